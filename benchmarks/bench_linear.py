"""Cost grows linearly with the work: ``fit_map`` + ``correct(order=1)`` + ``correct(order=2)``
on one batch of 10^3 to 10^5 stamps (the paper's 2-free MLE at S/N 20, ``method="fast"``).

Each size runs in a fresh subprocess: a warm-up call on up to 8192 of the stamps compiles every
program at the chunk lengths the whole batch uses, then the whole batch is timed stage by stage.
Prints the microseconds per galaxy of each stage and the subprocess's peak resident memory;
the per-galaxy cost should be constant within 20% and the memory bounded (the chunks, not the
batch, set the working set). Writes ``benchmarks/results/linear.json``.

    python benchmarks/bench_linear.py                      # 10^3, 10^4, 10^5
    python benchmarks/bench_linear.py --sizes 1000,20000
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def one(n: int) -> dict:
    import resource

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from numpyro_shapes import correct, fit_map, galaxy_model, sims

    sig = float(sims.noise_sigma_for_snr(20))
    st = sims.noisy_stamps(jax.random.PRNGKey(n), jnp.tile(jnp.array([0.3, 0.0]), (n, 1)), snr=20)
    images = jax.device_get(st.image)

    def stages(imgs) -> dict:
        t0 = time.perf_counter()
        fit = fit_map(galaxy_model, imgs, noise_sigma=sig, peak=1.0, method="fast")
        jax.block_until_ready(fit.flat)
        t1 = time.perf_counter()
        jax.block_until_ready(correct(fit, order=1).estimate)
        t2 = time.perf_counter()
        jax.block_until_ready(correct(fit, order=2).estimate)
        t3 = time.perf_counter()
        return {"fit": t1 - t0, "order1": t2 - t1, "order2": t3 - t2}

    # compiles every program at the chunk lengths of the full batch (fit: 512, order 1: 4096,
    # order 2: 128 rows; the fallback and screen refits at their fixed lengths)
    stages(images[: min(n, 8192)])
    t = stages(images)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    return {"n": n, "seconds": t, "us_per_galaxy": {k: 1e6 * v / n for k, v in t.items()}, "peak_rss_mib": rss}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1000,10000,100000")
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "linear.json"))
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(one(args.one)))
        return {}
    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        res = subprocess.run([sys.executable, os.path.abspath(__file__), "--one", str(n)], capture_output=True, text=True, check=True)
        row = json.loads(res.stdout.strip().splitlines()[-1])
        rows.append(row)
        u = row["us_per_galaxy"]
        print(f"n = {n:7d}: fit {u['fit']:8.1f} us/gal   order 1 {u['order1']:8.1f}   order 2 {u['order2']:8.1f}   "
              f"peak RSS {row['peak_rss_mib']:7.0f} MiB", flush=True)
    base = rows[0]["us_per_galaxy"]
    for r in rows[1:]:
        ratios = {k: r["us_per_galaxy"][k] / base[k] for k in base}
        print(f"per-galaxy cost at n = {r['n']} relative to n = {rows[0]['n']}: " + ", ".join(f"{k} {v:.2f}" for k, v in ratios.items()))
    out = {"date": time.strftime("%Y-%m-%d"), "cores": os.cpu_count(), "rows": rows}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(out, fh, indent=1)
    return out


if __name__ == "__main__":
    main()
