r"""Interim draws and the importance-reweighted likelihood of each galaxy.

Galaxy $i$ has draws $e_{ik}$ with normalised weights $w_{ik}$ under the interim prior $\pi$.
For a constant shear $g$ and a population $p_s(e_s \mid \sigma_e)$ its likelihood, relative to
the interim evidence, is the Monte Carlo mean

$$
\hat L_i = \sum_k w_{ik}\, r_{ik},\qquad r_{ik} = \frac{p(e_{ik} \mid g, \sigma_e)}{\pi(e_{ik})},
\qquad
\ell_i = \log \hat L_i\ \Big[+\ \tfrac12 \textstyle\sum_k (\tilde u_{ik} - w_{ik})^2\Big],
\quad \tilde u_{ik} = \frac{w_{ik} r_{ik}}{\hat L_i},
$$

the bracket being the delta-method correction of the logarithm of a mean (``correct=True``).
:func:`reweighting` gives the per-galaxy effective sample sizes $1/\sum_k \tilde u_{ik}^2$, the
scores $\nabla_\theta \ell_i$ and their Monte Carlo variances; :func:`_warn` turns them into a
:class:`ReweightingWarning` when the draws are too few.
"""

from __future__ import annotations

import math
import warnings
from functools import partial
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp
from numpyro.distributions import Distribution

from .._xla import jit
from ..distributions import EllipticityPrior
from ..errors import ShapesShapeError, ShapesValueError, check_finite, require_x64
from ..posterior import ellipticity_draws
from ..shear import lensed_log_prob
from ._programs import _cached

Array = jax.Array

#: Names of the shear components (ArviZ coordinate ``component``).
COMPONENTS = ("g1", "g2")


class ReweightingWarning(UserWarning):
    """The interim draws are too few for the reweighting: some galaxy's effective sample size
    is below ``min_ess``, or the Monte Carlo error of the shear from the finite number of draws
    exceeds ``max_interim_error`` posterior standard deviations."""


# --------------------------------------------------------------------------------------
# interim draws
# --------------------------------------------------------------------------------------


class InterimSamples(NamedTuple):
    r"""Validated per-galaxy draws under the interim prior.

    Attributes:
        e: ``(n_gal, K, 2)`` ellipticity draws, $|e| < 1$.
        log_weights: ``(n_gal, K)`` normalised log weights, $\operatorname{logsumexp}_k = 0$.
        log_interim: ``(n_gal, K)`` $\log\pi(e_{ik})$ (finite wherever the weight is positive;
            0 where the weight is zero).
        offset: ``(n_gal, K)`` $\log w_{ik} + \log(1 - |e_{ik}|^2) - \log\pi(e_{ik})$, the
            per-draw constant of :func:`galaxy_log_likelihood` for the default population.
        one_minus_e2: ``(n_gal, K)`` $1 - |e_{ik}|^2$.
    """

    e: Array
    log_weights: Array
    log_interim: Array
    offset: Array
    one_minus_e2: Array

    @property
    def n_gal(self) -> int:
        return int(self.e.shape[0])

    @property
    def ess(self) -> Array:
        """``(n_gal,)`` ESS of the interim weights, $1/\\sum_k w_{ik}^2$ ($K$ for MCMC draws)."""
        return 1.0 / jnp.sum(jnp.exp(2.0 * self.log_weights), axis=-1)


def _is_arviz(x: Any) -> bool:
    return hasattr(x, "posterior") or type(x).__name__ in ("InferenceData", "DataTree")


def _interim_log_prob(interim_prior: Any, e: Array) -> Array:
    if isinstance(interim_prior, Distribution):
        if tuple(interim_prior.event_shape) != (2,):
            raise ShapesValueError(f"interim_prior must have event_shape (2,) (a density over (e1, e2)), got {interim_prior.event_shape}")
        return interim_prior.log_prob(e)
    if callable(interim_prior):
        return jnp.asarray(interim_prior(e))
    raise ShapesValueError(f"interim_prior must be a NumPyro distribution over e or a callable e -> log density, got {type(interim_prior).__name__}")


