r"""Hierarchical shear inference from per-galaxy posteriors (two-stage), and its joint check.

**Two-stage.** Each galaxy $i$ has data $d_i$ (its stamp) and posterior draws
$e_{ik}$, $k = 1..K$, of its (lensed) ellipticity under an *interim* prior $\pi$, with
normalised weights $w_{ik}$ ($\sum_k w_{ik} = 1$; $1/K$ for MCMC draws, importance weights for
``laplace-is``). For a constant shear $g$ and a population of intrinsic ellipticities
$p_s(e_s \mid \sigma_e)$ the lensed ellipticities have the density

$$
p(e \mid g, \sigma_e) = p_s\big(e_s(e, g) \mid \sigma_e\big)\left|\frac{\partial e_s}{\partial e}\right|,
\qquad e_s(e, g) = \mathrm{lens}(e, -g),\qquad
\left|\frac{\partial e_s}{\partial e}\right| = \left(\frac{1 - |g|^2}{1 + |g|^2 - 2\,\mathrm{Re}(g e^*)}\right)^3
$$

(:func:`~numpyro_shapes.shear.lensed_log_prob`). Since $p(e \mid d_i) \propto L_i(e)\,\pi(e)$,

$$
\frac{p(d_i \mid g, \sigma_e)}{p_\pi(d_i)} = \int p(e \mid d_i)\,\frac{p(e \mid g, \sigma_e)}{\pi(e)}\,de
\;\approx\; \hat L_i = \sum_k w_{ik}\, r_{ik}, \qquad r_{ik} = \frac{p(e_{ik} \mid g, \sigma_e)}{\pi(e_{ik})},
$$

and $p(g, \sigma_e \mid \{d_i\}) \propto p(g)\,p(\sigma_e) \prod_i \hat L_i$ (Schneider et al. 2015),
evaluated as $\ell_i = \operatorname{logsumexp}_k(\log w_{ik} + \log r_{ik})$.

**Finite-$K$ correction.** $\log\hat L_i$ is biased low by $\mathrm{Var}(\hat L_i)/2L_i^2$, which
depends on $g$: with $\pi$ equal to the population at $g = 0$, $r \equiv 1$ there and the bias
is a penalty $\propto |g|^2/K$ that shrinks $g$ towards zero (a multiplicative bias
$m \sim -\mathrm{Var}(\partial_g \log r)/(K F)$). With ``correct=True`` (the default) each term
gets the delta-method correction

$$
\ell_i = \log \hat L_i + \tfrac12 \hat V_i,\qquad \hat V_i = \sum_k (\tilde u_{ik} - w_{ik})^2,
\qquad \tilde u_{ik} = \frac{w_{ik} r_{ik}}{\hat L_i},
$$

the plug-in $\mathrm{Var}(\hat L_i)/\hat L_i^2$ (self-normalised importance sampling), which leaves a
bias $O(K^{-2})$; $0 \le \hat V_i < 1$, so the correction is bounded by half a nat per galaxy.

**Diagnostics.** The effective sample size of the reweighting of galaxy $i$ is
$\mathrm{ESS}_i = 1/\sum_k \tilde u_{ik}^2$ (compare $1/\sum_k w_{ik}^2$ of the interim draws).
The Monte Carlo error of the shear from the finite $K$ is propagated by the delta method: the
per-galaxy score $\hat s_i = \sum_k \tilde u_{ik} a_{ik}$, $a_{ik} = \nabla_\theta \log r_{ik}$,
has variance $V_i = \sum_k \tilde u_{ik}^2 (a_{ik} - \hat s_i)(a_{ik} - \hat s_i)^T$, so the
estimate moves by $C(\sum_i V_i)C$ with $C$ the posterior covariance. A
:class:`ReweightingWarning` is issued when some $\mathrm{ESS}_i$ falls below ``min_ess`` or this
error exceeds ``max_interim_error`` posterior standard deviations: the reweighting then needs
more interim draws (or an interim prior closer to the population).

**Summaries.** :func:`shear_posterior` samples the posterior with NUTS (ArviZ output);
:func:`shear_laplace` gives its mode and Laplace covariance by Newton's method;
:func:`shear_moments` its mean and covariance by Gauss–Hermite quadrature on the Laplace
approximation, free of sampler noise (the posterior has two or three dimensions).

**Joint.** :func:`joint_model` is one NumPyro model with $g$ (and optionally $\sigma_e$), the
per-galaxy intrinsic $e_{s,i} \sim p_s(\cdot \mid \sigma_e)$, $e_i = \mathrm{lens}(e_{s,i}, g)$ and
the pixel likelihood of :func:`~numpyro_shapes.models.galaxy_model`; sampled directly it is the
exact answer the two-stage result must reproduce (for small problems).

Everything is float64 (:func:`~numpyro_shapes.errors.require_x64`).
"""

from __future__ import annotations

import math
import warnings
from functools import partial
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from jax.scipy.special import logsumexp
from numpyro import handlers
from numpyro.distributions import Distribution
from numpyro.infer import MCMC, NUTS, init_to_uniform, init_to_value
from numpyro.infer.hmc import hmc
from numpyro.infer.util import log_density

from ._autodiff import value_grad_hessian
from ._xla import jit
from .distributions import EllipticityPrior, UniformDisk
from .errors import (
    ShapesShapeError,
    ShapesValueError,
    check_ellipticity,
    check_finite,
    check_image,
    check_integer,
    check_positive,
    require_x64,
)
from .models import galaxy_model
from .posterior import ellipticity_draws, to_arviz
from .shear import lens, lensed_log_prob

__all__ = [
    "ReweightingWarning",
    "InterimSamples",
    "interim_samples",
    "galaxy_log_likelihood",
    "log_likelihood",
    "Reweighting",
    "reweighting",
    "shear_model",
    "ShearPosterior",
    "shear_posterior",
    "ShearLaplace",
    "shear_laplace",
    "ShearMoments",
    "shear_moments",
    "joint_model",
    "joint_shear_posterior",
]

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


def _population(population: Callable[[Any], Distribution] | None, sigma_e: Any) -> Distribution:
    if population is None:
        return EllipticityPrior(sigma_e, validate_args=False)
    return population(sigma_e)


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


_RUNNERS: dict = {}


def _cached(key, build):
    if key not in _RUNNERS:
        if len(_RUNNERS) > 32:
            _RUNNERS.pop(next(iter(_RUNNERS)))
        _RUNNERS[key] = build()
    return _RUNNERS[key]


def _diagnostics_runner(fit_sigma: bool, population, correct: bool):
    def build():
        def run(e, lw, li, theta, sigma_fixed):
            one = partial(_galaxy_diagnostics, fit_sigma=fit_sigma, sigma_fixed=sigma_fixed, population=population, correct=correct)
            return jax.vmap(one, in_axes=(0, 0, 0, None))(e, lw, li, theta)

        return jit(run)

    return _cached(("diag", fit_sigma, population, correct), build)


