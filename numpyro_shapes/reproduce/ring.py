r"""Stage ``ring``: the paper's 2-D ring test (section 6, figs m11MLE and m11MAP, priors A and B).

Galaxies have $|e_s| = 0.3$ at evenly spaced orientations, are lensed by
$(g_1, g_2) = (0.01, 0)$ with the exact map $e = \mathrm{lens}(e_s, g)$, drawn as the paper's
stamps (:data:`~numpyro_shapes.sims.PAPER`: 10×10, $r = 1.2$, peak $I_0 = 1$ at each galaxy's
lensed $e$, noise $\sigma_n$ from the S/N) and fitted for $(e_1, e_2)$ with size and the true
lensed flux fixed (:func:`~numpyro_shapes.fit.fit_map`, ``method="fast"``), by three
estimators on the same stamps: the MLE, the MAP with prior A
(:class:`~numpyro_shapes.distributions.EllipticityPrior` $\sigma_e = 0.3$) and with prior B
($\sigma_e = 0.2$). The shear estimator is the paper's $\hat g = \langle\cdot\rangle_S/R$,
$R = 2(1 - |e_s|^2/2)$.

**Design.** Half a ring of base galaxies (position angles in $[0°, 90°)$); each base galaxy $e$
with a noise field $n$ gives the unit of four stamps $(e, n), (e, -n), (-e, Rn), (-e, -Rn)$,
$R$ the 90° rotation ($e \to -e$, the other half of the ring). The rotated stamp of
$(-e_s, g)$ with noise $Rn$ *is* the stamp of $(e_s, -g)$ with noise $n$ rotated, so the
rotated pair is the $\pm g$ design with common noise, and the antithetic pair cancels what is
odd in the noise. Units are the independent groups of every error. A unit's
$m_{i1} = \langle\hat e_i - e_i\rangle_\text{unit}/(R g_1)$ with $e$ the noise-free lensed
ellipticity (:func:`unit_m`): every $m$ quoted is the noise-induced part $m - m_\text{ref}$,
as :func:`~numpyro_shapes.shear.multiplicative_bias` with ``reference=e_true``,
``group_size=4`` gives it; differences between estimators on the same stamps carry the error
of the difference. A unit with any failed fit is dropped whole (counted), for raw and
corrected alike. $c$ is not measured: in this design the $-g$ catalogue is minus the $+g$ one,
so $c \equiv 0$ (the prediction's $c$ is reported instead).

**Estimators** (each for the MLE, MAP A, MAP B):

* raw $\langle\hat e\rangle$;
* per-galaxy corrected $\langle\hat e - b(\hat e)\rangle$, $b = b^{(1)} + b^{(1)}_p$ at the
  estimate (what :func:`~numpyro_shapes.bias.correct` with ``order=1`` computes);
* globally corrected $\langle\hat e\rangle - R\,(m^\text{pred} g + c^\text{pred})$: the
  predicted population-averaged first-order bias $\langle b\rangle_S$, so it moves $m_{11}$ by
  exactly $-m^\text{pred}_{11}$.

**Prediction** (the paper's $m_{11} = \tfrac12(1-|e_s|^2/2)^{-1}\langle \partial b_{e_1}/\partial
\Theta_i\,\partial\Theta_i/\partial g_1\rangle_S$): $m_{ij} = R^{-1}\langle \partial_{g_j}
b_i[\mathrm{lens}(e_s, g)]\rangle$ over a ring of :data:`PREDICTION_ANGLES` orientations
(the ring average of a smooth periodic function: exact to rounding), with the flux following
the lensed $e$. Every first-order term scales as $\sigma_n^2$ at fixed flux, so it is computed
once per estimator at $\sigma_n = 1$ and scaled: $m^\text{pred}(\nu) = \sigma_n(\nu)^2\,m^\text{pred}(1)$.

**Compilations.** Every stamp is rescaled to one reference flux with its noise
($\hat I \to k\hat I$, $\sigma_n \to k\sigma_n$, $k = S_0/S_T$), which leaves the likelihood,
the MLE/MAP and the bias unchanged; chunks have one fixed size at every S/N and the noise
is a traced per-galaxy argument, so each estimator compiles one fast fit that also returns
the first-order terms at its modes (:func:`~numpyro_shapes.bias.fit_and_correct`: they come
from the derivatives of the fit's own final diagnosis, no second pass through the renderer),
one bias evaluation (a cached ``jit(vmap(noise_bias))``, for the prediction, whose
$g$-derivative is a central difference, and for the robust refits) and, outside ``tiny``, one
robust fit for the fallback. ``seconds_fit`` therefore includes the per-galaxy terms of the
fast fits; ``seconds_correct`` is the subtraction, and ``seconds_fallback`` the robust refits
with their terms.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from .._xla import jit
from .. import bias, shear, sims
from ..distributions import EllipticityPrior
from ..errors import require_x64
from ..fit import FitStatus, fit_map, map_chunks
from ..models import galaxy_model, render_mean
from ..render import quad_order_for
from ._common import Claim, Config, format_pm, progress, stage_key, verdict_from_interval

__all__ = [
    "NAME",
    "compute",
    "figures",
    "claims",
    "paired_units",
    "ring_base",
    "unit_stamps",
    "bias_evaluator",
    "predicted_bias_unit",
    "unit_m",
    "ratio_of_means",
    "change_in_abs_bias",
    "prob_within",
]

NAME = "ring"
#: Shear (g1, g2) of the ring test.
SHEAR = (0.01, 0.0)
#: |e_s| of the ring.
E_MOD = 0.3
#: Total multiplicative-bias requirement of a Euclid-like survey (paper section 5).
REQUIREMENT = 2e-3
#: Estimators: label -> prior sigma_e of the MAP (None: MLE).
ESTIMATORS: dict[str, float | None] = {"MLE": None, "MAP A": 0.3, "MAP B": 0.2}
#: Catalogues per estimator: raw, per-galaxy corrected, globally corrected.
KINDS = ("raw", "pg", "gl")
#: Orientations of the ring on which the first-order prediction is averaged.
PREDICTION_ANGLES = 64
#: Step of the central difference in g of the prediction (truncation ~ h^2 ~ 1e-8 relative).
PREDICTION_STEP = 1e-4
#: Modes that refit fast-path failures with ``method="robust"`` (one extra compile per
#: estimator, 15-35 s on 2 shared cores, for a few stamps at ν ≲ 15; ``tiny``/``quick`` flag them instead).
ROBUST_FALLBACK_MODES = ("full",)
#: Extra options of the fast fits (``fit_map(method="fast", ...)``). Empty: ``fit_map``'s
#: defaults, including its coarse Gauss–Newton steps for ``galaxy_model``
#: (``coarse_kwargs="auto"``: ``{"quad_order": 4}``), which converge on the ring stamps as the
#: plain steps do (``docs/performance.md``).
FAST_OPTIONS: dict = {}
#: Stamps per robust-fallback chunk (padded).
ROBUST_CHUNK = 32
#: Reference flux every stamp is rescaled to (the S/N reference galaxy's).
FLUX0 = float(sims.PAPER.flux(jnp.asarray(sims.PAPER.e_ref)))


# --------------------------------------------------------------------------------------
# design
# --------------------------------------------------------------------------------------


def ring_base(n_base: int, e_mod: float = E_MOD) -> jax.Array:
    """Half a ring: ``n_base`` position angles in ``[0, 90°)``; the paired design adds the other half."""
    return sims.ring(2 * int(n_base), e_mod)[: int(n_base)]


def paired_units(e_base: jax.Array, noise: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Four stamps per base galaxy: ``(e, n), (e, -n), (-e, R n), (-e, -R n)``.

    Args:
        e_base: ``(u, 2)`` base ellipticities.
        noise: ``(u, ny, nx)`` unit-variance noise fields.

    Returns:
        tuple: ``(e, noise)`` of shapes ``(4u, 2)`` and ``(4u, ny, nx)``; groups of 4 are the
        independent units.
    """
    u = e_base.shape[0]
    rot = jnp.rot90(noise, axes=(-2, -1))
    e = jnp.stack([e_base, e_base, -e_base, -e_base], axis=1).reshape(4 * u, 2)
    nz = jnp.stack([noise, -noise, rot, -rot], axis=1).reshape((4 * u,) + noise.shape[1:])
    return e, nz


