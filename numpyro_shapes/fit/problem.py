r"""One galaxy as an optimisation problem: the model's latent sites, the objective
$f(x) = -\log p(\hat I, T(x))$ without the Jacobian of $T$, the candidate starts, and the
model's Gaussian observation site."""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
from jax.flatten_util import ravel_pytree
from numpyro import handlers
from numpyro.distributions import biject_to
from numpyro.infer.initialization import init_to_median
from numpyro.infer.util import log_density

from ..errors import ShapesValueError
from .moments import adaptive_moments
from .results import ELLIPTICITY_SITES, FitSpec

def _latent_sites(model, kwargs, image, noise_sigma, key):
    """Trace once: latent sample sites, their supports and initial (median) values."""
    init_model = handlers.substitute(handlers.seed(model, key), substitute_fn=init_to_median(num_samples=15))
    tr = handlers.trace(init_model).get_trace(image=image, noise_sigma=noise_sigma, **kwargs)
    sites = {
        name: s
        for name, s in tr.items()
        if s["type"] == "sample" and not s["is_observed"] and not s.get("infer", {}).get("is_auxiliary", False)
    }
    if "image" in sites:
        sites.pop("image")
    return sites


def _candidates(sites, image, radii, n_angles: int, pixel_scale: float = 1.0):
    """Candidate initial values: median init, and for an ellipticity site the adaptive-moments
    estimate, the round galaxy and a polar grid (radii x angles; 1-D: ±radii)."""
    base = {k: v["value"] for k, v in sites.items()}
    # Nuisance sites of the galaxy model start from the stamp's adaptive moments when they
    # are inside the site's support (else from the prior's median).
    mom = adaptive_moments(image, pixel_scale=pixel_scale)
    for name, guess in (("size", mom.size), ("flux", mom.flux), ("centroid", mom.centroid)):
        if name in sites and jnp.shape(sites[name]["value"]) == jnp.shape(guess):
            inside = jnp.all(sites[name]["fn"].support(guess))
            base[name] = jnp.where(inside & jnp.all(jnp.isfinite(guess)), guess, base[name])
    e_sites = [k for k in sites if k in ELLIPTICITY_SITES]
    if not e_sites:
        return [base]
    name = e_sites[0]
    m = mom.e
    if name == "e":
        t = 2 * np.pi * np.arange(n_angles) / n_angles
        cands = [m, jnp.zeros(2)] + [jnp.array([r * np.cos(a), r * np.sin(a)]) for r in radii for a in t]
    else:
        comp = 0 if name == "e1" else 1
        cands = [m[comp], jnp.zeros(())] + [jnp.asarray(sg * r) for r in radii for sg in (-1.0, 1.0)]
    out = []
    for c in cands:
        s = dict(base)
        s[name] = jnp.asarray(c, dtype=jnp.result_type(float))
        out.append(s)
    return out


def _flat_inverse(transforms: dict, names: tuple, stacked: dict) -> jax.Array:
    """``(m, k)`` rows ``ravel_pytree({name: T_name^{-1}(value)})`` for ``m`` stacked values per site."""
    m = next(iter(stacked.values())).shape[0]
    return jnp.concatenate([jnp.reshape(transforms[k].inv(stacked[k]), (m, -1)) for k in names], axis=1)


class _Problem(NamedTuple):
    """The pieces of one galaxy's robust fit (traced per stage, cheap: no computation)."""

    sites: dict
    names: tuple
    transforms: dict
    unravel_t: Callable
    constrain: Callable
    f: Callable
    logp_flat: Callable


def _problem(image, noise_sigma, model, kwargs, key) -> _Problem:
    sites = _latent_sites(model, kwargs, image, noise_sigma, key)
    names = tuple(sorted(sites))
    transforms = {k: biject_to(sites[k]["fn"].support) for k in names}

    def logp_theta(theta: dict) -> jax.Array:
        return log_density(model, (), dict(image=image, noise_sigma=noise_sigma, **kwargs), theta)[0]

    init = {k: jnp.asarray(sites[k]["value"], dtype=jnp.result_type(float)) for k in names}
    _, unravel_x = ravel_pytree({k: transforms[k].inv(init[k]) for k in names})
    _, unravel_t = ravel_pytree(init)

    def constrain(xf):
        x = unravel_x(xf)
        return {k: transforms[k](x[k]) for k in names}

    def f(xf):  # -log p at T(x), no Jacobian: the minimiser is T^{-1}(mode in θ)
        v = -logp_theta(constrain(xf))
        return jnp.where(jnp.isfinite(v), v, jnp.inf)

    def logp_flat(tf):
        return logp_theta(unravel_t(tf))

    return _Problem(sites, names, transforms, unravel_t, constrain, f, logp_flat)



