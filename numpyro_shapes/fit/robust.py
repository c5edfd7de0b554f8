r"""The robust path of :func:`~numpyro_shapes.fit.fit_map` (``method="robust"``), for any model.

Per galaxy: the log density at every candidate (the adaptive-moments estimate, the round galaxy
and a polar grid of ellipticities), BFGS (``numpyro.optim.Minimize``) from the best
``n_starts`` of them, Newton polish of each end point on the exact Hessian with a backtracking
line search, the diagnosis (:func:`~numpyro_shapes.fit.status._status`), and the pick of the
best end point with a probe of the density near ``|e| = 1`` (a supremum on the edge is flagged,
not reported as a local mode).
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from numpyro.optim import Minimize

from .._autodiff import value_grad_hessian
from ..errors import ShapesValueError
from .problem import _candidates, _flat_inverse, _problem, gaussian_observation
from .results import ELLIPTICITY_SITES, FitStatus, GalaxyFit
from .status import Information, _information, _status


class RobustSettings(NamedTuple):
    """The static settings of the robust path (:func:`~numpyro_shapes.fit.fit_map`'s arguments
    of the same names; ``key`` seeds the median initialisation of non-ellipticity sites)."""

    key: jax.Array
    radii: tuple[float, ...]
    n_angles: int
    n_starts: int
    maxiter: int
    gtol: float
    newton_steps: int
    tol: float
    boundary: float
    edge_radii: tuple[float, ...]


class Starts(NamedTuple):
    """Stage 1's output for one galaxy (:func:`_fit_starts`)."""

    x0: jax.Array  # (n_starts, k) the best candidates, in the unconstrained space
    f_scale: jax.Array  # the objective's scale for BFGS, max(1, |f|) at the best candidate
    order: jax.Array  # (n_starts,) int32: each start's index among the candidates


class StartEnd(NamedTuple):
    """Stage 2's output for one start (:func:`_fit_from_start`): the polished end point and its diagnosis."""

    x: jax.Array  # (k,) the end point in the unconstrained space
    n_iter: jax.Array  # Newton polishing steps that moved the point
    flat: jax.Array  # (k,) the end point in the model's parameters, flattened
    log_density: jax.Array
    grad_norm: jax.Array
    decrement: jax.Array
    hessian: jax.Array  # (k, k) -∇²_θ log p
    status: jax.Array


def _fit_starts(image, noise_sigma, *, model, kwargs, opts: RobustSettings) -> Starts:
    """Stage 1 of the robust fit: evaluate every candidate, keep the best ``n_starts``.

    Returns the starts in the unconstrained space, the objective scale for BFGS and the
    candidate ranking."""
    pb = _problem(image, noise_sigma, model, kwargs, opts.key)
    cands = _candidates(pb.sites, image, opts.radii, opts.n_angles, float(kwargs.get("pixel_scale", 1.0)))
    # every candidate mapped to the unconstrained space in one call per site
    x_all = _flat_inverse(pb.transforms, pb.names, {k: jnp.stack([c[k] for c in cands]) for k in pb.names})
    f_all = jax.vmap(pb.f)(x_all)
    order = jnp.argsort(jnp.where(jnp.isfinite(f_all), f_all, jnp.inf))
    x0s = x_all[order[: min(opts.n_starts, x_all.shape[0])]]
    # BFGS starts with a unit inverse Hessian: scale f (which grows as 1/sigma^2) to O(1).
    f_best = f_all[order[0]]
    f_scale = jnp.where(jnp.isfinite(f_best), jnp.maximum(1.0, jnp.abs(f_best)), 1.0)
    return Starts(x0s, f_scale, order[: x0s.shape[0]].astype(jnp.int32))


