"""Throughput of the catalogue runner: in-process, and on a Dask LocalCluster of 1 and 2 workers.

Writes ``--n`` stamps of the paper's setup (a prior population, S/N 20, noise per object) to an
uncompressed ``.npz`` and runs :func:`numpyro_shapes.catalogue.run_catalogue` (MAP + MLE with the
first-order correction, ``method="fast"``) on it. Every configuration is run twice: the first run
("cold") includes compilation; the second ("warm", same process or same cluster, so the compiled
fits are reused, ``--repeat`` times, the best kept) is the steady state that a survey-length run
sees. Prints galaxies/s of wall
time and galaxies per CPU-second (user + system time of the processes doing the fits: this
process in-process, the workers on Dask), which stays meaningful on a shared, busy machine.

Run: python benchmarks/bench_catalogue.py [--n 4096] [--chunk-size 1024] [--workers 1 2]
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np

from numpyro_shapes import catalogue, sims


def make_input(path: Path, n: int, snr: float, seed: int = 0) -> None:
    e = sims.population(jax.random.PRNGKey(seed), n)
    st = sims.noisy_stamps(jax.random.PRNGKey(seed + 1), e, snr=snr)
    np.savez(path, images=np.asarray(st.image), noise_sigma=np.full(n, float(st.noise_sigma)))


def _peak_rss_mib() -> float:
    """Peak resident memory of this process (``VmHWM``: reset at exec, unlike ``ru_maxrss``)."""
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def timed(label: str, fn, n: int, cpu=_cpu_seconds) -> dict:
    c0, t = cpu(), time.perf_counter()
    summary = fn()
    wall, c = time.perf_counter() - t, cpu() - c0
    conv = {k: v["CONVERGED"] for k, v in summary.status_counts.items()}
    print(f"{label:<34s} {wall:7.2f} s wall {n / wall:7.1f} gal/s | {c:7.2f} CPU-s {n / c:7.1f} gal/CPU-s  converged {conv}", flush=True)
    return {"label": label, "wall_s": wall, "rate": n / wall, "cpu_s": c, "rate_per_cpu": n / c}


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=4096)
    ap.add_argument("--chunk-size", type=int, default=1024)
    ap.add_argument("--snr", type=float, default=20.0)
    ap.add_argument("--workers", type=int, nargs="*", default=[1, 2])
    ap.add_argument("--estimators", default="map,mle")
    ap.add_argument("--repeat", type=int, default=3, help="warm runs per configuration (the best is reported)")
    ap.add_argument("--skip-in-process", action="store_true")
    args = ap.parse_args(argv)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} (1 min); "
          f"jax {jax.__version__}; n = {args.n}, chunk_size = {args.chunk_size}, estimators {args.estimators}", flush=True)
    work = Path(tempfile.mkdtemp(prefix="cat_bench_"))
    src = work / "stamps.npz"
    make_input(src, args.n, args.snr)
    kw = dict(chunk_size=args.chunk_size, estimators=args.estimators, overwrite=True, progress=False)
    rows = []
    if not args.skip_in_process:
        for run in ["cold"] + ["warm"] * args.repeat:
            rows.append(timed(f"in-process ({run})", lambda: catalogue.run_catalogue(src, work / "inproc.parquet", **kw), args.n))
        print(f"  peak RSS of this process: {_peak_rss_mib():.0f} MiB", flush=True)
    if args.workers:
        from distributed import Client, LocalCluster

        for w in args.workers:
            with LocalCluster(n_workers=w, threads_per_worker=1, processes=True, dashboard_address=None) as lc, Client(lc) as client:
                def workers_cpu():
                    return sum(client.run(_cpu_seconds).values())

                for run in ["cold"] + ["warm"] * args.repeat:
                    rows.append(timed(f"LocalCluster {w} worker(s) ({run})",
                                      lambda: catalogue.run_catalogue(src, work / f"dask{w}.parquet", scheduler=client, **kw),
                                      args.n, cpu=workers_cpu))
                mem = client.run(_peak_rss_mib)
                print(f"  peak RSS per worker: {', '.join(f'{v:.0f}' for v in mem.values())} MiB", flush=True)
    best: dict = {}
    for r in rows:
        if "warm" in r["label"] and r["rate"] > best.get(r["label"], {"rate": 0})["rate"]:
            best[r["label"]] = r
    print("best warm runs:")
    for label, r in best.items():
        print(f"  {label:<34s} {r['rate']:7.1f} gal/s wall, {r['rate_per_cpu']:7.1f} gal/CPU-s, {r['cpu_s'] / r['wall_s']:.2f} cores busy")
    one, two = best.get("LocalCluster 1 worker(s) (warm)"), best.get("LocalCluster 2 worker(s) (warm)")
    if one and two:
        print(f"speed-up 1 -> 2 workers: {two['rate'] / one['rate']:.2f}x wall, CPU per galaxy x{one['rate_per_cpu'] / two['rate_per_cpu']:.2f}")
    return rows


if __name__ == "__main__":
    main()
