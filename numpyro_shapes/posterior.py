r"""Full per-galaxy posteriors, and the posterior-vs-MAP consistency checks.

Two samplers over the same NumPyro model that :func:`~numpyro_shapes.fit.fit_map` fits:

* ``method="nuts"``: NumPyro's NUTS kernel (``numpyro.infer.hmc.hmc``, the functional form of
  ``numpyro.infer.NUTS``) on the model's unconstrained potential, ``jax.vmap``-ed over
  galaxies *and* chains (one compiled program for a whole chunk of galaxies), every chain
  started from a draw of the Laplace approximation at the MAP. Per-galaxy split-:math:`\hat R`
  and bulk/tail ESS (ArviZ) flag the galaxies whose chains did not mix.
* ``method="laplace-is"``: importance sampling from a multivariate Student-t centred on the MAP
  with the Laplace covariance :math:`H^{-1}` (in the model's own parameters), the weights
  Pareto-smoothed (ArviZ ``psislw``); the Pareto :math:`\hat k` per galaxy flags the galaxies
  (:math:`\hat k > 0.7`) for which the weights cannot be trusted.

Both return ArviZ data with a ``galaxy`` dimension (:class:`arviz.InferenceData` on ArviZ
0.2x, :class:`xarray.DataTree` on ArviZ 1.x): ArviZ's groups ``posterior``, ``sample_stats``,
``log_likelihood`` (``image``: :math:`\log p(d_g\mid\theta)` per draw and galaxy, so
``az.loo``/``az.waic`` treat galaxies as observations) and ``observed_data`` (the stamps), and
two of the package's: ``diagnostics`` (per-galaxy :math:`\hat R`, ESS, :math:`\hat k`, flags) and
``map`` (the MAP fit the sampler started from, :meth:`~numpyro_shapes.fit.MapFit.to_dataset`:
``e1``, ``e2``, ``e_cov``, ``s2n``, ``flags``, ...).

:func:`check_consistency` compares the two sides (the MAP against the best draw refined to the
mode, the Laplace covariance against the posterior covariance, and with the truth of a
simulation the bias and mean-squared error of the MAP, the corrected MAP and the posterior
mean); :func:`sbc` runs simulation-based calibration (Talts et al. 2018).
"""

from __future__ import annotations

import math
from functools import partial
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.flatten_util import ravel_pytree
from numpyro import handlers
from numpyro.distributions.transforms import biject_to
from numpyro.infer.hmc import hmc
from numpyro.infer.util import log_density

from ._autodiff import value_grad_hessian
from ._xla import jit
from .errors import ShapesShapeError, ShapesValueError, check_positive, require_x64
from .fit import FitSpec, FitStatus, MapFit, _abstract_sites, _freeze, _Ref, _stable_key, default_threads, fit_map, map_chunks
from .fit.api import _model_kwargs, prepare
from .fit.per_galaxy import check_per_galaxy, per_galaxy_leaves, refuse_per_galaxy, split_per_galaxy

__all__ = [
    "METHODS",
    "sample",
    "ellipticity_draws",
    "draws",
    "posterior_mean",
    "Consistency",
    "check_consistency",
    "SBCResult",
    "sbc",
    "chi2_uniformity",
    "to_arviz",
    "psislw_numpy",
]

#: Samplers of :func:`sample`.
METHODS = ("nuts", "laplace-is")

#: Coordinate labels of the galaxy model's vector sites.
_LABELS = {"e": ["e1", "e2"], "centroid": ["x", "y"]}


# --------------------------------------------------------------------------------------
# the model in flat form: log density in θ, potential in unconstrained u
# --------------------------------------------------------------------------------------


class _Flat(NamedTuple):
    names: tuple
    shapes: tuple
    transforms: dict
    supports: dict
    unravel: Callable
    flat_names: tuple  # :attr:`FitSpec.flat_names` of this layout, e.g. ("e[0]", "e[1]", "size")


def _mean_and_se(x) -> tuple[float, float]:
    """Mean and its standard error ``std(ddof=1)/sqrt(m)``; NaN (without numpy's warnings)
    where they are undefined: no values for the mean, fewer than two for the error."""
    x = np.asarray(x, dtype=float)
    m = x.size
    mean = float(x.mean()) if m else math.nan
    return mean, (float(x.std(ddof=1) / math.sqrt(m)) if m > 1 else math.nan)


def _flat_model(model, kwargs, image, noise_sigma) -> _Flat:
    """Latent sites' names, shapes and supports, from an abstract trace of the model (no
    arithmetic, no compilation); eagerly only if a support depends on the traced data."""
    values, supports = _abstract_sites(model, kwargs, image, noise_sigma, jax.random.PRNGKey(0), supports=True)
    names = tuple(sorted(values))
    shapes = tuple(tuple(values[k].shape) for k in names)
    _, unravel = ravel_pytree({k: jnp.zeros(shape) for k, shape in zip(names, shapes)})
    supports = {k: supports[k] for k in names}
    flat_names = FitSpec(model=model, model_kwargs=dict(kwargs), names=names, shapes=shapes).flat_names
    return _Flat(names, shapes, {k: biject_to(supports[k]) for k in names}, supports, unravel, flat_names)


def _log_density_fn(model, kwargs, flat: _Flat, *, with_likelihood: bool = False):
    r"""``lp(t, image, sigma)``: log joint density at the flat *constrained* ``t`` (no Jacobian),
    ``-inf`` outside the support of any latent site. ``with_likelihood``: ``(lp, ll)`` with
    ``ll`` the observed site's own log density $\log p(d\mid\theta)$ (with its
    ``handlers.scale``), read from the same trace (no second evaluation of the model)."""

    def lp(t, image, sigma):
        theta = flat.unravel(t)
        inside = jnp.array(True)
        for k in flat.names:
            inside = inside & jnp.all(flat.supports[k](theta[k]))
        v, tr = log_density(model, (), dict(image=image, noise_sigma=sigma, **kwargs), theta)
        v = jnp.where(inside & jnp.isfinite(v), v, -jnp.inf)
        if not with_likelihood:
            return v
        site = tr["image"]
        ll = jnp.sum(site["fn"].log_prob(site["value"])) * (1.0 if site.get("scale") is None else site["scale"])
        return v, jnp.where(inside & jnp.isfinite(ll), ll, -jnp.inf)

    return lp


def _unconstrain(flat: _Flat, t):
    theta = flat.unravel(t)
    return ravel_pytree({k: flat.transforms[k].inv(theta[k]) for k in flat.names})[0]


def _constrain(flat: _Flat, u):
    x = flat.unravel(u)
    return ravel_pytree({k: flat.transforms[k](x[k]) for k in flat.names})[0]


def _potential_gen(model, kwargs, flat: _Flat):
    r"""``gen(image, sigma)(u) = -[log p(T(u)) + log|det ∂T/∂u|]``: NUTS's potential energy in the
    unconstrained space (the Jacobian term makes it the density of ``u``)."""

    def gen(image, sigma):
        def potential(u):
            x = flat.unravel(u)
            theta = {k: flat.transforms[k](x[k]) for k in flat.names}
            ladj = sum(jnp.sum(flat.transforms[k].log_abs_det_jacobian(x[k], theta[k])) for k in flat.names)
            v = log_density(model, (), dict(image=image, noise_sigma=sigma, **kwargs), theta)[0]
            return -(v + ladj)

        return potential

    return gen


