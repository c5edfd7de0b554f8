"""Ring test at survey scale: fit + first-order correction + shear for N galaxies per estimator.

Runs the ``reproduce`` ring stage (:mod:`numpyro_shapes.reproduce.ring`: the paper's 2-D ring,
|e_s| = 0.3, g = (0.01, 0), paired noise design, MLE and MAP with priors A and B) with
``--n`` stamps per estimator at each ``--snr``, and prints (and writes, with ``--out``) the
stage's own timing: seconds per estimator for the fast fits with their first-order terms
(``bias.fit_and_correct``), the robust fallback, the correction and the shear estimate,
after compilation (timed separately), plus the measured m11 of every catalogue.
The fitting issue's target: 10^6 galaxies in <= 5 min on the project's 2-core CPU.

    python benchmarks/bench_ring.py --n 1000000 --snr 20 --out benchmarks/results/ring
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np

from numpyro_shapes.reproduce import ring
from numpyro_shapes.reproduce._common import Config

FIELDS = ("snr", "estimators", "n_stamps", "rate", "seconds", "seconds_fit", "seconds_fallback", "seconds_correct",
          "seconds_shear", "seconds_stamps", "n_fast_failed", "n_rescued", "n_stamps_failed", "compile_seconds", "chunk",
          "m11", "m11_err", "m11_pred")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100_000, help="stamps per estimator and S/N point (multiple of 4; default 1e5)")
    ap.add_argument("--snr", type=float, nargs="+", default=[20.0])
    ap.add_argument("--batch-size", type=int, default=8192, help="stamps per compiled chunk (default 8192)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="folder for a JSON record")
    args = ap.parse_args(argv)
    snrs = tuple(float(v) for v in args.snr)
    # n(ν) = 4 ceil(per_snr2 ν²) base galaxies x 4 stamps: choose per_snr2 for n at the lowest S/N
    per = (args.n / 4) / min(snrs) ** 2
    cfg = Config(mode="full", seed=args.seed, ring_per_snr2=per, snr_ring=snrs, batch_size=args.batch_size,
                 show_progress=False)
    print(f"machine: {platform.machine()} {platform.processor() or ''} {os.cpu_count()} cores; jax {jax.__version__}")
    t = time.perf_counter()
    d = ring.compute(cfg)
    total = time.perf_counter() - t
    rec = {k: np.asarray(d[k]).tolist() for k in FIELDS}
    rec.update(seconds_stage=total, date=time.strftime("%Y-%m-%d %H:%M:%S"), argv=list(argv) if argv else None,
               machine=f"{platform.machine()} {os.cpu_count()} cores", jax=jax.__version__)
    labels = list(d["estimators"])
    for j, nu in enumerate(snrs):
        for i, lab in enumerate(labels):
            n = int(d["n_stamps"][i, j])
            sec = float(d["seconds"][i, j])
            print(f"ν={nu:g} {lab:6s}: {n} stamps in {sec:6.1f} s = {n / sec:7.0f} gal/s  -> 10^6 in {1e6 / (n / sec):5.0f} s "
                  f"(fit+terms {d['seconds_fit'][i, j]:.1f} s, fallback {d['seconds_fallback'][i, j]:.1f} s "
                  f"for {int(d['n_fast_failed'][i, j])} stamps, correct {d['seconds_correct'][i, j]:.2f} s, "
                  f"shear {d['seconds_shear'][i, j]:.2f} s); m11 per-galaxy corrected "
                  f"{d['m11'][i, 1, j]:+.5f} ± {d['m11_err'][i, 1, j]:.5f}")
    print(f"compile (per estimator) {np.round(d['compile_seconds'], 1).tolist()} s; stage total {total:.0f} s")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        path = out / f"ring_{int(args.n)}_{time.strftime('%Y%m%d-%H%M%S')}.json"
        path.write_text(json.dumps(rec, indent=1))
        print(f"wrote {path}")
    return rec


if __name__ == "__main__":
    main()