def unit_stamps(e_base: jax.Array, noise: jax.Array, sigma: float, g: Any = SHEAR) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The paper's stamps of the paired design, rescaled to the reference flux.

    Stamp $k$ is $k_k(I_T(e_k) + \\sigma_n n_k)$ with noise $k_k\\sigma_n$, $k_k = S_0/S_T(e_k)$:
    the same likelihood (hence estimate and bias) as the unscaled stamp fitted with its true flux.

    Returns:
        tuple: ``(images (4u, ny, nx), noise_sigma (4u,), e_true (4u, 2))``.
    """
    e_s, nz = paired_units(jnp.asarray(e_base, float), noise)
    e_true = shear.lens(e_s, jnp.asarray(g, float))
    clean = sims.noiseless_stamps(e_true)
    scale = FLUX0 / clean.flux
    return (clean.image + sigma * nz) * scale[:, None, None], sigma * scale, e_true


_STAMP_MAKERS: dict = {}


def _quad_order() -> int:
    """Gauss–Legendre order for every lensed ring galaxy (the rule of :func:`~numpyro_shapes.sims.noiseless_stamps`)."""
    e = shear.lens(sims.ring(64, E_MOD), jnp.asarray(SHEAR))
    return quad_order_for(np.asarray(jnp.concatenate([e, -e])), sims.PAPER.size, psf_sigma=sims.PAPER.psf_sigma,
                          pixel_scale=sims.PAPER.pixel_scale)


def _stamp_maker() -> Callable:
    """Compiled :func:`unit_stamps` with the noise drawn inside: ``f(key, e_base (u, 2), sigma)``."""
    order = _quad_order()
    if order not in _STAMP_MAKERS:
        setup = sims.PAPER

        def make(key, e_base, sigma):
            noise = jax.random.normal(key, (e_base.shape[0],) + setup.shape)
            e_s, nz = paired_units(e_base, noise)
            e_true = shear.lens(e_s, jnp.asarray(SHEAR))
            flux = setup.flux(e_true)
            clean = render_mean(e_true, jnp.full(e_true.shape[:1], setup.size), flux, jnp.zeros_like(e_true),
                                shape=setup.shape, psf_sigma=setup.psf_sigma, pixel_scale=setup.pixel_scale, quad_order=order)
            scale = FLUX0 / flux
            return (clean + sigma * nz) * scale[:, None, None], sigma * scale, e_true

        _STAMP_MAKERS[order] = jit(make, store_key=f"reproduce.ring._stamp_maker:{order}")
    return _STAMP_MAKERS[order]


# --------------------------------------------------------------------------------------
# bias terms, correction, prediction
# --------------------------------------------------------------------------------------

_EVALUATORS: dict = {}
_BIAS_JIT: dict = {}


def bias_evaluator(prior_sigma: float | None) -> Callable[[jax.Array, jax.Array], jax.Array]:
    r"""Cached ``jit(vmap)`` of the first-order bias $b^{(1)} + b^{(1)}_p$ of the fit at flux $S_0$.

    ``f(e (n, 2), sigma (n,)) -> (n, 2)``: the terms of
    :func:`~numpyro_shapes.bias.noise_bias` of :func:`~numpyro_shapes.models.galaxy_model`
    (``free="e"``, ``flux=FLUX0``, the estimator's prior), exactly what
    :func:`~numpyro_shapes.bias.correct` subtracts for these fits, compiled once for the MLE
    and once for all prior widths ($\sigma_e$ is an argument of the compiled function, so MAP A
    and MAP B share it) and called on fixed-length chunks. By flux/noise invariance, the bias
    of a galaxy of true flux $S$ and noise $\sigma_n$ is ``f(e, sigma_n * FLUX0 / S)``.
    """
    key = None if prior_sigma is None else float(prior_sigma)
    if key not in _EVALUATORS:
        # one compilation for every prior width: sigma_e is an argument, not a constant
        if (key is None) not in _BIAS_JIT:
            _BIAS_JIT[key is None] = jit(jax.vmap(_bias_one, in_axes=(0, 0, None)), store_key="reproduce.ring._bias_one")
        fn = _BIAS_JIT[key is None]
        sigma_e = None if key is None else jnp.asarray(key, dtype=jnp.float64)
        _EVALUATORS[key] = lambda e, s: fn(e, s, sigma_e)
    return _EVALUATORS[key]


def _bias_one(e, s, sigma_e):
    prior = None if sigma_e is None else EllipticityPrior(sigma_e)
    t = bias.noise_bias(galaxy_model, {"e": e}, noise_sigma=s, flux=FLUX0, prior=prior, free="e")
    return t.first_order + t.prior


def _chunked(fn: Callable, e: jax.Array, s: jax.Array, chunk: int) -> np.ndarray:
    """``fn`` on rows of ``(e, s)`` in fixed-size chunks (the last padded): one compilation."""
    return np.asarray(map_chunks(fn, (jnp.asarray(e), jnp.asarray(s)), chunk, exact=True))


def predicted_bias_unit(prior_sigma: float | None, *, n_angles: int = PREDICTION_ANGLES, chunk: int = 64,
                        h: float = PREDICTION_STEP, g_dir: Any = None) -> tuple[np.ndarray, np.ndarray]:
    r"""First-order $m_{ij}$, $c_i$ of the ring at $\sigma_n = 1$ (scale by $\sigma_n^2$).

    $m_{ij} = R^{-1}\langle [b_i(\mathrm{lens}(e_s, h\hat e_j)) - b_i(\mathrm{lens}(e_s, -h\hat e_j))]/2h\rangle$,
    $c_i = R^{-1}\langle b_i(e_s)\rangle$ over ``n_angles`` orientations of $|e_s| = 0.3$, with $b$
    the bias of the paper's galaxy at its own flux $S_T(e)$ (:func:`bias_evaluator` at noise
    $S_0/S_T(e)$) — :func:`~numpyro_shapes.shear.predicted_bias` with
    :func:`~numpyro_shapes.shear.galaxy_bias_fn`, by a central difference instead of ``jacfwd``
    (no extra compilation; error $O(h^2)$).

    Returns:
        tuple: ``(m (2, 2), c (2,))``.
    """
    fn = bias_evaluator(prior_sigma)
    e_s = sims.ring(int(n_angles), E_MOD)
    pts = [e_s]
    for j in range(2):
        step = jnp.zeros(2).at[j].set(h)
        pts += [shear.lens(e_s, step), shear.lens(e_s, -step)]
    e_all = jnp.concatenate(pts)
    s_all = FLUX0 / sims.PAPER.flux(e_all)
    b = _chunked(fn, e_all, s_all, chunk).reshape(5, int(n_angles), 2)
    r = float(shear.responsivity_ring(E_MOD))
    m = np.stack([np.mean(b[1 + 2 * j] - b[2 + 2 * j], axis=0) / (2 * h) for j in range(2)], axis=1) / r
    return m, np.mean(b[0], axis=0) / r


# --------------------------------------------------------------------------------------
# statistics
# --------------------------------------------------------------------------------------


def unit_m(cat: np.ndarray, ref: np.ndarray, g1: float = SHEAR[0]) -> np.ndarray:
    r"""Per-unit noise-induced $m_{i1}$: $u_{k,i} = \langle \hat e_i - e_i\rangle_{\text{unit }k}/(R g_1)$.

    ``cat``, ``ref``: ``(4u, 2)`` catalogue and reference (noise-free lensed $e$, or another
    estimator) in unit order. Returns ``(u, 2)``. With a single shear $(g_1, 0)$ and whole units,
    the mean over units is :func:`~numpyro_shapes.shear.multiplicative_bias`'s ``m[:, 0] - m_ref[:, 0]``
    (``group_size=4``, no intercept) and their scatter gives its ``dm_err``.
    """
    r = float(shear.responsivity_ring(E_MOD))
    d = (np.asarray(cat, float) - np.asarray(ref, float)).reshape(-1, 4, 2)
    return d.mean(axis=1) / (r * g1)


def ratio_of_means(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    r"""$\bar a/\bar b$ over paired units and its linearised standard error.

    $\mathrm{SE}^2 = \frac{1}{G(G-1)}\sum_k \left[(a_k - f b_k)/\bar b\right]^2$, $f = \bar a/\bar b$.
    """
    a, b = np.asarray(a, float), np.asarray(b, float)
    g = a.size
    if g < 2:
        return math.nan, math.nan
    f = a.mean() / b.mean()
    res = (a - f * b) / b.mean()
    return float(f), float(np.sqrt(np.sum((res - res.mean()) ** 2) / (g * (g - 1))))


def _mean_se(a: np.ndarray) -> tuple[float, float]:
    a = np.asarray(a, float)
    if a.size < 2:
        return math.nan, math.nan
    return float(a.mean()), float(a.std(ddof=1) / np.sqrt(a.size))


def prob_within(value: float, error: float, limit: float = REQUIREMENT) -> float:
    r"""$P(|m| < \text{limit})$ for $m \sim N(\text{value}, \text{error}^2)$ (the paper's "probability of meeting the requirement")."""
    if not (math.isfinite(value) and math.isfinite(error)) or error <= 0:
        return math.nan
    phi = lambda x: 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))  # noqa: E731
    return phi((limit - value) / error) - phi((-limit - value) / error)


