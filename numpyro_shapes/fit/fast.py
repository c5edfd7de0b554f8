r"""The fast path of :func:`~numpyro_shapes.fit.fit_map` (``method="fast"``): Levenberg–Marquardt
on a Gaussian likelihood with a fixed noise scale, then exact Newton steps, a fixed number of
iterations (no data-dependent loops under ``vmap``)."""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from numpyro import handlers
from numpyro.distributions import biject_to

from .._autodiff import pruned, staged, value_grad_hessian
from .._xla import jit
from .problem import _candidates, _flat_inverse, _latent_sites, gaussian_observation
from .results import ELLIPTICITY_SITES, FitStatus, GalaxyFit
from .._linalg import eigh, spd_solve
from .screen import ScreenResult, ring_points, ring_rival, rival_basin, screen_grid, second_rival, valley_points, valley_rival
from .status import _information, _status


class FastSettings(NamedTuple):
    """The settings of one pass of the fast path (:func:`_fit_one_fast`). The four fields of
    :class:`FastPlan` (``iterations``, ``exact_steps``, ``judge_last``, ``given_start``) reach
    the compiled program as arguments (:func:`split_plan`), so every pass of one
    :func:`~numpyro_shapes.fit.fit_map` call (quick, full, the screen's second fits) runs one
    compiled program; the others are part of its compilation key."""

    key: jax.Array  # seeds the median initialisation of non-ellipticity sites
    iterations: int  # steps in all
    tol: float  # convergence threshold on the Newton decrement
    boundary: float  # 1 - |e| below it: ON_BOUNDARY
    exact_steps: int = 1  # the last steps, with the exact Hessian
    coarse: tuple = ()  # (name, value) model arguments of the Gauss-Newton steps
    at_mode: Callable | None = None  # evaluated at the mode on the diagnosis's derivatives
    judge_last: bool = True  # judge the last proposed step (False: the quick first pass)
    screen: tuple | None = None  # the global-mode screen at the mode (fit/screen.py): None off, else its (name, value) model arguments
    given_start: bool = False  # start from a given point (the screen's rival), not the moments and the round galaxy


#: ``best_start`` of a fit started from the screen's rival grid point (0, 1: moments, round).
RIVAL_START = 2


class FastPlan(NamedTuple):
    """The dynamic settings of one pass: arguments of the compiled program (unbatched scalars),
    not part of its key. A loop with a traced trip count that is the same for every galaxy of a
    ``vmap`` is one ``while`` loop, as ``lax.scan`` of a fixed length is."""

    iterations: jax.Array  # int32: steps in all
    exact_steps: jax.Array  # int32: the last steps, with the exact Hessian
    judge_last: jax.Array  # bool: judge the last proposed step
    given_start: jax.Array  # bool: start from ``x_start``


def split_plan(opts: FastSettings) -> tuple[FastSettings, bool, FastPlan]:
    """``(key settings, first_exact, plan)`` of a pass: its settings with the plan's fields
    set to fixed values (the compiled program's key), whether its first step is an exact one
    (``iterations == exact_steps``: a different program, static) and the :class:`FastPlan`."""
    plan = FastPlan(np.asarray(opts.iterations, np.int32), np.asarray(opts.exact_steps, np.int32),
                    np.asarray(bool(opts.judge_last)), np.asarray(bool(opts.given_start)))
    first_exact = int(opts.iterations) == int(opts.exact_steps)
    return opts._replace(iterations=0, exact_steps=0, judge_last=True, given_start=False), first_exact, plan


class FastFit(NamedTuple):
    """:func:`_fit_one_fast`'s result: the fit, ``at_mode``'s output (``None`` without it) and,
    with the screen, the rival basin's gap and a start there (``None`` without it)."""

    fit: GalaxyFit
    at_mode: Any = None
    rival_gap: jax.Array | None = None  # f at the best rival grid point minus f at the mode (inf: none)
    rival_start: jax.Array | None = None  # (k,) that point with the mode's other parameters, in the model's parameters (flat)
    rotated_gap: jax.Array | None = None  # f at the mode's 90° rotation, -e, minus f at the mode
    rotated_start: jax.Array | None = None  # (k,) the mode with e -> -e (flat)
    second_gap: jax.Array | None = None  # f at the screen's second rival grid point minus f at the mode (inf: none)
    second_start: jax.Array | None = None  # (k,) that point with the mode's other parameters (flat)
    valley_gap: jax.Array | None = None  # f at the flattest direction's rival point minus f at the mode (inf: none)
    valley_start: jax.Array | None = None  # (k,) that point with the mode's other parameters (flat)
    ring_gap: jax.Array | None = None  # f at the orientation ring's rival point minus f at the mode (inf: none)
    ring_start: jax.Array | None = None  # (k,) that point with the mode's other parameters (flat)