# --------------------------------------------------------------------------------------
# priors on g and sigma_e
# --------------------------------------------------------------------------------------


def _check_g_prior(g_prior: Any) -> None:
    if g_prior is None or isinstance(g_prior, Distribution):
        if isinstance(g_prior, Distribution) and tuple(g_prior.event_shape) != (2,):
            raise ShapesValueError(f"g_prior must have event_shape (2,), got {g_prior.event_shape}")
        return
    check_positive("g_prior (the standard deviation of a Gaussian prior on g)", g_prior)


def _g_site(g_prior: Any) -> Array:
    r"""``g`` with the prior: flat on $|g| < 1$ (``None``), $N(0, \tau^2 I)$ truncated to the
    disk (a float $\tau$), or a user distribution (event shape ``(2,)``)."""
    if isinstance(g_prior, Distribution):
        return numpyro.sample("g", g_prior)
    g = numpyro.sample("g", UniformDisk(validate_args=False))
    if g_prior is not None:
        numpyro.factor("g_prior", -0.5 * jnp.sum(g**2) / jnp.asarray(g_prior) ** 2)
    return g


def _log_g_prior(g_prior: Any, g: Array) -> Array:
    if isinstance(g_prior, Distribution):
        return g_prior.log_prob(g)
    inside = jnp.where(jnp.sum(g**2) < 1.0, 0.0, -jnp.inf)
    return inside if g_prior is None else inside - 0.5 * jnp.sum(g**2) / jnp.asarray(g_prior) ** 2


def _sigma_site(sigma_e: Any) -> Any:
    if isinstance(sigma_e, Distribution):
        return numpyro.sample("sigma_e", sigma_e)
    return sigma_e


def _check_sigma_e(sigma_e: Any) -> None:
    if not isinstance(sigma_e, Distribution):
        check_positive("sigma_e", sigma_e)


# --------------------------------------------------------------------------------------
# the two-stage NumPyro model and its NUTS posterior
# --------------------------------------------------------------------------------------


def shear_model(
    interim: InterimSamples,
    *,
    sigma_e: float | Distribution = 0.3,
    g_prior: float | Distribution | None = None,
    population: Callable[[Any], Distribution] | None = None,
    correct: bool = True,
    loc: Array | None = None,
    scale_tril: Array | None = None,
) -> None:
    r"""NumPyro model of a constant shear from reweighted per-galaxy draws.

    Sites: ``g`` (event shape ``(2,)``; flat on $|g| < 1$ by default), ``sigma_e`` when
    ``sigma_e`` is a distribution, and the factor ``reweighted_likelihood``
    $= \sum_i \ell_i(g, \sigma_e)$ (:func:`galaxy_log_likelihood`).

    With ``loc`` and ``scale_tril`` the same posterior is written in whitened coordinates:
    the latent site is ``z`` (flat on $\mathbb{R}^d$), $\theta = (g[, \sigma_e]) =
    \mathrm{loc} + L z$ are deterministic sites, and the priors and supports enter as factors
    (the affine map has a constant Jacobian, so the density of $\theta$ is unchanged). With
    ``loc``, $L$ the Laplace mode and Cholesky factor of the covariance, NUTS sees a nearly
    standard normal and needs little warmup; :func:`shear_posterior` does this.

    Args:
        interim: the draws (:func:`interim_samples`).
        sigma_e: the population's $\sigma_e$ (fixed) or its prior (latent site ``sigma_e``).
        g_prior: ``None`` (flat on the disk), a float $\tau$ (Gaussian $N(0, \tau^2 I)$ truncated
            to the disk) or a distribution on the disk.
        population: ``sigma_e -> distribution`` of $e_s$ (default ``EllipticityPrior``).
        correct: the finite-$K$ correction.
        loc: ``(d,)`` centre of the whitened coordinates ($d = 2$, or 3 with a latent $\sigma_e$).
        scale_tril: ``(d, d)`` lower-triangular scale of the whitened coordinates.
    """
    fit_sigma = isinstance(sigma_e, Distribution)
    if loc is None:
        g = _g_site(g_prior)
        s = _sigma_site(sigma_e)
    else:
        d = 3 if fit_sigma else 2
        z = numpyro.sample("z", dist.ImproperUniform(dist.constraints.real_vector, (), (d,)))
        theta = jnp.asarray(loc) + jnp.asarray(scale_tril) @ z
        g = numpyro.deterministic("g", theta[:2])
        lp = _log_g_prior(g_prior, g)
        if fit_sigma:
            s = numpyro.deterministic("sigma_e", theta[2])
            ok = sigma_e.support(s)
            lp = lp + jnp.where(ok, sigma_e.log_prob(jnp.where(ok, s, sigma_e.support.feasible_like(s))), -jnp.inf)
        else:
            s = sigma_e
        numpyro.factor("prior", lp)
        s = jnp.where(s > 0, s, 1.0) if fit_sigma else s
    numpyro.factor("reweighted_likelihood", jnp.sum(_log_likelihood(interim, g, s, population, correct)))


class ShearPosterior(NamedTuple):
    r"""Posterior of the shear (and $\sigma_e$).

    Attributes:
        idata: ArviZ data (``InferenceData`` on ArviZ 0.2x, ``xarray.DataTree`` on 1.x,
            see :func:`~numpyro_shapes.posterior.to_arviz`): ``posterior`` (``g`` with coordinate ``component`` =
            ``g1, g2``; ``sigma_e`` when latent; the joint model's ``e_s`` with a ``galaxy``
            dimension), ``sample_stats`` (NUTS: ``diverging``, ``accept_prob``, ``num_steps``,
            ``potential_energy``), and for the two-stage result ``reweighting`` (per galaxy
            ``ess``, ``ess_interim``, ``log_likelihood`` at the posterior mean).
        names: parameter names of ``mean``: ``("g1", "g2")`` or ``("g1", "g2", "sigma_e")``.
        mean: ``(d,)`` posterior mean.
        cov: ``(d, d)`` posterior covariance.
        mcmc_stderr: ``(d,)`` Monte Carlo error of ``mean`` from the chains (sd / sqrt(bulk ESS)).
        interim_stderr: ``(d,)`` error of ``mean`` from the finite number of interim draws
            (delta method; ``NaN`` for the joint model, which has none).
        ess: ``(n_gal,)`` reweighting ESS per galaxy at the posterior mean (``NaN`` for the joint model).
        n_low_ess: galaxies with ``ess < min_ess``.
        r_hat: ``(d,)`` split-$\hat R$.
    """

    idata: Any
    names: tuple
    mean: np.ndarray
    cov: np.ndarray
    mcmc_stderr: np.ndarray
    interim_stderr: np.ndarray
    ess: np.ndarray
    n_low_ess: int
    r_hat: np.ndarray

    @property
    def stderr(self) -> np.ndarray:
        """``(d,)`` posterior standard deviations."""
        return np.sqrt(np.diag(self.cov))

    def interval(self, prob: float = 0.68) -> np.ndarray:
        """``(d, 2)`` equal-tailed credible intervals from the draws."""
        flat = _flat_draws(self.idata, self.names)
        q = 0.5 * (1.0 - float(prob))
        return np.stack([np.quantile(flat, q, axis=0), np.quantile(flat, 1.0 - q, axis=0)], axis=-1)