def _laplace_factor(h: jax.Array, fallback_sd: float = 1e-2) -> jax.Array:
    """Lower Cholesky factor ``L`` of the Laplace covariance ``H^{-1}`` (``H`` = observed information);
    ``fallback_sd · I`` where ``H`` is not positive definite or not finite."""
    k = h.shape[-1]
    hs = 0.5 * (h + h.T)
    ok = jnp.all(jnp.isfinite(jnp.linalg.cholesky(hs)))  # H positive definite
    cov = jnp.linalg.inv(jnp.where(ok, hs, jnp.eye(k)))
    lower = jnp.linalg.cholesky(0.5 * (cov + cov.T))
    ok = ok & jnp.all(jnp.isfinite(lower))
    return jnp.where(ok, lower, fallback_sd * jnp.eye(k))


# --------------------------------------------------------------------------------------
# samplers (one galaxy; vmapped)
# --------------------------------------------------------------------------------------


def _nuts_starts(image, sigma, t_map, h_map, key, *, flat, lp_fn, num_chains, init_scale, **_):
    """The chains' starting points ``(C, k)`` (a Laplace draw inside the support, else the
    MAP itself) and their keys, for one galaxy."""
    lfac = _laplace_factor(h_map)
    k_init, k_run = jax.random.split(key)

    def init_point(kc):
        t = t_map + init_scale * lfac @ jax.random.normal(kc, t_map.shape)
        return jnp.where(jnp.isfinite(lp_fn(t, image, sigma)), t, t_map)

    return jax.vmap(init_point)(jax.random.split(k_init, num_chains)), jax.random.split(k_run, num_chains)


def _nuts_chain(t_init, kc, image, sigma, *, flat, gen, num_warmup, num_samples, target_accept_prob, max_tree_depth,
                dense_mass, forward_mode, **_):
    """One chain of NUTS (NumPyro's ``hmc(algo="NUTS")`` kernel) from ``t_init``: warm-up
    (step size, mass matrix) then ``num_samples`` draws in unconstrained coordinates."""
    init_kernel, sample_kernel = hmc(potential_fn_gen=gen, algo="NUTS")
    state = init_kernel(
        _unconstrain(flat, t_init), num_warmup, target_accept_prob=target_accept_prob, max_tree_depth=max_tree_depth,
        dense_mass=dense_mass, forward_mode_differentiation=forward_mode, model_args=(image, sigma), rng_key=kc,
    )

    def step(s, _):
        s = sample_kernel(s, model_args=(image, sigma))
        return s, (s.z, s.diverging, s.num_steps, s.accept_prob, s.energy, s.potential_energy)

    # One scan over warm-up and sampling (the kernel adapts while its iteration count is below
    # num_warmup): the NUTS transition is traced, batched and compiled once, not once per
    # phase. The warm-up draws are dropped, their tree sizes kept.
    state, out = lax.scan(step, state, None, length=num_warmup + num_samples)
    warm_steps = out[2][:num_warmup]
    out = jax.tree_util.tree_map(lambda x: x[num_warmup:], out)
    return out + (state.adapt_state.step_size, warm_steps)


def _nuts_chunk(images, sigmas, t_maps, h_maps, index, key, *, flat, both_fn, **settings):
    """NUTS for a chunk of ``G`` galaxies, ``C`` chains each: one ``vmap`` over the ``G C``
    chains (a vmap of a vmap would batch NumPyro's nested tree-building loops twice when the
    program is traced), galaxy ``g`` seeded by ``fold_in(key, index[g])``."""
    keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(key, index)
    t0, kcs = jax.vmap(partial(_nuts_starts, flat=flat, **settings))(images, sigmas, t_maps, h_maps, keys)
    g, c = t0.shape[:2]
    per_chain = lambda x: jax.tree_util.tree_map(lambda a: jnp.repeat(a, c, axis=0), x)  # noqa: E731  (galaxy-major, as t0.reshape)
    u, div, nsteps, acc, energy, pe, step_size, warm_steps = jax.tree_util.tree_map(
        lambda x: x.reshape((g, c) + x.shape[1:]),
        jax.vmap(partial(_nuts_chain, flat=flat, **settings))(
            t0.reshape((g * c,) + t0.shape[2:]), kcs.reshape((g * c,) + kcs.shape[2:]), per_chain(images), per_chain(sigmas)),
    )
    t = jax.vmap(jax.vmap(jax.vmap(lambda ui: _constrain(flat, ui))))(u)
    lp, ll = jax.vmap(lambda tg, im, sg: jax.vmap(jax.vmap(lambda ti: both_fn(ti, im, sg)))(tg))(t, images, sigmas)
    return dict(t=t, diverging=div, n_steps=nsteps, acceptance_rate=acc, energy=energy, lp=-pe, log_density=lp,
                step_size=step_size, warmup_n_steps=warm_steps, log_likelihood=ll)


def _student_t(key, loc, lfac, df, n):
    """``n`` draws of a multivariate Student-t ``t_ν(loc, L Lᵀ)`` and their log density."""
    k = loc.shape[0]
    kz, ku = jax.random.split(key)
    z = jax.random.normal(kz, (n, k))
    w = jax.random.gamma(ku, df / 2.0, (n,)) * (2.0 / df)  # χ²_ν / ν
    x = loc + (z @ lfac.T) / jnp.sqrt(w)[:, None]
    maha = jnp.sum(jax.scipy.linalg.solve_triangular(lfac, (x - loc).T, lower=True) ** 2, axis=0)
    logdet = jnp.sum(jnp.log(jnp.abs(jnp.diag(lfac))))
    logq = (
        jax.scipy.special.gammaln((df + k) / 2) - jax.scipy.special.gammaln(df / 2) - 0.5 * k * jnp.log(df * jnp.pi)
        - logdet - 0.5 * (df + k) * jnp.log1p(maha / df)
    )
    return x, logq


def _laplace_is_one(image, sigma, t_map, h_map, key, *, both_fn, num_draws, df, scale):
    lfac = scale * _laplace_factor(h_map)
    t, logq = _student_t(key, t_map, lfac, df, num_draws)
    lp, ll = jax.vmap(lambda ti: both_fn(ti, image, sigma))(t)
    return dict(t=t, log_density=lp, log_proposal=logq, log_weight_raw=lp - logq, log_likelihood=ll)


# --------------------------------------------------------------------------------------
# ArviZ output
# --------------------------------------------------------------------------------------


def _arviz_major() -> int:
    """ArviZ's major version, read without touching names that ArviZ 1.x removed (reading
    ``arviz.InferenceData`` there prints a ``MigrationWarning``)."""
    import arviz as az

    return int(az.__version__.split(".")[0])


def to_arviz(groups: dict) -> Any:
    """ArviZ data from ``{group: xarray.Dataset}``: ``arviz.InferenceData`` on ArviZ 0.2x,
    ``xarray.DataTree`` (what ArviZ 1.x works on) where ``InferenceData`` is gone."""
    if _arviz_major() < 1:
        import arviz as az

        return az.InferenceData(**groups)
    import xarray as xr

    return xr.DataTree.from_dict({f"/{k}": v for k, v in groups.items()})


def _group(idata, name: str):
    """A group as an ``xarray.Dataset``, from ``InferenceData`` (0.2x) or ``DataTree`` (1.x)."""
    g = idata[name]
    return g.to_dataset() if type(g).__name__ == "DataTree" else g


def _site_arrays(flat: _Flat, t: np.ndarray) -> dict:
    """Split flat draws ``(..., k)`` into ``{site: (..., *shape)}``."""
    out, i = {}, 0
    for name, shp in zip(flat.names, flat.shapes):
        m = int(np.prod(shp)) if shp else 1
        out[name] = t[..., i : i + m].reshape(t.shape[:-1] + tuple(shp))
        i += m
    return out


