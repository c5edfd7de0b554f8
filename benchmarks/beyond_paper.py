"""Monte Carlo tables for "Beyond the paper": multivariate second order, nuisance parameters, PSF.

For each case, antithetic noise pairs at the truth e = (0.3, 0) (the paper's galaxy), fitted
with ``fit_map(method="fast")`` and corrected with ``correct(order=1)`` and, where it is cheap
enough, ``correct(order=2)``. Every mean is a pair mean minus the exact quadratic noise term
(a control variate with known mean, see ``tests/test_bias_multivariate.py``), with its
standard error; beside it the prediction of the bias engine at the truth:

* raw: E theta_hat - theta = b1 + b2 (prior terms included);
* first-order corrected: b2 - b1[b1];
* second-order corrected: O(nu^-6), i.e. ~0.

Cases: ``2free`` (e1, e2 free, flux and size fixed: the MLE), ``6free`` (e, size, flux,
centroid free, broad priors: the MAP), ``psf`` (2 free with a Gaussian PSF of width 0.5, 1, 1.5
pixels); ``iso`` prints the first-order bias on the e1 and e2 axes with and without a free
centroid (predictions only; S/N: the first of ``--snr``). Prints markdown tables and writes JSON
records.

    python benchmarks/beyond_paper.py --cases 2free,6free,psf --n-pairs 4000 --out benchmarks/results/beyond_paper
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import numpyro.distributions as dist  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

import numpyro_shapes as ns  # noqa: E402
from numpyro_shapes import sims  # noqa: E402
from numpyro_shapes.bias import correct, multivariate_second_order  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
from test_bias_multivariate import _pair_stats, _quadratic_control_variate  # noqa: E402

E0 = jnp.array([0.3, 0.0])


BATCH = 512


def run_case(label, key, snr, n_pairs, setup, model_kw, truth, stamp_kw, order2):
    clean = sims.noiseless_stamps(E0, setup=setup, **stamp_kw)
    st = sims.noisy_stamps(key, jnp.tile(E0, (n_pairs, 1)), snr=snr, setup=setup, **stamp_kw)
    noise = st.image - clean.image[0]
    images = jnp.concatenate([clean.image[0] + noise, clean.image[0] - noise])
    sigma = float(st.noise_sigma)
    kw = dict(model_kw, psf_sigma=setup.psf_sigma) if setup.psf_sigma else dict(model_kw)
    t0 = time.perf_counter()
    fit = ns.fit_map(ns.galaxy_model, images, noise_sigma=sigma, method="fast", batch_size=BATCH, **kw)
    c1 = correct(fit, order=1)
    c2 = correct(fit, order=2) if order2 else None
    wall = time.perf_counter() - t0
    valid = c1.valid if c2 is None else c1.valid & c2.valid
    ok = np.asarray(valid[:n_pairs] & valid[n_pairs:])
    cv = _quadratic_control_variate(ns.galaxy_model, truth, noise, sigma, **kw)
    t = multivariate_second_order(ns.galaxy_model, truth, noise_sigma=sigma, **kw)
    flat_truth = np.asarray(ravel_pytree(truth)[0])
    names = fit.spec.flat_names
    rec = dict(case=label, snr=snr, n_pairs=n_pairs, pairs_used=int(ok.sum()), names=names, wall_s=wall,
               pred_b1=np.asarray(t.first_total).tolist(), pred_raw=np.asarray(t.first_total + t.second_total).tolist(),
               pred_first=np.asarray(t.residual_first_corrected).tolist())
    for name, est in [("raw", c1.raw), ("first", c1.estimate)] + ([("second", c2.estimate)] if c2 is not None else []):
        m, se = _pair_stats(est, flat_truth, cv, ok)
        rec[name], rec[name + "_se"] = m.tolist(), se.tolist()
    return rec


def table(records, component="e[0]"):
    lines = ["| case | S/N | pairs | b1 + b2 (pred.) | raw (MC) | b2 - b1[b1] (pred.) | 1st-order corrected (MC) | 2nd-order corrected (MC) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in records:
        i = r["names"].index(component)
        f = lambda v, s: f"{v[i]:+.2e} ± {s[i]:.1e}"  # noqa: E731
        second = f(r["second"], r["second_se"]) if "second" in r else "—"
        lines.append(f"| {r['case']} | {r['snr']:g} | {r['pairs_used']} | {r['pred_raw'][i]:+.2e} | {f(r['raw'], r['raw_se'])} | "
                     f"{r['pred_first'][i]:+.2e} | {f(r['first'], r['first_se'])} | {second} |")
    return "\n".join(lines)


def isotropy_table(snr=20.0, e_mods=(0.3, 0.5, 0.7, 0.8, 0.9)):
    """First-order MLE bias of the radial component on the e1 and e2 axes, e free vs e + centroid free."""
    from numpyro_shapes.bias import noise_bias

    sigma = float(sims.noise_sigma_for_snr(snr))
    centroid = dist.Normal(jnp.zeros(2), 2.0).to_event(1)
    lines = ["| e_mod | e free: on e1 axis | e free: on e2 axis | e + centroid free: on e1 axis | e + centroid free: on e2 axis |",
             "| --- | --- | --- | --- | --- |"]
    for emod in e_mods:
        row = []
        for extra in ({}, {"centroid": centroid}):
            for axis in (0, 1):
                e = jnp.zeros(2).at[axis].set(emod)
                params = {"e": e, **({"centroid": jnp.zeros(2)} if extra else {})}
                t = noise_bias(ns.galaxy_model, params, noise_sigma=sigma, flux=float(ns.render.flux_from_peak(e, 1.2)), free="e", **extra)
                row.append(f"{float(t.first_order[t.names.index(f'e[{axis}]')]):+.2e}")
        lines.append(f"| {emod:g} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def main(argv=None):
    global BATCH
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="2free,6free,psf")
    ap.add_argument("--n-pairs", type=int, default=4000)
    ap.add_argument("--snr", default="15,20,40")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    ap.add_argument("--batch-size", type=int, default=BATCH, help="fit_map chunk length")
    args = ap.parse_args(argv)
    BATCH = args.batch_size
    print(f"machine: {platform.machine()} {os.cpu_count()} cores; jax {jax.__version__}; numpyro_shapes {ns.__version__}")
    snrs = [float(s) for s in args.snr.split(",")]
    key = jax.random.PRNGKey(args.seed)
    flux = float(ns.render.flux_from_peak(E0, 1.2))
    records = []
    cases = args.cases.split(",")
    if "iso" in cases:
        print(f"first-order MLE bias of the radial component, S/N {snrs[0]:g}:\n" + isotropy_table(snrs[0]))
        cases.remove("iso")
    for case in cases:
        for j, snr in enumerate(snrs):
            k = jax.random.fold_in(key, 100 * j + len(records))
            if case == "2free":
                records.append(run_case("e1, e2 free (MLE)", k, snr, args.n_pairs, sims.PAPER, dict(flux=flux, free="e"), {"e": E0}, {}, True))
            elif case == "6free":
                kw = dict(size=dist.LogNormal(jnp.log(1.2), 1.0), flux=dist.Normal(flux, 10 * flux),
                          centroid=dist.Normal(jnp.zeros(2), 2.0).to_event(1), free="e")
                truth = {"centroid": jnp.zeros(2), "e": E0, "flux": jnp.asarray(flux), "size": jnp.asarray(1.2)}
                records.append(run_case("e, size, flux, centroid free", k, snr, args.n_pairs, sims.PAPER, kw, truth, {}, False))
            elif case == "psf":
                for psf in (0.5, 1.0, 1.5):
                    setup = sims.Setup(psf_sigma=psf)
                    records.append(run_case(f"e1, e2 free, PSF σ = {psf:g}", jax.random.fold_in(k, int(10 * psf)), snr, args.n_pairs,
                                            setup, dict(flux=flux, free="e"), {"e": E0}, {}, True))
            else:
                raise SystemExit(f"unknown case {case!r}")
            print(table(records[-1:]), flush=True)
    if records:
        print("\ne1 (component e[0]):\n" + table(records))
        print("\ne2 (component e[1]):\n" + table(records, "e[1]"))
    if args.out and records:
        os.makedirs(args.out, exist_ok=True)
        path = os.path.join(args.out, f"records_seed{args.seed}_{int(time.time())}.json")
        with open(path, "w") as fh:
            json.dump(records, fh, indent=1)
        print("wrote", path)


if __name__ == "__main__":
    main()
