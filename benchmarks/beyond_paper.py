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
records. ``noise``: the 1-D e1 MLE under a variance map, correlated Gaussian and Poisson noise
(Newton on each model's own likelihood), raw and first-order corrected, vs S/N.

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


def noise_model_rows(snrs, n_pairs, key):
    """1-D e1 MLE under a variance map, correlated Gaussian and Poisson noise: MC vs predictions.

    Raw: mean error minus a zero-mean control variate; first-order corrected: e1 - b1(e1) per
    stamp, with b1 from the model's own noise (noise_bias vmapped over the estimates)."""
    import test_bias_noise_models as nm

    from numpyro_shapes.bias import noise_bias, second_order_bias

    def chunked(fn, x, size=500):  # bounded memory: the Poisson Cox-Snell route is (k, P)-sized per stamp
        x = jnp.asarray(x)
        return np.concatenate([np.asarray(fn(x[i : i + size])) for i in range(0, x.shape[0], size)])

    lines = ["| noise | S/N | stamps | b1 + b2 (pred.) | raw (MC) | b2 - b1[b1] (pred.) | 1st-order corrected (MC) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    mu0 = nm._render_e1(jnp.asarray(0.3))
    for j, snr in enumerate(snrs):
        sigma = float(sims.noise_sigma_for_snr(snr))
        k = jax.random.fold_in(key, 1000 + j)
        for kind in ("variance map", "correlated", "Poisson"):
            if kind == "Poisson":
                sky = 50.0
                amp = snr * np.sqrt(sky) / float(sims.reference_norm())
                rate0 = sky + nm._render_e1(jnp.asarray(0.3), amp)
                n = 2 * n_pairs
                data = jax.random.poisson(k, rate0, (n, 100)).astype(jnp.float64)
                rate = lambda b: sky + nm._render_e1(b, amp)  # noqa: E731

                def derivs(b, d):
                    m, m1, m2 = nm._derivs(rate, b)
                    return jnp.sum((d / m - 1) * m1), jnp.sum((d / m - 1) * m2 - d * m1**2 / m**2)

                e1 = np.asarray(nm._newton(derivs, data))
                _, m1, _ = nm._derivs(rate, jnp.asarray(0.3))
                cv = np.asarray((data - rate0) @ (m1 / rate0)) / float(jnp.sum(m1**2 / rate0))
                b_at = jax.jit(jax.vmap(lambda b: noise_bias(nm._poisson_model, {"e1": b}, amp=amp, sky=sky).first_order[0]))
                t1 = noise_bias(nm._poisson_model, {"e1": 0.3}, amp=amp, sky=sky)
                pred_raw, pred_first = float(t1.first_order[0]), None
                first = e1 - chunked(b_at, np.where(np.abs(e1) < 1, e1, 0.3))
                ok = np.isfinite(first) & (np.abs(e1) < 1)
                rows = {"raw": (e1 - 0.3 - cv)[ok], "first": (first - 0.3 - cv)[ok]}
            else:
                if kind == "correlated":
                    tril = jnp.linalg.cholesky(jnp.asarray(nm._covariance(sigma)))
                    linv = jax.scipy.linalg.solve_triangular(tril, jnp.eye(100), lower=True)
                    noise = jax.random.normal(k, (n_pairs, 100)) @ tril.T
                    white = lambda b, linv=linv: linv @ nm._render_e1(b)  # noqa: E731
                    to_white = lambda d, linv=linv: linv @ d  # noqa: E731
                    model, kw = nm._correlated_model, dict(tril=tril)
                else:
                    smap = jnp.asarray(nm._sigma_map(sigma)).ravel()
                    noise = jax.random.normal(k, (n_pairs, 100)) * smap
                    white = lambda b, smap=smap: nm._render_e1(b) / smap  # noqa: E731
                    to_white = lambda d, smap=smap: d / smap  # noqa: E731
                    model, kw = nm._gaussian_e1, dict(noise_sigma=smap)
                data = jnp.concatenate([mu0 + noise, mu0 - noise])

                def derivs(b, d, white=white, to_white=to_white):
                    m, m1, m2 = nm._derivs(white, b)
                    r = to_white(d) - m
                    return jnp.sum(r * m1), jnp.sum(r * m2 - m1**2)

                e1 = np.asarray(nm._newton(derivs, data))
                _, m1, _ = nm._derivs(white, jnp.asarray(0.3))
                z1 = np.asarray(jax.vmap(to_white)(noise) @ m1)
                cv = z1**2 / float(jnp.sum(m1**2)) - 1.0
                b_at = jax.jit(jax.vmap(lambda b: noise_bias(model, {"e1": b}, **kw).first_order[0]))
                t2 = second_order_bias(model, {"e1": 0.3}, **kw)
                pred_raw, pred_first = float(t2.first_order + t2.intrinsic), float(t2.residual_first_corrected)
                first = e1 - chunked(b_at, np.where(np.abs(e1) < 1, e1, 0.3))
                good = np.isfinite(first) & (np.abs(e1) < 1)  # plain Newton from the truth can diverge at low S/N
                ok = good[:n_pairs] & good[n_pairs:]
                pair = lambda x: ((x[:n_pairs] + x[n_pairs:]) / 2 - 0.3)[ok]  # noqa: E731
                rows = {}
                for name, x in (("raw", pair(e1)), ("first", pair(first))):
                    beta = np.cov(x, cv[ok])[0, 1] / np.var(cv[ok], ddof=1)
                    rows[name] = x - beta * cv[ok]
            stats = {name: (x.mean(), x.std(ddof=1) / np.sqrt(x.size)) for name, x in rows.items()}
            first_pred = "—" if pred_first is None else f"{pred_first:+.2e}"
            lines.append(f"| {kind} | {snr:g} | {int(np.sum(ok)) * (1 if kind == 'Poisson' else 2)}/{2 * n_pairs} | {pred_raw:+.2e} | {stats['raw'][0]:+.2e} ± {stats['raw'][1]:.1e} | "
                         f"{first_pred} | {stats['first'][0]:+.2e} ± {stats['first'][1]:.1e} |")
            print(lines[-1], flush=True)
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
    ap.add_argument("--six-order2", action="store_true",
                    help="also correct(order=2) in the 6free case (about 0.7 s per galaxy: the mean's 4th derivatives)")
    args = ap.parse_args(argv)
    BATCH = args.batch_size
    print(f"machine: {platform.machine()} {os.cpu_count()} cores; jax {jax.__version__}; numpyro_shapes {ns.__version__}")
    snrs = [float(s) for s in args.snr.split(",")]
    key = jax.random.PRNGKey(args.seed)
    flux = float(ns.render.flux_from_peak(E0, 1.2))
    records = []
    cases = args.cases.split(",")
    if "noise" in cases:
        print("1-D e1 MLE, other noise models:\n" + noise_model_rows(snrs, args.n_pairs, key))
        cases.remove("noise")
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
                records.append(run_case("e, size, flux, centroid free", k, snr, args.n_pairs, sims.PAPER, kw, truth, {}, args.six_order2))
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
