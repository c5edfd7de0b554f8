"""Throughput of fit_map against GalSim's adaptive moments on the same stamps.

Paper setup (10x10, r = 1.2, I0 = 1, e = (0.3, 0)) at S/N 20. Times, after compilation:
  * fit_map, 2 free parameters (e), MLE (3 starts) and MAP (1 start);
  * fit_map, 6 free parameters (e, size, flux, centroid), MAP (1 start);
  * galsim.hsm.FindAdaptiveMom on every stamp (the peer, same run, same machine).
Prints galaxies/s, the ratio to hsm, compile time, failure counts and peak memory.

    python benchmarks/bench_fit.py --n 10000
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import time

import jax

jax.config.update("jax_enable_x64", True)

import galsim
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist

import numpyro_shapes as ns
from numpyro_shapes.fit import fit_map


def _hsm(images: np.ndarray) -> tuple[float, int]:
    t = time.perf_counter()
    fails = 0
    for img in images:
        res = galsim.hsm.FindAdaptiveMom(galsim.Image(np.ascontiguousarray(img), scale=1.0), strict=False)
        fails += res.moments_status != 0
    return time.perf_counter() - t, fails


def _time_fit(images, sigma, batch_size, **kw):
    t = time.perf_counter()
    warm = fit_map(ns.galaxy_model, images[:batch_size], noise_sigma=sigma, batch_size=batch_size, **kw)
    jax.block_until_ready(warm.flat)
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    res = fit_map(ns.galaxy_model, images, noise_sigma=sigma, batch_size=batch_size, **kw)
    jax.block_until_ready(res.flat)
    return time.perf_counter() - t, compile_s, res


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=10000, help="stamps (default 10000)")
    ap.add_argument("--snr", type=float, default=20.0)
    ap.add_argument("--batch-size", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    e = jnp.array([0.3, 0.0])
    flux = float(ns.render.flux_from_peak(e, 1.2))
    st = ns.sims.noisy_stamps(jax.random.PRNGKey(args.seed), jnp.tile(e, (args.n, 1)), snr=args.snr)
    sigma = float(st.noise_sigma)
    images = np.asarray(st.image)
    print(f"machine: {platform.machine()} {platform.processor() or ''} {os.cpu_count()} cores; "
          f"jax {jax.__version__} ({jax.default_backend()}), galsim {galsim.__version__}")
    print(f"{args.n} stamps 10x10 at S/N {args.snr}")

    t_hsm, hsm_fail = _hsm(images)
    rate_hsm = args.n / t_hsm
    print(f"galsim.hsm.FindAdaptiveMom : {rate_hsm:10.1f} gal/s   failures {hsm_fail} ({100 * hsm_fail / args.n:.2f}%)")

    six = dict(
        prior=ns.EllipticityPrior(0.3), size=dist.LogNormal(jnp.log(1.2), 0.5),
        flux=dist.Normal(flux, 10 * flux), centroid=dist.Normal(jnp.zeros(2), 2.0).to_event(1), n_starts=1,
    )
    cases = {
        "fit_map 2-free MLE (3 starts)": dict(flux=flux),
        "fit_map 2-free MAP (1 start)": dict(flux=flux, prior=ns.EllipticityPrior(0.3), n_starts=1),
        "fit_map 6-free MAP (1 start)": six,
    }
    out = {"hsm_rate": rate_hsm, "hsm_failures": int(hsm_fail)}
    for name, kw in cases.items():
        t, comp, res = _time_fit(images, sigma, args.batch_size, **kw)
        rate = args.n / t
        c = res.status_counts()
        bad = args.n - c["CONVERGED"]
        print(f"{name:28s}: {rate:10.1f} gal/s   ratio to hsm {rate / rate_hsm:7.4f}   compile {comp:6.1f} s   "
              f"not converged {bad} {dict((k, v) for k, v in c.items() if v and k != 'CONVERGED')}")
        out[name] = {"rate": rate, "ratio": rate / rate_hsm, "compile_s": comp, "status": c}
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS {rss:.0f} MiB (chunks of {args.batch_size}: memory does not grow with --n beyond the stamps)")
    out["peak_rss_mib"] = rss
    return out


if __name__ == "__main__":
    main()
