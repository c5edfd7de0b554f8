"""Ring-test throughput: fit + first-order correction + shear estimate, in galaxies/s.

A ring of |e_s| = 0.3 (paper setup, 10x10, r = 1.2, I0 = 1) lensed by g = (0.01, 0), noisy
stamps at S/N --snr, then per stage (after compilation, which is timed separately):

  * fit_map (2 free: e), MLE and MAP (prior A), with the default 3 BFGS starts and with 1;
  * bias.correct (first-order per-galaxy correction);
  * shear.estimate (raw and corrected) -- negligible.

Prints galaxies/s per stage, the end-to-end rate and the extrapolated wall time for the
issue's target of 10^6 galaxies (target: <= 5 min on this machine).

    python benchmarks/bench_shear.py --n 4096
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp

import numpyro_shapes as ns
from numpyro_shapes import shear, sims


def _timed(fn):
    t = time.perf_counter()
    out = fn()
    jax.block_until_ready(jax.tree_util.tree_leaves(out))
    return out, time.perf_counter() - t


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=4096, help="galaxies (default 4096)")
    ap.add_argument("--snr", type=float, default=20.0)
    ap.add_argument("--batch-size", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    n, bs = args.n, min(args.batch_size, args.n)

    e_s = sims.ring(n, 0.3)
    e = shear.lens(e_s, jnp.array([0.01, 0.0]))
    flux0 = float(sims.PAPER.flux(jnp.asarray(sims.PAPER.e_ref)))
    clean = sims.noiseless_stamps(e)
    scale = flux0 / clean.flux  # rescale every stamp to one fitted flux (likelihood unchanged)
    sigma = float(sims.noise_sigma_for_snr(args.snr))
    noise = jax.random.normal(jax.random.PRNGKey(args.seed), clean.image.shape)
    images = (clean.image + sigma * noise) * scale[:, None, None]
    sig = sigma * scale
    R = shear.responsivity_ring(0.3)
    print(f"machine: {platform.machine()} {platform.processor() or ''} {os.cpu_count()} cores; "
          f"jax {jax.__version__} ({jax.default_backend()}); load average {os.getloadavg()[0]:.1f}")
    print(f"ring test: {n} galaxies |e_s| = 0.3, g = (0.01, 0), S/N {args.snr}, batch {bs}")

    cases = {
        "MLE, 3 starts": dict(),
        "MLE, 1 start": dict(n_starts=1),
        "MAP A, 3 starts": dict(prior=ns.EllipticityPrior(0.3)),
        "MAP A, 1 start": dict(prior=ns.EllipticityPrior(0.3), n_starts=1),
    }
    out = {}
    for name, kw in cases.items():
        def fit(imgs=images, s=sig, kw=kw):
            return ns.fit_map(ns.galaxy_model, imgs, noise_sigma=s, flux=flux0, batch_size=bs, **kw)

        _, t_comp = _timed(lambda: fit(images[:bs], sig[:bs]))
        res, t_fit = _timed(fit)
        cor, t_cor = _timed(lambda: ns.correct(res))  # includes its compilation (correct() jits per call)
        (g_raw, g_pg), t_est = _timed(lambda: (
            shear.estimate(res.ellipticity(), R, valid=cor.valid).g,
            shear.estimate(shear.corrected_ellipticity(cor), R, valid=cor.valid).g,
        ))
        total = t_fit + t_cor + t_est
        rate = n / total
        c = res.status_counts()
        print(f"{name:16s}: fit {n / t_fit:8.1f} gal/s  correct {n / t_cor:8.1f} gal/s  estimate {n / t_est:10.0f} gal/s  "
              f"| end-to-end {rate:7.1f} gal/s -> 10^6 in {1e6 / rate / 60:6.1f} min  (fit compile {t_comp:5.1f} s; "
              f"not converged {n - c['CONVERGED']}; g_raw {float(g_raw[0]):+.4f}, g_pg {float(g_pg[0]):+.4f})")
        out[name] = {"fit_rate": n / t_fit, "correct_rate": n / t_cor, "rate": rate, "minutes_for_1e6": 1e6 / rate / 60}
    return out


if __name__ == "__main__":
    main()
