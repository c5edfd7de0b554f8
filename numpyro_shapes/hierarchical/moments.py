r"""The posterior mean and covariance of the shear by adaptive Gauss–Hermite quadrature.

With the Laplace mode $\hat\theta$ and covariance $C = LL^T$,

$$
\mathrm{E}[h(\theta)] = \frac{\sum_j W_j\,h(\theta_j)}{\sum_j W_j},\qquad
\theta_j = \hat\theta + L z_j,\qquad
W_j = w_j\,\exp\!\big[\log p(\theta_j) + \tfrac12|z_j|^2\big],
$$

$(z_j, w_j)$ the tensor Gauss–Hermite rule for the weight $e^{-|z|^2/2}$: exact for a Gaussian
posterior, and free of sampler noise.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.distributions import Distribution

from .._xla import jit
from ..errors import ShapesValueError, check_integer
from ._programs import _cached
from .interim import InterimSamples, _interim_error, _warn, interim_samples
from .laplace import ShearLaplace, _laplace, _log_posterior_fn

Array = jax.Array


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
