r"""The mode and Laplace covariance of the two-stage shear posterior, by damped Newton.

$$
\log p(\theta) = \sum_i \ell_i(\theta) + \log p(g),\qquad \theta = (g_1, g_2[, \sigma_e]),\qquad
C = \big(-\nabla^2 \log p(\hat\theta)\big)^{-1},
$$

with exact gradient and Hessian by autodiff. The per-galaxy influence $C\,\nabla_\theta \ell_i$
is the linear response of the mode to galaxy $i$.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.distributions import Distribution

from .._autodiff import value_grad_hessian
from .._xla import jit
from ..errors import ShapesValueError, check_positive
from ._programs import _cached
from .interim import COMPONENTS, InterimSamples, Reweighting, _interim_error, _log_likelihood, _warn, interim_samples, reweighting
from .priors import _check_g_prior

Array = jax.Array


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