def interim_samples(samples: Any, interim_prior: Any, *, log_weights: Array | None = None) -> InterimSamples:
    r"""Validate per-galaxy draws and evaluate the interim prior on them (outside ``jit``).

    Args:
        samples: ``(n_gal, K, 2)`` ellipticity draws, or ArviZ data from
            :func:`numpyro_shapes.posterior.sample` (read with
            :func:`~numpyro_shapes.posterior.ellipticity_draws`, which also gives the weights).
        interim_prior: the prior the draws were made under: a NumPyro distribution over
            $(e_1, e_2)$ with ``log_prob`` (e.g.
            :class:`~numpyro_shapes.distributions.EllipticityPrior` or
            :class:`~numpyro_shapes.distributions.UniformDisk`), or a callable
            ``e (..., 2) -> log density (...)``.
        log_weights: ``(n_gal, K)`` log importance weights (any normalisation; normalised
            here per galaxy). Default: equal weights. Not allowed with ArviZ input.

    Returns:
        :class:`InterimSamples`.

    Raises:
        ShapesShapeError: ``samples`` not ``(n_gal, K, 2)``, or ``log_weights`` not ``(n_gal, K)``.
        ShapesValueError: NaN/inf in the draws, $|e| \ge 1$ at a draw of positive weight (draws of
            zero weight, e.g. ``laplace-is`` proposals off the disk, are ignored), NaN or $+\infty$ weights, a
            galaxy whose weights are all zero, or an interim density that is zero (or NaN) at a
            draw of positive weight.
        ShapesPrecisionError: x64 is off.
    """
    require_x64("hierarchical shear inference")
    if _is_arviz(samples):
        if log_weights is not None:
            raise ShapesValueError("log_weights must not be given with ArviZ input: the weights are read from it")
        samples, log_weights = ellipticity_draws(samples)
    e = np.asarray(samples, dtype=np.float64)
    if e.ndim != 3 or e.shape[-1] != 2 or e.shape[0] < 1 or e.shape[1] < 1:
        raise ShapesShapeError(f"samples must be (n_gal, K, 2) ellipticity draws with n_gal, K >= 1, got shape {e.shape}")
    check_finite("samples", e)
    n, k = e.shape[:2]
    if log_weights is None:
        lw = np.full((n, k), -math.log(k))
    else:
        lw = np.asarray(log_weights, dtype=np.float64)
        if lw.shape != (n, k):
            raise ShapesShapeError(f"log_weights must have shape {(n, k)} (one per draw), got {lw.shape}")
        if np.any(np.isnan(lw)) or np.any(lw == np.inf):
            raise ShapesValueError(f"log_weights must not be NaN or +inf ({int(np.sum(np.isnan(lw) | (lw == np.inf)))} are)")
        dead = ~np.any(np.isfinite(lw), axis=-1)
        if np.any(dead):
            raise ShapesValueError(f"{int(dead.sum())} galaxies have all log_weights = -inf (first: {int(np.flatnonzero(dead)[0])})")
        m = np.max(lw, axis=-1, keepdims=True)
        lw = lw - (m + np.log(np.sum(np.exp(lw - m), axis=-1, keepdims=True)))
    used = np.isfinite(lw)
    mod = np.sqrt(np.sum(e**2, axis=-1))
    if np.any(used & (mod >= 1.0)):
        raise ShapesValueError(
            f"samples must lie inside the unit disk, |e| < 1, wherever their weight is positive; got |e| = "
            f"{float(mod[used].max()):.6g} ({int(np.sum(used & (mod >= 1.0)))} draws)"
        )
    e = np.where(used[..., None], e, 0.0)  # zero-weight draws (e.g. laplace-is proposals off the disk) are ignored
    li = np.asarray(_interim_log_prob(interim_prior, jnp.asarray(e)), dtype=np.float64)
    if li.shape != (n, k):
        raise ShapesShapeError(f"interim_prior log density must have shape {(n, k)} on the draws, got {li.shape}")
    bad = used & ~np.isfinite(li)
    if np.any(bad):
        raise ShapesValueError(
            f"the interim prior's log density is -inf or NaN at {int(bad.sum())} draws of positive weight: the draws "
            "must come from a posterior under this interim prior (which must cover them)"
        )
    li = np.where(used, li, 0.0)
    return _make_interim(jnp.asarray(e), jnp.asarray(lw), jnp.asarray(li))


