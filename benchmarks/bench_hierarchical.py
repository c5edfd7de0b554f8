"""Hierarchical (two-stage) shear inference: m at low S/N, coverage, and wall time vs n_gal.

The paper's setup (10x10, r = 1.2, I0 = 1, no PSF); intrinsic ellipticities from
EllipticityPrior(0.3); a constant shear. Stage 1: per-galaxy draws of the lensed e under the
interim prior EllipticityPrior(0.3) with ``posterior.sample(method="laplace-is")`` on the
generative model (size and peak brightness I0 = 1 fixed, the flux following e; see MODEL);
stage 2:
``hierarchical.shear_posterior`` (NUTS), ``hierarchical.shear_laplace`` (Newton mode) and
``hierarchical.shear_moments`` (posterior mean by Gauss-Hermite quadrature).

Subcommands (each writes a JSON record under --out):

  m         paired +g/-g simulations at --snr (default 10): every base galaxy with a noise field
            n gives (e_s, +g, n), (e_s, +g, -n), (e_s, -g, n), (e_s, -g, -n). m_i =
            (g_hat(+g) - g_hat(-g))_i / (2 g_i) - 1, c = (g_hat(+g) + g_hat(-g))/2, for the
            hierarchical posterior mean (by quadrature, shear_moments; and with --nuts by NUTS,
            the same key for both catalogues), the hierarchical mode, and the first-order
            per-galaxy corrected MAP (fit_map(method="fast") + bias.correct(order=1) +
            shear.estimate) on the same fits. Errors: for the hierarchical estimators from the
            per-galaxy influence functions summed over each base galaxy's four stamps (the
            independent units), checked against the scatter between --batches independent
            sub-catalogues; for the MAP from shear.multiplicative_bias (group_size=2).
  coverage  --populations independent populations of --n-gal galaxies at each --snr, g = (0.02,
            -0.01): fraction of 68% and 95% equal-tailed NUTS intervals of g1 and g2 that contain
            the truth, with binomial errors (and the same for the Laplace intervals).
  timing    wall time vs n_gal of stage 1 (fit + laplace-is on real stamps) and of stage 2
            (Newton/Laplace, quadrature moments and NUTS, on draws replicated from the largest stage-1 run so that
            only the size changes), with log-log slopes (1 = linear).
  summary   combine the coverage records and the m runs found in --dir.

    python benchmarks/bench_hierarchical.py m --snr 10 --n-base 8192
    python benchmarks/bench_hierarchical.py coverage --snr 10 20 --populations 100 --n-gal 256
    python benchmarks/bench_hierarchical.py timing --n-gal 1000 10000 100000 --draws 32
    python benchmarks/bench_hierarchical.py summary --dir RESULTS   # combine coverage and m records
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
import warnings
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np

from numpyro_shapes import bias, hierarchical, posterior, shear, sims
from numpyro_shapes.distributions import EllipticityPrior
from numpyro_shapes.fit import fit_map
from numpyro_shapes.models import galaxy_model

#: The shear of the coverage and m runs.
SHEAR = (0.02, -0.01)
#: Population and interim prior width.
SIGMA_E = 0.3


def machine() -> str:
    return (f"{platform.machine()} {os.cpu_count()} cores, jax {jax.__version__} ({jax.default_backend()}), "
            f"load average {os.getloadavg()[0]:.1f}")


def stamps(e_true: jax.Array, noise: jax.Array, sigma: float) -> tuple[jax.Array, jax.Array]:
    """Paper stamps (peak I0 = 1, so the flux follows e) of true lensed ``e_true`` with unit noise
    fields ``noise`` scaled by ``sigma``; returns ``(images, noise_sigma)``."""
    clean = sims.noiseless_stamps(e_true)
    return clean.image + sigma * noise, jnp.full(e_true.shape[:1], sigma)


#: laplace-is proposal: Student-t degrees of freedom and width factor.
PROPOSAL = {"df": 5.0, "scale": 1.2}
#: Fixed galaxy-model arguments of every fit and sampler: the generative model of the stamps,
#: peak surface brightness I0 = 1 with the flux following the model's e. (Fixing the flux at
#: its true value instead conditions on |e_true|, which the flux then encodes, while the
#: hierarchical model's p(e | g) does not: that biases the shear, m ~ -5 % at S/N 10.)
MODEL = {"peak": 1.0}


def stage1(images, sig, *, draws: int, key, batch_size: int = 256):
    """MAP (prior = interim) and laplace-is draws for each stamp."""
    prior = EllipticityPrior(SIGMA_E)
    fit = fit_map(galaxy_model, images, noise_sigma=sig, prior=prior, method="fast", batch_size=batch_size, **MODEL)
    idata = posterior.sample(galaxy_model, images, noise_sigma=sig, method="laplace-is", fit=fit, num_draws=draws, key=key,
                             prior=prior, **PROPOSAL, **MODEL)
    return fit, idata


def corrected_map(fit) -> tuple[np.ndarray, np.ndarray]:
    cor = bias.correct(fit, order=1)
    return np.asarray(shear.corrected_ellipticity(cor)), np.asarray(cor.valid)


# --------------------------------------------------------------------------------------
# m: paired +g / -g
# --------------------------------------------------------------------------------------


def prior_modulus_quantiles(n: int, sigma_e: float = SIGMA_E) -> np.ndarray:
    """Stratified moduli ``F^{-1}((b + 1/2)/n)`` of the prior's |e| (bisection on ``cdf_modulus``)."""
    prior = EllipticityPrior(sigma_e)
    q = (np.arange(n) + 0.5) / n
    lo, hi = np.zeros(n), np.ones(n)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = np.asarray(prior.cdf_modulus(jnp.asarray(mid))) < q
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    return 0.5 * (lo + hi)