def _flat_draws(idata, names) -> np.ndarray:
    post = idata.posterior
    g = np.asarray(post["g"].values).reshape(-1, 2)
    cols = [g]
    if "sigma_e" in names:
        cols.append(np.asarray(post["sigma_e"].values).reshape(-1, 1))
    return np.concatenate(cols, axis=1)


def _nuts_settings(num_warmup, num_samples, num_chains, target_accept_prob):
    for name, v in (("num_warmup", num_warmup), ("num_samples", num_samples), ("num_chains", num_chains)):
        if int(v) != v or int(v) < (0 if name == "num_warmup" else 1):
            raise ShapesValueError(f"{name} must be a positive integer, got {v!r}")
    if not 0.0 < float(target_accept_prob) < 1.0:
        raise ShapesValueError(f"target_accept_prob must be in (0, 1), got {target_accept_prob!r}")


def _mcmc_for(model, *, num_warmup, num_samples, num_chains, target_accept_prob, init_strategy, dense_mass, progress_bar):
    """A NumPyro ``MCMC`` object (``jit_model_args=True``), for :func:`joint_shear_posterior`
    and for ``shear_posterior(progress_bar=True)``."""
    kernel = NUTS(model, target_accept_prob=float(target_accept_prob), dense_mass=dense_mass, init_strategy=init_strategy)
    return MCMC(kernel, num_warmup=int(num_warmup), num_samples=int(num_samples), num_chains=int(num_chains),
                chain_method="sequential", progress_bar=progress_bar, jit_model_args=True)


def _whitened_nuts(potential_gen, *, d, num_warmup, num_samples, num_chains, target_accept_prob):
    r"""``run(key, *args) -> (z, diverging, accept_prob, num_steps, potential_energy)``, each
    ``(num_chains, num_samples, ...)``: NumPyro's NUTS kernel (``numpyro.infer.hmc.hmc``, the
    functional form of ``NUTS``) on ``potential_gen(*args)`` over $z \in \mathbb{R}^d$, dense mass
    matrix adapted from the identity, chains started uniformly in $|z_j| < 1$ (at $z = 0$, the
    mode, where that start has no finite potential) and run one after the other (``lax.map``).

    One jitted program, compiled once per settings and argument shapes and reused by later
    calls. NumPyro's ``MCMC.run`` instead compiles its sampling loop at every call (0.22:
    ``fori_collect`` passes a new ``jax.jit`` wrapper of its body as a static argument of a
    module-level jitted loop), and every compiled loop stays in that loop's jit cache: a few
    hundred calls in one process (a coverage study) use up the process's memory-map limit and
    the next XLA compilation segfaults (``docs/hierarchical.md``)."""
    init_kernel, sample_kernel = hmc(potential_fn_gen=potential_gen, algo="NUTS")

    def run(key, *args):
        def chain(kc):
            k0, k1 = jax.random.split(kc)
            z0 = jax.random.uniform(k0, (d,), minval=-1.0, maxval=1.0)
            z0 = jnp.where(jnp.isfinite(potential_gen(*args)(z0)), z0, jnp.zeros(d))
            state = init_kernel(z0, num_warmup, target_accept_prob=target_accept_prob, dense_mass=True,
                                model_args=args, rng_key=k1)
            state = jax.lax.fori_loop(0, num_warmup, lambda _, st: sample_kernel(st, model_args=args), state)

            def step(st, _):
                st = sample_kernel(st, model_args=args)
                return st, (st.z, st.diverging, st.accept_prob, st.num_steps, st.potential_energy)

            return jax.lax.scan(step, state, None, length=num_samples)[1]

        return jax.lax.map(chain, jax.random.split(key, num_chains))

    return jit(run)


def _summaries(samples: dict, extra: dict, names: tuple, extra_posterior: dict | None = None):
    """``(groups, mean, cov, mcmc_stderr, r_hat)`` from a finished run's draws and sampler
    statistics, each ``(chain, draw, ...)``: ``groups`` are the ``posterior`` and
    ``sample_stats`` ``xarray.Dataset`` s (made ArviZ data by
    :func:`~numpyro_shapes.posterior.to_arviz`, which works on ArviZ 0.2x and 1.x)."""
    import arviz as az
    import xarray as xr

    g = np.asarray(samples["g"])  # (chain, draw, 2)
    cd = {"chain": np.arange(g.shape[0]), "draw": np.arange(g.shape[1])}
    post = {"g": (("chain", "draw", "component"), g)}
    coords = {**cd, "component": list(COMPONENTS)}
    if "sigma_e" in names:
        post["sigma_e"] = (("chain", "draw"), np.asarray(samples["sigma_e"]))
    for k, v in (extra_posterior or {}).items():
        a = np.asarray(samples[v])  # (chain, draw, galaxy, 2)
        post[k] = (("chain", "draw", "galaxy", "e_component"), a)
        coords.update(galaxy=np.arange(a.shape[2]), e_component=["e1", "e2"])
    stats = {k: (("chain", "draw"), np.asarray(extra[k])) for k in ("diverging", "accept_prob", "num_steps", "potential_energy") if k in extra}
    groups = {"posterior": xr.Dataset(post, coords=coords), "sample_stats": xr.Dataset(stats, coords=cd)}
    theta = [g[..., 0], g[..., 1]] + ([np.asarray(samples["sigma_e"])] if "sigma_e" in names else [])
    chains = np.stack(theta, axis=-1)  # (chain, draw, d)
    flat = chains.reshape(-1, len(names))
    mean = flat.mean(axis=0)
    cov = np.atleast_2d(np.cov(flat, rowvar=False))
    ds = xr.Dataset({"x": (("chain", "draw", "param"), chains)}, coords={"param": list(names)})
    ess = np.asarray(az.ess(ds)["x"], dtype=float)
    rhat = np.asarray(az.rhat(ds)["x"], dtype=float) if g.shape[0] > 1 else np.full(len(names), np.nan)
    mc = np.sqrt(np.diag(cov) / ess)
    return groups, mean, cov, mc, rhat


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