def _unwrap_normal(fn):
    """``(loc, scale, mask)`` of a Normal under ``Independent``/``Masked``/``expand`` wrappers, or raise."""
    mask, shape = None, None
    while True:
        if isinstance(fn, numpyro.distributions.Independent):
            fn = fn.base_dist
        elif isinstance(fn, numpyro.distributions.ExpandedDistribution):
            shape = fn.batch_shape if shape is None else shape
            fn = fn.base_dist
        elif isinstance(fn, numpyro.distributions.MaskedDistribution):
            m = fn._mask
            mask = m if mask is None else (mask & m)
            fn = fn.base_dist
        elif isinstance(fn, numpyro.distributions.Normal):
            shape = jnp.shape(fn.loc) if shape is None else shape
            return jnp.broadcast_to(fn.loc, shape), jnp.broadcast_to(fn.scale, shape), mask
        else:
            raise ShapesValueError(f"the observation site must be a Normal (optionally masked / to_event); got {type(fn).__name__}")


class GaussianObservation(NamedTuple):
    """A Gaussian observation site at given parameters (:func:`gaussian_observation`)."""

    loc: jax.Array  # the site's mean, broadcast to the site's shape
    scale: jax.Array  # its standard deviation, broadcast likewise
    weight: jax.Array  # 1/0 mask weights
    trace: dict  # the model's full trace


def gaussian_observation(model: Callable, params: dict, obs_site: str = "image", **model_kwargs: Any) -> GaussianObservation:
    """Mean, sigma and mask weights of a model's Gaussian observation site at ``params``.

    Runs ``model`` under ``handlers.substitute(data=params)`` + ``trace`` and unwraps the
    site's ``Normal`` (through ``mask`` / ``to_event``).

    Returns:
        GaussianObservation: ``(loc, scale, weight, trace)`` -- the site's mean and standard
        deviation (broadcast to the site's shape), 1/0 mask weights, and the full trace (a
        NamedTuple: unpack it or read the fields by name).

    Raises:
        ShapesValueError: no such site, or it is not Gaussian.
    """
    tr = handlers.trace(handlers.seed(handlers.substitute(model, data=params), jax.random.PRNGKey(0))).get_trace(**model_kwargs)
    if obs_site not in tr:
        raise ShapesValueError(f"model has no site {obs_site!r}; sites: {sorted(tr)}")
    loc, scale, mask = _unwrap_normal(tr[obs_site]["fn"])
    w = jnp.ones(jnp.shape(loc)) if mask is None else jnp.broadcast_to(jnp.asarray(mask, float), jnp.shape(loc))
    return GaussianObservation(loc, scale, w, tr)



def _holds_tracer(obj) -> bool:
    """Whether a constraint (a pytree, or an object with array attributes) holds a tracer."""
    leaves = jax.tree_util.tree_leaves(obj)
    return any(isinstance(v, jax.core.Tracer) for leaf in leaves for v in (leaf, *getattr(leaf, "__dict__", {}).values()))


def _abstract_sites(model, kwargs, image, noise_sigma, key, *, supports: bool = False):
    """The latent sites' values as ``jax.ShapeDtypeStruct`` from an abstract trace of the model
    (``jax.eval_shape``: no arithmetic, no compilation), and with ``supports=True`` also their
    supports, concrete: read from the same abstract trace, or from an eager trace where a support
    holds a tracer (a support built from the data). Returns ``values`` or ``(values, supports)``."""
    found = {}

    def sites_of(img, sig):
        sites = _latent_sites(model, kwargs, img, sig, key)
        found.update({k: v["fn"].support for k, v in sites.items()})
        return {k: v["value"] for k, v in sites.items()}

    values = jax.eval_shape(sites_of, image, noise_sigma)
    if not supports:
        return values
    if any(_holds_tracer(c) for c in found.values()):
        sites = _latent_sites(model, kwargs, image, noise_sigma, key)
        found = {k: v["fn"].support for k, v in sites.items()}
    return values, found


def _spec_of(model, kwargs, image, noise_sigma, key) -> FitSpec:
    """Names and shapes of the latent sites, from an abstract trace (no computation, no compilation)."""
    values = _abstract_sites(model, kwargs, image, noise_sigma, key)
    names = tuple(sorted(values))
    return FitSpec(model=model, model_kwargs=dict(kwargs), names=names, shapes=tuple(tuple(values[k].shape) for k in names))