def change_in_abs_bias(m_raw: float, err_raw: float, d: float, err_d: float) -> dict:
    r"""Whether a correction $m_c = m_r + d$ reduces $|m|$, from the raw value and the (correlated) shift.

    With $s = \mathrm{sign}(m_r)$, $|m_c| < |m_r|$ iff the shift points to zero, $A = -s\,d > 0$
    (error ``err_d``, the difference estimator), and does not overshoot past $-m_r$,
    $B = 2|m_r| + s\,d > 0$ (error $\sqrt{4\sigma_r^2 + \sigma_d^2}$). Each is judged from its
    value ± 2 SE (:func:`~numpyro_shapes.reproduce._common.verdict_from_interval`, "> 0"), and the
    sign of $m_r$ must itself be resolved ($|m_r| > 2\sigma_r$).

    Returns:
        dict: ``A, A_err, B, B_err`` and ``reduces``/``increases``, each ``"agrees"``,
        ``"disagrees"`` or ``"inconclusive"`` for that statement.
    """
    s = 1.0 if m_raw >= 0 else -1.0
    a, a_err = -s * d, err_d
    b, b_err = 2 * abs(m_raw) + s * d, math.sqrt(4 * err_raw**2 + err_d**2)
    sign_ok = verdict_from_interval(abs(m_raw), err_raw, lo=0.0) == "agrees"
    va, vb = verdict_from_interval(a, a_err, lo=0.0), verdict_from_interval(b, b_err, lo=0.0)
    if not sign_ok:
        reduces = increases = "inconclusive"
    else:
        reduces = "agrees" if va == vb == "agrees" else ("disagrees" if "disagrees" in (va, vb) else "inconclusive")
        increases = {"agrees": "disagrees", "disagrees": "agrees", "inconclusive": "inconclusive"}[reduces]
    return {"A": a, "A_err": a_err, "B": b, "B_err": b_err, "reduces": reduces, "increases": increases}