def _make_interim(e: Array, lw: Array, li: Array) -> InterimSamples:
    omb = 1.0 - jnp.sum(e**2, axis=-1)
    return InterimSamples(e, lw, li, lw + jnp.log(omb) - li, omb)


# --------------------------------------------------------------------------------------
# the reweighted likelihood: one galaxy, then vmap
# --------------------------------------------------------------------------------------


def _lensed_log_prob_prior(e: Array, g: Array, sigma_e: Any) -> Array:
    r"""$\log p(e \mid g, \sigma_e)$ for the :class:`~numpyro_shapes.distributions.EllipticityPrior`
    population, in the closed form that costs one logarithm per draw.

    With $D' = 1 + |g|^2 - 2\,\mathrm{Re}(g e^*)$ the inverse lensing satisfies
    $1 - |e_s|^2 = (1 - |g|^2)^2 (1 - |e|^2)/D'^2$ (the *Shear bias* page's identity, lensing by
    $-g$) and $|\partial e_s/\partial e| = [(1 - |g|^2)/D']^3$, so

    $$
    \log p(e \mid g) = \log(1 - |e|^2) + 5\log(1 - |g|^2) - 5\log D' - \frac{|e_s|^2}{2\sigma_e^2} - \log Z(\sigma_e),
    $$

    equal to :func:`~numpyro_shapes.shear.lensed_log_prob` (tested to rounding).
    """
    pop = EllipticityPrior(sigma_e, validate_args=False)
    e2 = jnp.sum(e**2, axis=-1)
    g2 = jnp.sum(g**2, axis=-1)
    dp = 1.0 + g2 - 2.0 * jnp.sum(e * g, axis=-1)
    q = 1.0 - g2
    one_minus_es2 = q**2 * (1.0 - e2) / dp**2
    return (jnp.log1p(-e2) + 5.0 * jnp.log(q) - 5.0 * jnp.log(dp) - (1.0 - one_minus_es2) * (0.5 / pop.sigma_e**2)
            - pop.log_normalizer)


def _log_ratio(e: Array, log_interim: Array, g: Array, sigma_e: Any, population) -> Array:
    r"""$\log r_k = \log p(e_k \mid g, \sigma_e) - \log\pi(e_k)$, shape ``(K,)``."""
    if population is None:
        return _lensed_log_prob_prior(e, g, sigma_e) - log_interim
    return lensed_log_prob(population(sigma_e), e, g) - log_interim


def galaxy_log_likelihood(
    e: Array,
    log_weights: Array,
    log_interim: Array,
    g: Array,
    sigma_e: Any = 0.3,
    *,
    population: Callable[[Any], Distribution] | None = None,
    correct: bool = True,
) -> Array:
    r"""One galaxy's reweighted log-likelihood $\ell_i(g, \sigma_e)$ (up to a constant).

    $$
    \ell_i = \operatorname{logsumexp}_k\big[\log w_k + \log p(e_k \mid g, \sigma_e) - \log\pi(e_k)\big]
    \;\Big[+\ \tfrac12\textstyle\sum_k (\tilde u_k - w_k)^2\Big],
    $$

    the bracket (the delta-method correction of $\log$ of a Monte Carlo mean) with ``correct``.
    Pure ``jnp``: jit/vmap/grad-able in ``g`` and ``sigma_e``.

    Args:
        e: ``(K, 2)`` draws of this galaxy's lensed ellipticity.
        log_weights: ``(K,)`` normalised log weights.
        log_interim: ``(K,)`` $\log\pi(e_k)$.
        g: ``(2,)`` shear, $|g| < 1$.
        sigma_e: population width $\sigma_e$.
        population: ``sigma_e -> distribution`` of the intrinsic ellipticity (default
            :class:`~numpyro_shapes.distributions.EllipticityPrior`).
        correct: add the finite-$K$ correction.

    Returns:
        Scalar $\ell_i$.
    """
    e = jnp.asarray(e)
    lw = jnp.asarray(log_weights)
    omb = 1.0 - jnp.sum(e**2, axis=-1)
    return _galaxy_ll(e, lw + jnp.log(omb) - log_interim, omb, lw, log_interim, g, sigma_e, population, correct)