def _fit_from_start(image, noise_sigma, x0, f_scale, *, model, kwargs, opts: RobustSettings) -> StartEnd:
    """Stage 2 of the robust fit, for one start: NumPyro BFGS, then Newton polish and diagnosis."""
    pb = _problem(image, noise_sigma, model, kwargs, opts.key)
    f, constrain = pb.f, pb.constrain
    f_scale = jax.lax.stop_gradient(f_scale)

    # BFGS only has to reach the basin of the mode; the Newton polish below gives the
    # precision (and Minimize's own success flag is not exposed anyway).
    opt = Minimize(method="BFGS", options={"maxiter": opts.maxiter, "gtol": opts.gtol})
    state = opt.init(x0)
    (_, _), state = opt.eval_and_update(lambda x: (f(x) / f_scale, None), state)
    x = opt.get_params(state)

    # Newton polish of the BFGS end point on the exact Hessian, backtracking line search.
    alphas = 2.0 ** -jnp.arange(12.0)

    def newton(carry, _):
        x, n_used = carry
        f_x, g, h = value_grad_hessian(f, x)
        evals, evecs = jnp.linalg.eigh(0.5 * (h + h.T))
        # Saddle-free Newton: |eigenvalues| (floored) keep the step a descent direction
        # where the Hessian is indefinite; at a proper minimum it is the Newton step.
        curv = jnp.maximum(jnp.abs(evals), 1e-6 * jnp.max(jnp.abs(evals)))
        step = -evecs @ ((evecs.T @ g) / curv)
        trial = x[None, :] + alphas[:, None] * step[None, :]
        ft = jax.vmap(f)(trial)
        j = jnp.argmin(ft)
        ok = jnp.all(jnp.isfinite(step))
        better = jnp.isfinite(ft[j]) & (ft[j] <= f_x) & ok
        # In the quadratic region f cannot resolve the decrease any more (it is below
        # rounding): take the full Newton step.
        quadratic = ok & (-(g @ step) < 1e-8) & jnp.isfinite(ft[0]) & (jnp.min(evals) > 0)
        new = jnp.where(quadratic, trial[0], jnp.where(better, trial[j], x))
        return (new, n_used + jnp.any(new != x).astype(jnp.int32)), None

    (x, n_iter), _ = jax.lax.scan(newton, (x, jnp.int32(0)), None, length=opts.newton_steps)
    theta = constrain(x)
    theta_flat, _ = ravel_pytree(theta)
    lp, g, h = value_grad_hessian(pb.logp_flat, theta_flat)
    h = -0.5 * (h + h.T)
    diag = _status(theta, pb.names, lp, g, h, opts.tol, opts.boundary)
    return StartEnd(x, n_iter, theta_flat, lp, diag.grad_norm, diag.decrement, h, diag.status)


def _fit_pick(image, noise_sigma, ends: StartEnd, order, *, model, kwargs, opts: RobustSettings) -> GalaxyFit:
    """Stage 3 of the robust fit: the best end point over the starts, and the edge probe."""
    pb = _problem(image, noise_sigma, model, kwargs, opts.key)
    names, transforms, f = pb.names, pb.transforms, pb.f
    lps, statuses = ends.log_density, ends.status
    # The winner: the highest log density (the global mode, even when it is a boundary
    # point: then the galaxy is flagged rather than given a lower local mode); among end
    # points of equal density (the same mode from two starts) a converged one.
    score = jnp.where(jnp.isfinite(lps), lps, -jnp.inf) + 1e-9 * (statuses == FitStatus.CONVERGED)
    w = jnp.argmax(score)
    theta = pb.constrain(ends.x[w])
    status = statuses[w]
    # Edge probe: if the density near |e| = 1 beats the interior mode, the global supremum is
    # on the boundary (a needle-like ML fit): flag it instead of reporting a local mode.
    e_names = [k for k in names if k in ELLIPTICITY_SITES]
    if e_names:
        name = e_names[0]
        if name == "e":
            t = 2 * np.pi * np.arange(16) / 16
            probes = [jnp.array([r * np.cos(a), r * np.sin(a)]) for r in opts.edge_radii for a in t]
        else:
            probes = [jnp.asarray(sg * r) for r in opts.edge_radii for sg in (-1.0, 1.0)]
        if probes:
            m = len(probes)
            stacked = {k: jnp.broadcast_to(theta[k], (m,) + jnp.shape(theta[k])) for k in names}
            stacked[name] = jnp.stack(probes).astype(jnp.result_type(theta[name]))
            x_edge = _flat_inverse(transforms, names, stacked)
            lp_edge = -jax.vmap(f)(x_edge)
            beaten = jnp.nanmax(jnp.where(jnp.isfinite(lp_edge), lp_edge, -jnp.inf)) > lps[w] + 1e-9
            status = jnp.where((status == FitStatus.CONVERGED) & beaten, FitStatus.ON_BOUNDARY, status).astype(jnp.int32)
    info = _information_at(ends.flat[w], pb, image, noise_sigma, model, kwargs)
    return GalaxyFit(theta, ends.flat[w], lps[w], ends.grad_norm[w], ends.decrement[w], ends.hessian[w], ends.n_iter[w], order[w],
                     status, info.s2n, info.fisher)