def shear_posterior(
    samples: Any,
    interim_prior: Any,
    *,
    log_weights: Array | None = None,
    sigma_e: float | Distribution = 0.3,
    g_prior: float | Distribution | None = None,
    population: Callable[[Any], Distribution] | None = None,
    correct: bool = True,
    key: Array | None = None,
    num_warmup: int = 300,
    num_samples: int = 500,
    num_chains: int = 2,
    target_accept_prob: float = 0.8,
    min_ess: float = 10.0,
    max_interim_error: float = 0.25,
    progress_bar: bool = False,
) -> ShearPosterior:
    r"""Posterior of a constant shear from per-galaxy draws under an interim prior (NUTS).

    $p(g, \sigma_e \mid \{d_i\}) \propto p(g)\,p(\sigma_e)\prod_i \sum_k w_{ik}\,
    p(e_{ik} \mid g, \sigma_e)/\pi(e_{ik})$ (see the module docstring), sampled with NumPyro's
    NUTS on :func:`shear_model` in whitened coordinates: a Newton run (:func:`shear_laplace`)
    gives the mode and Laplace covariance, NUTS samples $z$ with $\theta = \hat\theta + L z$
    (dense mass matrix adapted from the identity, chains started uniformly in $|z_j| < 1$), so
    a short warmup suffices and the cost is a fixed number of likelihood gradients, each linear
    in the number of draws $n_\mathrm{gal} K$. The chains run in one jitted program (NumPyro's
    functional ``hmc`` kernel in a ``lax.scan``): repeated calls with the same settings and data
    shapes reuse one compilation and compile nothing more (NumPyro's ``MCMC.run`` compiles and
    keeps a new loop at every call; see ``docs/hierarchical.md``).

    Args:
        samples: ``(n_gal, K, 2)`` draws, ArviZ data from :func:`numpyro_shapes.posterior.sample`,
            or an :class:`InterimSamples` (then ``interim_prior`` and ``log_weights`` are not used).
        interim_prior: the prior of the draws (distribution or callable), see :func:`interim_samples`.
        log_weights: ``(n_gal, K)`` log weights of the draws (default equal).
        sigma_e: population $\sigma_e$, fixed (float) or a prior distribution (then inferred).
        g_prior: ``None`` (flat on $|g| < 1$), a float $\tau$ (Gaussian), or a distribution.
        population: ``sigma_e -> distribution`` of $e_s$ (default ``EllipticityPrior``).
        correct: the finite-$K$ correction of $\log\hat L_i$ (see the module docstring).
        key: PRNG key (default ``PRNGKey(0)``).
        num_warmup: NUTS warmup (adaptation) steps per chain.
        num_samples: NUTS draws kept per chain.
        num_chains: chains (run one after the other).
        target_accept_prob: NUTS target acceptance probability.
        min_ess: warn when a galaxy's reweighting ESS at the posterior mean is below it.
        max_interim_error: warn when the interim Monte Carlo error exceeds this many posterior sd.
        progress_bar: NumPyro's progress bar; runs NumPyro's ``MCMC`` instead of the jitted loop
            (same sampler and settings, but it compiles its loop again at every call).

    Returns:
        :class:`ShearPosterior`.

    Warns:
        ReweightingWarning: too few interim draws (see ``min_ess``, ``max_interim_error``).

    Raises:
        ShapesShapeError, ShapesValueError: bad draws, weights or settings (see :func:`interim_samples`).
        ShapesPrecisionError: x64 is off.
    """
    interim = samples if isinstance(samples, InterimSamples) else interim_samples(samples, interim_prior, log_weights=log_weights)
    _check_sigma_e(sigma_e)
    _check_g_prior(g_prior)
    _nuts_settings(num_warmup, num_samples, num_chains, target_accept_prob)
    check_positive("min_ess", min_ess)
    check_positive("max_interim_error", max_interim_error)
    key = jax.random.PRNGKey(0) if key is None else key
    fit_sigma = isinstance(sigma_e, Distribution)
    names = COMPONENTS + (("sigma_e",) if fit_sigma else ())

    # Laplace preconditioning: NUTS runs in z with theta = mode + L z
    gp_newton = g_prior if (g_prior is None or not isinstance(g_prior, Distribution)) else None
    sig0 = _sigma_start(sigma_e)
    nt = _newton(interim, sigma_e=sig0, fit_sigma_e=fit_sigma, g_prior=gp_newton, population=population, correct=correct)
    loc, tril = _whitening(nt)

    fields = ("diverging", "accept_prob", "num_steps", "potential_energy")
    if progress_bar:  # NumPyro's MCMC, for its progress bar (compiles its loop at every call)
        def model(data, m, lt):
            shear_model(data, sigma_e=sigma_e, g_prior=g_prior, population=population, correct=correct, loc=m, scale_tril=lt)

        mcmc = _mcmc_for(model, num_warmup=num_warmup, num_samples=num_samples, num_chains=num_chains,
                         target_accept_prob=target_accept_prob, init_strategy=init_to_uniform(radius=1.0), dense_mass=True,
                         progress_bar=True)
        mcmc.run(key, interim, loc, tril, extra_fields=fields)
        samples, extra = mcmc.get_samples(group_by_chain=True), mcmc.get_extra_fields(group_by_chain=True)
    else:
        cacheable = not fit_sigma and not isinstance(g_prior, Distribution)
        settings = dict(d=len(names), num_warmup=int(num_warmup), num_samples=int(num_samples), num_chains=int(num_chains),
                        target_accept_prob=float(target_accept_prob))
        if cacheable:  # sigma_e and the Gaussian width of g are arguments: one program serves every value
            def potential_gen(data, s, t, m, lt):
                kw = dict(sigma_e=s, g_prior=t, population=population, correct=correct, loc=m, scale_tril=lt)
                return lambda z: -log_density(shear_model, (data,), kw, {"z": z})[0]

            tau = None if g_prior is None else jnp.asarray(float(g_prior))
            args = (interim, jnp.asarray(float(sigma_e)), tau, loc, tril)
            ck = ("nuts", interim.e.shape, g_prior is None, population, bool(correct), tuple(sorted(settings.items())))
            run = _cached(ck, lambda: _whitened_nuts(potential_gen, **settings))
        else:  # a prior distribution closed over: a program for this call (freed with it)
            def potential_gen(data, m, lt):
                kw = dict(sigma_e=sigma_e, g_prior=g_prior, population=population, correct=correct, loc=m, scale_tril=lt)
                return lambda z: -log_density(shear_model, (data,), kw, {"z": z})[0]

            args = (interim, loc, tril)
            run = _whitened_nuts(potential_gen, **settings)
        z, div, acc, nsteps, pe = (np.asarray(a) for a in run(key, *args))
        theta = np.asarray(loc) + z @ np.asarray(tril).T  # (chain, draw, d)
        samples = {"g": theta[..., :2], **({"sigma_e": theta[..., 2]} if fit_sigma else {})}
        extra = dict(zip(fields, (div, acc, nsteps, pe)))
    groups, mean, cov, mc, rhat = _summaries(samples, extra, names)

    sig_at = mean[2] if fit_sigma else float(sigma_e)
    rw = reweighting(interim, jnp.asarray(mean[:2]), sig_at, fit_sigma_e=fit_sigma, population=population, correct=correct)
    ierr = _interim_error(rw, cov)
    ess = np.asarray(rw.ess)
    n_low = int(np.sum(ess < min_ess))
    groups["reweighting"] = _reweighting_group(rw)
    groups["posterior"].attrs.update(method="two-stage", correct=int(bool(correct)), n_gal=interim.n_gal, n_draws=int(interim.e.shape[1]))
    idata = to_arviz(groups)
    _warn(n_low, interim.n_gal, min_ess, ierr, np.sqrt(np.diag(cov)), max_interim_error, names)
    return ShearPosterior(idata, names, mean, cov, mc, ierr, ess, n_low, rhat)