def _posterior_dataset(flat: _Flat, t: np.ndarray, attrs: dict):
    """``t``: ``(chain, draw, galaxy, k)`` -> Dataset with ArviZ dims ``(chain, draw, galaxy, ...)``."""
    import xarray as xr

    data, coords = {}, {"chain": np.arange(t.shape[0]), "draw": np.arange(t.shape[1]), "galaxy": np.arange(t.shape[2])}
    for name, arr in _site_arrays(flat, t).items():
        dims = ("chain", "draw", "galaxy") + tuple(f"{name}_dim_{j}" for j in range(arr.ndim - 3))
        for j, d in enumerate(dims[3:]):
            coords[d] = _LABELS.get(name, list(range(arr.shape[3 + j])))
        data[name] = (dims, arr)
    return xr.Dataset(data, coords=coords, attrs=attrs)


def _rhat_ess(t: np.ndarray, names: list):
    """Per-galaxy, per-parameter rank-normalised split-R̂ and bulk/tail ESS (ArviZ) of
    ``t``: ``(chain, draw, galaxy, k)``."""
    import arviz as az
    import xarray as xr

    ds = xr.Dataset({"x": (("chain", "draw", "galaxy", "param"), t)}, coords={"param": names})
    r = np.asarray(az.rhat(ds)["x"])
    bulk = np.asarray(az.ess(ds, method="bulk")["x"])
    tail = np.asarray(az.ess(ds, method="tail")["x"])
    return r, bulk, tail


def _psis(log_weights: np.ndarray):
    """Pareto-smoothed, normalised log weights and the Pareto k̂ per row (ArviZ ``psislw``)."""
    import arviz as az

    lw = np.array(log_weights, dtype=float)
    finite = np.isfinite(lw)
    # zero-weight draws (outside the support) enter as a weight far below every finite one
    floor = np.where(finite.any(-1), np.where(finite, lw, np.inf).min(-1), 0.0) - 1e3
    lw = np.where(finite, lw, floor[:, None])
    if _arviz_major() < 1:
        out, k = az.psislw(lw)
    else:  # ArviZ 1.x moved it (arviz_stats, another signature): the same algorithm, here
        out, k = psislw_numpy(lw)
    out, k = np.asarray(out), np.asarray(k)
    out = np.where(finite, out, -np.inf)
    out = out - _logsumexp(out)[:, None]
    return out, k


