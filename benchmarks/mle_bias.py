"""The 1-D MLE's mean noise bias from many noisy stamps, beside the first-order prediction.

Paper setup (10x10, r = 1.2, I0 = 1), true e = (0.3, 0), only e1 free (flux fixed), at the
given S/N values. Antithetic noise (each noise field n is also used as -n) cancels the odd
orders of the noise expansion in the mean and shrinks its scatter; the standard error is
computed over the antithetic pairs, so it is honest. Failed fits are counted and excluded.

    python benchmarks/mle_bias.py --n 100000 --snr 20 40
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np

import numpyro_shapes as ns
from numpyro_shapes.fit import fit_map


def measure(n: int, snr: float, seed: int = 0, chunk: int = 8192) -> dict:
    """Mean bias of the e1 MLE over ``n`` stamps (n/2 antithetic pairs) at S/N ``snr``."""
    e = jnp.array([0.3, 0.0])
    flux = float(ns.render.flux_from_peak(e, 1.2))
    clean = ns.sims.noiseless_stamps(e).image.reshape(10, 10)
    sigma = float(ns.sims.noise_sigma_for_snr(snr))
    kw = dict(noise_sigma=sigma, flux=flux, free="e1", method="fast", batch_size=chunk)
    key = jax.random.PRNGKey(seed)
    pair_means, failed, t0 = [], 0, time.perf_counter()
    for start in range(0, n // 2, chunk // 2):
        m = min(chunk // 2, n // 2 - start)
        key, sub = jax.random.split(key)
        noise = sigma * jax.random.normal(sub, (m,) + clean.shape)
        res = fit_map(ns.galaxy_model, jnp.concatenate([clean + noise, clean - noise]), **kw)
        est = np.asarray(res.params["e1"]).reshape(2, m)
        ok = np.asarray(res.converged).reshape(2, m)
        failed += int(np.sum(~ok))
        both = ok.all(axis=0)
        pair_means.append(0.5 * (est[0, both] + est[1, both]) - 0.3)
    d = np.concatenate(pair_means)
    terms = ns.bias.noise_bias(ns.galaxy_model, {"e1": jnp.asarray(0.3)}, noise_sigma=sigma, flux=flux, free="e1")
    return {
        "snr": snr, "n": 2 * d.size, "failed": failed, "bias": float(d.mean()),
        "se": float(d.std(ddof=1) / np.sqrt(d.size)), "first_order": float(terms.first_order[0]),
        "seconds": time.perf_counter() - t0,
    }


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100000)
    ap.add_argument("--snr", type=float, nargs="+", default=[20.0, 40.0])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rows = []
    for snr in args.snr:
        r = measure(args.n, snr, args.seed)
        rows.append(r)
        z = (r["bias"] - r["first_order"]) / r["se"]
        print(f"S/N {snr:5.1f}: n {r['n']:7d} (failed {r['failed']})  <e1_hat - e1> = {r['bias']:.3e} ± {r['se']:.1e}   "
              f"first-order b1 = {r['first_order']:.3e}   (measured - b1)/se = {z:+.1f}   [{r['seconds']:.0f} s]", flush=True)
    return rows


if __name__ == "__main__":
    main()