def _sigma_start(sigma_e: Any) -> float:
    """Fixed sigma_e, or a starting value inside the support of its prior (the prior's mean if finite)."""
    if not isinstance(sigma_e, Distribution):
        return float(sigma_e)
    try:
        m = float(sigma_e.mean)
    except Exception:  # noqa: BLE001 - distributions without a mean
        m = float("nan")
    if np.isfinite(m) and m > 0 and bool(sigma_e.support(jnp.asarray(m))):
        return m
    return 0.3


def _whitening(nt: "_NewtonResult") -> tuple[Array, Array]:
    """``(loc, L)`` from a Newton result: the mode and the Cholesky factor of its covariance
    (eigenvalues clipped positive; a small isotropic scale where the Newton run failed)."""
    d = nt.theta.shape[0]
    cov = 0.5 * (nt.cov + nt.cov.T)
    if not (np.all(np.isfinite(cov)) and np.all(np.isfinite(nt.theta))):
        return jnp.zeros(d).at[2:].set(0.3), 0.05 * jnp.eye(d)
    w, v = np.linalg.eigh(cov)
    w = np.clip(w, max(w.max(), 1e-300) * 1e-8, None)
    return jnp.asarray(nt.theta), jnp.asarray(np.linalg.cholesky((v * w) @ v.T))


def _reweighting_group(rw: Reweighting):
    import xarray as xr

    return xr.Dataset(
        {
            "ess": ("galaxy", np.asarray(rw.ess)),
            "ess_interim": ("galaxy", np.asarray(rw.ess_interim)),
            "log_likelihood": ("galaxy", np.asarray(rw.log_likelihood)),
        },
        coords={"galaxy": np.arange(rw.ess.shape[0])},
        attrs={"description": "per-galaxy reweighting diagnostics at the posterior mean"},
    )


# --------------------------------------------------------------------------------------
# fast deterministic path: Newton mode and Laplace covariance
# --------------------------------------------------------------------------------------


class ShearLaplace(NamedTuple):
    r"""Mode and Laplace approximation of the two-stage shear posterior.

    Attributes:
        names: ``("g1", "g2")`` or ``("g1", "g2", "sigma_e")``.
        mode: ``(d,)`` posterior mode (in $g$, $\sigma_e$ themselves).
        cov: ``(d, d)`` $(-\nabla^2 \log p)^{-1}$ at the mode.
        interim_stderr: ``(d,)`` Monte Carlo error of the mode from the finite interim draws.
        influence: ``(n_gal, d)`` $C\,\nabla_\theta \ell_i$ at the mode: the linear response
            of the mode to galaxy $i$ (sum over a group of galaxies for clustered errors,
            e.g. $\mathrm{Cov} \approx \sum_u \psi_u \psi_u^T$ for independent units $u$).
        ess: ``(n_gal,)`` reweighting ESS at the mode.
        log_posterior: $\log p$ at the mode (up to a constant).
        n_iter: Newton iterations.
        converged: Newton decrement below ``tol``.
    """

    names: tuple
    mode: np.ndarray
    cov: np.ndarray
    interim_stderr: np.ndarray
    influence: np.ndarray
    ess: np.ndarray
    log_posterior: float
    n_iter: int
    converged: bool

    @property
    def stderr(self) -> np.ndarray:
        return np.sqrt(np.diag(self.cov))


def _log_posterior_fn(fit_sigma: bool, g_prior_kind: str, population, correct: bool):
    r"""``f(theta, interim, sigma_fixed, tau)``: $\sum_i \ell_i(\theta) + \log p(g)$ (flat or
    Gaussian prior on $|g| < 1$; flat on $\sigma_e > 0$), up to a constant."""

    def f(theta, interim, sigma_fixed, tau):
        g = theta[:2]
        s = theta[2] if fit_sigma else sigma_fixed
        ll = jnp.sum(_log_likelihood(interim, g, s, population, correct))
        lp = jnp.where(jnp.sum(g**2) < 1.0, 0.0, -jnp.inf)
        if g_prior_kind == "gauss":
            lp = lp - 0.5 * jnp.sum(g**2) / tau**2
        return ll + lp

    return f


def _objective_runner(fit_sigma: bool, g_prior_kind: str, population, correct: bool):
    """Jitted ``(theta, interim, sigma_fixed, tau) -> (value, grad, hess)`` of the log posterior."""

    def build():
        f = _log_posterior_fn(fit_sigma, g_prior_kind, population, correct)

        def vgh(theta, *args):
            return value_grad_hessian(lambda th: f(th, *args), theta)

        return jit(vgh)

    return _cached(("newton", fit_sigma, g_prior_kind, population, correct), build)


class _NewtonResult(NamedTuple):
    theta: np.ndarray
    cov: np.ndarray
    value: float
    n_iter: int
    converged: bool


def _newton(interim, *, sigma_e, fit_sigma_e, g_prior, population, correct, max_iter=50, tol=1e-12) -> _NewtonResult:
    """Damped Newton ascent of the log posterior from g = 0 (and sigma_e = ``sigma_e``)."""
    fn = _objective_runner(bool(fit_sigma_e), "flat" if g_prior is None else "gauss", population, bool(correct))
    theta = np.zeros(3 if fit_sigma_e else 2)
    if fit_sigma_e:
        theta[2] = float(sigma_e)
    tau = jnp.asarray(1.0 if g_prior is None else float(g_prior))
    args = (interim, jnp.asarray(float(sigma_e)), tau)

    def evaluate(th):
        v, gr, h = fn(jnp.asarray(th), *args)
        return float(v), np.asarray(gr), np.asarray(h)

    v, gr, h = evaluate(theta)
    converged, it = False, 0
    for it in range(1, int(max_iter) + 1):
        neg = -0.5 * (h + h.T)
        try:
            step = np.linalg.solve(neg, gr)
            ok = bool(np.all(np.isfinite(step))) and float(gr @ step) > 0
        except np.linalg.LinAlgError:
            ok = False
        if not ok:  # not concave here: a gradient step scaled by the curvature
            step = gr / max(float(np.abs(np.diag(neg)).max()), 1.0)
        if float(gr @ step) < tol:
            converged = True
            break
        t, accepted = 1.0, False
        for _ in range(40):
            trial = theta + t * step
            if (not fit_sigma_e or trial[2] > 0) and np.sum(trial[:2] ** 2) < 1:
                vt, gt, ht = evaluate(trial)
                if np.isfinite(vt) and vt >= v - 1e-12 * abs(v):
                    accepted = True
                    break
            t *= 0.5
        if not accepted:
            break
        theta, v, gr, h = trial, vt, gt, ht
    try:
        cov = np.linalg.inv(-0.5 * (h + h.T))
    except np.linalg.LinAlgError:
        cov = np.full((theta.size, theta.size), np.nan)
    return _NewtonResult(theta, cov, v, it, converged)