def psislw_numpy(log_weights: np.ndarray, reff: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    r"""Pareto-smoothed importance sampling over the last axis (Vehtari et al. 2017, 2024).

    The algorithm of ArviZ 0.2x's ``psislw``, for ArviZ versions without it: the largest
    :math:`M = \lceil\min(S/5, 3\sqrt{S/r_{\rm eff}})\rceil` raw weights are replaced by the
    expected order statistics of a generalised Pareto distribution fitted to them (Zhang &
    Stephens' empirical-Bayes estimate, with the weakly informative prior on :math:`k`),
    truncated at the largest raw weight, and the log weights normalised. Returns the smoothed
    log weights and :math:`\hat k` per row (``inf`` when the tail has 4 draws or fewer).
    """
    lw = np.array(log_weights, dtype=float, ndmin=1)
    shape = lw.shape
    rows = lw.reshape(-1, shape[-1])
    s_n = shape[-1]
    cut = -int(np.ceil(min(s_n / 5.0, 3 * (s_n / reff) ** 0.5))) - 1
    out, ks = np.empty_like(rows), np.empty(rows.shape[0])
    for i, x in enumerate(rows):
        x = x - np.max(x)
        order = np.argsort(x)
        xcut = max(x[order[cut]], np.log(np.finfo(float).tiny))
        (tail,) = np.where(x > xcut)
        k = np.inf
        if len(tail) > 4:
            ts = np.argsort(x[tail])
            k, sigma = _gpdfit(np.exp(x[tail][ts]) - np.exp(xcut))
            if np.isfinite(k):
                p = np.arange(0.5, len(tail)) / len(tail)
                x[tail[ts]] = np.log(_gpinv(p, k, sigma) + np.exp(xcut))
                x[x > 0] = 0
        out[i], ks[i] = x - _logsumexp(x), k
    return out.reshape(shape), ks.reshape(shape[:-1])


def _gpdfit(x: np.ndarray) -> tuple[float, float]:
    """Generalised Pareto (k, σ) of sorted positive ``x`` (Zhang & Stephens 2009, prior on k)."""
    n = len(x)
    m = 30 + int(n**0.5)
    b = 1 - np.sqrt(m / (np.arange(1, m + 1, dtype=float) - 0.5))
    b = b / (3 * x[int(n / 4 + 0.5) - 1]) + 1 / x[-1]
    k = np.log1p(-b[:, None] * x).mean(axis=1)
    ll = n * (np.log(-(b / k)) - k - 1)
    w = 1 / np.exp(ll - ll[:, None]).sum(axis=1)
    keep = w >= 10 * np.finfo(float).eps
    w, b = w[keep] / w[keep].sum(), b[keep]
    b_post = np.sum(b * w)
    k_post = np.log1p(-b_post * x).mean()
    sigma = -k_post / b_post
    return (n * k_post + 10 * 0.5) / (n + 10), sigma


def _gpinv(p: np.ndarray, k: float, sigma: float) -> np.ndarray:
    """Quantiles of the generalised Pareto distribution at ``0 < p < 1``."""
    if sigma <= 0:
        return np.full_like(p, np.nan)
    if abs(k) < np.finfo(float).eps:
        return -sigma * np.log1p(-p)
    return sigma * np.expm1(-k * np.log1p(-p)) / k


def _logsumexp(a: np.ndarray) -> np.ndarray:
    m = np.max(a, axis=-1)
    m = np.where(np.isfinite(m), m, 0.0)
    return m + np.log(np.sum(np.exp(a - m[..., None]), axis=-1))


# --------------------------------------------------------------------------------------
# public: sample
# --------------------------------------------------------------------------------------


def sample(
    model: Callable,
    images: jax.Array,
    *,
    noise_sigma: jax.Array | None = None,
    method: str = "nuts",
    fit: MapFit | None = None,
    key: jax.Array | None = None,
    num_warmup: int = 500,
    num_samples: int = 500,
    num_chains: int = 4,
    target_accept_prob: float = 0.8,
    max_tree_depth: int = 10,
    dense_mass: bool = False,
    init_scale: float = 1.0,
    num_draws: int = 256,
    df: float = 5.0,
    scale: float = 1.2,
    r_hat_max: float = 1.01,
    ess_min: float | None = None,
    k_max: float = 0.7,
    batch_size: int | None = None,
    fit_kwargs: dict | None = None,
    mask: jax.Array | None = None,
    weight: jax.Array | None = None,
    data_arg: str = "image",
    noise_arg: str | None = "noise_sigma",
    obs_site: str = "image",
    model_kwargs: dict | None = None,
    **kwargs: Any,
) -> Any:
    r"""Posterior draws of ``model`` for one stamp or a batch, started from the MAP.

    The MAP (:func:`~numpyro_shapes.fit.fit_map` with its defaults: the fast path, with its
    robust fallback, where the model allows it) gives each galaxy's mode :math:`\hat\theta` and observed
    information :math:`H = -\nabla^2_\theta \log p(\hat\theta \mid d)`, in the model's own
    parameters.

    ``method="nuts"``: ``num_chains`` NUTS chains per galaxy on the potential
    :math:`U(u) = -\log p(T(u) \mid d) - \log|\det \partial T/\partial u|` (``u`` unconstrained,
    ``T`` NumPyro's ``biject_to`` of each site's support), each started at a draw of
    :math:`N(\hat\theta, s^2 H^{-1})` (``s = init_scale``; the MAP itself if the draw leaves the
    support), ``num_warmup`` steps of NumPyro's window adaptation (step size and diagonal, or
    dense, mass matrix), ``num_samples`` kept. Galaxies and chains run in one ``vmap`` (in
    lockstep: each tree-doubling loop runs until the longest trajectory in the chunk ends);
    gradients are forward-mode for up to three parameters (cheaper there), reverse-mode above. A
    galaxy is flagged ``mixed = False`` when any parameter has :math:`\hat R > ` ``r_hat_max``,
    bulk or tail ESS below ``ess_min`` (default ``100·num_chains``), or a divergent transition.

    ``method="laplace-is"``: ``num_draws`` draws :math:`\theta_k \sim q = t_\nu(\hat\theta,
    s^2 H^{-1})` (``ν = df``, ``s = scale``), raw weights :math:`\log w_k = \log p(\theta_k,
    d) - \log q(\theta_k)` (:math:`-\infty` outside the support), Pareto-smoothed and
    normalised (:math:`\sum_k w_k = 1`). A galaxy is flagged ``reliable = False`` when the
    Pareto :math:`\hat k > ` ``k_max`` (Vehtari et al. 2024: above 0.7 the smoothed estimate is
    unreliable). Weighted draws: use :func:`posterior_mean` / :func:`ellipticity_draws`, or the
    ``log_weight`` in ``sample_stats``; unweighted ArviZ summaries of the posterior group are
    summaries of the proposal.

    Args:
        model: a NumPyro model with an observed site ``image`` (e.g.
            :func:`~numpyro_shapes.models.galaxy_model`).
        images: ``(ny, nx)`` or ``(n, ny, nx)`` stamps.
        noise_sigma: pixel noise (as for :func:`~numpyro_shapes.fit.fit_map`).
        method: ``"nuts"`` or ``"laplace-is"``.
        fit: a :class:`~numpyro_shapes.fit.MapFit` of the same stamps to start from (default:
            fitted here with ``fit_kwargs``).
        key: PRNG key (default ``PRNGKey(0)``). Galaxy ``i`` uses ``fold_in(key, i)``: draws do
            not depend on ``batch_size``.
        num_warmup: NUTS warmup (adaptation) transitions per chain.
        num_samples: NUTS draws kept per chain.
        num_chains: NUTS chains per galaxy (>= 2).
        target_accept_prob: NUTS step-size adaptation target.
        max_tree_depth: NUTS maximum tree depth.
        dense_mass: adapt a dense (not diagonal) mass matrix.
        init_scale: spread of the chains' initial points, in units of the Laplace width.
        num_draws: ``laplace-is`` proposal draws per galaxy.
        df: degrees of freedom of the Student-t proposal.
        scale: width of the proposal in units of the Laplace width.
        r_hat_max: NUTS flag threshold on R-hat.
        ess_min: NUTS flag threshold on bulk and tail ESS (default ``100·num_chains``).
        k_max: laplace-is flag threshold on the Pareto k-hat.
        batch_size: galaxies per compiled chunk (default 32; a chunk holds ``batch_size × num_chains``
            NUTS chains, or ``batch_size × num_draws`` laplace-is draws).
        fit_kwargs: extra keyword arguments of the internal ``fit_map`` call.
        mask: per-pixel or per-galaxy boolean masks, as in :func:`~numpyro_shapes.fit.fit_map`
            (``images`` may also be a masked array or ``galsim.Image`` stamps): pixels that do
            not count are left out of the posterior.
        weight: inverse-variance weight maps instead of ``noise_sigma`` (0: a bad pixel).
        data_arg: the model's keyword for its data, as in :func:`~numpyro_shapes.fit.fit_map`
            (``docs/byo_model.md``).
        noise_arg: its keyword for the pixel noise (``None``: it takes none).
        obs_site: the name of its observed site.
        model_kwargs: fixed keyword arguments of ``model``, kept apart from this function's
            options (a model keyword named like one of them goes here).
        **kwargs: more fixed arguments of ``model`` (``flux=``, ``prior=``, ``free=``, ...),
            merged with ``model_kwargs``. An argument marked
            :func:`~numpyro_shapes.fit.per_galaxy` (e.g. ``psf=per_galaxy(stars)``) gives each
            galaxy's sampler its own value.

    Returns:
        ArviZ data (``InferenceData`` on ArviZ 0.2x, ``DataTree`` on
            1.x) with groups ``posterior`` (dims ``chain, draw, galaxy, ...``),
            ``sample_stats`` (NUTS - ``diverging``, ``n_steps``, ``tree_depth``,
            ``acceptance_rate``, ``energy``, ``lp`` (unconstrained, with the Jacobian),
            ``log_density`` (model parameters), ``step_size``; laplace-is - ``log_weight``
            (smoothed, normalised), ``log_weight_raw``, ``log_density``, ``log_proposal``),
            ``log_likelihood`` (``image``, per draw and galaxy), ``observed_data`` (``image``),
            ``diagnostics`` (per galaxy - ``r_hat``, ``ess_bulk``, ``ess_tail``,
            ``n_divergent``, ``mixed``; or ``pareto_k``, ``ess_is``, ``reliable``; and
            ``map_status``), ``map`` (the starting fit) and, for NUTS,
            ``warmup_sample_stats`` (``n_steps`` of every warmup transition).

    Raises:
        ShapesValueError: unknown ``method``, bad settings, a ``fit`` of other stamps.
        ShapesPrecisionError: x64 is off.
    """
    require_x64("posterior.sample")
    if method not in METHODS:
        raise ShapesValueError(f"method must be one of {METHODS}, got {method!r}")
    for name, v in (("num_warmup", num_warmup), ("num_samples", num_samples), ("num_chains", num_chains), ("num_draws", num_draws), ("max_tree_depth", max_tree_depth)):
        if int(v) < (0 if name == "num_warmup" else 1) or int(v) != v:
            raise ShapesValueError(f"{name} must be a positive integer, got {v!r}")
    if method == "nuts" and int(num_chains) < 2:
        raise ShapesValueError(f"num_chains must be >= 2 for R-hat, got {num_chains!r}")
    for name, v in (("df", df), ("scale", scale), ("init_scale", init_scale), ("k_max", k_max)):
        check_positive(name, v)
    if not 0.0 < float(target_accept_prob) < 1.0:
        raise ShapesValueError(f"target_accept_prob must be in (0, 1), got {target_accept_prob!r}")
    key = jax.random.PRNGKey(0) if key is None else key
    model, images, noise_sigma, model_kwargs = prepare(model, images, noise_sigma, mask, weight, _model_kwargs(model_kwargs, kwargs),
                                                       data_arg=data_arg, noise_arg=noise_arg, obs_site=obs_site)

    if fit is None:
        fit = fit_map(model, images, noise_sigma=noise_sigma, **(fit_kwargs or {}), model_kwargs=model_kwargs)
    imgs = jnp.asarray(images, dtype=jnp.float64)
    imgs = imgs[None] if imgs.ndim == 2 else imgs
    n = imgs.shape[0]
    if fit.flat.shape[0] != n:
        raise ShapesShapeError(f"fit has {fit.flat.shape[0]} galaxies but images has {n}")
    sig = fit.noise_sigma
    given_kwargs = model_kwargs
    model, model_kwargs, rows = _per_galaxy_model(model, model_kwargs, n)
    flat = _flat_model(model, model_kwargs, imgs[0], _noise_row(sig, rows, 0))
    if flat.flat_names != tuple(fit.spec.flat_names):
        raise ShapesValueError(f"fit parameters {fit.spec.flat_names} do not match the model's {flat.flat_names}")
    if method == "nuts":
        settings = dict(
            num_warmup=int(num_warmup), num_samples=int(num_samples), num_chains=int(num_chains),
            target_accept_prob=float(target_accept_prob), max_tree_depth=int(max_tree_depth), dense_mass=bool(dense_mass),
            init_scale=float(init_scale), forward_mode=int(fit.flat.shape[1]) <= 3,
        )
    else:
        settings = dict(num_draws=int(num_draws), df=float(df), scale=float(scale))
    run = _sampler(method, model, model_kwargs, settings, flat)
    bs = 32 if batch_size is None else int(batch_size)
    # Chunks run from default_threads() threads, as fit_map's do (docs/posterior.md). On jaxlib
    # 0.10/0.11 the sampler's batched LAPACK calls are chained inside its program
    # (_xla.serialise_lapack), so the threads' programs cannot deadlock the CPU runtime's pool.
    def chunk(im, s, t, h, index, *r):  # the noise carries the per-galaxy arguments' rows (_per_galaxy_model)
        return run(im, (s, r) if rows else s, t, h, index, key)

    out = map_chunks(chunk, (imgs, sig, fit.flat, fit.hessian, jnp.arange(n), *rows), bs, threads=default_threads())
    out = {k: np.asarray(v) for k, v in out.items()}
    return _assemble(method, flat, fit, out, r_hat_max=r_hat_max, ess_min=ess_min, k_max=k_max, num_chains=int(num_chains),
                     model_kwargs=given_kwargs, images=np.asarray(imgs))


#: Models with per-galaxy arguments (:func:`_per_galaxy_model`), one object per (model, layout):
#: the samplers' cache keys hold the model by identity, so a repeated call reuses its program.
_ROW_MODELS: dict = {}


class _RowModel:
    """``model`` whose per-galaxy arguments travel with the noise: called with
    ``noise_sigma=(sigma, rows)`` (``rows``: the leaves of one galaxy's values, ``tree`` their
    structure), it is ``model(noise_sigma=sigma, **kwargs, **unflatten(tree, rows))``. Every
    sampler here already takes one noise per galaxy, batched with its image, so the rows are
    batched and chunked with the images without a new argument anywhere."""

    def __init__(self, model, tree):
        self.model, self.tree = model, tree

    def __call__(self, image=None, *, noise_sigma, **kwargs):
        sigma, rows = noise_sigma
        return self.model(image=image, noise_sigma=sigma, **kwargs, **jax.tree_util.tree_unflatten(self.tree, list(rows)))


def _per_galaxy_model(model, model_kwargs: dict, n: int):
    """``(model, shared_kwargs, rows)``: with :func:`~numpyro_shapes.fit.per_galaxy` arguments, the
    :class:`_RowModel` of ``model`` and the leaves of their values (galaxy axis first); without,
    ``(model, model_kwargs, ())``."""
    shared, per = split_per_galaxy(model_kwargs)
    if not per:
        return model, model_kwargs, ()
    check_per_galaxy(model_kwargs, n)
    rows, tree = per_galaxy_leaves(model_kwargs)
    key = (_Ref(model), str(tree))
    if key not in _ROW_MODELS:
        if len(_ROW_MODELS) >= _MAX_RUNNERS:
            _ROW_MODELS.pop(next(iter(_ROW_MODELS)))
        _ROW_MODELS[key] = _RowModel(model, tree)
    return _ROW_MODELS[key], shared, tuple(jnp.asarray(r) for r in rows)


def _noise_row(sig, rows: tuple, i: int):
    """Galaxy ``i``'s noise as the (row) model takes it."""
    return (sig[i], tuple(r[i] for r in rows)) if rows else sig[i]


#: Compiled samplers by (method, model, arguments, settings); the oldest goes when
#: :data:`_MAX_RUNNERS` are held. The key holds the model itself (``fit.runners._Ref``: by
#: identity, a strong reference), so no new model can take a dropped one's ``id`` and its program.
_RUNNERS: dict = {}
_MAX_RUNNERS = 16


def _sampler(method: str, model, kwargs: dict, settings: dict, flat: _Flat):
    """The jitted sampler over a chunk of galaxies, cached on the model, its arguments and the
    settings (so repeated calls and every chunk of a catalogue share one compilation)."""
    cache_key = (method, _Ref(model), _freeze(kwargs), _freeze(settings))
    if cache_key not in _RUNNERS:
        lp_fn = _log_density_fn(model, kwargs, flat)
        both_fn = _log_density_fn(model, kwargs, flat, with_likelihood=True)
        if method == "nuts":
            chunk = partial(_nuts_chunk, flat=flat, lp_fn=lp_fn, both_fn=both_fn, gen=_potential_gen(model, kwargs, flat),
                            **settings)
        else:
            one = partial(_laplace_is_one, both_fn=both_fn, **settings)

            def per_galaxy(image, sigma, t_map, h_map, index, key):
                return one(image, sigma, t_map, h_map, jax.random.fold_in(key, index))

            chunk = jax.vmap(per_galaxy, in_axes=(0, 0, 0, 0, 0, None))
        if len(_RUNNERS) >= _MAX_RUNNERS:
            _RUNNERS.pop(next(iter(_RUNNERS)))
        _RUNNERS[cache_key] = jit(chunk, store_key=_stable_key(("posterior",) + cache_key))
    return _RUNNERS[cache_key]


def _assemble(method, flat, fit, out, *, r_hat_max, ess_min, k_max, num_chains, model_kwargs, images):
    import xarray as xr

    names = list(flat.flat_names)
    attrs = {"method": method, "sites": list(flat.names), "param_names": names}
    if "e_fixed" in model_kwargs:
        attrs["e_fixed"] = [float(x) for x in np.asarray(model_kwargs["e_fixed"], dtype=float)]
    gal = {"galaxy": np.arange(fit.flat.shape[0])}
    if method == "nuts":
        t = np.moveaxis(out["t"], 0, 2)  # (galaxy, chain, draw, k) -> (chain, draw, galaxy, k)
        loglik = np.moveaxis(out["log_likelihood"], 0, 2)
        stats = {}
        for k in ("diverging", "n_steps", "acceptance_rate", "energy", "lp", "log_density"):
            stats[k] = (("chain", "draw", "galaxy"), np.moveaxis(out[k], 0, 2))
        stats["tree_depth"] = (("chain", "draw", "galaxy"), np.floor(np.log2(np.moveaxis(out["n_steps"], 0, 2) + 1)).astype(int))
        stats["step_size"] = (("chain", "galaxy"), out["step_size"].T)
        warm = {"n_steps": (("chain", "draw", "galaxy"), np.moveaxis(out["warmup_n_steps"], 0, 2))}
        r, bulk, tail = _rhat_ess(t, names)
        n_div = np.sum(out["diverging"], axis=(1, 2))
        emin = 100.0 * num_chains if ess_min is None else float(ess_min)
        with np.errstate(invalid="ignore"):
            mixed = (np.max(r, -1) <= r_hat_max) & (np.min(bulk, -1) >= emin) & (np.min(tail, -1) >= emin) & (n_div == 0)
        diag = {
            "r_hat": (("galaxy", "param"), r), "ess_bulk": (("galaxy", "param"), bulk), "ess_tail": (("galaxy", "param"), tail),
            "n_divergent": (("galaxy",), n_div), "mixed": (("galaxy",), mixed),
        }
        attrs.update(r_hat_max=float(r_hat_max), ess_min=emin)
    else:
        warm = None
        t = out["t"][None]  # (1, galaxy, draw, k)
        t = np.moveaxis(t, 1, 2)  # (chain=1, draw, galaxy, k)
        loglik = out["log_likelihood"].T[None]
        lw, khat = _psis(out["log_weight_raw"])
        ess = 1.0 / np.sum(np.exp(2 * lw), axis=-1)
        stats = {
            "log_weight": (("chain", "draw", "galaxy"), lw.T[None]),
            "log_weight_raw": (("chain", "draw", "galaxy"), out["log_weight_raw"].T[None]),
            "log_density": (("chain", "draw", "galaxy"), out["log_density"].T[None]),
            "log_proposal": (("chain", "draw", "galaxy"), out["log_proposal"].T[None]),
        }
        diag = {"pareto_k": (("galaxy",), khat), "ess_is": (("galaxy",), ess), "reliable": (("galaxy",), np.asarray(khat <= k_max))}
        attrs.update(k_max=float(k_max), weighted=1)
    diag["map_status"] = (("galaxy",), np.asarray(fit.status))
    post = _posterior_dataset(flat, t, attrs)
    ss = xr.Dataset(stats, coords={"chain": post.chain, "draw": post.draw, **gal}, attrs=attrs)
    dg = xr.Dataset(diag, coords={**gal, "param": names}, attrs=attrs)
    dg["map_status"].attrs["flag_meanings"] = " ".join(s.name for s in FitStatus)
    # ArviZ's schema: the data in observed_data, log p(d_g | θ) per draw and galaxy in
    # log_likelihood (galaxy as the observation dimension: az.loo / az.waic over galaxies)
    ny, nx = images.shape[-2:]
    obs = xr.Dataset({"image": (("galaxy", "y", "x"), images)}, coords={**gal, "y": np.arange(ny), "x": np.arange(nx)})
    ll = xr.Dataset({"image": (("chain", "draw", "galaxy"), loglik)}, coords={"chain": post.chain, "draw": post.draw, **gal})
    groups = {"posterior": post, "sample_stats": ss, "log_likelihood": ll, "observed_data": obs, "diagnostics": dg,
              "map": fit.to_dataset()}
    if warm is not None:
        groups["warmup_sample_stats"] = xr.Dataset(warm, coords={"chain": post.chain, "draw": np.arange(warm["n_steps"][1].shape[1]), **gal})
    return to_arviz(groups)


# --------------------------------------------------------------------------------------
# draws with their weights
# --------------------------------------------------------------------------------------


def draws(idata: Any) -> tuple[np.ndarray, np.ndarray, list]:
    """All parameters' draws with their normalised log weights.

    Returns:
        ``(t, log_w, names)``: ``t`` ``(n_gal, K, k)`` draws in the flat parameter order
        ``names`` (chains concatenated into ``K``), ``log_w`` ``(n_gal, K)`` with
        ``logsumexp(log_w, -1) = 0`` (``-log K`` for every NUTS draw).
    """
    post = _group(idata, "posterior")
    sites = list(post.attrs["sites"])
    parts = []
    for s in sites:
        a = np.asarray(post[s].values)  # (chain, draw, galaxy, ...)
        a = a.reshape(a.shape[:3] + (-1,))
        parts.append(a)
    t = np.concatenate(parts, -1)
    c, d, g, k = t.shape
    t = np.moveaxis(t, 2, 0).reshape(g, c * d, k)
    ss = _group(idata, "sample_stats")
    if "log_weight" in ss:
        lw = np.moveaxis(np.asarray(ss["log_weight"].values), 2, 0).reshape(g, c * d)
    else:
        lw = np.full((g, c * d), -math.log(c * d))
    return t, lw, list(post.attrs["param_names"])


def ellipticity_draws(idata: Any) -> tuple[np.ndarray, np.ndarray]:
    """Ellipticity draws ``(n_gal, K, 2)`` and normalised log weights ``(n_gal, K)``.

    For a one-component model (site ``e1`` or ``e2``) the fixed component comes from the
    model's ``e_fixed`` (recorded in the posterior's attributes; default 0). This is what
    :func:`~numpyro_shapes.hierarchical.shear_posterior` reweights.
    """
    t, lw, names = draws(idata)
    post = _group(idata, "posterior")
    if "e[0]" in names:
        i = names.index("e[0]")
        return t[..., i : i + 2], lw
    fixed = np.asarray(post.attrs.get("e_fixed", (0.0, 0.0)), dtype=float)
    for comp, name in enumerate(("e1", "e2")):
        if name in names:
            e = np.broadcast_to(fixed, t.shape[:2] + (2,)).copy()
            e[..., comp] = t[..., names.index(name)]
            return e, lw
    raise ShapesValueError(f"the posterior has no ellipticity site (sites: {post.attrs['sites']})")


def posterior_mean(idata: Any) -> np.ndarray:
    """Weighted posterior mean ``(n_gal, k)`` in the flat parameter order."""
    t, lw, _ = draws(idata)
    return np.einsum("gk,gkj->gj", np.exp(lw), t)


def _weighted_cov(t, lw):
    w = np.exp(lw)
    mu = np.einsum("gk,gkj->gj", w, t)
    d = t - mu[:, None, :]
    return mu, np.einsum("gk,gki,gkj->gij", w, d, d)


# --------------------------------------------------------------------------------------
# consistency checks
# --------------------------------------------------------------------------------------


class Consistency(NamedTuple):
    """Result of :func:`check_consistency`.

    Attributes:
        table: ``pandas.DataFrame``, one row per check: ``check``, ``value`` (the number behind
            it), ``threshold``, ``passed``, ``n_failed`` (galaxies failing it), ``detail``.
        per_galaxy: ``xarray.Dataset`` with the per-galaxy numbers behind the table.
    """

    table: Any
    per_galaxy: Any


def _refine(lp_fn, t0, image, sigma, steps: int = 30):
    """Newton ascent of the log density from ``t0`` (step halving on failure)."""

    def body(t, _):
        f0, g, h = value_grad_hessian(lambda z: lp_fn(z, image, sigma), t)
        ev, V = jnp.linalg.eigh(0.5 * (h + h.T))
        step = -V @ ((V.T @ g) / -jnp.abs(ev))  # saddle-free Newton: ascent direction

        def try_(carry, _):
            a, best = carry
            tn = t + a * step
            fn = lp_fn(tn, image, sigma)
            ok = jnp.isfinite(fn) & (fn >= f0)
            best = jnp.where(ok & jnp.all(best == t), tn, best)
            return (a * 0.5, best), None

        (_, tb), _ = lax.scan(try_, (1.0, t), None, length=12)
        return tb, None

    t, _ = lax.scan(body, t0, None, length=steps)
    return t


def check_consistency(
    idata: Any,
    model: Callable,
    images: jax.Array,
    *,
    fit: MapFit | None = None,
    truth: jax.Array | None = None,
    corrected: Any = None,
    mode_tol: float = 1e-4,
    cov_rtol: float = 0.2,
    batch_size: int = 256,
    **model_kwargs: Any,
) -> Consistency:
    r"""The MAP and the posterior side by side, per galaxy and over a population.

    Checks (each a row of the table):

    Galaxies whose MAP did not converge are left out of the per-galaxy checks, and those whose
    posterior is not trusted (NUTS: not ``mixed``; laplace-is: not ``reliable``) out of the
    moment-based ones (covariance, population); both are counted in the ``detail`` column. A
    check with no galaxy left to test does not pass.

    * ``mode``: the best draw (largest :math:`\log p(\theta \mid d)` in the model's parameters)
      refined by Newton ascent lands on the MAP: :math:`\max_j |\theta^{ref}_j -
      \hat\theta_j| / \sigma_j \le` ``mode_tol`` (``σ_j`` the posterior sd), and no draw has a
      higher log density than the MAP (a draw above it means the optimiser missed the global
      mode).
    * ``laplace_cov``: the posterior variances agree with the Laplace ones
      (:math:`\mathrm{diag}\,H^{-1}`): :math:`|\mathrm{Var}_j / (H^{-1})_{jj} - 1| \le`
      ``cov_rtol`` plus three Monte Carlo standard errors
      (:math:`\sqrt{2/\mathrm{ESS}}`, Gaussian), and the same for the correlation.
    * with ``truth`` ``(n, k)``: bias and mean-squared error (each with its standard error) of
      the MAP, the corrected MAP (``corrected``: a :class:`~numpyro_shapes.bias.Corrected`,
      default ``bias.correct(fit, order=1)``) and the posterior mean, per parameter, and
      which estimator has the smallest MSE.

    Args:
        idata: output of :func:`sample`.
        model: the model ``idata`` was drawn for.
        images: the stamps ``idata`` was drawn for.
        fit: the :class:`~numpyro_shapes.fit.MapFit` the sampler started from (its noise and,
            for the population rows, its bias terms).
        truth: true parameters ``(n, k)`` in the flat order, for the population rows.
        corrected: corrected MAP estimates (default: first-order correction of ``fit``).
        mode_tol: threshold of the ``mode`` check (posterior-sd units).
        cov_rtol: relative tolerance of the ``laplace_cov`` check.
        batch_size: galaxies per compiled chunk for the refinement.
        **model_kwargs: the model's fixed arguments, as given to :func:`sample`.

    Returns:
        :class:`Consistency` (``table``: pandas DataFrame; ``per_galaxy``: xarray Dataset).
    """
    import pandas as pd
    import xarray as xr

    require_x64("posterior.check_consistency")
    t, lw, names = draws(idata)
    n, _, k = t.shape
    mp = _group(idata, "map")
    t_map = np.asarray(mp["estimate"].values)
    h_map = np.asarray(mp["hessian"].values)
    status = np.asarray(mp["status"].values)
    if list(mp["param"].values) != names:
        raise ShapesValueError("idata's map and posterior groups have different parameters")
    imgs = jnp.asarray(images, dtype=jnp.float64)
    imgs = imgs[None] if imgs.ndim == 2 else imgs
    if imgs.shape[0] != n:
        raise ShapesShapeError(f"images has {imgs.shape[0]} stamps but idata has {n} galaxies")
    sig = jnp.asarray(fit.noise_sigma) if fit is not None else None
    if sig is None:
        raise ShapesValueError("check_consistency needs fit= (the MapFit the sampler started from, for its noise and bias terms)")
    row_model, shared, per_rows = _per_galaxy_model(model, model_kwargs, n)
    flat = _flat_model(row_model, shared, imgs[0], _noise_row(sig, per_rows, 0))
    lp_fn = _log_density_fn(row_model, shared, flat)
    dg = _group(idata, "diagnostics")
    trusted = np.asarray(dg["mixed"].values if "mixed" in dg else dg["reliable"].values, dtype=bool)
    converged = status == FitStatus.CONVERGED
    ok = converged & trusted
    skipped = f"{int((~converged).sum())} unconverged MAPs and {int((converged & ~trusted).sum())} untrusted posteriors (not mixed / k-hat > k_max) excluded"
    rows, per = [], {}

    # --- mode -------------------------------------------------------------------------
    ss = _group(idata, "sample_stats")
    lpd = np.moveaxis(np.asarray(ss["log_density"].values), 2, 0).reshape(n, -1)
    best = t[np.arange(n), np.argmax(np.where(np.isfinite(lpd), lpd, -np.inf), -1)]
    refine = jax.vmap(lambda t0, im, s, *r: _refine(lp_fn, t0, im, (s, r) if per_rows else s))
    refined = np.asarray(map_chunks(jit(refine), (jnp.asarray(best), imgs, sig, *per_rows), batch_size))
    mu, cov = _weighted_cov(t, lw)
    sd = np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 1e-300))
    dist = np.max(np.abs(refined - t_map) / sd, -1)
    lp_map = np.asarray(mp["log_density"].values)
    excess = np.nanmax(lpd, -1) - lp_map
    mode_ok = (dist <= mode_tol) & (excess <= 1e-9 * np.maximum(1.0, np.abs(lp_map)))
    per.update(mode_distance=(("galaxy",), dist), best_draw_excess=(("galaxy",), excess), mode_ok=(("galaxy",), mode_ok))
    c = converged
    rows.append(dict(check="mode", value=float(np.max(dist[c])) if c.any() else np.nan, threshold=mode_tol, passed=bool(c.any() and np.all(mode_ok[c])), n_failed=int(np.sum(~mode_ok[c])), detail=f"max over {int(c.sum())} converged MAPs of |refined best draw - MAP|/sd; {int((~c).sum())} unconverged excluded"))

    # --- Laplace covariance -------------------------------------------------------------
    lap = np.linalg.inv(h_map)
    lap_var = np.diagonal(lap, axis1=1, axis2=2)
    ess = 1.0 / np.sum(np.exp(2 * lw), -1)
    if "ess_bulk" in dg:
        ess = np.minimum(ess, np.min(np.asarray(dg["ess_bulk"].values), -1))
    ratio = np.diagonal(cov, axis1=1, axis2=2) / lap_var
    allowed = cov_rtol + 3.0 * np.sqrt(2.0 / np.maximum(ess, 1.0))
    cov_ok = np.all(np.abs(ratio - 1.0) <= allowed[:, None], -1)
    if k > 1:
        corr_post = cov / (sd[:, :, None] * sd[:, None, :])
        corr_lap = lap / np.sqrt(lap_var[:, :, None] * lap_var[:, None, :])
        dcorr = np.max(np.abs(corr_post - corr_lap), axis=(1, 2))
        cov_ok &= dcorr <= allowed
        per["correlation_difference"] = (("galaxy",), dcorr)
    per.update(variance_ratio=(("galaxy", "param"), ratio), laplace_cov_ok=(("galaxy",), cov_ok))
    worst = np.max(np.abs(ratio[ok] - 1.0)) if ok.any() else np.nan
    rows.append(dict(check="laplace_cov", value=float(worst), threshold=cov_rtol, passed=bool(ok.any() and np.all(cov_ok[ok])), n_failed=int(np.sum(~cov_ok[ok])), detail=f"max |Var_post/Var_Laplace - 1| (allowed: threshold + 3 MC s.e. per galaxy); {skipped}"))

    # --- population: bias and MSE against the truth ---------------------------------------
    if truth is not None:
        truth = np.asarray(truth, dtype=float).reshape(n, -1)
        if truth.shape[1] != k:
            raise ShapesShapeError(f"truth must be (n, {k}) in the order {names}, got {truth.shape}")
        if corrected is None:
            from .bias import correct

            corrected = correct(fit, order=1)
        est = {"map": t_map, "corrected_map": np.asarray(corrected.estimate if hasattr(corrected, "estimate") else corrected), "posterior_mean": mu}
        use = ok & np.all(np.isfinite(est["corrected_map"]), -1)
        for name, v in est.items():
            err = v[use] - truth[use]
            m = use.sum()
            for j, p in enumerate(names):
                b, sb = _mean_and_se(err[:, j])
                sq, s_sq = _mean_and_se(err[:, j] ** 2)
                rows.append(dict(check=f"bias[{p}] {name}", value=b, threshold=sb, passed=bool(abs(b) <= 3 * sb), n_failed=0, detail=f"mean error over {m} galaxies; threshold = its s.e. (NaN for fewer than 2); passed = within 3 s.e. of 0"))
                rows.append(dict(check=f"mse[{p}] {name}", value=sq, threshold=s_sq, passed=True, n_failed=0, detail="mean squared error; threshold = its s.e."))
        for j, p in enumerate(names):
            mses = {name: _mean_and_se((v[use, j] - truth[use, j]) ** 2)[0] for name, v in est.items()}
            bestname = min(mses, key=mses.get)
            d, sd_d = _mean_and_se((est["corrected_map"][use, j] - truth[use, j]) ** 2 - (mu[use, j] - truth[use, j]) ** 2)
            rows.append(dict(check=f"smallest_mse[{p}]", value=d, threshold=sd_d, passed=True, n_failed=0, detail=f"{bestname}; value = MSE(corrected MAP) - MSE(posterior mean) (paired), threshold = its s.e."))
    table = pd.DataFrame(rows, columns=["check", "value", "threshold", "passed", "n_failed", "detail"])
    per_galaxy = xr.Dataset(per, coords={"galaxy": np.arange(n), "param": names})
    return Consistency(table, per_galaxy)


