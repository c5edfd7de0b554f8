r"""Priors on the shear $g$ and on the population width $\sigma_e$, and the population itself.

$g$ is flat on $|g| < 1$ (``g_prior=None``), Gaussian $N(0, \tau^2 I)$ truncated to the disk (a
float $\tau$), or a user distribution with event shape ``(2,)``; $\sigma_e$ is fixed (a float) or
a latent site with a user prior. The population of intrinsic ellipticities is
:class:`~numpyro_shapes.distributions.EllipticityPrior` unless a ``population(sigma_e)``
factory is given.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpyro
from numpyro.distributions import Distribution

from ..distributions import EllipticityPrior, UniformDisk
from ..errors import ShapesValueError, check_positive

Array = jax.Array


def _population(population: Callable[[Any], Distribution] | None, sigma_e: Any) -> Distribution:
    if population is None:
        return EllipticityPrior(sigma_e, validate_args=False)
    return population(sigma_e)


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