def shear_laplace(
    samples: Any,
    interim_prior: Any,
    *,
    log_weights: Array | None = None,
    sigma_e: float = 0.3,
    fit_sigma_e: bool = False,
    g_prior: float | None = None,
    population: Callable[[Any], Distribution] | None = None,
    correct: bool = True,
    max_iter: int = 50,
    tol: float = 1e-12,
    min_ess: float = 10.0,
    max_interim_error: float = 0.25,
) -> ShearLaplace:
    r"""Posterior mode and Laplace covariance of the two-stage shear posterior (no sampling).

    Damped Newton on $\log p(\theta) = \sum_i \ell_i(\theta) + \log p(g)$,
    $\theta = (g_1, g_2[, \sigma_e])$, from $g = 0$ (exact gradient and Hessian by autodiff); a
    step that lowers the log posterior is halved. The posterior is close to Gaussian for more
    than a few tens of galaxies, so ``mode ± stderr`` summarises it at a small fraction of the
    cost of :func:`shear_posterior` (coverage runs, large catalogues). The mode is in
    $(g, \sigma_e)$ themselves; with ``fit_sigma_e`` the prior on $\sigma_e$ is flat on
    $\sigma_e > 0$ and ``sigma_e`` is the starting value.

    Args:
        samples: the draws, as in :func:`interim_samples` (or its output).
        interim_prior: their interim prior, as in :func:`interim_samples`.
        log_weights: their log weights, as in :func:`interim_samples`.
        sigma_e: the population $\sigma_e$ (the starting value with ``fit_sigma_e``).
        fit_sigma_e: infer $\sigma_e$ as well.
        g_prior: ``None`` (flat on the disk) or a Gaussian standard deviation $\tau$.
        population: as in :func:`galaxy_log_likelihood`.
        correct: the finite-$K$ correction.
        max_iter: Newton iterations at most.
        tol: stop when the Newton decrement $\nabla^T C \nabla$ is below it.
        min_ess: warning threshold on the per-galaxy ESS, as in :func:`shear_posterior`.
        max_interim_error: warning threshold on the interim Monte Carlo error, as in :func:`shear_posterior`.

    Returns:
        :class:`ShearLaplace`.

    Warns:
        ReweightingWarning: too few interim draws.
    """
    interim = samples if isinstance(samples, InterimSamples) else interim_samples(samples, interim_prior, log_weights=log_weights)
    lap, _ = _laplace(interim, sigma_e=sigma_e, fit_sigma_e=fit_sigma_e, g_prior=g_prior, population=population,
                      correct=correct, max_iter=max_iter, tol=tol)
    _warn(int(np.sum(lap.ess < min_ess)), interim.n_gal, min_ess, lap.interim_stderr, lap.stderr, max_interim_error, lap.names)
    return lap


def _laplace(interim: InterimSamples, *, sigma_e, fit_sigma_e, g_prior, population, correct, max_iter=50,
             tol=1e-12) -> tuple[ShearLaplace, Reweighting]:
    """:func:`shear_laplace` without its warnings, and the reweighting diagnostics at the mode."""
    if isinstance(g_prior, Distribution) or isinstance(sigma_e, Distribution):
        raise ShapesValueError(
            "shear_laplace takes g_prior=None (flat) or a float (Gaussian sd) and a float sigma_e (with fit_sigma_e for a "
            "flat prior on sigma_e > 0); use shear_posterior for other priors"
        )
    _check_g_prior(g_prior)
    check_positive("sigma_e", sigma_e)
    if int(max_iter) < 1:
        raise ShapesValueError(f"max_iter must be >= 1, got {max_iter!r}")
    names = COMPONENTS + (("sigma_e",) if fit_sigma_e else ())
    nt = _newton(interim, sigma_e=sigma_e, fit_sigma_e=bool(fit_sigma_e), g_prior=g_prior, population=population,
                 correct=correct, max_iter=max_iter, tol=tol)
    theta, cov = nt.theta, nt.cov
    rw = reweighting(interim, jnp.asarray(theta[:2]), theta[2] if fit_sigma_e else float(sigma_e), fit_sigma_e=bool(fit_sigma_e),
                     population=population, correct=correct)
    ierr = _interim_error(rw, cov)
    influence = np.asarray(rw.score) @ cov
    return ShearLaplace(names, theta, cov, ierr, influence, np.asarray(rw.ess), nt.value, nt.n_iter, nt.converged), rw


class ShearMoments(NamedTuple):
    r"""Posterior mean and covariance of the two-stage shear posterior by adaptive Gauss–Hermite
    quadrature (no sampling, no Monte Carlo error from the sampler).

    Attributes:
        names: ``("g1", "g2")`` or ``("g1", "g2", "sigma_e")``.
        mean: ``(d,)`` posterior mean.
        cov: ``(d, d)`` posterior covariance.
        quadrature_error: ``(d,)`` $|\bar\theta_n - \bar\theta_{n-2}|$, the change of the mean
            from ``order - 2`` to ``order`` nodes per dimension (an upper estimate of the
            quadrature error of ``mean``).
        interim_stderr: ``(d,)`` Monte Carlo error of the mean from the finite interim draws
            (delta method, :func:`shear_laplace`'s with the posterior covariance).
        order: nodes per dimension ($n^d$ evaluations of the log posterior).
        laplace: the :class:`ShearLaplace` result that placed the nodes (mode, Laplace
            covariance, per-galaxy influence and ESS).
    """

    names: tuple
    mean: np.ndarray
    cov: np.ndarray
    quadrature_error: np.ndarray
    interim_stderr: np.ndarray
    order: int
    laplace: ShearLaplace

    @property
    def stderr(self) -> np.ndarray:
        """``(d,)`` posterior standard deviations."""
        return np.sqrt(np.diag(self.cov))


def _values_runner(fit_sigma: bool, g_prior_kind: str, population, correct: bool):
    """Jitted ``(thetas (m, d), inside (m,), interim, sigma_fixed, tau) -> (m,)`` log posterior
    values, evaluated a few nodes at a time (``lax.map``) so that memory stays ``O(n_gal K)``."""

    def build():
        f = _log_posterior_fn(fit_sigma, g_prior_kind, population, correct)

        def run(thetas, inside, interim, sigma_fixed, tau):
            m, d = thetas.shape
            pad = (-m) % 4
            blocks = jnp.concatenate([thetas, jnp.broadcast_to(thetas[:1], (pad, d))]).reshape(-1, 4, d)
            one = jax.vmap(lambda th: f(th, interim, sigma_fixed, tau))
            vals = jax.lax.map(one, blocks).reshape(-1)[:m]
            return jnp.where(inside, vals, -jnp.inf)

        return jit(run)

    return _cached(("values", fit_sigma, g_prior_kind, population, correct), build)