def _information_at(theta_flat, pb, image, noise_sigma, model, kwargs) -> Information:
    """S/N and Fisher information at the mode (:func:`~numpyro_shapes.fit.status._information`)
    from the model's Gaussian observation site; NaN for any other observation."""
    kw = dict(image=image, noise_sigma=noise_sigma, **kwargs)

    def obs(tf):
        return gaussian_observation(model, pb.unravel_t(tf), "image", **kw)

    try:
        o = obs(theta_flat)
    except ShapesValueError:  # not a Normal site: no Gaussian information to report
        k = theta_flat.shape[0]
        return Information(jnp.full((), jnp.nan), jnp.full((k, k), jnp.nan))
    lik_scale = 1.0 if o.trace["image"].get("scale") is None else o.trace["image"]["scale"]
    weight = (lik_scale * o.weight / o.scale**2).ravel()
    jac = jax.jacfwd(lambda tf: obs(tf).loc.ravel())(theta_flat)
    return _information(jac, o.loc.ravel(), weight)


#: (galaxy, start) pairs per group in the robust fit's BFGS stage: groups run one after another
#: (``lax.map``), the pairs of a group together (``vmap``). A batched ``while_loop`` runs until
#: its slowest member ends, so one long fit (a needle-like ML stamp at low S/N running to
#: ``maxiter``) holds up only the other pairs of its group, not the whole chunk
#: (``docs/performance.md`` has the measurements behind 8).
START_GROUP = 8


def _group_size(m: int) -> int:
    """The largest power of two ``<= START_GROUP`` dividing ``m`` (no remainder group to compile)."""
    return math.gcd(m, START_GROUP)  # START_GROUP is a power of two


def _robust_batch(images, sig, *, per_gal: bool, model, kwargs, opts: RobustSettings, per: dict | None = None) -> GalaxyFit:
    """The robust fit of a batch: candidates per galaxy (``vmap``), then BFGS, polish and
    diagnosis over every (galaxy, start) pair in groups of :data:`START_GROUP` (a
    ``lax.map`` over groups of a ``vmap``), then the pick per galaxy (``vmap``).

    Each galaxy's result is the same as from a per-galaxy fit with its own ``vmap`` over starts
    (to rounding); BFGS's nested while loops are batched once, not twice (a ``vmap`` over starts
    inside the ``vmap`` over galaxies), which cuts the time to trace and compile the fit by
    about a third. ``per``: model arguments with one value per galaxy
    (:mod:`~numpyro_shapes.fit.per_galaxy`), ``{name: value}`` with the galaxy axis first,
    batched with the images; galaxy ``i``'s model gets ``{**kwargs, **per[i]}``."""
    per = {} if per is None else per
    s_ax = 0 if per_gal else None

    def with_row(stage):  # a stage of one galaxy, its own per-galaxy arguments merged in
        return lambda *a: stage(*a[:-1], model=model, kwargs={**kwargs, **a[-1]}, opts=opts)

    starts = jax.vmap(with_row(_fit_starts), in_axes=(0, s_ax, 0))(images, sig, per)
    x0s = starts.x0
    n, n_s = x0s.shape[:2]
    m = n * n_s
    b = _group_size(m)

    def grouped(a):  # galaxy-major pairs, as x0s.reshape, in (m // b, b) groups
        return jnp.repeat(a, n_s, axis=0).reshape((m // b, b) + a.shape[1:])

    one = with_row(_fit_from_start)
    x0g = x0s.reshape((m // b, b) + x0s.shape[2:])
    per_g = jax.tree_util.tree_map(grouped, per)
    if per_gal:
        ends = jax.lax.map(lambda a: jax.vmap(one)(*a), (grouped(images), grouped(sig), x0g, grouped(starts.f_scale), per_g))
    else:
        ends = jax.lax.map(lambda a: jax.vmap(one, in_axes=(0, None, 0, 0, 0))(a[0], sig, a[1], a[2], a[3]),
                           (grouped(images), x0g, grouped(starts.f_scale), per_g))
    ends = jax.tree_util.tree_map(lambda a: a.reshape((n, n_s) + a.shape[2:]), ends)
    return jax.vmap(with_row(_fit_pick), in_axes=(0, s_ax, 0, 0, 0))(images, sig, ends, starts.order, per)