class _LMState(NamedTuple):
    """The Levenberg–Marquardt iterate: the accepted point with its objective, gradient and
    curvature, the damping, and the proposed (not yet judged) point."""

    x_acc: jax.Array
    f_acc: jax.Array
    grad: jax.Array
    curv: jax.Array
    lam: jax.Array
    x_try: jax.Array


class _Terms(NamedTuple):
    """Objective, gradient and curvature at a point; with ``derivs``, also the mean's
    derivatives and the objective before its non-finite guard."""

    f: jax.Array
    grad: jax.Array
    curv: jax.Array
    jac: jax.Array | None = None  # ∂μ_p/∂z_j
    hess_mu: jax.Array | None = None  # ∂²μ_p/∂z_j∂z_k
    f_raw: jax.Array | None = None
    mean: jax.Array | None = None  # μ_p


#: Relative slack in the step acceptance test of the fast path: within the quadratic region
#: of the mode a Newton step changes f by less than its rounding error.
_F_SLACK = 1e-13


def _no_worse(f_new, f_ref):
    """``f_new`` did not exceed ``f_ref`` by more than its rounding error (a kept step, not progress)."""
    return f_new <= f_ref + _F_SLACK * jnp.maximum(1.0, jnp.abs(f_ref))


def _fit_one_fast(image, noise_sigma, x_start, plan: FastPlan, *, model, kwargs, opts: FastSettings, first_exact: bool = False) -> FastFit:
    r"""One galaxy: Levenberg–Marquardt (Gauss–Newton), then exact Newton steps.

    Objective $f(x) = \tfrac12\sum_p w_p\,[d_p - \mu_p(T(x))]^2 - \log p(T(x))$ with
    $w_p = m_p/\sigma_p^2$ (the negative log posterior up to a constant, no Jacobian of $T$).
    Each step linearises once in forward mode (``jacfwd``: $k$ tangents through the renderer):
    $\nabla f = -J^\top W r - \nabla\log p$ and, for the first ``iterations - exact_steps``
    steps, the Gauss–Newton curvature $H = J^\top W J - \nabla^2\log p$; the last
    ``exact_steps`` use the exact Hessian, $H - \sum_p w_p r_p\,\partial^2\mu_p$ (nested
    ``jacfwd``), made positive by taking |eigenvalues|. The step
    $\delta = -(H + \lambda\,\mathrm{diag} H)^{-1}\nabla f$ is kept if $f$ decreased (judged
    on the next step's primal, so each step costs one linearisation) and $\lambda$ shrinks or
    grows tenfold. Fixed length (the plan's counts, the same for every galaxy): no
    data-dependent loops under ``vmap``.

    The pass is ``plan`` (:class:`FastPlan`: traced, so the passes of a call share one
    compilation); ``opts``'s own plan fields are not read. ``first_exact`` (static): the plan
    has no Gauss–Newton step (``iterations == exact_steps``), so the first is exact.

    ``opts.coarse`` (``(name, value)`` pairs) overrides model arguments in the Gauss–Newton steps
    (e.g. a lower quadrature order of the renderer): $\mu$ there is a cheaper approximation
    $\tilde\mu$, and $f$ is re-evaluated with the model as given before the exact steps. The
    exact steps then take $f$, $\nabla f$ and $J^\top W J$ from the model as given and only the
    residual curvature $\sum_p w_p r_p\,\partial^2\tilde\mu_p$ from the cheaper model (its
    nested ``jacfwd`` is the expensive part). A step with an exact gradient and a curvature
    good to the approximation's relative error $\epsilon$ still converges to the zero of the
    exact gradient, at rate $\epsilon$ per step instead of quadratically, which from a
    Gauss–Newton end point is as fast in practice. The diagnosis uses the model as given
    throughout, so the mode, its Hessian and its status are those of the model itself.

    Without ``coarse``, the first step's linearisation is done at both starts and the better
    start is the one with the lower $f$ there (the same choice as comparing $f$ alone, without
    a separate render of each start).

    ``plan.judge_last=False`` (the quick first pass of :func:`fit_map`): the last proposed step is
    diagnosed directly, with no separate evaluation of $f$ to judge it; if it did not decrease
    $f$ the galaxy is reported ``MAX_ITERATIONS`` (and refitted by the caller), so a
    ``CONVERGED`` result is the same point the judged diagnosis would return.

    ``opts.at_mode(theta_flat, jac, hess_mu, weight, log_prior)``, if given, is evaluated on the
    diagnosis's own derivatives of the mean at the returned mode (model parameters,
    $\partial\mu_p/\partial\theta_j$ and $\partial^2\mu_p/\partial\theta_j\partial\theta_k$, no
    extra pass through the renderer) and its output is returned in :attr:`FastFit.at_mode`.

    ``opts.screen`` (not ``None``): the global-mode screen (:mod:`~numpyro_shapes.fit.screen`)
    at the returned mode, the objective on a grid of ellipticities with the other parameters at
    the mode, under the model with the ``opts.screen`` arguments (a cheaper renderer; the mode's
    $f$ it is compared with is evaluated the same way); its
    gap and rival start come back in the :class:`FastFit`. ``plan.given_start``: the one start
    is ``x_start`` (``(k,)`` in the model's parameters, flattened; ``best_start`` is
    :data:`RIVAL_START`); without it ``x_start`` is not read (any finite values).
    """
    key, coarse = opts.key, opts.coarse
    iterations, exact_steps, judge_last, given_start = (jnp.asarray(v) for v in plan)
    sites = _latent_sites(model, kwargs, image, noise_sigma, key)
    names = tuple(sorted(sites))
    transforms = {k: biject_to(sites[k]["fn"].support) for k in names}
    model_kw = dict(image=image, noise_sigma=noise_sigma, **kwargs)
    cands = _candidates(sites, image, (), 0, float(kwargs.get("pixel_scale", 1.0)))
    x_cands = _flat_inverse(transforms, names, {k: jnp.stack([c[k] for c in cands]) for k in names})
    # a given start (x_start: (k,) in the model's parameters, flattened) is both candidates
    _, unravel_given = ravel_pytree({k: cands[0][k] for k in names})
    x_given = _flat_inverse(transforms, names, {k: v[None] for k, v in unravel_given(jnp.asarray(x_start, x_cands.dtype)).items()})
    x_cands = jnp.where(given_start, jnp.broadcast_to(x_given, x_cands.shape), x_cands)
    _, unravel_x = ravel_pytree({k: transforms[k].inv(cands[0][k]) for k in names})
    _, unravel_t = ravel_pytree({k: cands[0][k] for k in names})
    d = image.ravel()

    def constrain(xf):
        x = unravel_x(xf)
        return {k: transforms[k](x[k]) for k in names}

    def mean(theta, kw=model_kw):
        """The mean image μ(θ), raveled."""
        return gaussian_observation(model, theta, "image", **kw).loc.ravel()

    coarse_kw = {**model_kw, **dict(coarse)}

    obs0 = gaussian_observation(model, constrain(x_cands[0]), "image", **model_kw)
    scale0, mask0, tr0 = obs0.scale, obs0.weight, obs0.trace
    # a handlers.scale on the image site multiplies its log-likelihood, hence its weights w_p
    lik_scale = 1.0 if tr0["image"].get("scale") is None else tr0["image"]["scale"]  # a number (checked by fit_map)
    weight = (lik_scale * mask0 / scale0**2).ravel()  # fixed sigma (checked by fit_map)
    # the log density is -f plus the likelihood's normalisation
    log_norm = -lik_scale * jnp.sum(jnp.where(mask0 > 0, jnp.log(scale0) + 0.5 * math.log(2.0 * math.pi), 0.0))

    def log_prior(theta):
        """Every sample site but the image: the latent sites' priors and any other observed site
        or ``numpyro.factor`` (with its ``handlers.scale``)."""
        tr = handlers.trace(handlers.seed(handlers.substitute(model, data=theta), key)).get_trace(**model_kw)
        parts = [jnp.sum(v["fn"].log_prob(v["value"])) * (1.0 if v.get("scale") is None else v["scale"])
                 for k, v in tr.items() if v["type"] == "sample" and k != "image"]
        return sum(parts) if parts else jnp.zeros(())

    def terms(mean_fn, lp_fn, z, exact: bool, derivs: bool = False, curv_fn=None) -> _Terms:
        """f, ∇f and curvature at z for mean μ(z) and log prior lp(z) (any parametrisation);
        with ``derivs``, also (∂μ, ∂²μ) and f unguarded. With ``curv_fn`` (and ``exact``), ∂²μ
        in the residual curvature is that of the mean ``curv_fn`` (a cheaper approximation)."""
        def mu_aux(t):
            m = mean_fn(t)
            return m, m

        hmu = None
        if exact and curv_fn is not None:
            jac, m = jax.jacfwd(mu_aux, has_aux=True)(z)
            hmu = jax.jacfwd(jax.jacfwd(curv_fn))(z)
        elif exact:
            def jac_aux(t):
                jac, m = jax.jacfwd(mu_aux, has_aux=True)(t)
                return jac, (jac, m)

            hmu, (jac, m) = jax.jacfwd(jac_aux, has_aux=True)(z)
        else:
            jac, m = jax.jacfwd(mu_aux, has_aux=True)(z)
        r = d - m
        lp, lp_g, lp_h = value_grad_hessian(pruned(lp_fn, z), z)
        f = 0.5 * jnp.sum(weight * r * r) - lp
        g = -jac.T @ (weight * r) - lp_g
        h = jac.T @ (weight[:, None] * jac) - lp_h
        if exact:
            h = h - jnp.einsum("p,pjk->jk", weight * r, hmu)
        out = _Terms(jnp.where(jnp.isfinite(f), f, jnp.inf), g, 0.5 * (h + h.T))
        return out._replace(jac=jac, hess_mu=hmu, f_raw=f, mean=m) if derivs else out

    def objective(mean_fn, lp_fn, z):
        r"""$f = \tfrac12\sum_p w_p\,[d_p - \mu_p]^2 - \log p$ at ``z`` for mean ``mean_fn`` and log prior ``lp_fn``."""
        return 0.5 * jnp.sum(weight * (d - mean_fn(z)) ** 2) - lp_fn(z)

    # the model's mean and log prior traced once each (staged), then replayed under every
    # derivative and batching transformation below
    x0 = x_cands[0]
    mean_x = staged(lambda xf: mean(constrain(xf)), x0)
    mean_gn = staged(lambda xf: mean(constrain(xf), coarse_kw), x0) if coarse else mean_x
    lp_x = pruned(lambda xf: log_prior(constrain(xf)), x0)

    k = x_cands.shape[1]
    eye = jnp.eye(k)

    def propose(s: _LMState) -> _LMState:
        """Levenberg–Marquardt step from the accepted point (|eigenvalues| of the curvature)."""
        evals, evecs = eigh(s.curv)  # k <= 2: no LAPACK call in the program (numpyro_shapes._linalg)
        curv = jnp.maximum(jnp.abs(evals), 1e-12 * jnp.max(jnp.abs(evals)))
        hp = (evecs * curv) @ evecs.T
        delta = -spd_solve(hp + s.lam * jnp.diag(jnp.diag(hp)), s.grad)
        return s._replace(x_try=jnp.where(jnp.all(jnp.isfinite(delta)), s.x_acc + delta, s.x_acc))

    def judge(s: _LMState, t: _Terms) -> _LMState:
        """Accept the proposed point if f did not increase (``t``: the terms there); damp."""
        accept = _no_worse(t.f, s.f_acc)
        x_acc, f_acc, g, h = (jnp.where(accept, a, b) for a, b in ((s.x_try, s.x_acc), (t.f, s.f_acc), (t.grad, s.grad), (t.curv, s.curv)))
        lam = jnp.clip(jnp.where(accept, s.lam * 0.1, s.lam * 10.0), 1e-12, 1e12)
        return _LMState(x_acc, f_acc, g, h, lam, s.x_try)

    def make_step(exact: bool):
        mean_fn = mean_x if exact else mean_gn
        curv_fn = mean_gn if (exact and coarse) else None  # the residual curvature from the cheaper model

        def step(_, s):
            return propose(judge(s, terms(mean_fn, lp_x, s.x_try, exact, curv_fn=curv_fn)))
        return step

    n_gn = jnp.maximum(iterations - exact_steps, 0)
    if coarse:
        # starts: the moments estimate and the round galaxy; keep the better under the model itself
        f0 = jax.vmap(lambda xf: objective(mean_x, lp_x, xf))(x_cands)
        best = jnp.argmin(jnp.where(jnp.isfinite(f0), f0, jnp.inf))
        x_start = x_cands[best]
        state = _LMState(x_start, jnp.inf, jnp.zeros(k), eye, jnp.asarray(1e-3), x_start)
    else:
        # the first step's linearisation at both starts; keep the better (its f is the comparison)
        t0 = jax.vmap(lambda xf: terms(mean_x, lp_x, xf, first_exact))(x_cands)
        best = jnp.argmin(t0.f)
        x_start = x_cands[best]
        start = _LMState(x_start, jnp.inf, jnp.zeros(k), eye, jnp.asarray(1e-3), x_start)
        state = propose(judge(start, jax.tree_util.tree_map(lambda a: a[best], t0)))
        if first_exact:
            exact_steps = exact_steps - 1
        else:
            n_gn = n_gn - 1
    if not first_exact:
        state = jax.lax.fori_loop(0, n_gn, make_step(False), state)
        if coarse:  # the accepted point's f under the model itself, so the exact steps compare like with like
            x_acc = state.x_acc
            f_exact = objective(mean_x, lp_x, x_acc)
            state = state._replace(f_acc=jnp.where(jnp.isfinite(f_exact), f_exact, jnp.inf))
    state = jax.lax.fori_loop(0, exact_steps, make_step(True), state)
    # The last proposed step is not yet judged: diagnose both end points in the model's
    # parameters and keep the better (exact Hessian for the status and the result), or, with
    # judge_last=False, the proposal alone (not CONVERGED unless it decreased f).
    t_try = ravel_pytree(constrain(state.x_try))[0]
    mean_t = staged(lambda tf: mean(unravel_t(tf)), t_try)
    lp_t = pruned(lambda tf: log_prior(unravel_t(tf)), t_try)

    def improves(f_new):
        return jnp.isfinite(f_new) & _no_worse(f_new, state.f_acc)

    t_acc = ravel_pytree(constrain(state.x_acc))[0]
    # judged: f at the proposal (a cond on the unbatched flag: the quick pass skips the render)
    f_t = jax.lax.cond(judge_last, lambda: objective(mean_t, lp_t, t_try), lambda: jnp.zeros((), t_try.dtype))
    theta_flat = jnp.where(judge_last & ~improves(f_t), t_acc, t_try)
    at = terms(mean_t, lp_t, theta_flat, True, derivs=True)
    theta = unravel_t(theta_flat)
    diag = _status(theta, names, -at.f, -at.grad, at.curv, opts.tol, opts.boundary)
    status = diag.status
    not_judged = ~judge_last & (status == FitStatus.CONVERGED) & ~improves(at.f)
    status = jnp.where(not_judged, jnp.int32(FitStatus.MAX_ITERATIONS), status)
    start = jnp.where(given_start, jnp.int32(RIVAL_START), best.astype(jnp.int32))
    info = _information(at.jac, at.mean, weight)
    fit = GalaxyFit(theta, theta_flat, log_norm - at.f_raw, diag.grad_norm, diag.decrement, at.curv, iterations.astype(jnp.int32),
                    start, status, info.s2n, info.fisher)
    extra = None if opts.at_mode is None else opts.at_mode(theta_flat, at.jac, at.hess_mu, weight, lp_t)
    e_names = [k for k in names if k in ELLIPTICITY_SITES]
    if opts.screen is None or not e_names:
        return FastFit(fit, extra)
    # The screen: f on the ellipticity grid, every other parameter at the mode.
    e_name = e_names[0]
    offset = sum(int(math.prod(jnp.shape(cands[0][k]))) for k in names[: names.index(e_name)])
    dim = int(math.prod(jnp.shape(cands[0][e_name]))) or 1
    grid = screen_grid(dim)
    screen_kw = {**model_kw, **dict(opts.screen)}
    mean_screen = staged(lambda tf: mean(unravel_t(tf), screen_kw), theta_flat)

    def f_screen(tf):
        return objective(mean_screen, lp_t, tf)

    points = jnp.asarray(grid.points, theta_flat.dtype)
    t_grid = jnp.tile(theta_flat, (points.shape[0], 1)).at[:, offset : offset + dim].set(points)
    f_grid = jax.vmap(f_screen)(t_grid)
    e_hat = theta_flat[offset : offset + dim]
    f_mode = f_screen(theta_flat)
    h_ee = at.curv[offset : offset + dim, offset : offset + dim]
    rival = rival_basin(f_grid, f_mode, e_hat, grid)
    second = second_rival(f_grid, f_mode, e_hat, h_ee, grid, rival)
    # the valley probe: f along the mode's flattest direction, where a far basin can hide between the circles
    v_points, v_inside = valley_points(e_hat, h_ee)
    t_valley = jnp.tile(theta_flat, (v_points.shape[0], 1)).at[:, offset : offset + dim].set(v_points)
    f_valley = jnp.where(v_inside, jax.vmap(f_screen)(t_valley), jnp.inf)
    valley = valley_rival(f_valley, f_mode, e_hat, h_ee, v_points, v_inside)
    if dim == 2:  # the orientation ring: the circle |e| = |e_hat|, finer than the grid's
        r_points = ring_points(e_hat)
        t_ring = jnp.tile(theta_flat, (r_points.shape[0], 1)).at[:, offset : offset + dim].set(r_points)
        ring = ring_rival(jax.vmap(f_screen)(t_ring), f_mode, e_hat, h_ee, r_points)
    else:  # one component: its "ring" is the rotation, fitted below
        ring = ScreenResult(jnp.asarray(jnp.inf, theta_flat.dtype), e_hat)
    rotated = theta_flat.at[offset : offset + dim].set(-e_hat)  # the 90° rotation, the likeliest confusion
    f_rot = f_screen(rotated)
    gap_rot = jnp.where(jnp.isfinite(f_rot), f_rot - f_mode, jnp.inf)
    return FastFit(fit, extra, rival.gap, theta_flat.at[offset : offset + dim].set(rival.point), gap_rot, rotated,
                   second.gap, theta_flat.at[offset : offset + dim].set(second.point),
                   valley.gap, theta_flat.at[offset : offset + dim].set(valley.point),
                   ring.gap, theta_flat.at[offset : offset + dim].set(ring.point))