# --------------------------------------------------------------------------------------
# fitting
# --------------------------------------------------------------------------------------


class _Estimator:
    """One estimator's fits over the S/N points: fast path in fixed chunks, robust fallback, correction.

    The fast fits and their first-order terms come from one pass
    (:func:`~numpyro_shapes.bias.fit_and_correct`); only the robust refits of fast-path
    failures get their terms from the separate evaluator :func:`bias_evaluator`.
    """

    def __init__(self, label: str, prior_sigma: float | None, chunk: int, robust: bool):
        self.label, self.prior_sigma, self.chunk, self.robust = label, prior_sigma, chunk, robust
        self.prior = None if prior_sigma is None else EllipticityPrior(prior_sigma)
        self.bias_fn = bias_evaluator(prior_sigma)
        self.reset()

    def reset(self) -> None:
        self.raw, self.status, self.bias, self.failed_img, self.failed_sig, self.failed_idx = [], [], [], [], [], []
        self.n_done = 0
        self.t_fit = self.t_fallback = 0.0

    def _kw(self, sig, method: str, batch: int) -> dict:
        kw = dict(noise_sigma=sig, flux=FLUX0, prior=self.prior, free="e", batch_size=batch, method=method)
        if method == "fast":
            kw.update(FAST_OPTIONS, fallback=False)
        return kw

    @staticmethod
    def _pad(images, sig, size: int):
        n = images.shape[0]
        k = -(-n // size) * size
        if k == n:
            return images, sig
        return (jnp.concatenate([images, jnp.broadcast_to(images[-1:], (k - n,) + images.shape[1:])]),
                jnp.concatenate([sig, jnp.broadcast_to(sig[-1:], (k - n,))]))

    def process(self, images: jax.Array, sig: jax.Array) -> None:
        """Fast fits and their first-order terms for one block of stamps (padded to whole chunks); failures kept for the fallback."""
        t0 = time.perf_counter()
        n = images.shape[0]
        img_p, sig_p = self._pad(images, sig, self.chunk)
        fit, cor = bias.fit_and_correct(galaxy_model, img_p, **self._kw(sig_p, "fast", self.chunk))
        e, st = np.asarray(fit.ellipticity())[:n], np.asarray(fit.status)[:n]
        b = np.asarray(cor.noise + cor.prior)[:n]
        bad = np.flatnonzero(st != FitStatus.CONVERGED)
        if bad.size:
            self.failed_img.append(np.asarray(images)[bad])
            self.failed_sig.append(np.asarray(sig)[bad])
            self.failed_idx.append(bad + self.n_done)
        self.raw.append(e)
        self.status.append(st)
        self.bias.append(b)
        self.n_done += n
        self.t_fit += time.perf_counter() - t0

    def warm_fallback(self, images: jax.Array, sig: jax.Array) -> None:
        """Compile the robust fallback (one chunk of :data:`ROBUST_CHUNK` stamps), so that its
        compilation is counted with the others and not in the first S/N point's fallback time."""
        img_p, sig_p = self._pad(images[:ROBUST_CHUNK], sig[:ROBUST_CHUNK], ROBUST_CHUNK)
        jax.block_until_ready(fit_map(galaxy_model, img_p, **self._kw(sig_p, "robust", ROBUST_CHUNK)).flat)

    def finish(self) -> dict:
        """Robust refit of the fast-path failures (if enabled) and their terms; the catalogue at this S/N."""
        raw, status, b = np.concatenate(self.raw), np.concatenate(self.status), np.concatenate(self.bias)
        n_fast_failed = int(np.sum(status != FitStatus.CONVERGED))
        t0 = time.perf_counter()
        if self.robust and self.failed_idx:
            idx = np.concatenate(self.failed_idx)
            img, sig = jnp.asarray(np.concatenate(self.failed_img)), jnp.asarray(np.concatenate(self.failed_sig))
            img_p, sig_p = self._pad(img, sig, ROBUST_CHUNK)
            fit = fit_map(galaxy_model, img_p, **self._kw(sig_p, "robust", ROBUST_CHUNK))
            e, st = np.asarray(fit.ellipticity())[: idx.size], np.asarray(fit.status)[: idx.size]
            raw[idx], status[idx] = e, st
            ok = st == FitStatus.CONVERGED
            b[idx] = _chunked(self.bias_fn, jnp.asarray(np.where(ok[:, None], e, 0.0)), sig, self.chunk)
        self.t_fallback = time.perf_counter() - t0
        return {"raw": raw, "status": status, "bias": b, "n_fast_failed": n_fast_failed}

    @staticmethod
    def correct(raw: np.ndarray, bias_terms: np.ndarray, status: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r"""Per-galaxy first-order correction $\hat e - b^{(1)}(\hat e) - b^{(1)}_p(\hat e)$ and validity."""
        ok = status == FitStatus.CONVERGED
        pg = raw - bias_terms
        valid = ok & np.all(np.isfinite(pg), axis=-1)
        return np.where(valid[:, None], pg, np.nan), valid


def _chunk_size(cfg: Config) -> int:
    """Fixed fit chunk (stamps): about half the stamps at the lowest S/N, a multiple of 8, ≤ ``batch_size``."""
    n_min = 4 * min(cfg.n_at(cfg.ring_per_snr2, nu) for nu in cfg.snr_ring)
    c = max(8, int(math.ceil(n_min / 2 / 8)) * 8)
    return int(min(c, max(8, (cfg.batch_size // 8) * 8)))


def compute(cfg: Config) -> dict[str, np.ndarray]:
    """Run the ring test for every ``cfg.snr_ring`` and estimator; numbers only (see module docstring).

    Returned arrays are indexed ``[estimator, kind, snr]`` (estimators :data:`ESTIMATORS`, kinds
    :data:`KINDS`) or ``[estimator, snr]``; every ``m`` is the noise-induced part with its SE.
    """
    require_x64("the ring stage")
    t_stage = time.perf_counter()
    snrs = np.asarray(cfg.snr_ring, float)
    labels = list(ESTIMATORS)
    n_e, n_s = len(labels), len(snrs)
    chunk = _chunk_size(cfg)
    units_per_block = max(chunk // 2, 1)  # two chunks per fit_map call: both cores busy
    robust = cfg.mode in ROBUST_FALLBACK_MODES
    ests = [_Estimator(lab, ESTIMATORS[lab], chunk, robust) for lab in labels]
    r = float(shear.responsivity_ring(E_MOD))
    g = np.asarray(SHEAR, float)
    ref_norm = float(sims.reference_norm())
    make = _stamp_maker()

    # compile the stamp maker, each fast fit and bias evaluator on one block; σ=1 predictions
    compile_s = np.zeros(n_e)
    t0 = time.perf_counter()
    warm_img, warm_sig, _ = make(jax.random.PRNGKey(0), ring_base(units_per_block), 0.05)
    jax.block_until_ready(warm_img)
    compile_stamps = time.perf_counter() - t0
    m_unit, c_unit = np.zeros((n_e, 2, 2)), np.zeros((n_e, 2))
    for i, est in enumerate(ests):
        t0 = time.perf_counter()
        est.process(warm_img, warm_sig)
        _chunked(est.bias_fn, jnp.asarray(np.concatenate(est.raw)), warm_sig, chunk)  # the fallback rows' evaluator
        if robust:
            est.warm_fallback(warm_img, warm_sig)
        m_unit[i], c_unit[i] = predicted_bias_unit(est.prior_sigma, chunk=chunk)
        compile_s[i] = time.perf_counter() - t0
        est.reset()

    nan3 = lambda: np.full((n_e, len(KINDS), n_s), np.nan)  # noqa: E731
    nan2 = lambda: np.full((n_e, n_s), np.nan)  # noqa: E731
    res = {k: nan3() for k in ("m11", "m11_err", "m21", "m21_err")}
    res.update({k: np.full((n_e, 2, n_s), np.nan) for k in ("dm11", "dm11_err")})
    res.update({k: nan2() for k in ("m11_ref", "m21_ref", "frac_pg_removed", "frac_pg_removed_err",
                                    "frac_extra_removed", "frac_extra_removed_err")})
    ints = {k: np.zeros((n_e, n_s), np.int64) for k in ("n_units_used", "n_units_failed", "n_stamps_failed", "n_fast_failed", "n_rescued")}
    status_counts = np.zeros((n_e, n_s, len(FitStatus)), np.int64)
    secs = {k: np.zeros((n_e, n_s)) for k in ("seconds_fit", "seconds_fallback", "seconds_correct", "seconds_shear")}
    ratio_ba, ratio_ba_err = np.full(n_s, np.nan), np.full(n_s, np.nan)
    n_base = np.zeros(n_s, np.int64)
    seconds_stamps = np.zeros(n_s)
    sigmas = np.array([float(sims.noise_sigma_for_snr(nu)) for nu in snrs])
    m_pred = np.einsum("s,eij->esij", sigmas**2, m_unit)
    c_pred = np.einsum("s,ei->esi", sigmas**2, c_unit)

    for j, nu in enumerate(snrs):
        n = cfg.n_at(cfg.ring_per_snr2, nu)
        n_base[j] = n
        n_pad = -(-n // units_per_block) * units_per_block
        base = ring_base(n)
        base = jnp.concatenate([base, jnp.broadcast_to(base[-1:], (n_pad - n, 2))])  # padded units are dropped
        key = stage_key(cfg, NAME, nu)
        e_true_all, sig_all = [], []
        with progress(n_e * 4 * n, f"ring ν={nu:g}", cfg) as bar:
            for bi, a in enumerate(range(0, n, units_per_block)):
                t0 = time.perf_counter()
                keep = 4 * min(units_per_block, n - a)
                img, sig, e_true = make(jax.random.fold_in(key, bi), base[a : a + units_per_block], sigmas[j])
                if keep < img.shape[0]:  # the padded last block
                    img, sig, e_true = img[:keep], sig[:keep], e_true[:keep]
                jax.block_until_ready(img)
                seconds_stamps[j] += time.perf_counter() - t0
                e_true_all.append(np.asarray(e_true))
                sig_all.append(np.asarray(sig))
                for est in ests:
                    est.process(img, sig)
                    bar.update(keep)
        e_true, sig = np.concatenate(e_true_all), np.concatenate(sig_all)
        units: dict = {}
        for i, est in enumerate(ests):
            fr = est.finish()
            raw, status = fr["raw"], fr["status"]
            t0 = time.perf_counter()
            pg, valid = est.correct(raw, fr["bias"], status)
            secs["seconds_correct"][i, j] = time.perf_counter() - t0
            secs["seconds_fit"][i, j], secs["seconds_fallback"][i, j] = est.t_fit, est.t_fallback
            t0 = time.perf_counter()
            uv = valid.reshape(-1, 4).all(axis=1)  # a unit is used only if all four stamps are
            gl = raw - r * (m_pred[i, j] @ g + c_pred[i, j])  # minus the predicted <b>_S = R (m g + c)
            u = {kind: unit_m(cat, e_true)[uv] for kind, cat in zip(KINDS, (raw, pg, gl))}
            for k, kind in enumerate(KINDS):
                for c, name in enumerate(("m11", "m21")):
                    res[name][i, k, j], res[name + "_err"][i, k, j] = _mean_se(u[kind][:, c])
                if k:
                    res["dm11"][i, k - 1, j], res["dm11_err"][i, k - 1, j] = _mean_se(u[kind][:, 0] - u["raw"][:, 0])
            ref = np.asarray(e_true).reshape(-1, 4, 2)[uv].mean(axis=1) / (r * g[0])
            res["m11_ref"][i, j], res["m21_ref"][i, j] = ref[:, 0].mean() - 1.0, ref[:, 1].mean()
            res["frac_pg_removed"][i, j], res["frac_pg_removed_err"][i, j] = ratio_of_means(u["raw"][:, 0] - u["pg"][:, 0], u["raw"][:, 0])
            secs["seconds_shear"][i, j] = time.perf_counter() - t0
            units[est.label] = (uv, {kind: unit_m(cat, e_true)[:, 0] for kind, cat in zip(KINDS, (raw, pg, gl))})
            ints["n_units_used"][i, j] = int(uv.sum())
            ints["n_units_failed"][i, j] = int((~uv).sum())
            ints["n_stamps_failed"][i, j] = int((~valid).sum())
            ints["n_fast_failed"][i, j] = fr["n_fast_failed"]
            ints["n_rescued"][i, j] = fr["n_fast_failed"] - int(np.sum(status != FitStatus.CONVERGED))
            status_counts[i, j] = [int(np.sum(status == s.value)) for s in FitStatus]
            est.reset()
        # cross-estimator quantities, on the units valid for every estimator involved
        ok_m, um = units[labels[0]]
        for i, lab in enumerate(labels[1:], start=1):
            ok_x, ux = units[lab]
            ok = ok_m & ok_x
            extra = ux["raw"][ok] - um["raw"][ok]  # the MAP's extra (prior) bias, per unit
            resid = ux["pg"][ok] - um["pg"][ok]  # what is left of it after both are corrected
            res["frac_extra_removed"][i, j], res["frac_extra_removed_err"][i, j] = ratio_of_means(extra - resid, extra)
        (ok_a, ua), (ok_b, ub) = units[labels[1]], units[labels[2]]
        ok = ok_a & ok_b
        ratio_ba[j], ratio_ba_err[j] = ratio_of_means(ub["raw"][ok], ua["raw"][ok])

    seconds = secs["seconds_fit"] + secs["seconds_fallback"] + secs["seconds_correct"] + secs["seconds_shear"]
    n_stamps = np.broadcast_to(4 * n_base, (n_e, n_s)).copy()
    rate = n_stamps / np.maximum(seconds, 1e-12)
    curve_snr = np.geomspace(max(snrs.min() * 0.8, 1.0), snrs.max() * 1.15, 60)
    curve = np.einsum("c,e->ec", (ref_norm / curve_snr) ** 2, m_unit[:, 0, 0])
    data = dict(
        snr=snrs, estimators=np.array(labels), kinds=np.array(KINDS),
        prior_sigma=np.array([np.nan if ESTIMATORS[k] is None else ESTIMATORS[k] for k in labels]),
        g=g, e_mod=np.float64(E_MOD), responsivity=np.float64(r), requirement=np.float64(REQUIREMENT),
        noise_sigma=sigmas, ref_norm=np.float64(ref_norm), n_base=n_base, n_stamps=n_stamps,
        m11_pred=m_pred[:, :, 0, 0], m21_pred=m_pred[:, :, 1, 0], c_pred=c_pred, m_pred_unit=m_unit, c_pred_unit=c_unit,
        curve_snr=curve_snr, m11_pred_curve=curve, ratio_BA_raw=ratio_ba, ratio_BA_raw_err=ratio_ba_err,
        status_counts=status_counts, status_names=np.array([s.name for s in FitStatus]),
        seconds=seconds, rate=rate, seconds_per_1e6=1e6 / np.maximum(rate, 1e-12),
        seconds_stamps=seconds_stamps, compile_seconds=compile_s, compile_seconds_stamps=np.float64(compile_stamps),
        chunk=np.int64(chunk), robust_fallback=np.bool_(robust), seconds_total=np.float64(time.perf_counter() - t_stage),
    )
    data.update(res)
    data.update(ints)
    data.update(secs)
    return data


# --------------------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------------------


def _offsets(snr: np.ndarray) -> float:
    return 0.012 * float(np.max(snr) - np.min(snr) + 10.0)


def _plot_estimator(ax, data, i, styles: dict, dx: float, label: str):
    snr = np.asarray(data["snr"])
    m, e = np.asarray(data["m11"])[i], np.asarray(data["m11_err"])[i]
    ax.errorbar(snr, m[0], yerr=e[0], label=f"{label} uncorrected", **styles["raw"])
    ax.plot(data["curve_snr"], np.asarray(data["m11_pred_curve"])[i], label=f"{label} first-order prediction", **styles["pred"])
    ax.errorbar(snr + dx, m[2], yerr=e[2], label=f"{label} global correction", **styles["gl"])
    ax.errorbar(snr + 2 * dx, m[1], yerr=e[1], label=f"{label} per-galaxy correction", **styles["pg"])


def _requirement(ax, data):
    req = float(data["requirement"])
    for s in (1, -1):
        ax.axhline(s * req, color="k", ls="-.", lw=1, label="requirement" if s == 1 else None)
    ax.axhline(0.0, color="0.7", lw=0.6)


def figures(data: dict, outdir: Path) -> list[Path]:
    """``fig_m11MLE.png`` and ``fig_m11MAP.png`` (panels and symbols of the paper's captions)."""
    from matplotlib.figure import Figure

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    snr = np.asarray(data["snr"])
    dx = _offsets(snr)
    labels = [str(x) for x in np.asarray(data["estimators"])]
    paths = []

    mle = dict(raw=dict(fmt="o", color="tab:blue", ms=5, capsize=2), pred=dict(color="tab:blue", ls="--"),
               gl=dict(fmt="o", mfc="none", color="tab:green", ms=6, capsize=2),
               pg=dict(fmt="x", color="tab:red", ms=7, capsize=2))
    fig = Figure(figsize=(6.4, 4.6))
    ax = fig.subplots()
    _plot_estimator(ax, data, labels.index("MLE"), mle, dx, "MLE")
    _requirement(ax, data)
    ax.set_xlabel("S/N ν")
    ax.set_ylabel(r"$m_{11}$")
    ax.set_title(f"Ring test |e_s| = {float(data['e_mod']):g}, g = ({data['g'][0]:g}, {data['g'][1]:g}): MLE")
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    p = outdir / "fig_m11MLE.png"
    fig.savefig(p, dpi=120)
    paths.append(p)

    styles = {
        "MAP A": dict(raw=dict(fmt="o", color="tab:blue", ms=5, capsize=2), pred=dict(color="tab:blue", ls="--"),
                      gl=dict(fmt="o", mfc="none", color="tab:green", ms=6, capsize=2),
                      pg=dict(fmt="s", mfc="none", color="tab:red", ms=6, capsize=2)),
        "MAP B": dict(raw=dict(fmt="o", color="gold", mec="goldenrod", ms=5, capsize=2), pred=dict(color="goldenrod", ls="--"),
                      gl=dict(fmt="D", mfc="none", color="saddlebrown", ms=6, capsize=2),
                      pg=dict(fmt="x", color="magenta", ms=7, capsize=2)),
    }
    names = {"MAP A": "prior A (σ_e = 0.3)", "MAP B": "prior B (σ_e = 0.2)"}
    fig = Figure(figsize=(12.0, 4.8))
    axes = fig.subplots(1, 2)
    for ax in axes:
        for n_lab, (lab, st) in enumerate(styles.items()):
            _plot_estimator(ax, data, labels.index(lab), st, dx + 2.2 * n_lab * dx, names[lab])
        _requirement(ax, data)
        ax.set_xlabel("S/N ν")
        ax.set_ylabel(r"$m_{11}$")
    axes[0].set_title("MAP: uncorrected, prediction, corrected")
    axes[0].legend(fontsize=6.5, loc="lower right")
    m = np.asarray(data["m11"])[[labels.index("MAP A"), labels.index("MAP B")]][:, 1:]
    me = np.asarray(data["m11_err"])[[labels.index("MAP A"), labels.index("MAP B")]][:, 1:]
    lim = np.nanmax(np.abs(m) + me) if np.any(np.isfinite(m)) else 0.01
    lim = float(max(min(lim * 1.15, 0.05), 3 * float(data["requirement"])))
    axes[1].set_ylim(-lim, lim)
    axes[1].set_title("zoom on low |m|")
    fig.tight_layout()
    p = outdir / "fig_m11MAP.png"
    fig.savefig(p, dpi=120)
    paths.append(p)
    return paths


# --------------------------------------------------------------------------------------
# claims
# --------------------------------------------------------------------------------------


def _idx(snr: np.ndarray, nu: float) -> int:
    return int(np.argmin(np.abs(np.asarray(snr) - nu) + 1e-9 * np.asarray(snr)))


def _finite(v: float, e: float) -> tuple[float, float, bool]:
    ok = math.isfinite(v) and math.isfinite(e)
    return (float(v) if math.isfinite(v) else 0.0), (float(e) if math.isfinite(e) else 0.0), ok


def _consistent_with_zero(v: float, e: float) -> str:
    """``agrees`` if 0 lies in ``v ± 2e`` (i.e. the interval rule applied to "the quantity is 0")."""
    if not (math.isfinite(v) and math.isfinite(e)) or e <= 0:
        return "inconclusive"
    return "agrees" if abs(v) <= 2 * e else "disagrees"


def _weighted(v: np.ndarray, e: np.ndarray) -> tuple[float, float]:
    ok = np.isfinite(v) & np.isfinite(e) & (e > 0)
    if not np.any(ok):
        return math.nan, math.nan
    w = 1.0 / e[ok] ** 2
    return float(np.sum(w * v[ok]) / np.sum(w)), float(1.0 / np.sqrt(np.sum(w)))


def _at_note(snr, j, nu) -> str:
    return "" if abs(snr[j] - nu) < 1e-9 else f" (ν = {nu:g} not run: nearest ν = {snr[j]:g})"


def claims(data: dict) -> list[Claim]:
    """The paper's section-6 statements beside our ring-test numbers (keys ``ring_*``)."""
    snr = np.asarray(data["snr"], float)
    labels = [str(x) for x in np.asarray(data["estimators"])]
    iM, iA, iB = labels.index("MLE"), labels.index("MAP A"), labels.index("MAP B")
    m, me = np.asarray(data["m11"]), np.asarray(data["m11_err"])
    dm, dme = np.asarray(data["dm11"]), np.asarray(data["dm11_err"])
    req = float(data["requirement"])
    where = "§6, fig m11MLE"
    out: list[Claim] = []

    # m21 consistent with zero (raw, inverse-variance mean over S/N: independent noise per S/N)
    v, e = np.asarray(data["m21"])[:, 0], np.asarray(data["m21_err"])[:, 0]
    wv, we = _weighted(v[iM], e[iM])
    wv, we, ok = _finite(wv, we)
    out.append(Claim(
        "ring_m21_zero", "§6", "the measured bias m21 is consistent with zero", "0", wv, we, format_pm(wv, we),
        _consistent_with_zero(wv, we) if ok else "inconclusive",
        f"raw MLE m21, inverse-variance mean over ν = {', '.join(f'{x:g}' for x in snr)}; 'agrees' if 0 ∈ value ± 2 SE; "
        f"largest |pull| over all {v.size} (estimator, ν) rows, raw: {np.nanmax(np.abs(v / e)):.1f}σ."))
    # c = 0 by isotropy: the first-order prediction on the ring (measured c is 0 by construction here)
    cp = np.asarray(data["c_pred"])
    scale = float(np.max(np.abs(np.asarray(data["m11_pred"])))) * float(data["g"][0])
    cmax = float(np.max(np.abs(cp)))
    out.append(Claim(
        "ring_c_zero", "§6", "c1 = c2 = m12 = m21 = 0 by virtue of isotropy (first-order prediction)", "0", cmax, 0.0,
        f"{cmax:.1e}", "agrees" if cmax <= 1e-9 * max(scale, 1e-300) + 1e-15 else "disagrees",
        f"largest |c_i| of the first-order prediction over estimators and ν (vs |m11 g1| up to {scale:.1e}); the paired "
        "design's −g catalogue is minus the +g one, so a measured c is identically 0 and only m is measured."))

    # MLE at ν=40: both corrections reduce |m|; at ν=30 they increase it
    for nu, stmt, paper_txt in ((40.0, "reduces", "at S/N = 40 the {} correction reduces the MLE bias (strongly correlated points)"),
                                (30.0, "increases", "at S/N = 30 the {} correction decisively increases the MLE bias")):
        j = _idx(snr, nu)
        for k, kind in ((0, "per-galaxy"), (1, "global")):
            ch = change_in_abs_bias(m[iM, 0, j], me[iM, 0, j], dm[iM, k, j], dme[iM, k, j])
            a, ae, ok = _finite(ch["A"], ch["A_err"])
            out.append(Claim(
                f"ring_mle{int(nu)}_{'pg' if k == 0 else 'gl'}_{stmt}", where, paper_txt.format(kind), "", a, ae,
                format_pm(a, ae), ch[stmt] if ok else "inconclusive",
                f"value: shift of m11 toward zero by the correction (−sign(m_raw)·Δm, difference estimator); raw "
                f"{format_pm(m[iM, 0, j], me[iM, 0, j])}, corrected {format_pm(m[iM, 1 + k, j], me[iM, 1 + k, j])}; "
                f"|m| reduced iff shift > 0 and no overshoot (2|m_raw| + s·Δm = {format_pm(ch['B'], ch['B_err'])} > 0), each from value ± 2 SE"
                + _at_note(snr, j, nu) + "."))

    # MAP: extra prior bias removed by the per-galaxy correction for ν ≳ 20
    j20 = [j for j in range(snr.size) if snr[j] >= 20 - 1e-9] or [int(np.argmax(snr))]
    for i, name in ((iA, "A"), (iB, "B")):
        f, fe = np.asarray(data["frac_extra_removed"])[i], np.asarray(data["frac_extra_removed_err"])[i]
        j = j20[0]
        v, e, ok = _finite(f[j], fe[j])
        verdicts = [verdict_from_interval(f[jj], fe[jj], 0.9, 1.1) for jj in j20]
        verdict = "disagrees" if "disagrees" in verdicts else ("agrees" if all(x == "agrees" for x in verdicts) else "inconclusive")
        out.append(Claim(
            f"ring_map{name}_extra_removed", "§6, fig m11MAP",
            "the extra bias from the prior can be almost completely removed for S/N ≳ 20 (per-galaxy correction)",
            "≈ 100 %", v, e, format_pm(v, e), verdict if ok else "inconclusive",
            f"fraction 1 − (m_pg,MAP − m_pg,MLE)/(m_raw,MAP − m_raw,MLE) at ν = {snr[j]:g} (common stamps, ratio SE); "
            f"'agrees' if within [0.9, 1.1] (± 2 SE) at every ν ≥ 20: "
            + ", ".join(f"ν={snr[jj]:g}: {format_pm(f[jj], fe[jj])}" for jj in j20) + "."))

    # global correction performs poorly for ν ≲ 30 (MAP): |m_gl| beyond the requirement
    j30 = [j for j in range(snr.size) if snr[j] <= 30 + 1e-9] or [int(np.argmin(snr))]
    for i, name in ((iA, "A"), (iB, "B")):
        j = j30[-1]
        v, e, ok = _finite(abs(m[i, 2, j]), me[i, 2, j])
        out.append(Claim(
            f"ring_map{name}_global_poor", "§6, fig m11MAP",
            f"the globally corrected MAP (prior {name}) performs poorly for S/N ≲ 30", f"|m| > {req:g}",
            v, e, format_pm(v, e), verdict_from_interval(v, e, lo=req) if ok else "inconclusive",
            f"|m11| after the global correction at ν = {snr[j]:g} vs the requirement {req:g} (value ± 2 SE above it: agrees); "
            + ", ".join(f"ν={snr[jj]:g}: {format_pm(m[i, 2, jj], me[i, 2, jj])} (per-galaxy {format_pm(m[i, 1, jj], me[i, 1, jj])})"
                        for jj in j30) + "."))

    # prior B's uncorrected bias more than twice prior A's
    rb, rbe = np.asarray(data["ratio_BA_raw"]), np.asarray(data["ratio_BA_raw_err"])
    j = int(np.argmax(snr))
    v, e, ok = _finite(rb[j], rbe[j])
    pred_ratio = float(np.asarray(data["m11_pred"])[iB, j] / np.asarray(data["m11_pred"])[iA, j])
    out.append(Claim(
        "ring_B_over_A_raw", "§6, fig m11MAP", "the uncorrected MAP bias with prior B is over twice that with prior A",
        "> 2", v, e, format_pm(v, e), verdict_from_interval(v, e, lo=2.0) if ok else "inconclusive",
        f"m11_raw(B)/m11_raw(A) at ν = {snr[j]:g} (ratio SE on common stamps); first-order ratio {pred_ratio:.2f}; "
        + ", ".join(f"ν={snr[jj]:g}: {format_pm(rb[jj], rbe[jj])}" for jj in range(snr.size)) + "."))

    # probabilities of meeting the requirement at ν = 40
    j = _idx(snr, 40.0)
    for key, i, k, paper, pval, stance in (
        ("ring_mapA40_p_requirement", iA, 1, "the probability of the total bias requirement being satisfied at S/N = 40 "
         "is roughly 60% (bias-corrected MAP)", "≈ 60 %", "meets"),
        ("ring_mle40_p_raw", iM, 0, "probability that the uncorrected MLE bias at S/N = 40 is below the requirement: about 16%",
         "≈ 16 %", "misses"),
    ):
        v, e, ok = _finite(m[i, k, j], me[i, k, j])
        p = prob_within(v, e, req)
        if stance == "meets":
            verdict = verdict_from_interval(v, e, -req, req)
        else:
            verdict = verdict_from_interval(abs(v), e, lo=req)
        out.append(Claim(
            key, "§6, figs m11MLE/m11MAP", paper, pval, v, e, f"{format_pm(v, e)} (P = {100 * p:.0f} %)",
            verdict if ok else "inconclusive",
            f"m11 ({KINDS[k]}) at ν = {snr[j]:g}; P(|m| < {req:g}) = {100 * p:.1f} % from value and SE (Gaussian) — it "
            f"depends on the run's size, so the verdict is on the statement it supports: {stance} the requirement "
            f"(value ± 2 SE {'inside' if stance == 'meets' else 'outside'} ±{req:g})" + _at_note(snr, j, 40.0) + "."))
    return out