def _galaxy_ll(e, offset, omb, lw, li, g, sigma_e, population, correct) -> Array:
    r"""The fused form of :func:`galaxy_log_likelihood` (one logarithm and one exponential per
    draw for the default population; see :func:`_lensed_log_prob_prior`)."""
    if population is None:
        pop = EllipticityPrior(sigma_e, validate_args=False)
        g2 = jnp.sum(g**2)
        q = 1.0 - g2
        log_dp = jnp.log(1.0 + g2 - 2.0 * (e[..., 0] * g[0] + e[..., 1] * g[1]))
        es2 = 1.0 - q**2 * omb * jnp.exp(-2.0 * log_dp)
        a = offset + 5.0 * jnp.log(q) - 5.0 * log_dp - es2 * (0.5 / pop.sigma_e**2) - pop.log_normalizer
    else:
        a = lw - li + lensed_log_prob(population(sigma_e), e, g)
    m = jax.lax.stop_gradient(jnp.max(a))
    m = jnp.where(jnp.isfinite(m), m, 0.0)
    ex = jnp.exp(a - m)
    total = jnp.sum(ex)
    ll = m + jnp.log(total)
    if correct:
        ll = ll + 0.5 * jnp.sum((ex / total - jnp.exp(lw)) ** 2)
    return ll


def log_likelihood(
    interim: InterimSamples,
    g: Array,
    sigma_e: Any = 0.3,
    *,
    population: Callable[[Any], Distribution] | None = None,
    correct: bool = True,
) -> Array:
    """``(n_gal,)`` per-galaxy $\\ell_i(g, \\sigma_e)$: :func:`galaxy_log_likelihood` vmapped over galaxies."""
    return _log_likelihood(interim, g, sigma_e, population, correct)


def _log_likelihood(interim: InterimSamples, g, sigma_e, population, correct) -> Array:
    one = partial(_galaxy_ll, population=population, correct=correct)
    return jax.vmap(one, in_axes=(0, 0, 0, 0, 0, None, None))(
        interim.e, interim.offset, interim.one_minus_e2, interim.log_weights, interim.log_interim, g, sigma_e
    )


# --------------------------------------------------------------------------------------
# diagnostics: ESS, scores, Monte Carlo error of the estimate
# --------------------------------------------------------------------------------------


class Reweighting(NamedTuple):
    r"""Per-galaxy diagnostics of the reweighting at one $(g, \sigma_e)$.

    Attributes:
        log_likelihood: ``(n_gal,)`` $\ell_i$ (with the correction if asked).
        ess: ``(n_gal,)`` $1/\sum_k \tilde u_{ik}^2$.
        ess_interim: ``(n_gal,)`` $1/\sum_k w_{ik}^2$ (ESS of the interim weights).
        log_var: ``(n_gal,)`` $\log \hat V_i$, the relative variance of $\hat L_i$.
        score: ``(n_gal, d)`` $\nabla_\theta \ell_i$, $\theta = (g_1, g_2[, \sigma_e])$ (with the
            correction if asked; without it, $\hat s_i = \sum_k \tilde u_{ik} a_{ik}$).
        score_var: ``(n_gal, d, d)`` the Monte Carlo variance $V_i$ of $\hat s_i$ from the finite $K$.
    """

    log_likelihood: Array
    ess: Array
    ess_interim: Array
    log_var: Array
    score: Array
    score_var: Array