def _gauss_hermite_nodes(order: int, d: int) -> tuple[np.ndarray, np.ndarray]:
    """``(z (m, d), log w (m,))``: the tensor ``order``-point Gauss–Hermite rule for the weight
    $e^{-|z|^2/2}$ in ``d`` dimensions."""
    x, w = np.polynomial.hermite_e.hermegauss(int(order))
    z = np.stack(np.meshgrid(*([x] * d), indexing="ij"), -1).reshape(-1, d)
    lw = np.sum(np.log(np.stack(np.meshgrid(*([w] * d), indexing="ij"), -1).reshape(-1, d)), axis=1)
    return z, lw


def _gauss_hermite_moments(z: np.ndarray, lw: np.ndarray, theta: np.ndarray, lp: np.ndarray):
    r"""Mean and covariance of $p(\theta) \propto e^{\log p(\theta)}$ from the rule's nodes
    $\theta = \hat\theta + L z$ and $\log p$ there:
    $\int p\,h = |L|\int \phi(z)\,[p(\theta)/\phi(z)]\,h\,dz$."""
    if np.any(np.isnan(lp)) or not np.any(np.isfinite(lp)):
        raise ShapesValueError("the shear log posterior is NaN (or -inf everywhere) at the quadrature nodes; check the "
                               "draws, the interim prior and sigma_e")
    h = lw + lp + 0.5 * np.sum(z**2, axis=1)
    p = np.exp(h - np.max(h))
    p /= p.sum()
    mean = p @ theta
    dt = theta - mean
    return mean, np.einsum("k,ki,kj->ij", p, dt, dt)


def shear_moments(
    samples: Any,
    interim_prior: Any,
    *,
    log_weights: Array | None = None,
    sigma_e: float = 0.3,
    fit_sigma_e: bool = False,
    g_prior: float | None = None,
    population: Callable[[Any], Distribution] | None = None,
    correct: bool = True,
    order: int = 10,
    min_ess: float = 10.0,
    max_interim_error: float = 0.25,
) -> ShearMoments:
    r"""Posterior mean and covariance of the shear by adaptive Gauss–Hermite quadrature.

    The same posterior as :func:`shear_posterior` and :func:`shear_laplace`,
    $\log p(\theta) = \sum_i \ell_i(\theta) + \log p(g)$, $\theta = (g_1, g_2[, \sigma_e])$.
    With the mode $\hat\theta$ and Laplace covariance $C = LL^T$ of :func:`shear_laplace`,

    $$
    \mathrm{E}[h(\theta)] = \frac{\sum_j W_j\,h(\theta_j)}{\sum_j W_j},\qquad
    \theta_j = \hat\theta + L z_j,\qquad
    W_j = w_j\,\exp\!\big[\log p(\theta_j) + \tfrac12|z_j|^2\big],
    $$

    with $(z_j, w_j)$ the tensor product of the ``order``-point Gauss–Hermite rule for the weight
    $e^{-z^2/2}$. The rule is exact when $\log p$ is quadratic and converges quickly for a
    posterior close to Gaussian (many galaxies), so the mean carries no sampler noise: only the
    Monte Carlo error of the interim draws (``interim_stderr``), which the mode and the NUTS mean
    share. This is the estimator to use where the posterior mean of a large catalogue must be
    known to a small fraction of its width (e.g. a multiplicative bias to $10^{-3}$).

    Args:
        samples: the draws, as in :func:`interim_samples` (or its output).
        interim_prior: their interim prior, as in :func:`interim_samples`.
        log_weights: their log weights, as in :func:`interim_samples`.
        sigma_e: the population $\sigma_e$ (the starting value with ``fit_sigma_e``).
        fit_sigma_e: infer $\sigma_e$ as well (flat prior on $\sigma_e > 0$).
        g_prior: ``None`` (flat on the disk) or a Gaussian standard deviation $\tau$.
        population: as in :func:`galaxy_log_likelihood`.
        correct: the finite-$K$ correction.
        order: Gauss–Hermite nodes per dimension, at least 3 ($n^d + (n-2)^d$ evaluations).
        min_ess: warning threshold on the per-galaxy ESS, as in :func:`shear_posterior`.
        max_interim_error: warning threshold on the interim Monte Carlo error, as in :func:`shear_posterior`.

    Returns:
        :class:`ShearMoments`.

    Raises:
        ShapesValueError: bad settings, or a log posterior that is not concave at its mode
            (no Laplace covariance to place the nodes; use :func:`shear_posterior`).

    Warns:
        ReweightingWarning: too few interim draws.
    """
    check_integer("order", order, minimum=3, note="Gauss–Hermite nodes per dimension")
    interim = samples if isinstance(samples, InterimSamples) else interim_samples(samples, interim_prior, log_weights=log_weights)
    lap, rw = _laplace(interim, sigma_e=sigma_e, fit_sigma_e=fit_sigma_e, g_prior=g_prior, population=population,
                       correct=correct)
    _warn(int(np.sum(lap.ess < min_ess)), interim.n_gal, min_ess, lap.interim_stderr, lap.stderr, max_interim_error, lap.names)
    if not np.all(np.isfinite(lap.cov)) or np.any(np.linalg.eigvalsh(lap.cov) <= 0):
        raise ShapesValueError("the shear log posterior is not concave at its mode (no Laplace covariance to place the "
                               "quadrature nodes); use shear_posterior (NUTS)")
    fit_sigma = bool(fit_sigma_e)
    fn = _values_runner(fit_sigma, "flat" if g_prior is None else "gauss", population, bool(correct))
    args = (interim, jnp.asarray(float(sigma_e)), jnp.asarray(1.0 if g_prior is None else float(g_prior)))
    mode = np.asarray(lap.mode, dtype=float)

    # both rules (order and order - 2, for the error estimate) in one evaluation of log p
    rules = [_gauss_hermite_nodes(int(order), mode.size), _gauss_hermite_nodes(int(order) - 2, mode.size)]
    tril = np.linalg.cholesky(lap.cov)
    theta = mode + np.concatenate([z for z, _ in rules]) @ tril.T
    inside = np.sum(theta[:, :2] ** 2, axis=1) < 1.0
    if fit_sigma:
        inside &= theta[:, 2] > 0
    lp = np.asarray(fn(jnp.asarray(np.where(inside[:, None], theta, mode)), jnp.asarray(inside), *args))
    m = rules[0][0].shape[0]
    mean, cov = _gauss_hermite_moments(*rules[0], theta[:m], lp[:m])
    coarse, _ = _gauss_hermite_moments(*rules[1], theta[m:], lp[m:])
    ierr = _interim_error(rw, cov)  # the mode's reweighting diagnostics, with the posterior covariance
    return ShearMoments(lap.names, mean, cov, np.abs(mean - coarse), ierr, int(order), lap)


# --------------------------------------------------------------------------------------
# the joint model: g, per-galaxy e_s, pixels
# --------------------------------------------------------------------------------------


