"""Time to a first fit in a fresh process, with and without JAX's persistent compilation cache.

Each case runs in a new Python process: import the package, simulate 16 paper stamps
(10 x 10, r = 1.2, e = (0.3, 0), S/N 20) and time the first ``fit_map`` call to its result
(compilation included), then a second call on new stamps (the compiled program reused). Four
settings per fit: no cache; a cold cache (an empty folder, filled by this process:
``enable_compilation_cache``, which also stores the traced programs); a warm cache (a later
process, the folder the cold run filled); the warm cache with ``programs=False`` (JAX's
compiled programs only: the model is traced again). The goal of the fast-fitter issue is a
first fit within 5 s, and within 2 s from the cache. Prints one line per case and appends a
JSON record to ``benchmarks/results/first_call.jsonl``.

    python benchmarks/bench_first_call.py
    python benchmarks/bench_first_call.py --methods fast robust --prior map
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

CHILD = """
import json, sys, time
t0 = time.perf_counter()
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpyro_shapes as ns
cache, method, prior, programs = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4] == "1"
if cache != "-":
    ns.enable_compilation_cache(cache, programs=programs)
t_import = time.perf_counter() - t0
flux = float(ns.render.flux_from_peak(jnp.array([0.3, 0.0]), 1.2, 1.0))
kw = dict(flux=flux, prior=ns.EllipticityPrior(0.3) if prior == "map" else None, method=method)
times = []
for seed in (0, 1):
    st = ns.sims.noisy_stamps(jax.random.PRNGKey(seed), jnp.tile(jnp.array([0.3, 0.0]), (16, 1)), snr=20.0)
    t = time.perf_counter()
    fit = ns.fit_map(ns.galaxy_model, st.image, noise_sigma=st.noise_sigma, **kw)
    jax.block_until_ready(fit.flat)
    times.append(time.perf_counter() - t)
print(json.dumps({"import_s": t_import, "first_s": times[0], "second_s": times[1],
                  "converged": int(fit.converged.sum()), "jax": jax.__version__}))
"""


def _child(cache: str, method: str, prior: str, programs: bool = True) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # XLA's defaults, as a user gets them
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(CHILD), cache, method, prior, "1" if programs else "0"], env=env,
                         capture_output=True, text=True, check=True)
    rec = json.loads(out.stdout.strip().splitlines()[-1])
    rec["process_s"] = time.perf_counter() - t
    return rec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--methods", nargs="+", default=["fast", "robust"], choices=("fast", "robust"))
    ap.add_argument("--prior", nargs="+", default=["mle"], choices=("mle", "map"))
    a = ap.parse_args()
    records = []
    for method in a.methods:
        for prior in a.prior:
            with tempfile.TemporaryDirectory(prefix="first_call_cache_") as d:
                for setting, cache, programs in (("no cache", "-", False), ("cold cache", d, True), ("warm cache", d, True),
                                                 ("warm, JAX's cache only", d, False)):
                    rec = {"method": method, "estimator": prior, "setting": setting, **_child(cache, method, prior, programs)}
                    records.append(rec)
                    print(f"{method:6s} {prior}  {setting:22s}: first fit {rec['first_s']:6.2f} s, second {rec['second_s']:5.2f} s, "
                          f"import {rec['import_s']:4.1f} s, whole process {rec['process_s']:5.1f} s, converged {rec['converged']}/16")
    out = Path(__file__).resolve().parent / "results" / "first_call.jsonl"
    out.parent.mkdir(exist_ok=True)
    with out.open("a") as f:
        f.write(json.dumps({"date": time.strftime("%Y-%m-%d %H:%M"), "machine": platform.machine(),
                            "cores": os.cpu_count(), "python": platform.python_version(), "records": records}) + "\n")
    print(f"appended to {out}")


if __name__ == "__main__":
    main()
