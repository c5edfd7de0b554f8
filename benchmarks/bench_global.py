"""Does ``fit_map(method="fast")`` return the global mode? An independent global search says.

For each configuration (true e fixed at (0.3, 0) or drawn from the prior; MLE or MAP; 2 free
parameters, e, or 6, e, size, flux and centroid) at S/N 10:

  * ``fit_map(..., method="fast")`` with its defaults (the global-mode screen on, the robust
    fallback on), timed after a warm-up call of the same shape, beside
    ``galsim.hsm.FindAdaptiveMom`` on the same stamps in the same run;
  * the same without the screen (``screen_gap=None``), for the count it removes;
  * ``method="robust"`` (candidate grid, BFGS from three starts, edge probe), the reference the
    fast path must match to be the default (``--methods`` picks which of the three run);
  * for every galaxy flagged ``CONVERGED``, an independent search written here from NumPyro's
    own pieces (``numpyro.infer.util.log_density``, not the package's fitters): the log density
    on a dense Cartesian grid of ellipticities (spacing ``--step``, default 0.1, |e| <= 0.99) with the other
    parameters at the fitted mode, then damped Newton in every free parameter (unconstrained by
    NumPyro's ``biject_to``) from the best grid point farther than 0.15 from the fitted e whose
    density is within 8 of the mode's. A Newton end point above the fitted mode's log density
    by more than 1e-6 (a stationary point, decrement < 1e-10) proves the fit was not global.

Prints, per configuration and fit: the count of non-global modes flagged ``CONVERGED`` (goal 0), the count flagged ``MULTIMODAL``, the status counts and the fast fit's
throughput ratio to hsm; writes ``benchmarks/results/global.json``.

    python benchmarks/bench_global.py               # 10^5 stamps per configuration
    python benchmarks/bench_global.py --n 2000      # a quick look
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import galsim  # noqa: E402
import jax.flatten_util  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import numpyro.distributions as dist  # noqa: E402
from numpyro import handlers  # noqa: E402
from numpyro.distributions import biject_to  # noqa: E402
from numpyro.infer.util import log_density  # noqa: E402

import numpyro_shapes as ns  # noqa: E402
from numpyro_shapes import FitStatus, fit_map, galaxy_model, sims  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def _hsm_seconds(images: np.ndarray) -> float:
    t = time.perf_counter()
    for img in images:
        galsim.hsm.FindAdaptiveMom(galsim.Image(np.ascontiguousarray(img), scale=1.0), strict=False)
    return time.perf_counter() - t


def _config(name: str) -> tuple[dict, bool]:
    """(model arguments, prior-drawn truth) of a configuration ``{fixed,prior}-{mle,map}-{2,6}``."""
    truth, est, free = name.split("-")
    flux = float(ns.render.flux_from_peak(jnp.array([0.3, 0.0]), 1.2))
    if free == "2":
        kw = dict(peak=1.0)
        if est == "map":
            kw["prior"] = ns.EllipticityPrior(0.3)
    else:
        kw = dict(size=dist.LogNormal(jnp.log(1.2), 0.5), flux=dist.Normal(flux, 10 * flux),
                  centroid=dist.Normal(jnp.zeros(2), 2.0).to_event(1))
        if est == "map":
            kw["prior"] = ns.EllipticityPrior(0.3)
    return kw, truth == "prior"


def _grid(step: float, e_max: float = 0.99) -> np.ndarray:
    k = int(np.floor(e_max / step))
    ax = step * np.arange(-k, k + 1)
    x, y = np.meshgrid(ax, ax, indexing="ij")
    inside = x**2 + y**2 <= e_max**2
    return np.stack([x[inside], y[inside]], -1)


def _global_search(images, sig, kw, fit, grid: np.ndarray, chunk: int = 256):
    """Best log density found by the independent search per galaxy (``-inf`` where no rival
    basin was searched), and the ellipticity there."""
    names = fit.spec.names
    supports = {}

    def logp(img, params):
        return log_density(galaxy_model, (), dict(image=img, noise_sigma=sig, **kw), params)[0]

    trace = handlers.trace(handlers.seed(galaxy_model, 0)).get_trace(image=images[0], noise_sigma=sig, **kw)
    for k in names:
        supports[k] = biject_to(trace[k]["fn"].support)
    g = jnp.asarray(grid)

    def one(img, params, lp_mode):
        # the dense grid, other parameters at the mode
        lp_grid = jax.vmap(lambda e: logp(img, {**params, "e": e}))(g)
        far = jnp.linalg.norm(g - params["e"], axis=-1) > 0.15
        score = jnp.where(far & jnp.isfinite(lp_grid), lp_grid, -jnp.inf)
        j = jnp.argmax(score)
        searched = score[j] > lp_mode - 8.0
        u0 = {k: supports[k].inv(v) for k, v in {**params, "e": g[j]}.items()}
        flat0, unravel = jax.flatten_util.ravel_pytree(u0)

        def f(u):  # -log p at the constrained point (no Jacobian: the mode in the model's parameters)
            x = unravel(u)
            v = -logp(img, {k: supports[k](x[k]) for k in names})
            return jnp.where(jnp.isfinite(v), v, jnp.inf)

        def newton(u, _):
            val, gr = jax.value_and_grad(f)(u)
            h = jax.hessian(f)(u)
            w, v = jnp.linalg.eigh(0.5 * (h + h.T))
            step = -v @ ((v.T @ gr) / jnp.maximum(jnp.abs(w), 1e-8))
            ts = 2.0 ** -jnp.arange(10.0)
            fs = jax.vmap(lambda t: f(u + t * step))(ts)
            i = jnp.argmin(fs)
            return jnp.where(fs[i] <= val, u + ts[i] * step, u), None

        u, _ = jax.lax.scan(newton, flat0, None, length=40)
        val, gr = jax.value_and_grad(f)(u)
        h = jax.hessian(f)(u)
        dec = gr @ jnp.linalg.solve(h, gr)
        stationary = jnp.isfinite(val) & (dec < 1e-10)
        x = unravel(u)
        best = jnp.where(searched & stationary, -val, -jnp.inf)
        return best, supports["e"](x["e"])

    run = jax.jit(jax.vmap(one))
    lps, es = [], []
    params = {k: np.asarray(v) for k, v in fit.params.items()}
    lp_mode = np.asarray(fit.log_density)
    n = images.shape[0]
    for i in range(0, n, chunk):
        sl = slice(i, min(i + chunk, n))
        m = sl.stop - sl.start
        pad = lambda a: np.concatenate([a, np.repeat(a[-1:], chunk - m, 0)]) if m < chunk else a  # noqa: E731
        b, e = run(pad(np.asarray(images[sl])), {k: pad(v[sl]) for k, v in params.items()}, pad(lp_mode[sl]))
        lps.append(np.asarray(b)[:m])
        es.append(np.asarray(e)[:m])
    return np.concatenate(lps), np.concatenate(es)


def run_config(name: str, n: int, step: float, seed: int, methods: tuple[str, ...] = ("screen", "no_screen", "robust")) -> dict:
    kw, prior_truth = _config(name)
    key_e, key_n = jax.random.split(jax.random.PRNGKey(seed))
    e_true = sims.population(key_e, n, 0.3) if prior_truth else jnp.tile(jnp.array([0.3, 0.0]), (n, 1))
    st = sims.noisy_stamps(key_n, e_true, snr=10)
    sig = float(st.noise_sigma)
    images = np.asarray(st.image)
    out = {"n": n}
    for label in methods:
        extra = {"screen": dict(method="fast"), "no_screen": dict(method="fast", screen_gap=None), "robust": dict(method="robust")}[label]
        fit_map(galaxy_model, images, noise_sigma=sig, **extra, **kw)  # warm-up: every program it runs compiled
        t = time.perf_counter()
        fit = fit_map(galaxy_model, images, noise_sigma=sig, **extra, **kw)
        t_fit = time.perf_counter() - t
        t_hsm = _hsm_seconds(images)
        status = np.asarray(fit.status)
        conv = status == FitStatus.CONVERGED
        lp_g, e_g = _global_search(images[conv], sig, kw, _sub(fit, conv), _grid(step))
        lp_fit = np.asarray(fit.log_density)[conv]
        missed = lp_g > lp_fit + 1e-6
        non_global = int(np.sum(missed))
        out[label] = {
            "seconds": t_fit, "rate": n / t_fit, "hsm_rate": n / t_hsm, "ratio_to_hsm": t_hsm / t_fit,
            "status_counts": {s.name: int(np.sum(status == s)) for s in FitStatus},
            "non_global_converged": non_global, "rival_searched": int(np.sum(np.isfinite(lp_g))),
            # the stamps to study: index in the run (same seed and n), the fit's e and log density,
            # the higher mode's e and log density found by the independent search
            "non_global": [{"index": int(i), "e_fit": np.asarray(fit.params["e"])[i].tolist(), "lp_fit": float(a),
                            "e_global": np.asarray(eg).tolist(), "lp_global": float(b)}
                           for i, a, b, eg in zip(np.flatnonzero(conv)[missed], lp_fit[missed], lp_g[missed], e_g[missed])],
        }
        c = out[label]
        print(f"{name:16s} {label:9s}: non-global CONVERGED {non_global:4d} / {int(conv.sum())}   "
              f"MULTIMODAL {c['status_counts']['MULTIMODAL']:4d}   {c['rate']:8.0f} gal/s   ratio to hsm {c['ratio_to_hsm']:.3f}   "
              f"{c['status_counts']}", flush=True)
    return out


def _sub(fit, rows):
    """The rows ``rows`` of a MapFit: every per-galaxy field (its static spec kept)."""
    return fit._replace(**{k: jax.tree_util.tree_map(lambda a: np.asarray(a)[rows], getattr(fit, k))
                           for k in fit._fields if k != "spec" and getattr(fit, k) is not None})


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100_000, help="stamps per configuration (default 10^5)")
    ap.add_argument("--configs", default="fixed-mle-2,fixed-map-2,prior-mle-2,prior-map-2,fixed-mle-6,fixed-map-6,prior-mle-6,prior-map-6")
    ap.add_argument("--step", type=float, default=0.1, help="spacing of the independent search's grid (default 0.1)")
    ap.add_argument("--seed", type=int, default=202)
    ap.add_argument("--methods", default="screen,no_screen,robust",
                    help="fits to check: the fast path with its screen, without it, and the robust path")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "global.json"))
    args = ap.parse_args(argv)
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__}, galsim {galsim.__version__}")
    res = {"n": args.n, "step": args.step, "seed": args.seed, "jax": jax.__version__, "cores": os.cpu_count(),
           "date": time.strftime("%Y-%m-%d"), "configs": {}}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    for name in args.configs.split(","):
        res["configs"][name] = run_config(name, args.n, args.step, args.seed, tuple(args.methods.split(",")))
        with open(args.out, "w") as fh:  # after every configuration: a long run keeps what it measured
            json.dump(res, fh, indent=1)
    return res


if __name__ == "__main__":
    main()