def _fast_path_refusal(model, kwargs, image, noise_sigma, key) -> str | None:
    """Why ``method="fast"`` cannot fit this model (``None`` if it can).

    One small compiled probe (traced once, run once) rather than the same work op by op: the
    model run eagerly under ``jacfwd`` dispatches (and compiles) a few hundred single
    primitives, several seconds at the first call."""
    info: dict = {}

    def probe(image, noise_sigma):
        sites = _latent_sites(model, kwargs, image, noise_sigma, key)
        flat0, unravel = ravel_pytree({k: v["value"] for k, v in sites.items()})
        tr = gaussian_observation(model, unravel(flat0), "image", image=image, noise_sigma=noise_sigma, **kwargs).trace
        lik_scale = tr["image"].get("scale")
        info["scale_shape"] = None if lik_scale is None else tuple(jnp.shape(lik_scale))

        def scale(tf):
            return gaussian_observation(model, unravel(tf), "image", image=image, noise_sigma=noise_sigma, **kwargs).scale

        return jnp.any(jax.jacfwd(scale)(flat0) != 0)

    sigma_moves = bool(jit(probe)(image, noise_sigma))
    if info["scale_shape"] not in (None, ()):
        return (f"method='fast' needs a scalar handlers.scale on the observation site 'image', got shape {info['scale_shape']}; "
                "weight pixels with a noise_sigma map or a mask, or use method='robust'")
    if sigma_moves:
        return "method='fast' needs the observation site's sigma to be fixed (it depends on a latent site); use method='robust'"
    return None
