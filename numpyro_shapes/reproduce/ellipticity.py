r"""Stage ``ellipticity``: simulated 1-D MLE/MAP ellipticity bias, raw and bias-corrected (paper §3.3, §4.2).

Setup (the paper's): 10×10 stamps of the $r = 1.2$ px Gaussian galaxy with peak brightness 1
at the true ellipticity $e_0 = 0.3$ along the fitted component (``component 1``: $e = (0.3, 0)$,
fitting $e_1$; ``component 2``: $e = (0, 0.3)$, fitting $e_2$), the other component fixed at 0,
size and flux fixed at the truth; pixel noise from the S/N ν of the reference galaxy
(:func:`numpyro_shapes.sims.noise_sigma_for_snr`); $N(\nu) = $ ``ellipticity_per_snr2`` $\cdot\nu^2$
stamps per S/N (1000ν² with ``--full``, as the paper).

**Estimators**, on the same stamps: the MLE and the MAP with ``EllipticityPrior1D(0.3)``, found
by the exact tabulated fitter (:mod:`.tab1d`, the paper's "gridded likelihood"), and their
first- and second-order corrected versions with the terms evaluated at the estimate,

$$
\hat e^{(1)} = \hat e - b^{(1)}_\mathrm{tot}(\hat e), \qquad
\hat e^{(2)} = \hat e - b^{(1)}_\mathrm{tot}(\hat e) - b^{(2)}_\mathrm{tot}(\hat e) + b^{(1)}[b^{(1)}]_\mathrm{tot}(\hat e)
$$

(prior parts included for the MAP, exactly as :func:`numpyro_shapes.bias.correct`).

**Antithetic noise.** Stamps come in pairs $\mu + n$, $\mu - n$. Every estimator is a function
of the noise; its odd part cancels in the pair mean, so the pair means $\bar X_i$ have the same
expectation as single stamps and a smaller variance. Means and standard errors are those of
the $N/2$ pair means ($\mathrm{SE} = \mathrm{sd}(\bar X)/\sqrt{N/2}$); a pair enters only if
both fits converged (failed fits — chiefly ``ON_BOUNDARY``, the MLE's likelihood rising toward
$|e| \to 1$ — are counted per estimator, never averaged).

Measured quantities per (component, estimator, ν) (``QUANTITIES``): the errors
$\hat e - e_0$, $\hat e^{(1)} - e_0$, $\hat e^{(2)} - e_0$, and the measured terms
$b^{(1)}_\mathrm{tot}(\hat e)$, $b^{(2)}_\mathrm{tot}(\hat e)$, $b^{(1)}[b^{(1)}]_\mathrm{tot}(\hat e)$
and their noise/prior parts; ``true`` holds the same terms at $e_0$ (for the errors: the
predicted bias $b^{(1)} + b^{(2)}$, the predicted residual of $\hat e^{(1)}$, $b^{(2)} - b^{(1)}[b^{(1)}]$,
and NaN for $\hat e^{(2)}$, whose bias is $O(\nu^{-6})$).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import sims
from ..errors import require_x64
from ._common import Claim, Config, format_pm, progress, stage_key, verdict_from_interval
from . import tab1d

NAME = "ellipticity"

__all__ = ["NAME", "compute", "figures", "claims", "QUANTITIES", "E0", "PRIOR_SIGMA_E"]

#: True ellipticity along the fitted component.
E0 = 0.3
#: σ_e of the MAP's EllipticityPrior1D.
PRIOR_SIGMA_E = 0.3
#: Measured quantities (last axis of ``mean``/``se``/``true``).
QUANTITIES = (
    "raw", "first_corrected", "second_corrected",
    "b_first", "b_second", "b_bias_on_bias",
    "first", "prior", "intrinsic", "intrinsic_prior", "bias_on_bias", "bias_on_bias_prior",
)
ESTIMATORS = ("mle", "map")
#: Stamps generated and fitted per block (bounds memory: 32768 stamps ≈ 26 MB).
BLOCK = 32768
_Q = {q: i for i, q in enumerate(QUANTITIES)}


def _quantities(e_hat, b: tab1d.Bias1D) -> np.ndarray:
    """``(n, Q)`` per-stamp quantities (rows NaN where the fit failed)."""
    cols = [
        e_hat - E0,
        b.corrected(e_hat, 1) - E0,
        b.corrected(e_hat, 2) - E0,
        b.first_total, b.second_total, b.bias_on_bias_total,
        b.first, b.prior, b.intrinsic, b.intrinsic_prior, b.bias_on_bias, b.bias_on_bias_prior,
    ]
    return np.stack([np.asarray(c, float) for c in cols], axis=1)


def _true_row(b: tab1d.Bias1D) -> np.ndarray:
    vals = [
        b.first_total + b.second_total, b.residual_first_corrected, np.full_like(b.first, np.nan),
        b.first_total, b.second_total, b.bias_on_bias_total,
        b.first, b.prior, b.intrinsic, b.intrinsic_prior, b.bias_on_bias, b.bias_on_bias_prior,
    ]
    return np.array([float(np.asarray(v).ravel()[0]) for v in vals])


class _Acc:
    """Running sums of pair means: count, Σx, Σxxᵀ (float64; shifted by a reference for accuracy)."""

    def __init__(self, q: int):
        self.n = 0
        self.shift = None
        self.s1 = np.zeros(q)
        self.s2 = np.zeros((q, q))

    def add(self, x: np.ndarray) -> None:
        if x.shape[0] == 0:
            return
        if self.shift is None:
            self.shift = np.mean(x, axis=0)
        y = x - self.shift
        self.n += x.shape[0]
        self.s1 += y.sum(axis=0)
        self.s2 += y.T @ y

    def result(self):
        q = self.s1.shape[0]
        if self.n < 2:
            return np.full(q, np.nan), np.full(q, np.nan), np.full((q, q), np.nan)
        m = self.s1 / self.n
        cov = (self.s2 - self.n * np.outer(m, m)) / (self.n - 1)
        cov_mean = cov / self.n
        return m + self.shift, np.sqrt(np.maximum(np.diag(cov_mean), 0.0)), cov_mean


def compute(cfg: Config) -> dict[str, np.ndarray]:
    """Fit MLE and MAP on antithetic stamps for both components and every ν; see the module docstring."""
    require_x64("the ellipticity stage")
    snrs = np.asarray(cfg.snr_ellipticity, float)
    n_snr, n_q = len(snrs), len(QUANTITIES)
    shape = (2, 2, n_snr)
    mean = np.full(shape + (n_q,), np.nan)
    se = np.full(shape + (n_q,), np.nan)
    cov = np.full(shape + (n_q, n_q), np.nan)
    true = np.full(shape + (n_q,), np.nan)
    n_pairs = np.zeros(shape, np.int64)
    n_fail = np.zeros(shape, np.int64)
    n_boundary = np.zeros(shape, np.int64)
    n_stamps = np.array([cfg.n_at(cfg.ellipticity_per_snr2, nu, multiple=2) for nu in snrs], np.int64)
    wall = np.zeros((2, n_snr))
    batch = int(cfg.batch_size)
    block = max(batch, (BLOCK // batch) * batch)
    t_start = time.perf_counter()
    t_build = 0.0
    for ci, comp in enumerate((1, 2)):
        t0 = time.perf_counter()
        table = tab1d.build_table(comp)
        btabs = [tab1d.build_bias_table(comp, table=table), tab1d.build_bias_table(comp, prior_sigma_e=PRIOR_SIGMA_E, table=table)]
        t_build += time.perf_counter() - t0
        e_true = np.array([E0, 0.0]) if comp == 1 else np.array([0.0, E0])
        flux = float(sims.PAPER.flux(jnp.asarray(e_true)))
        clean = np.asarray(sims.noiseless_stamps(jnp.asarray(e_true), flux=flux).image)[0]
        for i, nu in enumerate(snrs):
            sigma = float(sims.noise_sigma_for_snr(float(nu)))
            for k in range(2):
                true[ci, k, i] = _true_row(tab1d.bias_1d(btabs[k], [E0], sigma, flux=flux))
            key = stage_key(cfg, NAME, comp, float(nu))
            accs = [_Acc(n_q), _Acc(n_q)]
            n_tot = int(n_stamps[i])
            done_pairs = 0
            t0 = time.perf_counter()
            with progress(n_tot, f"ellipticity e{comp} ν={nu:g}", cfg) as bar:
                b_idx = 0
                while done_pairs < n_tot // 2:
                    m = min(block // 2, n_tot // 2 - done_pairs)
                    noise = sigma * np.asarray(jax.random.normal(jax.random.fold_in(key, b_idx), (m,) + clean.shape))
                    imgs = np.concatenate([clean + noise, clean - noise])  # pair j: rows j and m + j
                    n_pad = (-imgs.shape[0]) % batch
                    if n_pad:
                        imgs = np.concatenate([imgs, np.broadcast_to(clean, (n_pad,) + clean.shape)])
                    for k in range(2):
                        fit = tab1d.fit_1d(table, imgs, sigma, flux=flux, prior_sigma_e=None if k == 0 else PRIOR_SIGMA_E, batch_size=batch)
                        e_hat = fit.e[: 2 * m]
                        st = fit.status[: 2 * m]
                        ok = st == 0
                        n_fail[ci, k, i] += int(np.sum(~ok))
                        n_boundary[ci, k, i] += int(np.sum(st == 3))
                        b = tab1d.bias_1d(btabs[k], np.where(ok, e_hat, 0.0), sigma, flux=flux)
                        x = _quantities(e_hat, b)
                        pair_ok = ok[:m] & ok[m:]
                        pm = 0.5 * (x[:m] + x[m:])[pair_ok]
                        accs[k].add(pm)
                        n_pairs[ci, k, i] += int(pair_ok.sum())
                    done_pairs += m
                    b_idx += 1
                    bar.update(2 * m)
            wall[ci, i] = time.perf_counter() - t0
            for k in range(2):
                mean[ci, k, i], se[ci, k, i], cov[ci, k, i] = accs[k].result()
    return {
        "snr": snrs,
        "e0": np.asarray(E0),
        "prior_sigma_e": np.asarray(PRIOR_SIGMA_E),
        "quantities": np.array(QUANTITIES),
        "mean": mean,
        "se": se,
        "cov": cov,
        "true": true,
        "n_stamps": n_stamps,
        "n_pairs": n_pairs,
        "n_fail": n_fail,
        "n_boundary": n_boundary,
        "wall_s": wall,
        "fits_per_s": 2.0 * n_stamps[None, :] / np.maximum(wall, 1e-9),  # MLE + MAP fits (+ terms)
        "build_s": np.asarray(t_build),
        "total_s": np.asarray(time.perf_counter() - t_start),
    }


# --------------------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------------------


def _panel_errorbar(ax, x, m, s, e0, **kw):
    """|m|/e0 with 1σ bars on a log axis (lower bar clipped at a tenth of the point)."""
    y = np.abs(m) / e0
    err = np.asarray(s) / e0
    lo = np.minimum(err, 0.9 * y)
    ok = np.isfinite(y) & (y > 0)
    ax.errorbar(x[ok], y[ok], yerr=[lo[ok], err[ok]], capsize=3, **kw)


def figures(data: dict, outdir: Path) -> list[Path]:
    """``fig4_simbnp.png``, ``fig8_simbp.png``, ``fig_simbnpests.png``, ``fig_simbpests.png``."""
    from matplotlib.figure import Figure

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    snr, e0 = np.asarray(data["snr"]), float(data["e0"])
    mean, se, true = (np.asarray(data[k]) for k in ("mean", "se", "true"))
    paths = []
    for k, (name, label) in enumerate((("fig4_simbnp.png", "MLE"), ("fig8_simbp.png", "MAP"))):
        fig = Figure(figsize=(11, 4.4), dpi=120)
        for ci in range(2):
            ax = fig.add_subplot(1, 2, ci + 1)
            for q, color, ls, lab in (("raw", "k", "-", f"{label}"), ("first_corrected", "g", "-", "first-order corrected"),
                                      ("second_corrected", "r", "--", "second-order corrected")):
                j = _Q[q]
                _panel_errorbar(ax, snr, mean[ci, k, :, j], se[ci, k, :, j], e0, color=color, ls=ls, marker="o", ms=4, label=lab)
            ax.set_yscale("log")
            ax.set_xlabel("S/N")
            ax.set_ylabel(f"|b| / e0  (e{ci + 1})")
            ax.set_title(f"{label} bias on e{ci + 1}, true e{ci + 1} = {e0:g}")
            ax.grid(alpha=0.3, which="both")
            ax.legend(fontsize=8)
        fig.tight_layout()
        p = outdir / name
        fig.savefig(p)
        paths.append(p)
    for k, (name, label) in enumerate((("fig_simbnpests.png", "MLE"), ("fig_simbpests.png", "MAP"))):
        fig = Figure(figsize=(11, 4.4), dpi=120)
        for ci in range(2):
            ax = fig.add_subplot(1, 2, ci + 1)
            j = _Q["raw"]
            _panel_errorbar(ax, snr, mean[ci, k, :, j], se[ci, k, :, j], e0, color="k", ls="-", marker="o", ms=4, label=f"{label} total bias")
            for q, color, lab in (("b_first", "r", "first-order"), ("b_second", "g", "intrinsic 2nd-order"), ("b_bias_on_bias", "b", "bias-on-bias")):
                j = _Q[q]
                _panel_errorbar(ax, snr, mean[ci, k, :, j], se[ci, k, :, j], e0, color=color, ls="-", marker="o", ms=3, label=f"{lab} measured")
                ax.plot(snr, np.abs(true[ci, k, :, j]) / e0, color=color, ls="--", label=f"{lab} at truth")
            ax.set_yscale("log")
            ax.set_xlabel("S/N")
            ax.set_ylabel(f"|b| / e0  (e{ci + 1})")
            ax.set_title(f"{label} bias terms on e{ci + 1}: measured (solid) vs true (dashed)")
            ax.grid(alpha=0.3, which="both")
            ax.legend(fontsize=7)
        fig.tight_layout()
        p = outdir / name
        fig.savefig(p)
        paths.append(p)
    return paths


# --------------------------------------------------------------------------------------
# claims
# --------------------------------------------------------------------------------------


def _nearest(snr: np.ndarray, target: float) -> int:
    return int(np.argmin(np.abs(np.asarray(snr) - target)))


def _log_ratio(a, sa, b, sb):
    """log10(|a|/|b|) with a 2σ interval from the separate 2σ intervals of a and b.

    Returns ``(point, lo, hi)``; ``hi = inf`` when ``b`` is consistent with zero and
    ``lo = -inf`` when ``a`` is.
    """
    num_lo, num_hi = max(abs(a) - 2 * sa, 0.0), abs(a) + 2 * sa
    den_lo, den_hi = max(abs(b) - 2 * sb, 0.0), abs(b) + 2 * sb
    point = math.log10(abs(a) / abs(b)) if a != 0 and b != 0 else math.nan
    lo = math.log10(num_lo / den_hi) if num_lo > 0 and den_hi > 0 else -math.inf
    hi = math.log10(num_hi / den_lo) if den_lo > 0 else math.inf
    return point, lo, hi


def _ratio_claim(key, where, paper, paper_value, a, sa, b, sb, threshold, what) -> Claim:
    """Claim "log10(|a|/|b|) >= threshold", verdict from the 2σ interval (bounds where one side is consistent with 0)."""
    point, lo, hi = _log_ratio(a, sa, b, sb)
    if lo >= threshold:
        verdict = "agrees"
    elif hi < threshold:
        verdict = "disagrees"
    else:
        verdict = "inconclusive"
    if math.isfinite(lo) and math.isfinite(hi):
        value, err, note = point, (hi - lo) / 4.0, f"{what}; log10 ratio, error from the 2σ interval [{lo:.2f}, {hi:.2f}]"
    elif math.isfinite(lo):
        value, err, note = lo, 0.0, f"{what}; denominator consistent with 0: value is the 2σ lower bound of the log10 ratio"
    elif math.isfinite(hi):
        value, err, note = hi, 0.0, f"{what}; numerator consistent with 0: value is the 2σ upper bound of the log10 ratio"
    else:
        value, err, note = 0.0, 0.0, f"{what}; both consistent with 0: no bound"
        verdict = "inconclusive"
    ours = format_pm(value, err) if err > 0 else (f"≥ {value:.2f}" if math.isfinite(lo) and not math.isfinite(hi) else f"{value:.2f}")
    return Claim(key, where, paper, paper_value, float(value), float(err), ours, verdict, note)


def _compare(mean, se, cov, worse: int, better: int) -> tuple[float, float, str]:
    """Is |E better| < |E worse|? Returns (d, se_d, verdict) with d = |m_worse| - |m_better|.

    ``worse`` consistent with 0 (2σ): inconclusive. Both significant: the paired difference
    ``s_w m_w - s_b m_b`` (signs of the means; same stamps, covariance included). ``better``
    consistent with 0: agrees if the 2σ intervals of |m| separate.
    """
    mw, mb = mean[worse], mean[better]
    sw, sb = se[worse], se[better]
    d = abs(mw) - abs(mb)
    if not (np.isfinite(mw) and np.isfinite(mb) and np.isfinite(sw) and np.isfinite(sb)):
        return float("nan"), float("nan"), "inconclusive"
    if abs(mw) <= 2 * sw:
        return float(d), float(math.hypot(sw, sb)), "inconclusive"
    if abs(mb) > 2 * sb:
        gw, gb = np.sign(mw), np.sign(mb)
        var = cov[worse, worse] + cov[better, better] - 2 * gw * gb * cov[worse, better]
        s_d = math.sqrt(max(float(var), 0.0))
        return float(d), s_d, verdict_from_interval(d, s_d, 0.0)
    s_d = math.hypot(sw, sb)
    if abs(mw) - 2 * sw > abs(mb) + 2 * sb:
        return float(d), float(s_d), "agrees"
    return float(d), float(s_d), "inconclusive"


def _better_claim(key, where, paper, data, ci, k, idx, worse: str, better: str, what: str) -> Claim:
    """Claim "|bias of `better`| < |bias of `worse`|" at every ν index in ``idx``."""
    mean, se, cov, snr = (np.asarray(data[n]) for n in ("mean", "se", "cov", "snr"))
    res = [_compare(mean[ci, k, i], se[ci, k, i], cov[ci, k, i], _Q[worse], _Q[better]) for i in idx]
    verdicts = [r[2] for r in res]
    if all(v == "agrees" for v in verdicts):
        verdict = "agrees"
    elif any(v == "disagrees" for v in verdicts):
        verdict = "disagrees"
    else:
        verdict = "inconclusive"
    # report the least favourable S/N (smallest difference in units of its error)
    z = [r[0] / r[1] if r[1] > 0 else (math.copysign(math.inf, r[0]) if math.isfinite(r[0]) else math.inf) for r in res]
    j = int(np.argmin(z))
    d, s, _ = res[j]
    e0 = float(data["e0"])
    d, s = (0.0, 0.0) if not math.isfinite(d) else (d, s if math.isfinite(s) else 0.0)
    per = ", ".join(f"{snr[i]:g}: {v}" for i, v in zip(idx, verdicts))
    note = (f"{what}; |b_{worse}| - |b_{better}| in units of e0 (> 0: {better} better); shown: S/N = {snr[idx[j]]:g}, "
            f"the least favourable; per S/N: {per}; paired errors; inconclusive where |b_{worse}| is consistent with 0")
    return Claim(key, where, paper, "> 0", d / e0, s / e0, format_pm(d / e0, s / e0), verdict, note)


def claims(data: dict) -> list[Claim]:
    """The paper's statements of §3.3 and §4.2 beside the simulated numbers."""
    snr = np.asarray(data["snr"])
    mean, se = np.asarray(data["mean"]), np.asarray(data["se"])
    e0 = float(data["e0"])
    out: list[Claim] = []
    hi_idx = [i for i, v in enumerate(snr) if v >= 30] or [int(np.argmax(snr))]
    i_top = int(np.argmax(snr))
    R, C1, C2 = _Q["raw"], _Q["first_corrected"], _Q["second_corrected"]

    def m(ci, k, i, q):
        return float(mean[ci, k, i, q]), float(se[ci, k, i, q])

    # (a) several orders of magnitude at high S/N (e1, MLE): the worst of the S/N >= 30 points
    cands = [_ratio_claim("", "", "", "", *m(0, 0, i, R), *m(0, 0, i, C1), 2.0, "") for i in hi_idx]
    worst = int(np.argmin([c.value for c in cands]))
    c = _ratio_claim(
        "ellipticity_mle_e1_first_highsnr", "§3.3, fig simbnp (left)",
        "A first-order correction reduces the bias on the MLE by several orders of magnitude at high S/N (≳ 30).",
        "≥ 2 orders", *m(0, 0, hi_idx[worst], R), *m(0, 0, hi_idx[worst], C1), 2.0,
        f"log10(|raw bias| / |first-order corrected bias|) at S/N = {snr[hi_idx[worst]]:g} (the least favourable S/N ≥ 30); 'several' read as ≥ 2",
    )
    out.append(c)

    # (b) first order helps down to S/N = 15
    idx15 = [i for i, v in enumerate(snr) if v >= 15 - 1e-9]
    if idx15:
        out.append(_better_claim(
            "ellipticity_mle_e1_first_helps_to_15", "§3.3, fig simbnp (left)",
            "A first-order correction helps to reduce the MLE bias all the way down to S/N = 15.",
            data, 0, 0, idx15, "raw", "first_corrected", "e1 MLE"))
    # (c) second order reduces it further down to S/N = 12 (nearest grid point >= 12)
    above12 = [i for i, v in enumerate(snr) if v >= 12]
    if above12:
        i12 = min(above12, key=lambda i: snr[i])
        out.append(_better_claim(
            "ellipticity_mle_e1_second_better_to_12", "§3.3, fig simbnp (left)",
            "The second-order correction does even better, clearly reducing the bias further down to S/N = 12.",
            data, 0, 0, [i for i in above12], "first_corrected", "second_corrected",
            f"e1 MLE; the paper's S/N = 12 is not on our grid: checked at every S/N ≥ {snr[i12]:g}"))
    below = [i for i, v in enumerate(snr) if v < 12]
    if below:
        out.append(_better_claim(
            "ellipticity_mle_e1_second_worse_below_12", "§3.3, fig simbnp (left)",
            "For noisier images (S/N < 12) a second-order correction actually increases the bias.",
            data, 0, 0, [max(below, key=lambda i: snr[i])], "second_corrected", "raw",
            "e1 MLE, at the highest S/N < 12 on our grid"))

    # (d) e2 MLE bias ≈ 2× the e1 bias at high S/N
    a, sa = m(1, 0, i_top, R)
    b, sb = m(0, 0, i_top, R)
    ratio = a / b if b != 0 else math.nan
    err = abs(ratio) * math.sqrt((sa / a) ** 2 + (sb / b) ** 2) if a != 0 and b != 0 else math.nan
    tr = float(data["true"][1, 0, i_top, R] / data["true"][0, 0, i_top, R])
    v = verdict_from_interval(ratio, err, 1.5, 2.5) if math.isfinite(err) else "inconclusive"
    out.append(Claim(
        "ellipticity_mle_e2_over_e1_highsnr", "§3.3, fig simbnp",
        "At high S/N the measured e2 MLE bias is roughly twice the e1 bias.", "≈ 2",
        float(ratio) if math.isfinite(ratio) else 0.0, float(err) if math.isfinite(err) else 0.0,
        format_pm(ratio, err), v,
        f"b(e2)/b(e1) of the raw MLE at S/N = {snr[i_top]:g} (independent samples); 'roughly twice' read as [1.5, 2.5]; predicted ratio at the truth {tr:.2f}"))

    i10 = _nearest(snr, 10.0)
    # (e) MAP at S/N = 10: O(1e-1) -> O(1e-3)
    a, sa = m(0, 1, i10, R)
    lv = math.log10(abs(a)) if a != 0 else -300.0
    lo, hi = math.log10(max(abs(a) - 2 * sa, 1e-300)), math.log10(abs(a) + 2 * sa)
    out.append(Claim(
        "ellipticity_map_e1_snr10_raw", "§4.2, fig simbp (left)",
        "At S/N = 10 the (uncorrected) MAP bias on e1 is O(1e-1).", "O(1e-1)",
        float(lv), (hi - lo) / 4.0, format_pm(lv, (hi - lo) / 4.0), verdict_from_interval(lv, (hi - lo) / 4.0, -1.5, -0.5),
        f"log10|b| of the raw MAP at S/N = {snr[i10]:g} (|b|/e0 = {abs(a) / e0:.2f}); O(1e-1) read as log10|b| in [-1.5, -0.5]"))
    out.append(_ratio_claim(
        "ellipticity_map_e1_snr10_first", "§4.2, fig simbp (left)",
        "Even at S/N = 10 a first-order correction reduces the MAP bias by roughly two orders of magnitude, from O(1e-1) to O(1e-3).",
        "≈ 2 orders", *m(0, 1, i10, R), *m(0, 1, i10, C1), 1.5,
        f"log10(|raw MAP bias| / |first-order corrected|) at S/N = {snr[i10]:g}; agrees if ≥ 1.5"))
    # (f) the same correction worsens the MLE at S/N = 10
    out.append(_better_claim(
        "ellipticity_mle_e1_snr10_first_worsens", "§4.2",
        "The same (first-order) correction applied to the MLE at S/N = 10 actually worsens the bias.",
        data, 0, 0, [i10], "first_corrected", "raw", f"e1 MLE at S/N = {snr[i10]:g}"))
    # (g) bias-corrected MAP: >= 2 orders for all S/N (e1)
    cands = [_ratio_claim("", "", "", "", *m(0, 1, i, R), *m(0, 1, i, C1), 2.0, "") for i in range(len(snr))]
    verdicts = [c.verdict for c in cands]
    worst = int(np.argmin([c.value for c in cands]))
    c = cands[worst]
    verdict = "agrees" if all(v == "agrees" for v in verdicts) else ("disagrees" if "disagrees" in verdicts else "inconclusive")
    out.append(c._replace(
        key="ellipticity_map_e1_corrected_all_snr", where="§4.2, fig simbp (left)",
        paper="Across the entire S/N range the bias-corrected MAP reduces the bias by at least two orders of magnitude.",
        paper_value="≥ 2 orders", verdict=verdict,
        note=f"log10(|raw MAP| / |first-order corrected MAP|) at every S/N; shown: S/N = {snr[worst]:g} (smallest); per-S/N verdicts: "
             + ", ".join(f"{snr[i]:g}: {v}" for i, v in enumerate(verdicts)) + "; " + c.note))
    # (h) e2 MLE: first order always improves; second order > 10x at S/N = 5
    out.append(_better_claim(
        "ellipticity_mle_e2_first_always_improves", "§3.3, fig simbnp (right)",
        "For e2 a first-order correction always improves the MLE.",
        data, 1, 0, list(range(len(snr))), "raw", "first_corrected", "e2 MLE, every S/N"))
    i5 = _nearest(snr, 5.0)
    out.append(_ratio_claim(
        "ellipticity_mle_e2_second_snr5", "§3.3, fig simbnp (right)",
        "For e2 a second-order correction gives more than an order-of-magnitude improvement even at S/N = 5.",
        "> 1 order", *m(1, 0, i5, R), *m(1, 0, i5, C2), 1.0,
        f"log10(|raw e2 MLE bias| / |second-order corrected|) at S/N = {snr[i5]:g}"))
    # (i) e2 MAP: second order worse than first order at S/N <= 15
    low = [i for i, v in enumerate(snr) if v <= 15 + 1e-9]
    if low:
        out.append(_better_claim(
            "ellipticity_map_e2_second_worse_low_snr", "§4.2, fig simbp (right)",
            "For e2 the second-order-corrected MAP performs worse than the first-order-corrected MAP at S/N ≲ 15.",
            data, 1, 1, low, "second_corrected", "first_corrected", "e2 MAP"))
    return out