def design(key, nb: int, kind: str, orientations: int) -> tuple[jax.Array, jax.Array, int]:
    """Intrinsic shapes and unit noise fields of one catalogue, and the stamps per unit.

    ``random``: ``nb`` draws from the prior, each with noise ``n`` and ``-n`` (unit = 2 stamps).
    ``ring``: ``nb`` stratified moduli of the prior at a random angle, each at ``orientations``
    evenly spaced orientations with independent noise fields, each with ``n`` and ``-n``
    (unit = 2 x orientations stamps): the ring averages out the orientation dependence of the
    response, the strata the sampling of |e|.
    """
    k1, k2, k3 = jax.random.split(key, 3)
    if kind == "random":
        e_s = EllipticityPrior(SIGMA_E).sample(k1, (nb,))
        per = 1
    else:
        mod = prior_modulus_quantiles(nb)
        phi = np.asarray(jax.random.uniform(k3, (nb,))) * 2 * np.pi
        ang = phi[:, None] + 2 * np.pi * np.arange(orientations)[None, :] / orientations
        e_s = jnp.asarray((mod[:, None, None] * np.stack([np.cos(ang), np.sin(ang)], -1)).reshape(-1, 2))
        per = orientations
    noise = jax.random.normal(k2, (e_s.shape[0],) + sims.PAPER.shape)
    e_cat = jnp.repeat(e_s, 2, axis=0)
    n_cat = jnp.stack([noise, -noise], axis=1).reshape((2 * e_s.shape[0],) + sims.PAPER.shape)
    return e_cat, n_cat, 2 * per