def _galaxy_diagnostics(e, lw, li, theta, *, fit_sigma, sigma_fixed, population, correct):
    """Diagnostics of one galaxy at ``theta = (g1, g2[, sigma_e])``."""

    def log_r(th):
        g, s = th[:2], (th[2] if fit_sigma else sigma_fixed)
        return _log_ratio(e, li, g, s, population)

    def ell(th):
        a = lw + log_r(th)
        ll0 = logsumexp(a)
        v = jnp.sum((jnp.exp(a - ll0) - jnp.exp(lw)) ** 2)
        return (ll0 + 0.5 * v if correct else ll0), (ll0, v)

    ll, (ll0, v) = ell(theta)
    score = jax.jacfwd(lambda th: ell(th)[0])(theta)
    u = jnp.exp(lw + log_r(theta) - ll0)
    jac = jax.jacfwd(log_r)(theta)  # (K, d)
    jac = jnp.where(jnp.isfinite(lw)[:, None], jac, 0.0)
    d = jac - u @ jac
    var = jnp.einsum("k,ki,kj->ij", u**2, d, d)
    return ll, 1.0 / jnp.sum(u**2), jnp.log(v), score, var


def reweighting(
    interim: InterimSamples,
    g: Array,
    sigma_e: Any = 0.3,
    *,
    fit_sigma_e: bool = False,
    population: Callable[[Any], Distribution] | None = None,
    correct: bool = True,
) -> Reweighting:
    r"""Effective sample sizes, scores and their Monte Carlo variances at one $(g, \sigma_e)$.

    Args:
        interim: :func:`interim_samples` output.
        g: ``(2,)`` shear.
        sigma_e: population $\sigma_e$.
        fit_sigma_e: include $\sigma_e$ as a third parameter of ``score``/``score_var``.
        population: as in :func:`galaxy_log_likelihood`.
        correct: apply the finite-$K$ correction to ``log_likelihood``.

    Returns:
        :class:`Reweighting`.
    """
    theta = jnp.concatenate([jnp.asarray(g, jnp.float64), jnp.atleast_1d(jnp.asarray(sigma_e, jnp.float64))]) if fit_sigma_e else jnp.asarray(g, jnp.float64)
    out = _diagnostics_runner(bool(fit_sigma_e), population, bool(correct))(interim.e, interim.log_weights, interim.log_interim, theta, jnp.asarray(sigma_e, jnp.float64))
    ll, ess, logv, s, var = out
    return Reweighting(ll, ess, interim.ess, logv, s, var)


def _diagnostics_runner(fit_sigma: bool, population, correct: bool):
    def build():
        def run(e, lw, li, theta, sigma_fixed):
            one = partial(_galaxy_diagnostics, fit_sigma=fit_sigma, sigma_fixed=sigma_fixed, population=population, correct=correct)
            return jax.vmap(one, in_axes=(0, 0, 0, None))(e, lw, li, theta)

        return jit(run)

    return _cached(("diag", fit_sigma, population, correct), build)


def _interim_error(rw: Reweighting, cov: np.ndarray) -> np.ndarray:
    """``(d,)`` delta-method error of the estimate from the finite interim draws: ``sqrt(diag(C ΣV C))``."""
    v = np.asarray(jnp.sum(rw.score_var, axis=0))
    return np.sqrt(np.clip(np.diag(cov @ v @ cov), 0.0, None))


def _warn(n_low: int, n: int, min_ess: float, interim_err: np.ndarray, sd: np.ndarray, max_interim_error: float, names) -> None:
    if n_low:
        warnings.warn(
            f"{n_low} of {n} galaxies have a reweighting ESS below min_ess={min_ess:g} at the posterior mean: their "
            "interim draws are too few (or the interim prior too unlike the population) for the reweighting; "
            "draw more per galaxy", ReweightingWarning, stacklevel=3,
        )
    ratio = interim_err / sd
    if np.any(ratio > max_interim_error):
        worst = int(np.argmax(ratio))
        warnings.warn(
            f"the Monte Carlo error of the {names[worst]} estimate from the finite number of interim draws is "
            f"{ratio[worst]:.2f} posterior standard deviations (> max_interim_error={max_interim_error:g}); draw more per galaxy",
            ReweightingWarning, stacklevel=3,
        )