def _per_galaxy(name: str, x: Any, n: int) -> Any:
    """A per-galaxy scalar ``(n,)`` as ``(n, 1, 1)`` so that it broadcasts against ``(n, ny, nx)``."""
    a = jnp.asarray(x, dtype=jnp.float64)
    if a.ndim == 1:
        if a.shape[0] != n:
            raise ShapesShapeError(f"{name} of shape {a.shape} must have one value per galaxy ({n})")
        return a[:, None, None]
    return a


def joint_model(
    images: Array | None = None,
    *,
    noise_sigma: Array,
    n_gal: int | None = None,
    sigma_e: float | Distribution = 0.3,
    g_prior: float | Distribution | None = None,
    population: Callable[[Any], Distribution] | None = None,
    **galaxy_kwargs: Any,
) -> None:
    r"""One NumPyro model of the shear, the galaxies' intrinsic shapes and their pixels.

    $$
    g \sim p(g),\quad e_{s,i} \sim p_s(\cdot \mid \sigma_e),\quad e_i = \mathrm{lens}(e_{s,i}, g),\quad
    d_i \sim \text{galaxy\_model}(e_i)
    $$

    inside a ``numpyro.plate("galaxy", n)``. The pixel likelihood is exactly that of
    :func:`~numpyro_shapes.models.galaxy_model` (its ``e`` site conditioned on the lensed
    $e_i$ under the flat prior, a constant), so a two-stage run on ``galaxy_model`` stamps and
    this model describe the same posterior.

    Args:
        images: ``(n, ny, nx)`` stamps (``None`` simulates, then give ``n_gal``).
        noise_sigma: pixel noise: scalar, ``(n,)`` per galaxy, or anything broadcasting to the stamps.
        n_gal: number of galaxies when simulating.
        sigma_e: fixed $\sigma_e$ or its prior (latent site ``sigma_e``).
        g_prior: as in :func:`shear_model`.
        population: ``sigma_e -> distribution`` of $e_s$ (default ``EllipticityPrior``).
        **galaxy_kwargs: fixed arguments of ``galaxy_model`` (``flux=`` or ``peak=``,
            ``size=``, ``psf_sigma=``, ...); ``flux`` may be ``(n,)``. Not ``prior``/``free``.
    """
    for bad in ("prior", "free"):
        if bad in galaxy_kwargs:
            raise ShapesValueError(f"joint_model takes no {bad}=: the ellipticity is lens(e_s, g) with e_s from the population")
    if images is not None:
        n = int(check_image("images", images, batch=True)[0])
    elif n_gal is not None:
        n = int(n_gal)
    else:
        raise ShapesValueError("give images, or n_gal to simulate")
    sig = _per_galaxy("noise_sigma", noise_sigma, n)
    g = _g_site(g_prior)
    s = _sigma_site(sigma_e)
    with numpyro.plate("galaxy", n):
        e_s = numpyro.sample("e_s", _population(population, s))
        e = lens(e_s, g)
        handlers.condition(galaxy_model, data={"e": e})(images, noise_sigma=sig, **galaxy_kwargs)


def joint_shear_posterior(
    images: Array,
    *,
    noise_sigma: Array,
    sigma_e: float | Distribution = 0.3,
    g_prior: float | Distribution | None = None,
    population: Callable[[Any], Distribution] | None = None,
    init_e: Array | None = None,
    key: Array | None = None,
    num_warmup: int = 500,
    num_samples: int = 500,
    num_chains: int = 2,
    target_accept_prob: float = 0.8,
    dense_mass: bool = True,
    progress_bar: bool = False,
    **galaxy_kwargs: Any,
) -> ShearPosterior:
    r"""Sample :func:`joint_model` with NUTS: the direct (one-stage) shear posterior.

    For small problems (the dimension is $2 + 2n$): it validates :func:`shear_posterior`.

    Args:
        images: ``(n, ny, nx)`` stamps.
        noise_sigma: pixel noise (scalar, ``(n,)`` or broadcasting).
        sigma_e: fixed $\sigma_e$ or its prior, as in :func:`joint_model`.
        g_prior: the prior on $g$, as in :func:`joint_model`.
        population: the intrinsic distribution, as in :func:`joint_model`.
        init_e: ``(n, 2)`` starting ellipticities (e.g. MAPs; default 0).
        key: PRNG key (default ``PRNGKey(0)``).
        num_warmup: NUTS warmup (adaptation) steps per chain.
        num_samples: NUTS draws kept per chain.
        num_chains: chains (run one after the other).
        target_accept_prob: NUTS target acceptance probability.
        dense_mass: adapt a dense mass matrix (the default: $g$ and every $e_{s,i}$ are
            correlated, $e_{s,i} \approx e_i - 2g$, so a diagonal one needs long trajectories).
        progress_bar: NumPyro's progress bar.
        **galaxy_kwargs: fixed arguments of ``galaxy_model`` (``flux=``, ``size=``, ...).

    Returns:
        :class:`ShearPosterior` (``posterior`` also holds ``e_s``; ``ess``/``interim_stderr`` are NaN).
    """
    require_x64("joint_shear_posterior")
    n = int(check_image("images", images, batch=True)[0])
    _check_sigma_e(sigma_e)
    _check_g_prior(g_prior)
    _nuts_settings(num_warmup, num_samples, num_chains, target_accept_prob)
    key = jax.random.PRNGKey(0) if key is None else key
    if init_e is None:
        e0 = jnp.zeros((n, 2))
    else:
        e0 = jnp.asarray(init_e, jnp.float64)
        if e0.shape != (n, 2):
            raise ShapesShapeError(f"init_e must be ({n}, 2), got {e0.shape}")
        check_ellipticity("init_e", e0)
        mod = jnp.sqrt(jnp.sum(e0**2, -1, keepdims=True))
        e0 = e0 * jnp.minimum(1.0, 0.9 / jnp.maximum(mod, 1e-300))
    fit_sigma = isinstance(sigma_e, Distribution)
    names = COMPONENTS + (("sigma_e",) if fit_sigma else ())

    def model(imgs):
        joint_model(imgs, noise_sigma=noise_sigma, sigma_e=sigma_e, g_prior=g_prior, population=population, **galaxy_kwargs)

    mcmc = _mcmc_for(model, num_warmup=num_warmup, num_samples=num_samples, num_chains=num_chains,
                     target_accept_prob=target_accept_prob, init_strategy=init_to_value(values={"g": jnp.zeros(2), "e_s": e0}), dense_mass=bool(dense_mass),
                     progress_bar=progress_bar)
    mcmc.run(key, jnp.asarray(images, jnp.float64), extra_fields=("diverging", "accept_prob", "num_steps", "potential_energy"))
    groups, mean, cov, mc, rhat = _summaries(mcmc.get_samples(group_by_chain=True), mcmc.get_extra_fields(group_by_chain=True),
                                             names, extra_posterior={"e_s": "e_s"})
    groups["posterior"].attrs.update(method="joint", n_gal=n)
    idata = to_arviz(groups)
    nan = np.full(len(names), np.nan)
    return ShearPosterior(idata, names, mean, cov, mc, nan, np.full(n, np.nan), 0, rhat)