# --------------------------------------------------------------------------------------
# simulation-based calibration
# --------------------------------------------------------------------------------------


class SBCResult(NamedTuple):
    """Result of :func:`sbc`.

    Attributes:
        ranks: ``(n_stamps, k)`` rank of each true parameter among ``n_rank_draws`` posterior
            draws (``0 … n_rank_draws``).
        n_rank_draws: draws each rank is taken among.
        chi2: ``(k,)`` Pearson χ² of the rank histogram (``bins`` equal bins) per parameter.
        dof: degrees of freedom (``bins - 1``).
        p_value: ``(k,)`` χ² survival probability.
        truth: ``(n_stamps, k)`` the parameters drawn from the prior.
        names: flat parameter names.
        idata: the posterior of the simulated stamps.
    """

    ranks: np.ndarray
    n_rank_draws: int
    chi2: np.ndarray
    dof: int
    p_value: np.ndarray
    truth: np.ndarray
    names: list
    idata: Any


def chi2_uniformity(ranks: np.ndarray, n_rank_draws: int, bins: int = 10) -> tuple[np.ndarray, int, np.ndarray]:
    r"""Pearson χ² test that integer ranks in ``0 … L`` are uniform.

    The ``L + 1`` rank values are split into ``bins`` groups of as equal size as possible;
    :math:`\chi^2 = \sum_b (O_b - E_b)^2 / E_b` with :math:`E_b = n\,|b| / (L + 1)`, ``bins - 1``
    degrees of freedom, p-value :math:`Q(\tfrac{\mathrm{dof}}{2}, \tfrac{\chi^2}{2})`.

    Returns:
        ``(chi2 (k,), dof, p_value (k,))``.
    """
    ranks = np.asarray(ranks).reshape(np.shape(ranks)[0], -1)
    n = ranks.shape[0]
    edges = np.linspace(0, n_rank_draws + 1, bins + 1).round().astype(int)
    size = np.diff(edges)
    b = np.searchsorted(edges, ranks, side="right") - 1
    obs = np.stack([np.bincount(b[:, j], minlength=bins)[:bins] for j in range(ranks.shape[1])], 1)
    exp = n * size[:, None] / (n_rank_draws + 1)
    chi2 = np.sum((obs - exp) ** 2 / exp, 0)
    dof = bins - 1
    p = np.asarray(jax.scipy.special.gammaincc(dof / 2.0, jnp.asarray(chi2) / 2.0))
    return chi2, dof, p