def run_m(args) -> dict:
    g = np.asarray(SHEAR)
    sigma = float(sims.noise_sigma_for_snr(args.snr))
    key = jax.random.PRNGKey(args.seed)
    k_pop, k_post, k_nuts = jax.random.split(key, 3)
    nb = int(args.n_base)
    e_cat, n_cat, unit = design(k_pop, nb, args.design, args.orientations)
    prior = EllipticityPrior(SIGMA_E)
    out = {"snr": args.snr, "n_base": nb, "design": args.design, "unit_stamps_per_shear": unit, "stamps": 2 * int(e_cat.shape[0]), "draws": args.draws, "proposal": dict(PROPOSAL), "shear": list(SHEAR), "seed": args.seed,
           "machine": machine(), "command": args.command_line}
    res = {}
    t0 = time.perf_counter()
    for sign in (+1, -1):
        e_true = shear.lens(e_cat, jnp.asarray(sign * g))
        images, sig = stamps(e_true, n_cat, sigma)
        t = time.perf_counter()
        fit, idata = stage1(images, sig, draws=args.draws, key=k_post)
        t1 = time.perf_counter() - t
        khat = np.asarray(idata.diagnostics.pareto_k.values)
        e_map, valid = corrected_map(fit)
        e_raw = np.asarray(fit.ellipticity())
        interim = hierarchical.interim_samples(idata, prior)
        t = time.perf_counter()
        with warnings.catch_warnings(record=True) as wrec:
            warnings.simplefilter("always", hierarchical.ReweightingWarning)
            moments = hierarchical.shear_moments(interim, None, sigma_e=SIGMA_E)  # posterior mean by quadrature
            lap = moments.laplace
            lap_raw = hierarchical.shear_laplace(interim, None, sigma_e=SIGMA_E, correct=False)
            post = (hierarchical.shear_posterior(interim, None, sigma_e=SIGMA_E, key=k_nuts, num_warmup=args.num_warmup,
                                                 num_samples=args.num_samples)
                    if args.nuts else None)
        t2 = time.perf_counter() - t
        # batches: independent sub-catalogues (whole base galaxies)
        bmodes = []
        for b in range(args.batches):
            sl = slice(unit * (b * nb // args.batches), unit * ((b + 1) * nb // args.batches))
            sub = hierarchical.InterimSamples(*(x[sl] for x in interim))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                bmodes.append(hierarchical.shear_laplace(sub, None, sigma_e=SIGMA_E).mode)
        res[sign] = dict(lap=lap, lap_raw=lap_raw, post=post, moments=moments, e_map=e_map, e_raw=e_raw, valid=valid, bmodes=np.asarray(bmodes),
                         t_stage1=t1, t_stage2=t2, khat_bad=int(np.sum(khat > 0.7)), warnings=[str(w.message) for w in wrec],
                         fit_failed=int(np.sum(~np.asarray(fit.converged))), ess_median=float(np.median(lap.ess)),
                         ess_min=float(np.min(lap.ess)))
        print(f"  sign {sign:+d}: stage 1 {t1:.0f} s, stage 2 {t2:.0f} s, mode {lap.mode}, mean {moments.mean} (NUTS {None if post is None else post.mean}), "
              f"khat>0.7: {res[sign]['khat_bad']}, ESS median {res[sign]['ess_median']:.0f} min {res[sign]['ess_min']:.1f}", flush=True)
    out["wall_s"] = time.perf_counter() - t0

    def paired(est_p, est_m, inf_p=None, inf_m=None):
        m = (est_p - est_m) / (2 * g) - 1
        c = 0.5 * (est_p + est_m)
        d = dict(m=m.tolist(), c=c.tolist())
        if inf_p is not None:
            u_m = (inf_p - inf_m).reshape(nb, unit, -1).sum(1)[:, :2]  # per unit (its stamps at both shears)
            u_c = (inf_p + inf_m).reshape(nb, unit, -1).sum(1)[:, :2]
            d["m_err"] = (np.sqrt(np.sum(u_m**2, 0)) / (2 * np.abs(g))).tolist()
            d["c_err"] = (0.5 * np.sqrt(np.sum(u_c**2, 0))).tolist()
        return d

    P, M = res[+1], res[-1]
    if args.nuts:
        out["hier_mean"] = paired(P["post"].mean[:2], M["post"].mean[:2], P["lap"].influence, M["lap"].influence)
        out["mcmc_stderr"] = P["post"].mcmc_stderr.tolist()
    # the posterior mean by Gauss-Hermite quadrature: no sampler noise; its influence is the mode's (to O(1/n))
    out["hier_mean_quadrature"] = paired(P["moments"].mean, M["moments"].mean, P["lap"].influence, M["lap"].influence)
    out["quadrature_error"] = [P["moments"].quadrature_error.tolist(), M["moments"].quadrature_error.tolist()]
    out["mean_minus_mode"] = [(P["moments"].mean - P["lap"].mode).tolist(), (M["moments"].mean - M["lap"].mode).tolist()]
    out["hier_mode"] = paired(P["lap"].mode, M["lap"].mode, P["lap"].influence, M["lap"].influence)
    out["hier_mode_uncorrected"] = paired(P["lap_raw"].mode, M["lap_raw"].mode, P["lap_raw"].influence, M["lap_raw"].influence)
    bm = (P["bmodes"] - M["bmodes"]) / (2 * g) - 1
    out["hier_mode_batches"] = dict(m=bm.mean(0).tolist(), m_err=(bm.std(0, ddof=1) / np.sqrt(args.batches)).tolist(), n=args.batches)
    out["posterior_sd"] = P["lap"].stderr.tolist()
    out["interim_stderr"] = P["lap"].interim_stderr.tolist()
    # MAP (prior = interim): per-galaxy first-order corrected, and raw, on the same fits
    R = shear.responsivity_prior(SIGMA_E)
    valid = P["valid"] & M["valid"]
    for name, col in (("map_corrected", "e_map"), ("map_raw", "e_raw")):
        ep, em = np.where(valid[:, None], P[col], 0.0), np.where(valid[:, None], M[col], 0.0)
        est_d = shear.estimate(0.5 * (ep - em), R, valid=valid, group_size=unit)  # (g_hat(+g) - g_hat(-g)) / 2
        est_s = shear.estimate(0.5 * (ep + em), R, valid=valid, group_size=unit)
        out[name] = dict(m=(np.asarray(est_d.g) / g - 1).tolist(), m_err=(np.asarray(est_d.stderr) / np.abs(g)).tolist(),
                         c=np.asarray(est_s.g).tolist(), c_err=np.asarray(est_s.stderr).tolist(), n_failed=int(np.sum(~valid)))
    for k in ("t_stage1", "t_stage2", "khat_bad", "fit_failed", "ess_median", "ess_min", "warnings"):
        out[k] = [P[k], M[k]]
    return out


# --------------------------------------------------------------------------------------
# coverage
# --------------------------------------------------------------------------------------


KINDS = ("nuts68", "nuts95", "lap68", "lap95")


def coverage_table(rec: dict) -> dict:
    """Rates with binomial errors from the counts of a coverage record (or a sum of records)."""
    n_pop = rec["populations_done"]
    out = {"populations": n_pop}
    for k in KINDS:
        nominal = 0.68 if k.endswith("68") else 0.95
        hits = np.asarray(rec["hits"][k], float)
        rate = float(hits.sum() / (2 * n_pop))
        err = float(np.sqrt(nominal * (1 - nominal) / (2 * n_pop)))
        out[k] = dict(rate=rate, err=err, pull=(rate - nominal) / err, per_component=(hits / n_pop).tolist())
    m1, m2 = np.asarray(rec["pull_sum"]) / n_pop, np.asarray(rec["pull_sumsq"]) / n_pop
    out["pull_mean"] = m1.tolist()
    out["pull_sd"] = np.sqrt((m2 - m1**2) * n_pop / (n_pop - 1)).tolist()
    out["r_hat_max"] = rec["r_hat_max"]
    out["galaxies_low_ess"] = rec["galaxies_low_ess"]
    return out


def run_coverage(args) -> dict:
    """Per S/N, the counts of intervals containing the truth, saved after every population
    (``--out``) so that a run stopped by a time limit keeps what it did."""
    g = np.asarray(SHEAR)
    out = {"populations": args.populations, "n_gal": args.n_gal, "draws": args.draws, "shear": list(SHEAR), "seed": args.seed,
           "machine": machine(), "command": args.command_line, "snr": {}}
    prior = EllipticityPrior(SIGMA_E)
    z = {"68": 0.994457883, "95": 1.959963985}
    for snr in args.snr:
        sigma = float(sims.noise_sigma_for_snr(snr))
        rec = {"snr": snr, "seed": args.seed, "n_gal": args.n_gal, "draws": args.draws, "populations_done": 0,
               "hits": {k: [0, 0] for k in KINDS}, "pull_sum": [0.0, 0.0], "pull_sumsq": [0.0, 0.0], "r_hat_max": 0.0,
               "galaxies_low_ess": 0, "wall_s": 0.0, "machine": machine(), "command": args.command_line}
        t0 = time.perf_counter()
        for p in range(args.populations):
            kp = jax.random.fold_in(jax.random.PRNGKey(args.seed), int(1000 * snr) + p)
            k1, k2, k3, k4 = jax.random.split(kp, 4)
            e_true = shear.lens(EllipticityPrior(SIGMA_E).sample(k1, (args.n_gal,)), jnp.asarray(g))
            images, sig = stamps(e_true, jax.random.normal(k2, (args.n_gal,) + sims.PAPER.shape), sigma)
            _, idata = stage1(images, sig, draws=args.draws, key=k3)
            interim = hierarchical.interim_samples(idata, prior)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                post = hierarchical.shear_posterior(interim, None, sigma_e=SIGMA_E, key=k4)
                lap = hierarchical.shear_laplace(interim, None, sigma_e=SIGMA_E)
            for tag, prob in (("68", 0.68), ("95", 0.95)):
                lo, hi = post.interval(prob)[:2].T
                rec["hits"]["nuts" + tag] = (np.asarray(rec["hits"]["nuts" + tag]) + ((lo <= g) & (g <= hi))).tolist()
                rec["hits"]["lap" + tag] = (np.asarray(rec["hits"]["lap" + tag]) + (np.abs(lap.mode - g) <= z[tag] * lap.stderr)).tolist()
            pull = (post.mean[:2] - g) / post.stderr[:2]
            rec["pull_sum"] = (np.asarray(rec["pull_sum"]) + pull).tolist()
            rec["pull_sumsq"] = (np.asarray(rec["pull_sumsq"]) + pull**2).tolist()
            rec["r_hat_max"] = max(rec["r_hat_max"], float(np.nanmax(post.r_hat)))
            rec["galaxies_low_ess"] += int(post.n_low_ess)
            rec["populations_done"] = p + 1
            rec["wall_s"] = time.perf_counter() - t0
            if args.out:
                Path(args.out).mkdir(parents=True, exist_ok=True)
                (Path(args.out) / f"coverage_snr{snr:g}_seed{args.seed}.json").write_text(json.dumps(rec, indent=1))
            if (p + 1) % 10 == 0:
                print(f"  snr {snr}: {p + 1}/{args.populations} populations, {rec['wall_s']:.0f} s", flush=True)
        out["snr"][str(snr)] = dict(coverage_table(rec), wall_s=rec["wall_s"])
        print(f"  snr {snr}: {json.dumps(out['snr'][str(snr)])}", flush=True)
    return out


def run_summary(args) -> dict:
    """Combine the coverage records (``coverage_snr*_seed*.json``) and the m runs
    (``hierarchical_m_*.json``, inverse-variance weighted per estimator) found in ``--dir``."""
    d = Path(args.dir)
    out = {"coverage": {}, "m": {}}
    by_snr: dict = {}
    for f in sorted(d.glob("coverage_snr*_seed*.json")):
        r = json.loads(f.read_text())
        by_snr.setdefault(str(r["snr"]), []).append(r)
    for snr, recs in by_snr.items():
        tot = {"populations_done": sum(r["populations_done"] for r in recs),
               "hits": {k: np.sum([r["hits"][k] for r in recs], axis=0).tolist() for k in KINDS},
               "pull_sum": np.sum([r["pull_sum"] for r in recs], axis=0), "pull_sumsq": np.sum([r["pull_sumsq"] for r in recs], axis=0),
               "r_hat_max": max(r["r_hat_max"] for r in recs), "galaxies_low_ess": sum(r["galaxies_low_ess"] for r in recs)}
        out["coverage"][snr] = dict(coverage_table(tot), seeds=[r["seed"] for r in recs], n_gal=recs[0]["n_gal"], draws=recs[0]["draws"],
                                    wall_s=sum(r["wall_s"] for r in recs))
    runs = [json.loads(f.read_text()) for f in sorted(d.glob("hierarchical_m_*.json"))]
    runs = [r for r in runs if r.get("design") == args.design and r.get("snr") == args.snr and r.get("draws") == args.draws]
    for est in ("hier_mean", "hier_mean_quadrature", "hier_mode", "hier_mode_uncorrected", "hier_mode_batches", "map_corrected", "map_raw"):
        rs = [r[est] for r in runs if est in r and "m_err" in r[est]]
        if not rs:
            continue
        m, e = np.asarray([r["m"] for r in rs]), np.asarray([r["m_err"] for r in rs])
        w = 1 / e**2
        out["m"][est] = dict(m=(np.sum(w * m, 0) / np.sum(w, 0)).tolist(), m_err=(1 / np.sqrt(np.sum(w, 0))).tolist(), runs=len(rs))
        if all("c_err" in r for r in rs):
            c, ce = np.asarray([r["c"] for r in rs]), np.asarray([r["c_err"] for r in rs])
            wc = 1 / ce**2
            out["m"][est].update(c=(np.sum(wc * c, 0) / np.sum(wc, 0)).tolist(), c_err=(1 / np.sqrt(np.sum(wc, 0))).tolist())
        # chi^2 of the runs about the combined value: is the quoted error right?
        out["m"][est]["chi2_per_dof"] = (np.sum(w * (m - out["m"][est]["m"]) ** 2, 0) / max(len(rs) - 1, 1)).tolist()
    out["m"]["stamps"] = int(sum(r["stamps"] for r in runs))
    out["m"]["seeds"] = [r["seed"] for r in runs]
    out["m"]["wall_s"] = float(sum(r["wall_s"] for r in runs))
    return out


# --------------------------------------------------------------------------------------
# timing
# --------------------------------------------------------------------------------------


def run_timing(args) -> dict:
    """Stage 1 (MAP + laplace-is, real stamps) and stage 2 (Newton/Laplace and NUTS) wall time vs n_gal.

    Stage 1 is timed after a warm-up that compiles it: one call on 2 048 stamps, and the robust
    fallback (the refit of fast fits that fail) at each of its chunk lengths, which depend on the
    number of failures; up to ``--repeat-below`` stamps each size is run twice and the second
    call timed (a new size can compile a new chunk length). Stage 2 runs on draws replicated from
    the largest stage-1 run (only the size changes); each call is made twice where that fits
    (``--repeat-below``), the second (compiled) time is the one fitted; above it one call is made
    and its time includes the compilation (a few seconds against minutes)."""
    g = np.asarray(SHEAR)
    sigma = float(sims.noise_sigma_for_snr(args.snr))
    out = {"snr": args.snr, "draws": args.draws, "machine": machine(), "command": args.command_line, "stage1": [], "stage2": []}

    def simulate(n, seed):
        k1, k2, k3 = jax.random.split(jax.random.PRNGKey(seed), 3)
        e_true = shear.lens(EllipticityPrior(SIGMA_E).sample(k1, (n,)), jnp.asarray(g))
        images, sig = stamps(e_true, jax.random.normal(k2, (n,) + sims.PAPER.shape), sigma)
        return images, sig, k3

    # warm-up: stage 1 once, and the robust fallback (refit of the fast fits that fail) at every chunk length
    images, sig, k = simulate(2048, 99)
    t = time.perf_counter()
    stage1(images, sig, draws=args.draws, key=k)
    prior = EllipticityPrior(SIGMA_E)
    for b in (32, 64, 128, 256):  # the fallback's chunk lengths (failures rounded up to a power of two)
        fit_map(galaxy_model, images[:b], noise_sigma=sig[:b], prior=prior, method="robust", batch_size=256, **MODEL)
    out["stage1_warmup"] = {"n_gal": 2048, "s": time.perf_counter() - t}
    print(f"  stage 1 warm-up (compile) {out['stage1_warmup']['s']:.1f} s", flush=True)
    idata = None
    for n in args.stage1_n:
        images, sig, k = simulate(n, args.seed + n)
        t = time.perf_counter()
        _, idata = stage1(images, sig, draws=args.draws, key=k)
        row = {"n_gal": n, "first_s": time.perf_counter() - t}  # may include a compile for a new chunk length
        if n <= args.repeat_below:
            t = time.perf_counter()
            _, idata = stage1(images, sig, draws=args.draws, key=k)
            row["s"] = time.perf_counter() - t
        else:
            row["s"] = row["first_s"]
        out["stage1"].append(row)
        print(f"  stage 1 {json.dumps(row)}", flush=True)
    base = hierarchical.interim_samples(idata, EllipticityPrior(SIGMA_E))
    n0 = base.n_gal
    for n in args.n_gal:
        reps = -(-n // n0)
        sub = hierarchical.InterimSamples(*(jnp.concatenate([x] * reps)[:n] for x in base))
        row = {"n_gal": n}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            stage2 = {"laplace": lambda: hierarchical.shear_laplace(sub, None, sigma_e=SIGMA_E),
                      "moments": lambda: hierarchical.shear_moments(sub, None, sigma_e=SIGMA_E),
                      "nuts": lambda: hierarchical.shear_posterior(sub, None, sigma_e=SIGMA_E)}
            for label in args.stage2:
                fn = stage2[label]
                t = time.perf_counter()
                res = fn()
                row[f"{label}_first_s"] = time.perf_counter() - t  # includes compilation for this shape
                if n <= args.repeat_below or label != "nuts":
                    t = time.perf_counter()
                    res = fn()
                    row[f"{label}_s"] = time.perf_counter() - t
                else:
                    row[f"{label}_s"] = row[f"{label}_first_s"]
                if label == "nuts":
                    row["nuts_steps_per_draw"] = float(np.mean(res.idata.sample_stats["num_steps"].values))
        out["stage2"].append(row)
        print(f"  stage 2 {json.dumps(row)}", flush=True)
        if args.out:  # keep what is done if a time limit stops the run
            Path(args.out).mkdir(parents=True, exist_ok=True)
            (Path(args.out) / f"timing_partial_seed{args.seed}_{args.n_gal[-1]}.json").write_text(json.dumps(out, indent=1))
    for name, rows, keys in (("stage1", out["stage1"], ("s",)), ("stage2", out["stage2"], tuple(f"{k}_s" for k in args.stage2))):
        if len(rows) > 1:
            ln = np.log([r["n_gal"] for r in rows])
            for kk in keys:
                out[f"{name}_{kk}_loglog_slope"] = float(np.polyfit(ln, np.log([r[kk] for r in rows]), 1)[0])
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sp = ap.add_subparsers(dest="what", required=True)
    a = sp.add_parser("m")
    a.add_argument("--snr", type=float, default=10.0)
    a.add_argument("--n-base", type=int, default=8192)
    a.add_argument("--draws", type=int, default=64)
    a.add_argument("--batches", type=int, default=16)
    a.add_argument("--num-warmup", type=int, default=200)
    a.add_argument("--num-samples", type=int, default=500)
    a.add_argument("--design", choices=["random", "ring"], default="ring")
    a.add_argument("--orientations", type=int, default=4)
    a.add_argument("--nuts", action=argparse.BooleanOptionalAction, default=True, help="also the NUTS posterior mean")
    b = sp.add_parser("coverage")
    b.add_argument("--snr", type=float, nargs="+", default=[10.0, 20.0])
    b.add_argument("--populations", type=int, default=100)
    b.add_argument("--n-gal", type=int, default=256)
    b.add_argument("--draws", type=int, default=64)
    c = sp.add_parser("timing")
    c.add_argument("--snr", type=float, default=10.0)
    c.add_argument("--n-gal", type=int, nargs="+", default=[1000, 10000, 100000], help="stage-2 sizes")
    c.add_argument("--stage1-n", type=int, nargs="+", default=[1000, 4000, 16000], help="stage-1 sizes (stamps)")
    c.add_argument("--repeat-below", type=int, default=30000,
                   help="time a second (compiled) stage-1 and NUTS call up to this size")
    c.add_argument("--draws", type=int, default=32)
    c.add_argument("--stage2", nargs="+", choices=["laplace", "moments", "nuts"], default=["laplace", "moments", "nuts"],
                   help="stage-2 summaries to time")
    dd = sp.add_parser("summary")
    dd.add_argument("--dir", default="benchmarks/results")
    dd.add_argument("--snr", type=float, default=10.0, help="the m runs to combine")
    dd.add_argument("--design", default="random")
    dd.add_argument("--draws", type=int, default=64)
    dd.add_argument("--out", default=None)
    dd.add_argument("--seed", type=int, default=0)
    dd.add_argument("--df", type=float, default=5.0)
    dd.add_argument("--scale", type=float, default=1.2)
    for p in (a, b, c):
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--df", type=float, default=5.0, help="laplace-is Student-t degrees of freedom")
        p.add_argument("--scale", type=float, default=1.2, help="laplace-is proposal width factor")
        p.add_argument("--out", default=None, help="folder for a JSON record (default: print only)")
    args = ap.parse_args(argv)
    PROPOSAL.update(df=args.df, scale=args.scale)
    import sys

    args.command_line = "python benchmarks/bench_hierarchical.py " + " ".join(sys.argv[1:] if argv is None else argv)
    print(machine(), flush=True)
    out = {"m": run_m, "coverage": run_coverage, "timing": run_timing, "summary": run_summary}[args.what](args)
    text = json.dumps(out, indent=1, default=lambda x: np.asarray(x).tolist())
    print(text)
    if args.out:
        path = Path(args.out)
        path.mkdir(parents=True, exist_ok=True)
        f = path / f"hierarchical_{args.what}_{time.strftime('%Y%m%d-%H%M%S')}.json"
        f.write_text(text)
        print(f"wrote {f}")
    return out


if __name__ == "__main__":
    main()
