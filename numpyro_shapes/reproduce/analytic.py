r"""Stage ``analytic``: the exact bias curves (paper figs 1-3, 5-7) and the predicted 1-D shear bias (fig 1Dm).

Nothing is simulated. For the paper's galaxy (:data:`~numpyro_shapes.sims.PAPER`: 10×10 unit
pixels, $r = 1.2$, peak $I_0 = 1$ at each galaxy's own $e$, so $S_T = \pi r^2\sqrt{1-|e|^2}$)
fitted for one ellipticity component — $e_1$ with $e_2 = 0$, or $e_2$ with $e_1 = 0$ — with
size and flux fixed at the truth, :func:`~numpyro_shapes.bias.second_order_bias` gives every
term through $O(\nu^{-4})$ from the pixel sums $S_{ab} = \sum_p\mu^{(a)}_p\mu^{(b)}_p/\sigma_n^2$
and the prior's log-derivatives $\ell_k = L_p^{(k)}$ (``EllipticityPrior1D(0.3)`` for the MAP):

$$
b^{(1)} = -\frac{S_{12}}{2F^2},\quad b^{(1)}_p = \frac{\ell_1}{F},\quad
b^{(2)},\ b^{(2)}_p,\ b^{(1)}[b^{(1)}],\ b^{(1)}[b^{(1)}]_p\ \text{(Derivations page)},
$$

pixelised (:func:`~numpyro_shapes.models.galaxy_model`) and in the continuum limit
(:func:`~numpyro_shapes.bias.continuum_galaxy_model`, same noise per unit pixel). All terms are
evaluated at the noise of $\nu = 10$ (the paper's S/N, reference galaxy $e = (0.3, 0)$), which
*is* the paper's normalisation: $b^{(1)}(\nu/10)^2$ and $b^{(2)}(\nu/10)^4$ are
$\nu$-independent. The MLE's terms are the noise parts, the MAP's the totals
(noise + prior). $\nu_\mathrm{min} = 10\sqrt{|b^{(2)}_\mathrm{tot}/b^{(1)}_\mathrm{tot}|}$ and
$\nu_{10\%} = \sqrt{10}\,\nu_\mathrm{min}$ (:func:`~numpyro_shapes.bias.nu_min`).

**Fig 1Dm.** For the population $e_1\sim$ ``EllipticityPrior1D(0.3)``, $e_2 = 0$, sheared along
$e_1$ (paper eq. 1Dm),

$$
m = \frac1R\left\langle\frac{\mathrm d}{\mathrm dg}\,b\big[\Theta(e_s, g)\big]\Big|_{g=0}\right\rangle_S,
\qquad R = 2(1 - \mathrm{Var}\,e_1),
$$

$\Theta = (e, S_T(e))$ with $e = \mathrm{lens}(e_s, g)$ (the flux follows the lensed $e$), the
$g$-derivative by forward-mode autodiff through :func:`~numpyro_shapes.shear.lens` and the
bias terms, the average by Gauss–Legendre quadrature of the prior density over
$|e_1| \le 0.98$ (the paper's computed range; the MAP's second-order population averages grow
without bound as the cut approaches 1, see :data:`CUTS`). Each term is computed once at
$\nu = 10$ and scaled exactly, $m^{(1)}\propto\nu^{-2}$, $m^{(2)}\propto\nu^{-4}$.

The paper-as-printed second-order MAP terms (fig 6's faint curves) are evaluated from the
same pixel sums with the printed coefficient $1$ (ours: $\tfrac14$) on $L_p'\bar P$ in
$n^2\bar F^3 b^{(2)}_p$, and, separately, also with the printed sign
$\bar K = +3S_{12}/n$ (ours: $\bar K = -3\bar J = -3S_{12}/n$).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .._xla import jit
from .. import shear
from ..bias import continuum_galaxy_model, second_order_bias
from ..distributions import EllipticityPrior1D
from ..errors import require_x64
from ..models import galaxy_model
from ..render import flux_from_peak, quad_order_for
from ..sims import PAPER, noise_sigma_for_snr
from ._common import Claim, Config, format_pm, progress, verdict_from_interval

__all__ = ["NAME", "compute", "figures", "claims", "printed_terms", "quadrature_truncated", "crossing_snr"]

NAME = "analytic"
#: Prior width of the MAP and of the 1-D source population.
SIGMA_E = 0.3
#: S/N at which every term is evaluated (= the paper's normalisation (ν/10)^2, (ν/10)^4).
SNR_NORM = 10.0
#: Largest |e| of the curves (the paper's range) and the half-width of the zoomed panels.
E_MAX, E_ZOOM = 0.98, 0.3
#: Extra evaluation points (exact values quoted in the claims).
E_PROBE = (0.3,)
#: Population cuts |e1| <= a of the 1Dm averages; the last is the one plotted.
CUTS = (0.9, 0.95, 0.98)
#: Total multiplicative-bias requirement of a Euclid-like survey (paper section 5).
REQUIREMENT = 2e-3
#: Columns of the ``terms_*`` arrays (all at ν = 10).
TERM_NAMES = ("first_order", "prior", "intrinsic", "intrinsic_prior", "bias_on_bias", "bias_on_bias_prior")
#: Columns of the ``printed_*`` arrays: the MAP's second-order totals with the paper's printed forms.
PRINTED_NAMES = ("intrinsic_total_printed_quarter", "intrinsic_total_printed_all", "bias_on_bias_total_printed_all")
#: Columns of the ``m1d_*`` arrays (the 1Dm terms, signed).
M_NAMES = ("first", "bias_on_bias", "intrinsic")
COMPONENTS = ("e1", "e2")
MODELS = ("pix", "cont")
RANGES = ("full", "zoom")
ESTIMATORS = ("mle", "map")
#: Relative tolerance of "≈" claims on exact numbers.
TOL = 0.3


# --------------------------------------------------------------------------------------
# Exact terms
# --------------------------------------------------------------------------------------


def _ellipticity(free: str, x: jax.Array) -> jax.Array:
    zero = jnp.zeros_like(x)
    return jnp.stack([x, zero] if free == "e1" else [zero, x])


def _evaluator(kind: str, free: str, with_shear: bool) -> Callable:
    r"""``f(xs, sigma) -> (SecondOrderTerms, (n, 6) d/dg of the terms or None)`` over a batch ``xs``.

    ``kind`` is ``"pix"`` (the 10×10 pixelised galaxy) or ``"cont"`` (continuum limit); the
    free component ``free`` ("e1"/"e2"), the other zero; prior ``EllipticityPrior1D(0.3)``
    (the MLE's terms are the noise parts). With ``with_shear`` also the derivative of every
    term (:data:`TERM_NAMES` order) along the lensing path $x \to \mathrm{lens}((x, 0), (g, 0))_1$ at $g = 0$ (e1 only).
    """
    prior = EllipticityPrior1D(SIGMA_E)
    if kind == "pix":
        worst = np.array([[E_MAX, 0.0]] if free == "e1" else [[0.0, E_MAX]])
        model = galaxy_model
        kw = dict(shape=PAPER.shape, quad_order=quad_order_for(worst, np.array([PAPER.size])))
    else:
        model, kw = continuum_galaxy_model, {}

    def terms_at(x, sigma):
        e = _ellipticity(free, x)
        flux = flux_from_peak(e, PAPER.size, PAPER.peak)
        return second_order_bias(model, {free: x}, noise_sigma=sigma, flux=flux, free=free, e_fixed=e,
                                 size=PAPER.size, prior=prior, **kw)

    def one(x, sigma):
        if not with_shear:
            return terms_at(x, sigma), None

        def lensed(g):
            e_l = shear.lens(jnp.stack([x, jnp.zeros_like(x)]), jnp.stack([g, jnp.zeros_like(g)]))
            t = terms_at(e_l[0], sigma)
            return jnp.stack([getattr(t, k) for k in TERM_NAMES]), t

        (_, t), (d, _) = jax.jvp(lensed, (jnp.zeros_like(x),), (jnp.ones_like(x),))
        return t, d  # only the six terms' tangents are used: the rest is dead code to XLA

    # the program is that of (kind, free, with_shear) and the module's constants: a stored program
    return jit(jax.vmap(one, in_axes=(0, None)), store_key=f"reproduce.analytic._evaluator:{kind}:{free}:{with_shear}")


def _run(fn: Callable, xs: np.ndarray, sigma: float, chunk: int, bar) -> tuple:
    """``fn`` over ``xs`` in chunks of one fixed length (one compilation), as numpy pytrees."""
    xs = np.asarray(xs, float)
    outs = []
    for i in range(0, len(xs), chunk):
        part = xs[i:i + chunk]
        pad = np.zeros(chunk)
        pad[:len(part)] = part
        res = jax.tree_util.tree_map(lambda a, k=len(part): np.asarray(a)[:k], fn(jnp.asarray(pad), sigma))
        outs.append(res)
        bar.update(len(part))
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *outs)


def _term_matrix(t) -> np.ndarray:
    return np.stack([np.asarray(getattr(t, k)) for k in TERM_NAMES], axis=-1)


def printed_terms(sums, log_prior_derivs, *, p_coefficient: float = 1.0, k_sign: float = -1.0) -> dict[str, np.ndarray]:
    r"""The paper's printed one-parameter second-order forms, from pixel sums (numpy).

    With $n\bar F = F = S_{11}$, $n\bar P = S_{22}$, $n\bar R = S_{23}$,
    $n\bar M = -(4S_{13} + 3S_{22})$, $n\bar Q = -5(S_{14} + 2S_{23})$ and
    $n\bar K = $ ``k_sign``$\cdot 3S_{12}$ (the paper prints $+3$; ours, $\bar K = -3\bar J$, is $-3$):

    $$
    \begin{aligned}
    F^3 b^{(2)} &= \frac{KP}{2F} + \frac{K^3}{24F^2} + \frac{KM}{12F} + \frac R2 + \frac Q{40},\\
    F^3 b^{(1)}[b^{(1)}] &= -\frac{13KP}{48F} + \frac{7K^3}{27F^2} + \frac{13KM}{48F} - \frac R4 + \frac Q{20},\\
    F^3 b^{(2)}_p &= c\,L_p'P + \frac{L_p'K^2}{2F} + \frac{5L_p''K}{6} + \frac{(L_p')^2K}{2} + \frac{L_p'M}{4} + L_p'L_p''F + \frac{L_p'''F}{2},\\
    F^3 b^{(1)}[b^{(1)}]_p &= -\frac{3L_p'P}{8} + \frac{7L_p'K^2}{9F} + \frac{5L_p''K}{6} + \frac{2(L_p')^2K}{3} + \frac{3L_p'M}{8} + L_p'L_p''F + \frac{L_p'''F}{2},
    \end{aligned}
    $$

    $c$ = ``p_coefficient`` (printed: 1; correct: 1/4). With ``k_sign=-1, p_coefficient=0.25``
    these equal :func:`~numpyro_shapes.bias.second_order_gaussian` to rounding.

    Args:
        sums: a :class:`~numpyro_shapes.bias.PixelSums` (arrays).
        log_prior_derivs: ``(..., 3)`` $(L_p', L_p'', L_p''')$.
        p_coefficient: $c$.
        k_sign: sign of $n\bar K / 3S_{12}$.

    Returns:
        dict with ``intrinsic``, ``bias_on_bias``, ``intrinsic_prior``, ``bias_on_bias_prior``.
    """
    f, s12, s13, s22 = (np.asarray(getattr(sums, k), float) for k in ("s11", "s12", "s13", "s22"))
    s14, s23 = np.asarray(sums.s14, float), np.asarray(sums.s23, float)
    lp = np.asarray(log_prior_derivs, float)
    l1, l2, l3 = lp[..., 0], lp[..., 1], lp[..., 2]
    k, p, r = k_sign * 3.0 * s12, s22, s23
    m, q = -(4.0 * s13 + 3.0 * s22), -5.0 * (s14 + 2.0 * s23)
    f3 = f**3
    return {
        "intrinsic": (k * p / (2 * f) + k**3 / (24 * f**2) + k * m / (12 * f) + r / 2 + q / 40) / f3,
        "bias_on_bias": (-13 * k * p / (48 * f) + 7 * k**3 / (27 * f**2) + 13 * k * m / (48 * f) - r / 4 + q / 20) / f3,
        "intrinsic_prior": (p_coefficient * l1 * p + l1 * k**2 / (2 * f) + 5 * l2 * k / 6 + l1**2 * k / 2 + l1 * m / 4
                            + l1 * l2 * f + l3 * f / 2) / f3,
        "bias_on_bias_prior": (-3 * l1 * p / 8 + 7 * l1 * k**2 / (9 * f) + 5 * l2 * k / 6 + 2 * l1**2 * k / 3
                               + 3 * l1 * m / 8 + l1 * l2 * f + l3 * f / 2) / f3,
    }


def _printed_matrix(t) -> np.ndarray:
    ours_b2 = np.asarray(t.intrinsic)
    quarter = printed_terms(t.sums, t.log_prior_derivs, p_coefficient=1.0, k_sign=-1.0)
    allp = printed_terms(t.sums, t.log_prior_derivs, p_coefficient=1.0, k_sign=+1.0)
    return np.stack([ours_b2 + quarter["intrinsic_prior"], allp["intrinsic"] + allp["intrinsic_prior"],
                     allp["bias_on_bias"] + allp["bias_on_bias_prior"]], axis=-1)


def _nu_min(terms: np.ndarray, estimator: str, e: np.ndarray) -> np.ndarray:
    """``(n, 2)``: ν_min (second order = first order) and ν_10% from ``terms`` at ν = 10.

    NaN at ``e = 0``, where both terms vanish (odd in ``e``) and their rounding-level ratio means nothing.
    """
    if estimator == "mle":
        first, second = terms[:, 0], terms[:, 2]
    else:
        first, second = terms[:, 0] + terms[:, 1], terms[:, 2] + terms[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        nu = SNR_NORM * np.sqrt(np.abs(second / first))
    nu = np.where(np.abs(e) > 1e-9, nu, np.nan)
    return np.stack([nu, math.sqrt(10.0) * nu], axis=-1)


def quadrature_truncated(sigma_e: float, n: int, cut: float) -> tuple[np.ndarray, np.ndarray]:
    r"""Gauss–Legendre rule for averages over the 1-D prior truncated to $|e_1| \le a$.

    Nodes $x_k = a\,t_k$ ($t_k$, $\omega_k$ the Legendre rule on $(-1, 1)$), weights
    $w_k \propto \omega_k\,p(x_k)$ normalised to $\sum_k w_k = 1$ (the population renormalised
    to the cut). Unlike :func:`~numpyro_shapes.shear.prior_quadrature_1d` (whole range), the
    rule converges exponentially here even for integrands that blow up at $|e_1|\to1$.

    Returns:
        tuple: ``(x, w)``, each ``(n,)``.
    """
    t, om = np.polynomial.legendre.leggauss(int(n))
    x = cut * t
    w = om * np.exp(np.asarray(EllipticityPrior1D(sigma_e).log_prob(jnp.asarray(x))))
    return x, w / w.sum()


def crossing_snr(coef_first: float, coef_second: float) -> float:
    r"""S/N where $|c_2|\nu^{-4} = |c_1|\nu^{-2}$ for terms given at ν = 10: $\nu = 10\sqrt{|c_2/c_1|}$."""
    return float(SNR_NORM * math.sqrt(abs(coef_second / coef_first)))


def _m_coefficients(d_terms: np.ndarray, w: np.ndarray, resp: float) -> dict[str, np.ndarray]:
    """m at ν = 10 for the MLE and the MAP, columns :data:`M_NAMES`, from ``d/dg`` terms ``(n, 6)``."""
    avg = (w[:, None] * d_terms).sum(0) / resp
    b1, b1p, b2, b2p, bb, bbp = avg
    return {"mle": np.array([b1, bb, b2]), "map": np.array([b1 + b1p, bb + bbp, b2 + b2p])}


def _n_quad(cfg: Config) -> tuple[int, int]:
    """Nodes of the 1Dm quadrature (and of its convergence check) from the curve resolution."""
    n = int(np.clip(16 * round(cfg.n_curve / 1.5 / 16), 32, 192))
    return n, 3 * n // 4


def _first_sign_change(fn: Callable, x_pos: np.ndarray, prod: np.ndarray, sigma: float, chunk: int, bar,
                       steps: int = 3) -> float:
    """Smallest $x > 0$ where $b^{(2)}b^{(1)}[b^{(1)}] < 0$ (MLE), refined by re-gridding the bracket.

    Returns :data:`E_MAX` if the product never turns negative on the grid.
    """
    neg = np.nonzero(prod < 0)[0]
    if len(neg) == 0:
        return float(E_MAX)
    i = int(neg[0])
    lo, hi = (x_pos[i - 1] if i > 0 else 0.0), x_pos[i]
    for _ in range(steps):
        xs = np.linspace(lo, hi, chunk)
        t, _ = _run(fn, xs, sigma, chunk, bar)
        j = int(np.nonzero(np.asarray(t.intrinsic) * np.asarray(t.bias_on_bias) < 0)[0][0])
        lo, hi = xs[max(j - 1, 0)], xs[j]
    return float(0.5 * (lo + hi))


def compute(cfg: Config) -> dict[str, np.ndarray]:
    """All curves of figs 1-3, 5-7 and 1Dm (exact; see the module docstring).

    Returns:
        dict of numpy arrays: ``e_full``, ``e_zoom``, ``e_probe``; for each component
        (e1, e2), model (pix, cont) and range (full, zoom, probe) ``terms_<c>_<m>_<r>``
        ``(n, 6)`` (:data:`TERM_NAMES`, at ν = 10) and ``printed_<c>_<m>_<r>`` ``(n, 3)``
        (:data:`PRINTED_NAMES`); ``numin_<est>_<c>_<m>_<r>`` ``(n, 2)`` (ν_min, ν_10%);
        ``sign_change_mle_e1`` (first |e1| where the MLE's two second-order terms differ in
        sign); the 1Dm arrays ``snr_curve``, ``m1d_coef_<est>`` (3,) at ν = 10 (:data:`M_NAMES`),
        ``m1d_<est>`` ``(k, 3)`` over ``snr_curve``, ``m1d_coef_check_<est>`` (fewer nodes),
        ``m1d_cuts``, ``m1d_cut_coef_<est>`` ``(len(CUTS), 3)``, ``m1d_fullrange_coef_<est>``
        (the untruncated :func:`~numpyro_shapes.shear.prior_quadrature_1d` average),
        ``m1d_n_quad``, ``m1d_responsivity``.
    """
    require_x64("reproduce.analytic")
    sigma = float(noise_sigma_for_snr(SNR_NORM))
    e_full = np.linspace(-E_MAX, E_MAX, int(cfg.n_curve))
    e_zoom = np.linspace(-E_ZOOM, E_ZOOM, int(cfg.n_curve_zoom))
    e_probe = np.asarray(E_PROBE, float)
    points = np.concatenate([e_full, e_zoom, e_probe])
    chunk = len(points)
    n_quad, n_check = _n_quad(cfg)
    resp = float(shear.responsivity_1d(SIGMA_E))
    x_main, w_main = quadrature_truncated(SIGMA_E, n_quad, CUTS[-1])
    x_chk, w_chk = quadrature_truncated(SIGMA_E, n_check, CUTS[-1])
    cut_rules = [quadrature_truncated(SIGMA_E, n_quad, a) for a in CUTS[:-1]]
    x_fr, w_fr = shear.prior_quadrature_1d(SIGMA_E, n_quad)
    x_fr, w_fr = np.asarray(x_fr)[:, 0], np.asarray(w_fr)
    nodes = np.concatenate([x_main, x_chk, *(x for x, _ in cut_rules), x_fr])
    n_refine = 3
    total = 4 * chunk + len(nodes) + n_refine * chunk

    out: dict[str, np.ndarray] = {"e_full": e_full, "e_zoom": e_zoom, "e_probe": e_probe}
    sl = {"full": slice(0, len(e_full)), "zoom": slice(len(e_full), len(e_full) + len(e_zoom)),
          "probe": slice(len(e_full) + len(e_zoom), chunk)}
    with progress(total, "analytic terms", cfg, unit="pt") as bar:
        for comp in COMPONENTS:
            for kind in MODELS:
                with_shear = comp == "e1" and kind == "pix"
                fn = _evaluator(kind, comp, with_shear)
                t, _ = _run(fn, points, sigma, chunk, bar)
                terms, printed = _term_matrix(t), _printed_matrix(t)
                for rng, s in sl.items():
                    out[f"terms_{comp}_{kind}_{rng}"] = terms[s]
                    out[f"printed_{comp}_{kind}_{rng}"] = printed[s]
                    for est in ESTIMATORS:
                        out[f"numin_{est}_{comp}_{kind}_{rng}"] = _nu_min(terms[s], est, points[s])
                if not with_shear:
                    continue
                # first |e1| where the MLE's two second-order terms differ in sign (antisymmetric: e1 > 0)
                pos = e_full > 0
                full = terms[sl["full"]]
                prod = full[pos, 2] * full[pos, 4]
                out["sign_change_mle_e1"] = np.asarray(
                    _first_sign_change(fn, e_full[pos], prod, sigma, chunk, bar, steps=n_refine))
                # fig 1Dm: d/dg of every term (:data:`TERM_NAMES` order) along the lensing path, averaged over the population
                _, dt = _run(fn, nodes, sigma, chunk, bar)
                d = np.asarray(dt)
                parts = np.cumsum([0, n_quad, n_check] + [n_quad] * len(cut_rules) + [n_quad])
                rules = [w_main, w_chk, *(w for _, w in cut_rules), w_fr]
                coefs = [_m_coefficients(d[parts[i]:parts[i + 1]], rules[i], resp) for i in range(len(rules))]
                for est in ESTIMATORS:
                    main = coefs[0][est]
                    out[f"m1d_coef_{est}"] = main
                    out[f"m1d_coef_check_{est}"] = coefs[1][est]
                    out[f"m1d_cut_coef_{est}"] = np.stack([c[est] for c in coefs[2:2 + len(cut_rules)]] + [main])
                    out[f"m1d_fullrange_coef_{est}"] = coefs[-1][est]
    snr = np.asarray(cfg.snr_curve, float)
    scale = np.stack([(SNR_NORM / snr) ** 2, (SNR_NORM / snr) ** 4, (SNR_NORM / snr) ** 4], axis=-1)
    for est in ESTIMATORS:
        out[f"m1d_{est}"] = out[f"m1d_coef_{est}"][None, :] * scale
    out.update(snr_curve=snr, m1d_cuts=np.asarray(CUTS), m1d_n_quad=np.asarray([n_quad, n_check]),
               m1d_responsivity=np.asarray(resp), snr_norm=np.asarray(SNR_NORM))
    return out


# --------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------

_BLUE, _RED, _BLACK, _GREEN = "tab:blue", "tab:red", "black", "tab:green"


def _new_figure(w: float, h: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), constrained_layout=True)


def _panels(fig, layout: str):
    return fig.subplots(3, 1) if layout == "column" else fig.subplots(1, 3)


def _scale_y(ax, e: np.ndarray, data: np.ndarray) -> None:
    """Symmetric-log y axis when the curve spans decades (|e| → 1), linear otherwise.

    The linear range is the power of ten below the largest value over |e| ≤ 0.3.
    """
    small = np.abs(data[..., np.abs(e) <= E_ZOOM])
    small = float(np.nanmax(small)) if small.size else 0.0
    big = float(np.nanmax(np.abs(data)))
    if small > 0 and big > 30 * small:
        ax.set_yscale("symlog", linthresh=10.0 ** math.floor(math.log10(small)))


_PANEL_SPEC = (("e1", "full", r"$e_1$"), ("e1", "zoom", r"$e_1$"), ("e2", "full", r"$e_2$"))


def _fig_first(data, outdir: Path, est: str, name: str) -> Path:
    fig = _new_figure(6.0, 9.0) if est == "mle" else _new_figure(13.0, 4.2)
    axes = _panels(fig, "column" if est == "mle" else "row")
    label = "MLE" if est == "mle" else "MAP (noise + prior)"
    for ax, (comp, rng, xl) in zip(axes, _PANEL_SPEC):
        e = data["e_full" if rng == "full" else "e_zoom"]
        for kind, style, colour, lab in (("pix", "-", _BLUE, "pixelised"), ("cont", "--", _RED, "continuum limit")):
            if kind == "cont" and rng == "full" and comp == "e1":
                continue  # the paper's upper/left panel: pixelised only
            t = data[f"terms_{comp}_{kind}_{rng}"]
            b = t[:, 0] if est == "mle" else t[:, 0] + t[:, 1]
            ax.plot(e, b, style, color=colour, label=lab)
        _scale_y(ax, e, b)
        ax.axhline(0.0, color="0.7", lw=0.6)
        ax.set_xlabel(f"true {xl}")
        ylab = r"$b^{(1)}$" if est == "mle" else r"$(b^{(1)} + b^{(1)}_p)$"
        ax.set_ylabel(ylab + rf"$(\nu/10)^2$ on {xl}")
        ax.legend(fontsize=8)
    axes[0].set_title(f"First-order {label} bias", fontsize=10)
    path = outdir / name
    fig.savefig(path, dpi=120)
    return path


def _fig_second(data, outdir: Path, est: str, name: str) -> Path:
    fig = _new_figure(14.0, 4.4)
    axes = _panels(fig, "row")
    for ax, (comp, rng, xl) in zip(axes, _PANEL_SPEC):
        e = data["e_full" if rng == "full" else "e_zoom"]
        kinds = ("pix",) if (comp == "e1" and rng == "full") else ("pix", "cont")
        shown = []
        for kind in kinds:
            t = data[f"terms_{comp}_{kind}_{rng}"]
            bb = t[:, 4] if est == "mle" else t[:, 4] + t[:, 5]
            b2 = t[:, 2] if est == "mle" else t[:, 2] + t[:, 3]
            cont = kind == "cont"
            ax.plot(e, bb, "-." if cont else "-", color=_BLUE,
                    label=r"$b^{(1)}[b^{(1)}]$" + (" continuum" if cont else ""))
            ax.plot(e, b2, ":" if cont else "--", color=_RED, label=r"$b^{(2)}$" + (" continuum" if cont else ""))
            shown += [bb, b2]
        if est == "map":  # the paper's printed forms, faint (K-sign variants on the zoom only)
            p = data[f"printed_{comp}_pix_{rng}"]
            ax.plot(e, p[:, 0], "--", color=_RED, alpha=0.3, lw=2.5,
                    label=r"$b^{(2)}$ as printed ($L_p'\bar P$, not $\frac{1}{4}L_p'\bar P$)")
            if rng == "zoom":
                ax.plot(e, p[:, 1], ":", color=_RED, alpha=0.35, lw=1.5, label=r"$b^{(2)}$ as printed, also $n\bar K=+3S_{12}$")
                ax.plot(e, p[:, 2], ":", color=_BLUE, alpha=0.35, lw=1.5,
                        label=r"$b^{(1)}[b^{(1)}]$ with $n\bar K=+3S_{12}$")
        _scale_y(ax, e, np.stack(shown))
        ax.axhline(0.0, color="0.7", lw=0.6)
        ax.set_xlabel(f"true {xl}")
        ax.set_ylabel(rf"second-order bias $\times(\nu/10)^4$ on {xl}")
        ax.legend(fontsize=7)
    axes[0].set_title(("MLE" if est == "mle" else "MAP (noise + prior)") + " second-order terms", fontsize=10)
    path = outdir / name
    fig.savefig(path, dpi=120)
    return path


def _fig_numin(data, outdir: Path, est: str, name: str) -> Path:
    fig = _new_figure(14.0, 4.2)
    axes = _panels(fig, "row")
    for ax, (comp, rng, xl) in zip(axes, _PANEL_SPEC):
        e = data["e_full" if rng == "full" else "e_zoom"]
        nu = data[f"numin_{est}_{comp}_pix_{rng}"]
        ax.semilogy(e, nu[:, 0], "-", color=_BLUE, label=r"$\nu_\mathrm{min}$: $|b^{(2)}| = |b^{(1)}|$")
        ax.semilogy(e, nu[:, 1], "--", color=_RED, label=r"$|b^{(2)}| = 0.1\,|b^{(1)}|$")
        ax.set_xlabel(f"true {xl}")
        ax.set_ylabel(r"S/N $\nu$")
        ax.legend(fontsize=8)
    axes[0].set_title(("MLE" if est == "mle" else "MAP") + r": minimum S/N of the perturbative series", fontsize=10)
    path = outdir / name
    fig.savefig(path, dpi=120)
    return path


def _fig_1dm(data, outdir: Path) -> Path:
    fig = _new_figure(6.0, 8.0)
    axes = fig.subplots(2, 1, sharex=True)
    snr = data["snr_curve"]
    for ax, est in zip(axes, ESTIMATORS):
        m = data[f"m1d_{est}"]
        for j, (lab, style, colour) in enumerate((("first order", "-", _BLACK), ("bias-on-bias", "-.", _GREEN),
                                                   ("intrinsic second order", "--", _RED))):
            sign = "+" if m[0, j] > 0 else "−"
            ax.loglog(snr, np.abs(m[:, j]), style, color=colour, label=f"{lab} ({sign})")
            if j > 0 and est == "map":  # the cut dependence of the second-order averages
                c0 = data[f"m1d_cut_coef_{est}"][0, j]
                ax.loglog(snr, np.abs(c0) * (SNR_NORM / snr) ** 4, style, color=colour, alpha=0.35,
                          label=f"{lab}, $|e_1| \\leq {data['m1d_cuts'][0]:.2f}$")
        ax.axhline(REQUIREMENT, color="0.5", lw=1.0, ls=":", label=r"requirement $2\times10^{-3}$")
        ax.set_ylabel(r"$|m|$ (1-D, $e_1$)")
        ax.set_title(("MLE" if est == "mle" else r"MAP, $\sigma_e = 0.3$")
                     + rf", population $|e_1| \leq {data['m1d_cuts'][-1]:.2f}$", fontsize=10)
        ax.legend(fontsize=8)
    axes[-1].set_xlabel(r"S/N $\nu$")
    path = outdir / "fig_1Dm.png"
    fig.savefig(path, dpi=120)
    return path


def figures(data: dict, outdir: Path) -> list[Path]:
    """Draw ``fig1_b1np.png``, ``fig2_b2np.png``, ``fig3_numinnp.png``, ``fig5_b1p.png``,
    ``fig6_b2p.png``, ``fig7_numinp.png`` and ``fig_1Dm.png`` into ``outdir``."""
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    return [
        _fig_first(data, outdir, "mle", "fig1_b1np.png"),
        _fig_second(data, outdir, "mle", "fig2_b2np.png"),
        _fig_numin(data, outdir, "mle", "fig3_numinnp.png"),
        _fig_first(data, outdir, "map", "fig5_b1p.png"),
        _fig_second(data, outdir, "map", "fig6_b2p.png"),
        _fig_numin(data, outdir, "map", "fig7_numinp.png"),
        _fig_1dm(data, outdir),
    ]


# --------------------------------------------------------------------------------------
# Claims
# --------------------------------------------------------------------------------------


def _near(value: float, target: float, tol: float = TOL) -> str:
    """Verdict of "value ≈ target" for an exact number: within ``tol`` relative."""
    return verdict_from_interval(value, 0.0, target * (1 - tol), target * (1 + tol))


def _claim(key: str, where: str, paper: str, paper_value: str, value: float, verdict: str, note: str,
           ours: str | None = None) -> Claim:
    value = float(value)
    return Claim(f"analytic_{key}", where, paper, paper_value, value, 0.0,
                 format_pm(value) if ours is None else ours, verdict, note)


def _probe(data, comp: str, kind: str = "pix") -> np.ndarray:
    return data[f"terms_{comp}_{kind}_probe"][0]


def claims(data: dict) -> list[Claim]:
    """The paper's statements about figs 1-3, 5-7 and 1Dm beside our exact numbers (error 0)."""
    out: list[Claim] = []
    tol_note = f"exact; '≈' means within {TOL:.0%}"
    t1, t2 = _probe(data, "e1"), _probe(data, "e2")

    # ---- fig 1: first order, MLE
    ratio = t2[0] / t1[0]
    out.append(_claim("b1_e2_over_e1", "§3.2, fig 1", "MLE bias on e2 at 0.3 is roughly twice that on e1",
                      "≈ 2", ratio, _near(ratio, 2.0),
                      f"b1(e2=0.3)/b1(e1=0.3), pixelised, = {t2[0]:.4g}/{t1[0]:.4g} at ν=10; {tol_note}"))
    iso = 0.0
    for rng in RANGES:
        a, b = data[f"terms_e1_cont_{rng}"], data[f"terms_e2_cont_{rng}"]
        scale = np.max(np.abs(a), axis=0)
        iso = max(iso, float(np.max(np.abs(a - b) / np.where(scale > 0, scale, 1.0))))
    out.append(_claim("continuum_isotropy", "§3.2, fig 1", "continuum-limit biases are equal for e1 and e2",
                      "0", iso, verdict_from_interval(iso, 0.0, -1e-8, 1e-8),
                      "max over the grids and all six terms of |term(e1) - term(e2)| / max|term|; agrees if < 1e-8",
                      ours=f"{iso:.1e}"))
    ez = data["e_zoom"]
    pz, cz = data["terms_e1_pix_zoom"][:, 0], data["terms_e1_cont_zoom"][:, 0]
    keep = np.abs(ez) > 1e-9
    rel = np.abs(pz[keep] / cz[keep] - 1)
    pf, cf, ef = data["terms_e1_pix_full"][:, 0], data["terms_e1_cont_full"][:, 0], data["e_full"]
    wide = np.abs(ef) >= 0.6
    rel_wide = float(np.median(np.abs(pf[wide] / cf[wide] - 1)))
    out.append(_claim("pix_vs_cont_e1", "§3.2, fig 1", "pixelised and continuum first-order biases agree reasonably for |e1| ≲ 0.3",
                      "", float(rel.max()), verdict_from_interval(float(rel.max()), 0.0, 0.0, 0.5),
                      f"max |b_pix/b_cont - 1| over 0 < |e1| ≤ 0.3 (pixelised amplitude {pz[keep][np.argmin(np.abs(ez[keep]))] / cz[keep][np.argmin(np.abs(ez[keep]))]:.2f}× "
                      f"the continuum near e1 = 0; median {rel_wide:.2g} for |e1| ≥ 0.6); 'reasonably' read as ≤ 50%"))

    # ---- fig 2: second order, MLE
    sc = float(data["sign_change_mle_e1"])
    out.append(_claim("same_sign_mle_e1", "§3.3, fig 2", "for |e1| ≲ 0.75 the two second-order MLE terms have the same sign",
                      "0.75", sc, verdict_from_interval(sc, 0.0, 0.75 - 0.1, 0.75 + 0.1),
                      "smallest |e1| > 0 where b2 and b1[b1] differ in sign (grid, then bisection); agrees if within ±0.1"))
    tz = data["terms_e1_pix_zoom"]
    ratio_bb = float(np.min(np.abs(tz[keep, 4]) / np.abs(tz[keep, 2])))
    out.append(_claim("bob_gt_intrinsic_e1", "§3.3, fig 2", "for typical ellipticities the bias-on-bias term is larger than the intrinsic one",
                      "> 1", ratio_bb, verdict_from_interval(ratio_bb, 0.0, 1.0),
                      "min over 0 < |e1| ≤ 0.3 of |b1[b1]| / |b2| (MLE, pixelised); agrees if > 1"))
    t2f = data["terms_e2_pix_full"]
    pos2 = data["e_full"] > 1e-9
    same2 = t2f[pos2, 2] * t2f[pos2, 4] > 0
    frac2 = float(np.mean(same2))
    first2 = float(data["e_full"][pos2][np.argmin(same2)]) if not same2.all() else float(E_MAX)
    out.append(_claim("same_sign_mle_e2", "§3.3, fig 2", "both second-order MLE terms for e2 are of the same sign",
                      "1", frac2, verdict_from_interval(frac2, 0.0, 1.0, 1.0),
                      f"fraction of the 0 < e2 ≤ 0.98 grid where b2 and b1[b1] have the same sign (first grid point "
                      f"with opposite signs: e2 = {first2:.2f}); agrees if 1"))

    # ---- figs 3, 7: nu_min at 0.3
    for est, comp, target, where, txt in (
        ("mle", "e1", 10.0, "§3.3, fig 3", "MLE e1 (|e1| small): second-order terms become significant at S/N ≈ 10"),
        ("mle", "e2", 10.0, "§3.3, fig 3", "MLE e2: S/N ≈ 10 is a reasonable approximation to the minimum S/N"),
        ("map", "e1", 20.0, "§4.1, fig 7", "MAP e1: at the r.m.s. ellipticity e1 = 0.3, ν_min ≈ 20"),
        ("map", "e2", 20.0, "§4.1, fig 7", "MAP e2: ν_min rather similar to e1's (≈ 20)"),
    ):
        nu = data[f"numin_{est}_{comp}_pix_probe"][0]
        for j, (suffix, what) in enumerate((("equal", "ν_min (|b2| = |b1|, the paper's definition)"),
                                            ("10pct", "ν at |b2| = 0.1|b1|"))):
            out.append(_claim(f"numin_{est}_{comp}_{suffix}", where, txt, f"≈ {target:.0f}", nu[j], _near(nu[j], target),
                              f"{what} at {comp} = 0.3, pixelised; the other definition gives {nu[1 - j]:.3g}; {tol_note}"))

    # ---- fig 5/6: MAP second-order terms, same sign; the printed forms
    tmf = data["terms_e1_pix_full"]
    posf = data["e_full"] > 1e-9
    frac_map = float(np.mean((tmf[posf, 2] + tmf[posf, 3]) * (tmf[posf, 4] + tmf[posf, 5]) > 0))
    out.append(_claim("same_sign_map_e1", "§4.1, fig 6", "MAP: the two second-order terms have the same sign for all e1",
                      "1", frac_map, verdict_from_interval(frac_map, 0.0, 1.0, 1.0),
                      "fraction of the 0 < e1 ≤ 0.98 grid where b2_tot and b1[b1]_tot have the same sign; agrees if 1"))
    ours_b2 = t1[2] + t1[3]
    pr = data["printed_e1_pix_probe"][0]
    for key, val, what in (("printed_quarter", pr[0], "with the printed coefficient L_p'P̄ (ours ¼L_p'P̄)"),
                           ("printed_ksign", pr[1], "with the printed coefficient and also the printed K̄ = +3S12/n")):
        change = float(ours_b2 / val - 1)
        out.append(_claim(f"fig6_{key}", "§4.1 (n²F̄³b₂ₚ), §2.1 (K̄), fig 6",
                          f"the MAP's intrinsic second-order bias at e1 = 0.3 {what}", f"{val:.4g}", ours_b2,
                          verdict_from_interval(change, 0.0, -0.01, 0.01),
                          f"ours (b2 + b2p)(ν/10)^4 = {ours_b2:.4g}, {change:+.1%} from the printed form; the printed forms miss the "
                          "exact oracles (tests/test_bias_second_order.py); agrees only if within 1%"))
    out.append(_claim("fig6_printed_ksign_bob", "§2.1 (K̄), fig 6",
                      "the MAP's bias-on-bias at e1 = 0.3 with the printed K̄ = +3S12/n", f"{pr[2]:.4g}", t1[4] + t1[5],
                      verdict_from_interval(float((t1[4] + t1[5]) / pr[2] - 1), 0.0, -0.01, 0.01),
                      f"ours {t1[4] + t1[5]:.4g} ({(t1[4] + t1[5]) / pr[2] - 1:+.1%}); the printed b1[b1]_p is right with K̄ = -3J̄; agrees only if within 1%"))

    # ---- fig 1Dm
    cm, cp = data["m1d_coef_mle"], data["m1d_coef_map"]
    cut = float(data["m1d_cuts"][-1])
    conv = max(float(np.max(np.abs(data[f"m1d_coef_check_{e}"] / data[f"m1d_coef_{e}"] - 1))) for e in ESTIMATORS)
    qnote = (f"population |e1| ≤ {cut:.2f}, {int(data['m1d_n_quad'][0])}-node Gauss–Legendre "
             f"(vs {int(data['m1d_n_quad'][1])} nodes: max rel. change {conv:.1e})")
    m40 = abs(cm[0]) * (SNR_NORM / 40.0) ** 2
    out.append(_claim("m1d_mle_first_at40", "§5, fig 1Dm", "noise m is O(1e-4) at S/N ≳ 40 (MLE)", "O(1e-4)", m40,
                      verdict_from_interval(m40, 0.0, 3e-5, 1e-3),
                      f"|m| of the first-order MLE term at ν = 40; 'O(1e-4)' read as a×1e-4 with 0.3 ≤ a < 10 "
                      f"(the requirement is 2e-3); second-order terms at ν = 40: {abs(cm[2]) * (SNR_NORM / 40) ** 4:.1e} "
                      f"(intrinsic), {abs(cm[1]) * (SNR_NORM / 40) ** 4:.1e} (bias-on-bias); {qnote}",
                      ours=f"{m40:.2e}"))
    nu_x = crossing_snr(cm[0], cm[2])
    out.append(_claim("m1d_mle_crossing", "§5, fig 1Dm", "MLE: the intrinsic second-order m is subdominant to the first-order one only for S/N ≳ 40",
                      "≈ 40", nu_x, _near(nu_x, 40.0), f"S/N where |m_intrinsic| = |m_first|; {tol_note}; {qnote}"))
    cuts = data["m1d_cuts"]
    nu_map = [max(crossing_snr(c[0], c[1]), crossing_snr(c[0], c[2])) for c in data["m1d_cut_coef_map"]]
    out.append(_claim("m1d_map_crossing", "§5, fig 1Dm", "MAP: second-order terms subdominant to first order for almost all S/N ≳ 10",
                      "≲ 10", nu_map[-1], verdict_from_interval(nu_map[-1], 0.0, 0.0, 10.0 * (1 + TOL)),
                      "largest S/N where a second-order |m| equals the first-order |m|; with cuts |e1| ≤ "
                      + ", ".join(f"{a:.2f}: {v:.3g}" for a, v in zip(cuts, nu_map))
                      + f" (the MAP's second-order averages grow without bound as the cut → 1); agrees if ≤ 13; {qnote}"))
    for key, j, expect, txt in (
        ("mle_first", 0, -1, "MLE first-order m is negative"),
        ("mle_intrinsic", 2, +1, "MLE intrinsic second-order m is positive"),
        ("mle_bob", 1, -1, "MLE bias-on-bias m is negative"),
    ):
        s = float(np.sign(cm[j]))
        by_cut = ", ".join(f"{a:.2f}: {c[j]:+.3g}" for a, c in zip(cuts, data["m1d_cut_coef_mle"]))
        out.append(_claim(f"m1d_sign_{key}", "§5, fig 1Dm caption", txt, f"{expect:+d}", s,
                          "agrees" if s == expect else "disagrees",
                          f"sign of m; its coefficient at ν = 10 with cuts |e1| ≤ {by_cut}; {qnote}", ours=f"{s:+.0f}"))
    s = float(np.sign(cp[1]) * np.sign(cp[2]))
    out.append(_claim("m1d_sign_map_same", "§5, fig 1Dm caption", "MAP: the second-order m terms have the same sign", "+1", s,
                      "agrees" if s > 0 else "disagrees",
                      f"sign(m_bob)·sign(m_intrinsic) (coefficients at ν=10: {cp[1]:.3g}, {cp[2]:.3g}); {qnote}", ours=f"{s:+.0f}"))
    return out