def sbc(
    model: Callable,
    key: jax.Array,
    *,
    n_stamps: int,
    noise_sigma: jax.Array,
    shape: tuple[int, int] = (10, 10),
    method: str = "nuts",
    n_rank_draws: int = 99,
    bins: int = 10,
    **kwargs: Any,
) -> SBCResult:
    r"""Simulation-based calibration of :func:`sample` (Talts et al. 2018).

    For ``s = 1 … n_stamps``: :math:`\theta_s \sim p(\theta)` (the model's own priors, so every
    latent site must have a proper prior), :math:`d_s \sim p(d \mid \theta_s)` (the model run
    with ``image=None``), posterior draws of :math:`\theta \mid d_s`, and the rank of each
    component of :math:`\theta_s` among ``n_rank_draws`` of them: NUTS draws thinned evenly
    over the chains (so they are close to independent), laplace-is draws resampled with their
    weights. If the posterior is right, every rank is uniform on ``0 … n_rank_draws``; the
    χ² of the rank histograms (:func:`chi2_uniformity`) tests it.

    Args:
        model: the NumPyro model (``image=None`` simulates).
        key: PRNG key.
        n_stamps: simulated stamps.
        noise_sigma: pixel noise.
        shape: stamp shape.
        method: ``"nuts"`` or ``"laplace-is"``.
        n_rank_draws: posterior draws each rank is taken among.
        bins: histogram bins of the χ² test.
        **kwargs: model keyword arguments and :func:`sample` settings (``num_samples=``, ...).

    Returns:
        :class:`SBCResult`.
    """
    import inspect

    require_x64("posterior.sbc")
    refuse_per_galaxy(kwargs, "posterior.sbc")  # it simulates its own galaxies
    if int(n_stamps) < bins:
        raise ShapesValueError(f"n_stamps must be >= bins ({bins}), got {n_stamps!r}")
    sample_args = set(inspect.signature(sample).parameters) - {"model", "images", "noise_sigma", "model_kwargs"}
    skw = {k: kwargs.pop(k) for k in list(kwargs) if k in sample_args}
    k_prior, k_post, k_rank = jax.random.split(key, 3)

    def simulate(kk):
        tr = handlers.trace(handlers.seed(model, kk)).get_trace(image=None, noise_sigma=noise_sigma, shape=shape, **kwargs)
        return {k: v["value"] for k, v in tr.items() if v["type"] == "sample" and not v.get("is_observed", False)}

    sims = jax.vmap(simulate)(jax.random.split(k_prior, int(n_stamps)))
    images = sims.pop("image")
    idata = sample(model, images, noise_sigma=noise_sigma, method=method, key=k_post, **skw, **kwargs)
    t, lw, names = draws(idata)
    sites = list(_group(idata, "posterior").attrs["sites"])
    truth = np.concatenate([np.asarray(sims[s]).reshape(int(n_stamps), -1) for s in sites], -1)
    L = int(n_rank_draws)
    if method == "nuts":
        K = t.shape[1]
        if K < L:
            raise ShapesValueError(f"n_rank_draws={L} exceeds the {K} draws per galaxy")
        pick = np.linspace(0, K - 1, L).round().astype(int)
        sub = t[:, pick]
    else:
        keys = jax.random.split(k_rank, int(n_stamps))
        pick = np.asarray(jax.vmap(lambda kk, l: jax.random.categorical(kk, l, shape=(L,)))(keys, jnp.asarray(lw)))
        sub = np.take_along_axis(t, pick[:, :, None], 1)
    ranks = np.sum(sub < truth[:, None, :], axis=1)
    chi2, dof, p = chi2_uniformity(ranks, L, bins)
    return SBCResult(ranks, L, chi2, dof, p, truth, names, idata)
