"""Throughput of fit_map (and the bias correction) against GalSim's adaptive moments.

Paper setup (10x10, r = 1.2, I0 = 1, e = (0.3, 0)) at S/N 20. Times, after compilation:
  * galsim.hsm.FindAdaptiveMom on every stamp (the peer, same run, same machine);
  * fit_map method="fast" and "robust": 2 free parameters (e), MLE and MAP (the fast fits with
    fit_map's default coarse Gauss-Newton steps, galaxy_model.coarse_kwargs, and the fast MAP
    also without them, coarse_kwargs=None); 6 free parameters (e, size, flux, centroid), MAP;
  * bias.correct (first order) on the 2-free MAP fits, alone and fit + correction, and the two
    in one pass (bias.fit_and_correct);
  * optionally (--stream N) N stamps simulated and fitted chunk by chunk, printing the
    resident memory after each chunk (bounded: it must not grow with N).
Prints galaxies/s, the ratio to hsm, compile time and failure counts. Each timed call is
paired with an hsm run on the same stamps right before it, and the ratio is the median of the
per-pair ratios (``--reps``, default 3): this machine's speed drifts by tens of percent within
minutes, so one hsm timing at the start does not measure the ratio.

    python benchmarks/bench_fit.py --n 10000
    python benchmarks/bench_fit.py --n 2000 --cases fast --stream 200000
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


def _paired(run, images: np.ndarray, reps: int) -> tuple[float, float, float]:
    """``run()`` timed ``reps`` times, each right after hsm on the same stamps.

    This machine's speed drifts by tens of percent within minutes, so a ratio against one
    hsm timing at the start of the run is not a measurement. Each pair is timed back to back
    and the ratio reported is the median of the per-pair ratios (hsm seconds / our seconds);
    also returned: the median seconds of ``run`` and of hsm."""
    t_run, t_hsm = [], []
    for _ in range(max(int(reps), 1)):
        t_hsm.append(_hsm(images)[0])
        t = time.perf_counter()
        run()
        t_run.append(time.perf_counter() - t)
    ratios = [h / r for h, r in zip(t_hsm, t_run)]
    return float(np.median(ratios)), float(np.median(t_run)), float(np.median(t_hsm))


def _time_fit(images, sigma, batch_size, reps: int = 1, **kw):
    """Median ratio to hsm, median seconds for the fit after compilation, the compile time,
    and the result.

    The first call fits every stamp (so whatever it compiles, the quick pass, the refits of
    what it leaves and the robust fallback, is compiled before the timed calls); its excess
    over the median timed call is reported as the compile time. Each timed call is paired with
    an hsm run on the same stamps (:func:`_paired`)."""
    out = []

    def fit():
        out.append(fit_map(ns.galaxy_model, images, noise_sigma=sigma, batch_size=batch_size, **kw))
        jax.block_until_ready(out[-1].flat)

    t = time.perf_counter()
    fit()
    first = time.perf_counter() - t
    ratio, run, _ = _paired(fit, images, reps)
    return ratio, run, first - run, out[-1]


def _rss_mib() -> float:
    """Current resident set size (Linux /proc; falls back to the peak)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _stream(n_total: int, chunk: int, snr: float, flux: float, seed: int) -> None:
    """Simulate and fit ``n_total`` stamps chunk by chunk; only per-chunk summaries are kept."""
    e = jnp.array([0.3, 0.0])
    key = jax.random.PRNGKey(seed + 1)
    done, failed, sum_e, t0 = 0, 0, 0.0, time.perf_counter()
    rss = []
    while done < n_total:
        key, sub = jax.random.split(key)
        m = min(chunk, n_total - done)
        st = ns.sims.noisy_stamps(sub, jnp.tile(e, (chunk, 1)), snr=snr)
        res = fit_map(ns.galaxy_model, st.image, noise_sigma=st.noise_sigma, flux=flux, method="fast", batch_size=chunk)
        ok = np.asarray(res.converged)[:m]
        failed += int(np.sum(~ok))
        sum_e += float(np.sum(np.asarray(res.flat)[:m][ok, 0]))
        done += m
        rss.append(_rss_mib())
        if len(rss) in (1, 2, 5, 10, 20, 50, 100, 200) or done >= n_total:
            print(f"  streamed {done:9d} stamps: {done / (time.perf_counter() - t0):8.1f} gal/s, RSS {rss[-1]:7.0f} MiB, "
                  f"failed {failed}, mean e1 {sum_e / max(done - failed, 1):.5f}", flush=True)
    print(f"  RSS after first chunk {rss[0]:.0f} MiB, after last {rss[-1]:.0f} MiB (max {max(rss):.0f})")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=10000, help="stamps (default 10000)")
    ap.add_argument("--snr", type=float, default=20.0)
    ap.add_argument("--batch-size", type=lambda v: v if v == "auto" else int(v), default="auto",
                    help="fit_map's batch_size: 'auto' (default, its own choice) or galaxies per compiled chunk")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cases", default="all", choices=["all", "fast", "robust"], help="which fit methods to time")
    ap.add_argument("--reps", type=int, default=3, help="timed calls per case, each paired with an hsm run (default 3)")
    ap.add_argument("--stream", type=int, default=0, help="also stream this many stamps through method='fast' in chunks")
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
        flux=dist.Normal(flux, 10 * flux), centroid=dist.Normal(jnp.zeros(2), 2.0).to_event(1),
    )
    cases = {}
    if args.cases in ("all", "fast"):
        cases.update({
            "fast 2-free MLE": dict(flux=flux, method="fast"),
            "fast 2-free MAP": dict(flux=flux, prior=ns.EllipticityPrior(0.3), method="fast"),
            "fast 2-free MAP, no coarse GN": dict(flux=flux, prior=ns.EllipticityPrior(0.3), method="fast",
                                                  coarse_kwargs=None),
            "fast 6-free MAP": dict(six, method="fast"),
        })
    if args.cases in ("all", "robust"):
        cases.update({
            "robust 2-free MLE (3 starts)": dict(flux=flux),
            "robust 2-free MAP (1 start)": dict(flux=flux, prior=ns.EllipticityPrior(0.3), n_starts=1),
            "robust 6-free MAP (1 start)": dict(six, n_starts=1),
        })
    out = {"hsm_rate": rate_hsm, "hsm_failures": int(hsm_fail)}
    map_fit = None
    for name, kw in cases.items():
        ratio, t, comp, res = _time_fit(images, sigma, args.batch_size, reps=args.reps, **kw)
        rate = args.n / t
        c = res.status_counts()
        bad = args.n - c["CONVERGED"]
        print(f"{name:28s}: {rate:10.1f} gal/s   ratio to hsm {ratio:7.4f}   compile {comp:6.1f} s   "
              f"not converged {bad} {dict((k, v) for k, v in c.items() if v and k != 'CONVERGED')}", flush=True)
        out[name] = {"rate": rate, "ratio": ratio, "compile_s": comp, "status": c, "seconds": t}
        if "2-free MAP" in name and map_fit is None:  # the first MAP case gets the correction timing
            map_fit = (name, t, ratio, res)
    if map_fit is not None:
        name, t_fit, ratio_fit, res = map_fit
        t = time.perf_counter()
        jax.block_until_ready(ns.bias.correct(res).estimate)  # compile + run
        t_first = time.perf_counter() - t
        t = time.perf_counter()
        jax.block_until_ready(ns.bias.correct(res).estimate)
        t_corr = time.perf_counter() - t
        rate_c = args.n / t_corr
        rate_fc = args.n / (t_fit + t_corr)
        print(f"{'correct(order=1)':28s}: {rate_c:10.1f} gal/s   (first call incl. compile {t_first:.1f} s)")
        print(f"{name + ' + correct':28s}: {rate_fc:10.1f} gal/s   ratio to hsm {ratio_fit * t_fit / (t_fit + t_corr):7.4f}")
        out["correct"] = {"rate": rate_c, "fit_plus_correct_rate": rate_fc, "ratio": ratio_fit * t_fit / (t_fit + t_corr)}
        # the same fit and correction in one pass (the terms from the fit's own derivatives);
        # also without the coarse Gauss-Newton steps where that case was timed
        for fused_name in [name] + [k for k in cases if "no coarse" in k]:
            kw = dict(cases[fused_name], batch_size=args.batch_size, noise_sigma=sigma)
            fused_out = []

            def fused_run():
                fused_out.append(ns.bias.fit_and_correct(ns.galaxy_model, images, **kw)[1])
                jax.block_until_ready(fused_out[-1].estimate)

            fused_run()  # compile
            ratio_f, t_fused, _ = _paired(fused_run, images, args.reps)
            rate_f = args.n / t_fused
            same = float(np.nanmax(np.abs(np.asarray(fused_out[-1].estimate) - np.asarray(ns.bias.correct(res).estimate))))
            print(f"{fused_name + ', fit_and_correct':28s}: {rate_f:10.1f} gal/s   ratio to hsm {ratio_f:7.4f}   "
                  f"max |difference| from fit + correct {same:.1e}", flush=True)
            out["fit_and_correct" if fused_name == name else f"fit_and_correct ({fused_name})"] = {
                "rate": rate_f, "ratio": ratio_f, "max_abs_difference": same}
    if args.cases in ("all", "fast"):
        # the cost of the second-order transform (1-D fits, as in the paper)
        one_d = dict(flux=flux, free="e1", prior=ns.EllipticityPrior1D(0.3), method="fast")
        _, t_fit, _, res1 = _time_fit(images, sigma, args.batch_size, **one_d)
        for order in (1, 2):
            jax.block_until_ready(ns.bias.correct(res1, order=order).estimate)  # compile
            t = time.perf_counter()
            jax.block_until_ready(ns.bias.correct(res1, order=order).estimate)
            dt = time.perf_counter() - t
            print(f"1-D MAP fit {args.n / t_fit:8.1f} gal/s; correct(order={order}) {args.n / dt:10.1f} gal/s "
                  f"({1e6 * dt / args.n:.1f} us/galaxy)", flush=True)
            out[f"correct_1d_order{order}"] = {"rate": args.n / dt, "us_per_galaxy": 1e6 * dt / args.n}
    if args.stream:
        chunk = 512 if args.batch_size == "auto" else args.batch_size
        print(f"streaming {args.stream} stamps in chunks of {chunk} (method='fast', 2-free MLE):")
        _stream(args.stream, chunk, args.snr, flux, args.seed)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS {rss:.0f} MiB (batch_size {args.batch_size}: memory does not grow with --n beyond the stamps)")
    out["peak_rss_mib"] = rss
    return out


if __name__ == "__main__":
    main()
