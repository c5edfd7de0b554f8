r"""The joint (one-stage) model of the shear, the intrinsic shapes and the pixels.

$$
g \sim p(g),\quad e_{s,i} \sim p_s(\cdot \mid \sigma_e),\quad e_i = \mathrm{lens}(e_{s,i}, g),\quad
d_i \sim \text{galaxy\_model}(e_i),
$$

sampled directly with NUTS: the exact answer the two-stage estimators must reproduce on small
problems (its dimension is $2 + 2n$).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
from numpyro import handlers
from numpyro.distributions import Distribution
from numpyro.infer import init_to_value

from ..errors import ShapesShapeError, ShapesValueError, check_ellipticity, check_image, require_x64
from ..models import galaxy_model
from ..posterior import to_arviz
from ..shear import lens
from .interim import COMPONENTS
from .nuts import ShearPosterior, _mcmc_for, _nuts_settings, _summaries
from .priors import _check_g_prior, _check_sigma_e, _g_site, _population, _sigma_site

Array = jax.Array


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
