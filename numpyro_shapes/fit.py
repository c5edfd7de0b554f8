r"""MAP and MLE shapes with NumPyro's optimisers, for one stamp or a million.

The estimate is the mode of the posterior density **in the model's own parameters**
$\theta = (e_1, e_2, r, S_T, \ldots)$:

$$
\hat\theta = \arg\max_\theta \left[\log p(\hat I \mid \theta) + \log p(\theta)\right],
$$

which is the MLE when the prior is flat (``prior=None`` in
:func:`~numpyro_shapes.models.galaxy_model`). NumPyro's ``potential_energy`` lives in the
unconstrained space $x$ with $\theta = T(x)$ and adds $\log|\det \partial T/\partial x|$: its
minimum is a *different* point (the mode ``AutoLaplaceApproximation`` finds). Here the objective
is $f(x) = -\log p(\hat I, T(x))$ **without** the Jacobian, whose minimiser is
$T^{-1}(\hat\theta)$ exactly: $T$ only keeps the search inside the support (e.g. the unit disk).

Per galaxy, from several starts (an adaptive-moments estimate of $e$, the round galaxy, and a ring of
ellipticities), BFGS (``numpyro.optim.Minimize``) runs to convergence; the best start is then
polished by Newton steps on the exact Hessian with a backtracking line search. Convergence is
checked here (``Minimize`` discards the optimiser's own flag) with the Newton decrement in the
model's parameters,

$$
\lambda^2 = \nabla\log p^\top\,[-\nabla^2 \log p]^{-1}\,\nabla\log p ,
$$

the squared distance to the mode in units of the posterior width (Laplace approximation).
Every galaxy gets a :class:`FitStatus`; a failing galaxy never stops the batch.
"""

from __future__ import annotations

import enum
import inspect
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import partial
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
from numpyro.optim import Minimize

from ._xla import jit
from ._autodiff import pruned, value_grad_hessian
from .errors import ShapesShapeError, ShapesValueError, check_image, check_integer, check_positive, require_x64

__all__ = [
    "FitStatus",
    "FitSpec",
    "MapFit",
    "fit_map",
    "moments_ellipticity",
    "image_moments",
    "adaptive_moments",
    "Moments",
    "ELLIPTICITY_SITES",
    "gaussian_observation",
    "auto_batch_size",
]

#: Latent site names treated as ellipticity (get extra starts and the boundary check).
ELLIPTICITY_SITES = ("e", "e1", "e2")


class FitStatus(enum.IntEnum):
    """Per-galaxy outcome of :func:`fit_map` (stored as ``int`` codes in :attr:`MapFit.status`)."""

    #: Newton decrement below tolerance at a strict local maximum.
    CONVERGED = 0
    #: Iteration limit reached before the decrement fell below tolerance.
    MAX_ITERATIONS = 1
    #: NaN/inf in the parameters, log density, gradient or Hessian (e.g. a NaN pixel).
    NON_FINITE = 2
    #: The ellipticity ran to the edge of its support, |e| -> 1 (no interior mode).
    ON_BOUNDARY = 3
    #: Stationary point whose Hessian is not negative definite (saddle or flat direction).
    NOT_A_MAXIMUM = 4


@jax.tree_util.register_static
@dataclass(frozen=True, eq=False)
class FitSpec:
    """What was fitted: the model, its fixed keyword arguments and the parameter layout.

    Static (no array leaves): it travels through ``jit``/``vmap`` untouched, and lets the
    bias engine re-evaluate the same model at the mode.
    """

    model: Callable
    model_kwargs: dict = field(default_factory=dict)
    names: tuple[str, ...] = ()
    shapes: tuple[tuple[int, ...], ...] = ()

    @property
    def flat_names(self) -> tuple[str, ...]:
        """Names of the flattened parameter vector, e.g. ``("e[0]", "e[1]", "size")``."""
        out = []
        for n, s in zip(self.names, self.shapes):
            k = int(np.prod(s)) if s else 1
            out += [n] if not s else [f"{n}[{i}]" for i in range(k)]
        return tuple(out)


class MapFit(NamedTuple):
    """Per-galaxy MAP/MLE results (leading axis: galaxies). A pytree: jit, vmap, save.

    Attributes:
        params: the mode in the model's own parameters, ``{site: (n, *site_shape)}``.
        flat: ``(n, k)`` the same, flattened in :attr:`FitSpec.flat_names` order.
        log_density: ``(n,)`` log joint density at the mode (log likelihood + log prior).
        grad_norm: ``(n,)`` Euclidean norm of ``∇_θ log p`` at the mode.
        decrement: ``(n,)`` Newton decrement ``λ² = g^T H^{-1} g`` at the mode.
        hessian: ``(n, k, k)`` ``-∇²_θ log p`` at the mode (the observed information; its
            inverse is the Laplace covariance).
        n_iter: ``(n,)`` Newton polishing iterations used after BFGS.
        best_start: ``(n,)`` index of the start that won.
        status: ``(n,)`` :class:`FitStatus` codes.
        noise_sigma: the pixel noise each galaxy was fitted with (broadcast to ``(n, ...)``).
        spec: the static :class:`FitSpec`.
    """

    params: dict
    flat: jax.Array
    log_density: jax.Array
    grad_norm: jax.Array
    decrement: jax.Array
    hessian: jax.Array
    n_iter: jax.Array
    best_start: jax.Array
    status: jax.Array
    noise_sigma: jax.Array
    spec: FitSpec

    @property
    def converged(self) -> jax.Array:
        """``(n,)`` boolean: status is CONVERGED."""
        return self.status == FitStatus.CONVERGED

    def ellipticity(self) -> jax.Array:
        """``(n, 2)`` fitted ellipticity of a galaxy model (fixed component filled in for 1-D fits)."""
        p = self.params
        if "e" in p:
            return p["e"]
        fixed = jnp.asarray(self.spec.model_kwargs.get("e_fixed", (0.0, 0.0)), dtype=float)
        if "e1" in p:
            return jnp.stack([p["e1"], jnp.broadcast_to(fixed[1], p["e1"].shape)], -1)
        if "e2" in p:
            return jnp.stack([jnp.broadcast_to(fixed[0], p["e2"].shape), p["e2"]], -1)
        raise ShapesValueError(f"this fit has no ellipticity site (sites: {self.spec.names})")

    def status_names(self) -> list[str]:
        """Readable status per galaxy (``"CONVERGED"``, ``"ON_BOUNDARY"``, ...)."""
        return [FitStatus(int(s)).name for s in np.asarray(self.status)]

    def status_counts(self) -> dict[str, int]:
        """How many galaxies ended in each status."""
        s = np.asarray(self.status)
        return {st.name: int(np.sum(s == st.value)) for st in FitStatus}

    def to_dataset(self):
        """An ``xarray.Dataset`` with dimensions ``galaxy`` and ``param`` (ArviZ-friendly)."""
        import xarray as xr

        names = list(self.spec.flat_names)
        n = int(self.flat.shape[0])
        data = {
            "estimate": (("galaxy", "param"), np.asarray(self.flat)),
            "log_density": (("galaxy",), np.asarray(self.log_density)),
            "grad_norm": (("galaxy",), np.asarray(self.grad_norm)),
            "decrement": (("galaxy",), np.asarray(self.decrement)),
            "hessian": (("galaxy", "param", "param_b"), np.asarray(self.hessian)),
            "n_iter": (("galaxy",), np.asarray(self.n_iter)),
            "best_start": (("galaxy",), np.asarray(self.best_start)),
            "status": (("galaxy",), np.asarray(self.status)),
        }
        coords = {"galaxy": np.arange(n), "param": names, "param_b": names}
        ds = xr.Dataset(data, coords=coords)
        ds["status"].attrs["flag_values"] = [s.value for s in FitStatus]
        ds["status"].attrs["flag_meanings"] = " ".join(s.name for s in FitStatus)
        return ds


class Moments(NamedTuple):
    """Moment estimates used as starting points (:func:`image_moments`, :func:`adaptive_moments`)."""

    e: jax.Array  # (2,) ellipticity, |e| <= max_abs
    size: jax.Array  # r with r^2 = Q_xx + Q_yy
    flux: jax.Array  # sum of pixels
    centroid: jax.Array  # (dx, dy) offset from the stamp centre


def image_moments(image: jax.Array, *, pixel_scale: float = 1.0, max_abs: float = 0.9) -> Moments:
    r"""Cheap starting values from unweighted moments of the positive part $I^+$ of a stamp.

    $\bar{\mathbf x} = \sum_p I^+_p \mathbf x_p / \sum_p I^+_p$,
    $Q_{ij} = \sum_p I^+_p (x_i - \bar x_i)(x_j - \bar x_j) / \sum_p I^+_p - \delta_{ij}/12$
    (the $1/12$ removes the pixel window), $e = (Q_{xx} - Q_{yy}, 2Q_{xy})/(Q_{xx} + Q_{yy})$
    clipped to ``|e| <= max_abs``, $r^2 = Q_{xx} + Q_{yy}$ (since $\mathrm{tr}\,Q = r^2$), flux
    $= \sum_p I_p$. Pure ``jnp``; finite for any finite stamp.
    """
    ny, nx = image.shape[-2:]
    y, x = jnp.meshgrid(jnp.arange(ny) + 0.5, jnp.arange(nx) + 0.5, indexing="ij")
    w = jnp.maximum(image, 0.0)
    tot = jnp.maximum(jnp.sum(w), 1e-300)
    mx, my = jnp.sum(w * x) / tot, jnp.sum(w * y) / tot
    qxx = jnp.maximum(jnp.sum(w * (x - mx) ** 2) / tot - 1.0 / 12.0, 1e-3)
    qyy = jnp.maximum(jnp.sum(w * (y - my) ** 2) / tot - 1.0 / 12.0, 1e-3)
    qxy = jnp.sum(w * (x - mx) * (y - my)) / tot
    e = jnp.stack([qxx - qyy, 2.0 * qxy]) / (qxx + qyy)
    mod = jnp.linalg.norm(e)
    e = jnp.where(mod > max_abs, e * max_abs / jnp.maximum(mod, 1e-300), e)
    size = jnp.sqrt(qxx + qyy) * pixel_scale
    centroid = (jnp.stack([mx - 0.5 * nx, my - 0.5 * ny])) * pixel_scale
    return Moments(e, size, jnp.sum(image), centroid)


def adaptive_moments(image: jax.Array, *, pixel_scale: float = 1.0, max_abs: float = 0.9, n_iter: int = 8) -> Moments:
    r"""Starting values from Gaussian-weighted (adaptive) moments, the fixed point of HSM's iteration.

    With the weight $W(\mathbf x) = \exp[-\tfrac12(\mathbf x - \bar{\mathbf x})^\top M^{-1}
    (\mathbf x - \bar{\mathbf x})]$, the weighted centroid and second moments of a Gaussian
    $I = S\,\mathcal N(\mathbf x_c, C)$ are those of the product
    $\mathcal N(\mathbf x_c, C)\,W \propto \mathcal N\big(\cdot, (C^{-1} + M^{-1})^{-1}\big)$:
    the centroid is $\mathbf x_c$ once $\bar{\mathbf x} = \mathbf x_c$, and the moments are
    $Q_W = (C^{-1} + M^{-1})^{-1}$, so $M \leftarrow 2Q_W$ has the fixed point $M = C$ (its
    error halves per iteration near it). ``n_iter`` iterations start from a round weight of one
    pixel ($M = \mathbb 1$) at the unweighted centroid of the positive part; an update is
    rejected if it leaves the stamp, makes the weight narrower than half a pixel or stops being
    positive definite. Then, with the pixel's variance $1/12$ removed, $C \approx M - \mathbb 1/12$:
    $e = (C_{xx} - C_{yy}, 2C_{xy})/(C_{xx} + C_{yy})$ (clipped to ``|e| <= max_abs``),
    $r^2 = \operatorname{tr} C$, and the flux from
    $\sum_p W_p I_p = S\,|\mathbb 1 + C M^{-1}|^{-1/2} = S/2$ at $M = C$. (For galaxies smaller
    than a pixel, $r \lesssim 0.8$, the pixel sampling biases $e$ by up to 0.3; the fit's
    second start, the round galaxy, covers them.)

    The weight suppresses the noise far from the galaxy, which dominates the unweighted moments
    of a small stamp: at S/N 20 on the paper's 10x10 stamps the size comes out 1.24 ± 0.06 for
    r = 1.2 (unweighted: 2.7; ``tests/test_fit.py``), and :func:`fit_map`'s ``method="fast"`` converges in
    fewer steps from it (``docs/api/fit.md``). Pure ``jnp``, fixed iteration count (``vmap``
    it); finite for any finite stamp.
    """
    ny, nx = image.shape[-2:]
    y, x = jnp.meshgrid(jnp.arange(ny) + 0.5, jnp.arange(nx) + 0.5, indexing="ij")
    pos = jnp.maximum(image, 0.0)
    lit = jnp.sum(pos) > 0  # else (a blank stamp) the stamp's centre
    tot0 = jnp.where(lit, jnp.sum(pos), 1.0)
    mx = jnp.where(lit, jnp.sum(pos * x) / tot0, 0.5 * nx)
    my = jnp.where(lit, jnp.sum(pos * y) / tot0, 0.5 * ny)
    lim = float(max(nx, ny)) ** 2
    mxx, myy, mxy = jnp.ones(()), jnp.ones(()), jnp.zeros(())  # a round weight of one pixel

    def weight(mx, my, mxx, myy, mxy):
        dx, dy = x - mx, y - my
        return jnp.exp(-0.5 * (myy * dx * dx - 2.0 * mxy * dx * dy + mxx * dy * dy) / (mxx * myy - mxy * mxy))

    # the weighted sums of 1, x, y, x^2, y^2, xy in one product (coordinates from the stamp's
    # centre, so the central moments below lose no digits to cancellation)
    xs, ys = (x - 0.5 * nx).ravel(), (y - 0.5 * ny).ravel()
    basis = jnp.stack([jnp.ones_like(xs), xs, ys, xs * xs, ys * ys, xs * ys], axis=1)

    def weighted(mx, my, mxx, myy, mxy):
        wi = weight(mx, my, mxx, myy, mxy) * image
        tot, sx, sy, sxx, syy, sxy = wi.ravel() @ basis
        safe = jnp.where(tot > 0, tot, 1.0)
        cx, cy = sx / safe, sy / safe
        qxx, qyy, qxy = sxx / safe - cx * cx, syy / safe - cy * cy, sxy / safe - cx * cy
        return tot, cx + 0.5 * nx, cy + 0.5 * ny, qxx, qyy, qxy

    for _ in range(int(n_iter)):
        tot, cx, cy, qxx, qyy, qxy = weighted(mx, my, mxx, myy, mxy)
        qxx, qyy, qxy = 2.0 * qxx, 2.0 * qyy, 2.0 * qxy  # M <- 2 Q_W
        good = (tot > 0) & (jnp.abs(cx - 0.5 * nx) < 0.5 * nx) & (jnp.abs(cy - 0.5 * ny) < 0.5 * ny)
        good = good & (qxx > 0.25) & (qyy > 0.25) & (qxx < lim) & (qyy < lim) & (qxx * qyy - qxy * qxy > 1e-2 * qxx * qyy)
        good = good & jnp.isfinite(qxx + qyy + qxy + cx + cy)
        mx, my, mxx, myy, mxy = (jnp.where(good, a, b) for a, b in ((cx, mx), (cy, my), (qxx, mxx), (qyy, myy), (qxy, mxy)))
    flux = 2.0 * jnp.sum(weight(mx, my, mxx, myy, mxy) * image)
    cxx, cyy = jnp.maximum(mxx - 1.0 / 12.0, 1e-3), jnp.maximum(myy - 1.0 / 12.0, 1e-3)
    e = jnp.stack([cxx - cyy, 2.0 * mxy]) / (cxx + cyy)
    mod = jnp.linalg.norm(e)
    e = jnp.where(mod > max_abs, e * max_abs / jnp.maximum(mod, 1e-300), e)
    centroid = jnp.stack([mx - 0.5 * nx, my - 0.5 * ny]) * pixel_scale
    return Moments(e, jnp.sqrt(cxx + cyy) * pixel_scale, flux, centroid)


def moments_ellipticity(image: jax.Array, *, max_abs: float = 0.9) -> jax.Array:
    r"""Cheap start: $e$ from unweighted second moments of the positive part of the stamp.

    $Q_{ij} = \sum_p I^+_p (x_i - \bar x_i)(x_j - \bar x_j) / \sum_p I^+_p - \delta_{ij}/12$
    (the $1/12$ removes the pixel window's variance), then
    $e = (Q_{xx} - Q_{yy},\, 2Q_{xy}) / (Q_{xx} + Q_{yy})$, clipped to ``|e| <= max_abs``.
    Pure ``jnp``; NaN-free for any finite stamp. (The ``e`` of :func:`image_moments`.)
    """
    return image_moments(image, max_abs=max_abs).e


# --------------------------------------------------------------------------------------
# one galaxy
# --------------------------------------------------------------------------------------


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


def _fit_starts(image, noise_sigma, *, model, kwargs, key, radii, n_angles, n_starts, **_):
    """Stage 1 of the robust fit: evaluate every candidate, keep the best ``n_starts``.

    Returns the starts ``(n_starts, k)`` in the unconstrained space, the objective scale for
    BFGS and the candidate ranking."""
    pb = _problem(image, noise_sigma, model, kwargs, key)
    cands = _candidates(pb.sites, image, radii, n_angles, float(kwargs.get("pixel_scale", 1.0)))
    # every candidate mapped to the unconstrained space in one call per site
    x_all = _flat_inverse(pb.transforms, pb.names, {k: jnp.stack([c[k] for c in cands]) for k in pb.names})
    f_all = jax.vmap(pb.f)(x_all)
    order = jnp.argsort(jnp.where(jnp.isfinite(f_all), f_all, jnp.inf))
    x0s = x_all[order[: min(n_starts, x_all.shape[0])]]
    # BFGS starts with a unit inverse Hessian: scale f (which grows as 1/sigma^2) to O(1).
    f_best = f_all[order[0]]
    f_scale = jnp.where(jnp.isfinite(f_best), jnp.maximum(1.0, jnp.abs(f_best)), 1.0)
    return x0s, f_scale, order[: x0s.shape[0]].astype(jnp.int32)


def _fit_from_start(image, noise_sigma, x0, f_scale, *, model, kwargs, key, maxiter, gtol, newton_steps, tol, boundary, **_):
    """Stage 2 of the robust fit, for one start: NumPyro BFGS, then Newton polish and diagnosis."""
    pb = _problem(image, noise_sigma, model, kwargs, key)
    f, constrain = pb.f, pb.constrain
    f_scale = jax.lax.stop_gradient(f_scale)

    # BFGS only has to reach the basin of the mode; the Newton polish below gives the
    # precision (and Minimize's own success flag is not exposed anyway).
    opt = Minimize(method="BFGS", options={"maxiter": maxiter, "gtol": gtol})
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

    (x, n_iter), _ = jax.lax.scan(newton, (x, jnp.int32(0)), None, length=newton_steps)
    theta = constrain(x)
    theta_flat, _ = ravel_pytree(theta)
    lp, g, h = value_grad_hessian(pb.logp_flat, theta_flat)
    h = -0.5 * (h + h.T)
    status, gn, dec = _status(theta, pb.names, lp, g, h, tol, boundary)
    return x, n_iter, theta_flat, lp, gn, dec, h, status


def _fit_pick(image, noise_sigma, ends, order, *, model, kwargs, key, edge_radii, **_):
    """Stage 3 of the robust fit: the best end point over the starts, and the edge probe."""
    pb = _problem(image, noise_sigma, model, kwargs, key)
    names, transforms, f = pb.names, pb.transforms, pb.f
    xs, n_iters, flats, lps, gns, decs, hs, statuses = ends
    # The winner: the highest log density (the global mode, even when it is a boundary
    # point: then the galaxy is flagged rather than given a lower local mode); among end
    # points of equal density (the same mode from two starts) a converged one.
    score = jnp.where(jnp.isfinite(lps), lps, -jnp.inf) + 1e-9 * (statuses == FitStatus.CONVERGED)
    w = jnp.argmax(score)
    theta = pb.constrain(xs[w])
    status = statuses[w]
    # Edge probe: if the density near |e| = 1 beats the interior mode, the global supremum is
    # on the boundary (a needle-like ML fit): flag it instead of reporting a local mode.
    e_names = [k for k in names if k in ELLIPTICITY_SITES]
    if e_names:
        name = e_names[0]
        if name == "e":
            t = 2 * np.pi * np.arange(16) / 16
            probes = [jnp.array([r * np.cos(a), r * np.sin(a)]) for r in edge_radii for a in t]
        else:
            probes = [jnp.asarray(sg * r) for r in edge_radii for sg in (-1.0, 1.0)]
        if probes:
            m = len(probes)
            stacked = {k: jnp.broadcast_to(theta[k], (m,) + jnp.shape(theta[k])) for k in names}
            stacked[name] = jnp.stack(probes).astype(jnp.result_type(theta[name]))
            x_edge = _flat_inverse(transforms, names, stacked)
            lp_edge = -jax.vmap(f)(x_edge)
            beaten = jnp.nanmax(jnp.where(jnp.isfinite(lp_edge), lp_edge, -jnp.inf)) > lps[w] + 1e-9
            status = jnp.where((status == FitStatus.CONVERGED) & beaten, FitStatus.ON_BOUNDARY, status).astype(jnp.int32)
    return theta, flats[w], lps[w], gns[w], decs[w], hs[w], n_iters[w], order[w], status


#: (galaxy, start) pairs per group in the robust fit's BFGS stage: groups run one after another
#: (``lax.map``), the pairs of a group together (``vmap``). A batched ``while_loop`` runs until
#: its slowest member ends, so one long fit (a needle-like ML stamp at low S/N running to
#: ``maxiter``) would hold up the whole chunk; in groups of 8 it holds up 7 others. Measured on
#: 128 paper stamps, 2 cores: ν = 10 MLE with 3 starts 2.7 s against 17 s for one ``vmap`` over
#: every pair; ν = 20 MAP with 1 start 0.55 s against 0.55 s; compile time unchanged.
START_GROUP = 8


def _group_size(m: int) -> int:
    """The largest power of two ``<= START_GROUP`` dividing ``m`` (no remainder group to compile)."""
    return math.gcd(m, START_GROUP)  # START_GROUP is a power of two


def _robust_batch(images, sig, *, per_gal: bool, **settings):
    """The robust fit of a batch: candidates per galaxy (``vmap``), then BFGS, polish and
    diagnosis over every (galaxy, start) pair in groups of :data:`START_GROUP` (a
    ``lax.map`` over groups of a ``vmap``), then the pick per galaxy (``vmap``).

    Each galaxy's result is the same as from a per-galaxy fit with its own ``vmap`` over starts
    (to rounding); BFGS's nested while loops are batched once, not twice (a ``vmap`` over starts
    inside the ``vmap`` over galaxies), which cuts the time to trace and compile the fit by
    about a third."""
    s_ax = 0 if per_gal else None
    x0s, f_scale, order = jax.vmap(partial(_fit_starts, **settings), in_axes=(0, s_ax))(images, sig)
    n, n_s = x0s.shape[:2]
    m = n * n_s
    b = _group_size(m)

    def grouped(a):  # galaxy-major pairs, as x0s.reshape, in (m // b, b) groups
        return jnp.repeat(a, n_s, axis=0).reshape((m // b, b) + a.shape[1:])

    one = partial(_fit_from_start, **settings)
    x0g = x0s.reshape((m // b, b) + x0s.shape[2:])
    if per_gal:
        ends = jax.lax.map(lambda a: jax.vmap(one)(*a), (grouped(images), grouped(sig), x0g, grouped(f_scale)))
    else:
        ends = jax.lax.map(lambda a: jax.vmap(one, in_axes=(0, None, 0, 0))(a[0], sig, a[1], a[2]), (grouped(images), x0g, grouped(f_scale)))
    ends = jax.tree_util.tree_map(lambda a: a.reshape((n, n_s) + a.shape[2:]), ends)
    return jax.vmap(partial(_fit_pick, **settings), in_axes=(0, s_ax, 0, 0))(images, sig, ends, order)


# --------------------------------------------------------------------------------------
# fast path: Levenberg–Marquardt on the Gaussian likelihood, fixed iteration count
# --------------------------------------------------------------------------------------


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


def gaussian_observation(model: Callable, params: dict, obs_site: str = "image", **model_kwargs: Any) -> tuple:
    """Mean, sigma and mask weights of a model's Gaussian observation site at ``params``.

    Runs ``model`` under ``handlers.substitute(data=params)`` + ``trace`` and unwraps the
    site's ``Normal`` (through ``mask`` / ``to_event``).

    Returns:
        tuple: ``(loc, scale, weight, trace)`` -- the site's mean and standard deviation
        (broadcast to the site's shape), 1/0 mask weights, and the full trace.

    Raises:
        ShapesValueError: no such site, or it is not Gaussian.
    """
    tr = handlers.trace(handlers.seed(handlers.substitute(model, data=params), jax.random.PRNGKey(0))).get_trace(**model_kwargs)
    if obs_site not in tr:
        raise ShapesValueError(f"model has no site {obs_site!r}; sites: {sorted(tr)}")
    loc, scale, mask = _unwrap_normal(tr[obs_site]["fn"])
    w = jnp.ones(jnp.shape(loc)) if mask is None else jnp.broadcast_to(jnp.asarray(mask, float), jnp.shape(loc))
    return loc, scale, w, tr


#: Relative slack in the step acceptance test of the fast path: within the quadratic region
#: of the mode a Newton step changes f by less than its rounding error.
_F_SLACK = 1e-13


def _no_worse(f_new, f_ref):
    """``f_new`` did not exceed ``f_ref`` by more than its rounding error (a kept step, not progress)."""
    return f_new <= f_ref + _F_SLACK * jnp.maximum(1.0, jnp.abs(f_ref))


def _fit_one_fast(image, noise_sigma, *, model, kwargs, key, iterations, tol, boundary, exact_steps=1, coarse=(), at_mode=None,
                  judge_last=True):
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
    grows tenfold. Fixed length (``lax.scan``): no data-dependent loops under ``vmap``.

    ``coarse`` (``(name, value)`` pairs) overrides model arguments in the Gauss–Newton steps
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

    ``judge_last=False`` (the quick first pass of :func:`fit_map`): the last proposed step is
    diagnosed directly, with no separate evaluation of $f$ to judge it; if it did not decrease
    $f$ the galaxy is reported ``MAX_ITERATIONS`` (and refitted by the caller), so a
    ``CONVERGED`` result is the same point the judged diagnosis would return.

    ``at_mode(theta_flat, jac, hess_mu, weight, log_prior)``, if given, is evaluated on the
    diagnosis's own derivatives of the mean at the returned mode (model parameters,
    $\partial\mu_p/\partial\theta_j$ and $\partial^2\mu_p/\partial\theta_j\partial\theta_k$, no
    extra pass through the renderer) and its output is appended to the result.
    """
    sites = _latent_sites(model, kwargs, image, noise_sigma, key)
    names = tuple(sorted(sites))
    transforms = {k: biject_to(sites[k]["fn"].support) for k in names}
    model_kw = dict(image=image, noise_sigma=noise_sigma, **kwargs)
    cands = _candidates(sites, image, (), 0, float(kwargs.get("pixel_scale", 1.0)))
    x_cands = _flat_inverse(transforms, names, {k: jnp.stack([c[k] for c in cands]) for k in names})
    _, unravel_x = ravel_pytree({k: transforms[k].inv(cands[0][k]) for k in names})
    _, unravel_t = ravel_pytree({k: cands[0][k] for k in names})
    d = image.ravel()

    def constrain(xf):
        x = unravel_x(xf)
        return {k: transforms[k](x[k]) for k in names}

    def observe(theta, kw=model_kw):
        loc, scale, w, _ = gaussian_observation(model, theta, "image", **kw)
        return loc.ravel(), (w / scale**2).ravel()

    coarse_kw = {**model_kw, **dict(coarse)}

    _, scale0, mask0, tr0 = gaussian_observation(model, constrain(x_cands[0]), "image", **model_kw)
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

    def terms(mean_fn, lp_fn, z, exact: bool, derivs: bool = False, curv_fn=None):
        """f, ∇f and curvature at z for mean μ(z) and log prior lp(z) (any parametrisation);
        with ``derivs``, also (∂μ, ∂²μ). With ``curv_fn`` (and ``exact``), ∂²μ in the
        residual curvature is that of the mean ``curv_fn`` (a cheaper approximation)."""
        def mu_aux(t):
            m = mean_fn(t)
            return m, m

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
        out = (jnp.where(jnp.isfinite(f), f, jnp.inf), g, 0.5 * (h + h.T))
        return out + ((jac, hmu), f) if derivs else out

    mean_x = lambda xf: observe(constrain(xf))[0]  # noqa: E731
    mean_gn = (lambda xf: observe(constrain(xf), coarse_kw)[0]) if coarse else mean_x  # noqa: E731
    lp_x = lambda xf: log_prior(constrain(xf))  # noqa: E731

    k = x_cands.shape[1]
    eye = jnp.eye(k)

    def propose(x_acc, f_acc, g, h, lam):
        """Levenberg–Marquardt step from the accepted point (|eigenvalues| of the curvature)."""
        evals, evecs = jnp.linalg.eigh(h)
        curv = jnp.maximum(jnp.abs(evals), 1e-12 * jnp.max(jnp.abs(evals)))
        hp = (evecs * curv) @ evecs.T
        delta = -jnp.linalg.solve(hp + lam * jnp.diag(jnp.diag(hp)), g)
        x_new = jnp.where(jnp.all(jnp.isfinite(delta)), x_acc + delta, x_acc)
        return (x_acc, f_acc, g, h, lam, x_new)

    def judge(carry, f_t, g_t, h_t):
        x_acc, f_acc, g, h, lam, x_try = carry
        accept = _no_worse(f_t, f_acc)
        x_acc, f_acc, g, h = (jnp.where(accept, a, b) for a, b in ((x_try, x_acc), (f_t, f_acc), (g_t, g), (h_t, h)))
        lam = jnp.clip(jnp.where(accept, lam * 0.1, lam * 10.0), 1e-12, 1e12)
        return x_acc, f_acc, g, h, lam

    def make_step(exact: bool):
        mean_fn = mean_x if exact else mean_gn
        curv_fn = mean_gn if (exact and coarse) else None  # the residual curvature from the cheaper model

        def step(carry, _):
            return propose(*judge(carry, *terms(mean_fn, lp_x, carry[5], exact, curv_fn=curv_fn))), None
        return step

    n_gn = max(iterations - exact_steps, 0)
    if coarse:
        # starts: the moments estimate and the round galaxy; keep the better under the model itself
        f0 = jax.vmap(lambda xf: 0.5 * jnp.sum(weight * (d - mean_x(xf)) ** 2) - lp_x(xf))(x_cands)
        best = jnp.argmin(jnp.where(jnp.isfinite(f0), f0, jnp.inf))
        x_start = x_cands[best]
        carry = (x_start, jnp.inf, jnp.zeros(k), eye, jnp.asarray(1e-3), x_start)
    else:
        # the first step's linearisation at both starts; keep the better (its f is the comparison)
        first_exact = n_gn == 0
        f0, g0, h0 = jax.vmap(lambda xf: terms(mean_x, lp_x, xf, first_exact))(x_cands)
        best = jnp.argmin(f0)
        x_start = x_cands[best]
        start = (x_start, jnp.inf, jnp.zeros(k), eye, jnp.asarray(1e-3), x_start)
        carry = propose(*judge(start, f0[best], g0[best], h0[best]))
        if first_exact:
            exact_steps = exact_steps - 1
        else:
            n_gn = n_gn - 1
    if n_gn:
        carry, _ = jax.lax.scan(make_step(False), carry, None, length=n_gn)
        if coarse:  # the accepted point's f under the model itself, so the exact steps compare like with like
            x_acc = carry[0]
            f_exact = 0.5 * jnp.sum(weight * (d - mean_x(x_acc)) ** 2) - lp_x(x_acc)
            carry = (x_acc, jnp.where(jnp.isfinite(f_exact), f_exact, jnp.inf)) + carry[2:]
    if exact_steps:
        carry, _ = jax.lax.scan(make_step(True), carry, None, length=exact_steps)
    x_acc, f_acc, _, _, _, x_try = carry
    # The last proposed step is not yet judged: diagnose both end points in the model's
    # parameters and keep the better (exact Hessian for the status and the result), or, with
    # judge_last=False, the proposal alone (not CONVERGED unless it decreased f).
    mean_t = lambda tf: observe(unravel_t(tf))[0]  # noqa: E731
    lp_t = lambda tf: log_prior(unravel_t(tf))  # noqa: E731
    t_try = ravel_pytree(constrain(x_try))[0]

    def improves(f_new):
        return jnp.isfinite(f_new) & _no_worse(f_new, f_acc)

    if judge_last:
        t_acc = ravel_pytree(constrain(x_acc))[0]
        f_t = 0.5 * jnp.sum(weight * (d - mean_t(t_try)) ** 2) - lp_t(t_try)
        theta_flat = jnp.where(improves(f_t), t_try, t_acc)
    else:
        theta_flat = t_try
    f, g, h, (jac, hmu), f_raw = terms(mean_t, lp_t, theta_flat, True, derivs=True)
    theta = unravel_t(theta_flat)
    status, gn, dec = _status(theta, names, -f, -g, h, tol, boundary)
    if not judge_last:
        status = jnp.where((status == FitStatus.CONVERGED) & ~improves(f), jnp.int32(FitStatus.MAX_ITERATIONS), status)
    lp = log_norm - f_raw
    out = (theta, theta_flat, lp, gn, dec, h, jnp.int32(iterations), best.astype(jnp.int32), status)
    if at_mode is not None:
        out = out + (at_mode(theta_flat, jac, hmu, weight, lp_t),)
    return out


def _status(theta, names, lp, g, h, tol, boundary):
    """FitStatus code, gradient norm and Newton decrement at a candidate mode."""
    theta_flat, _ = ravel_pytree(theta)
    pd = jnp.min(jnp.linalg.eigvalsh(h)) > 0
    dec = g @ jnp.linalg.solve(h, g)
    finite = jnp.isfinite(lp) & jnp.all(jnp.isfinite(theta_flat)) & jnp.all(jnp.isfinite(g)) & jnp.all(jnp.isfinite(h))
    on_edge = jnp.array(False)
    for k in names:
        if k in ELLIPTICITY_SITES:
            on_edge = on_edge | (jnp.linalg.norm(jnp.atleast_1d(theta[k])) > 1.0 - boundary)
    status = jnp.where(
        ~finite,
        FitStatus.NON_FINITE,
        jnp.where(
            on_edge,
            FitStatus.ON_BOUNDARY,
            jnp.where(~pd, FitStatus.NOT_A_MAXIMUM, jnp.where(dec < tol, FitStatus.CONVERGED, FitStatus.MAX_ITERATIONS)),
        ),
    ).astype(jnp.int32)
    return status, jnp.linalg.norm(g), dec


def _freeze(obj: Any) -> Any:
    """A hashable fingerprint of model arguments (values, not identities, where possible)."""
    if obj is None or isinstance(obj, (str, bool, int, float, complex)):
        return (type(obj).__name__, obj)
    if isinstance(obj, (tuple, list)):
        return ("seq", tuple(_freeze(o) for o in obj))
    if isinstance(obj, dict):
        return ("dict", tuple(sorted((str(k), _freeze(v)) for k, v in obj.items())))
    if isinstance(obj, (np.ndarray, jax.Array, np.generic)):
        if isinstance(obj, jax.core.Tracer):
            return ("id", id(obj))
        a = np.asarray(obj)
        return ("array", a.shape, str(a.dtype), a.tobytes())
    if isinstance(obj, numpyro.distributions.Distribution):
        leaves, treedef = jax.tree_util.tree_flatten(obj)
        return ("dist", type(obj).__qualname__, str(treedef), tuple(_freeze(v) for v in leaves))
    if callable(obj):
        return ("callable", id(obj))
    return ("id", id(obj))


_RUNNERS: dict = {}
_MAX_RUNNERS = 32


def _split_distributions(kwargs: dict) -> tuple[dict, dict]:
    """Model arguments that are Distributions with array parameters (passed to the compiled fit
    as traced pytrees, so priors that differ only in their parameters, e.g. ``σ_e = 0.3`` and
    ``0.2``, share one compilation) vs the rest (static: part of the compilation key, since a
    model may need their concrete values, as ``galaxy_model`` does with a fixed ``size``)."""
    traced, static = {}, {}
    for k, v in kwargs.items():
        leaves = jax.tree_util.tree_leaves(v) if isinstance(v, numpyro.distributions.Distribution) else None
        if leaves is not None and all(isinstance(a, (jax.Array, np.ndarray)) and not isinstance(a, jax.core.Tracer) for a in leaves):
            traced[k] = v
        else:
            static[k] = v
    return traced, static


def _runner(model, kwargs, settings: dict, per_gal: bool, method: str = "robust"):
    """A jitted, vmapped single-galaxy fit ``run(images, sig)``, compiled once per model, static
    arguments and settings (cached on their values); Distribution arguments are traced."""
    traced, static = _split_distributions(kwargs)
    key = (id(model), _freeze(static), tuple(sorted(traced)), _freeze(settings), per_gal, method)
    if key not in _RUNNERS:
        if method == "robust":

            def run(images, sig, dists):
                return _robust_batch(images, sig, per_gal=per_gal, model=model, kwargs={**static, **dists}, **settings)

        else:

            def run(images, sig, dists):
                one = partial(_fit_one_fast, model=model, kwargs={**static, **dists}, **settings)
                return jax.vmap(one, in_axes=(0, 0 if per_gal else None))(images, sig)

        if len(_RUNNERS) >= _MAX_RUNNERS:
            old = next(iter(_RUNNERS))
            _RUNNERS.pop(old)
            _WARM.difference_update({w for w in _WARM if w[0] == old})  # a new jit object traces again
        _RUNNERS[key] = (model, jit(run))  # holding the model keeps its id unique
    run = _RUNNERS[key][1]

    def call(images, sig):
        return run(images, sig, traced)

    call.key, call.traced = key, traced  # for _run_chunks: which compiled program this is
    return call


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


def fit_map(
    model: Callable,
    images: jax.Array,
    *,
    noise_sigma: jax.Array,
    radii: tuple[float, ...] = (0.25, 0.5, 0.75, 0.9, 0.97),
    n_angles: int = 8,
    n_starts: int = 3,
    maxiter: int = 50,
    gtol: float = 1e-5,
    newton_steps: int | None = None,
    tol: float = 1e-16,
    boundary: float = 1e-3,
    edge_radii: tuple[float, ...] = (0.99, 0.995, 0.999),
    batch_size: int | str = "auto",
    key: jax.Array | None = None,
    nan_policy: str = "raise",
    method: str = "robust",
    iterations: int | None = None,
    exact_steps: int = 3,
    quick: tuple[int, int] | str | None = "auto",
    fallback: bool = True,
    coarse_kwargs: dict | str | None = "auto",
    **model_kwargs: Any,
) -> MapFit:
    r"""Mode of the posterior (or likelihood) of ``model`` for one stamp or a batch.

    Args:
        model: a NumPyro model taking ``image`` and ``noise_sigma`` keywords with an observed
            site ``image`` (e.g. :func:`~numpyro_shapes.models.galaxy_model`).
        images: ``(ny, nx)`` or ``(n, ny, nx)``.
        noise_sigma: pixel noise: a scalar, ``(n,)`` per galaxy, a ``(ny, nx)`` map, or
            ``(n, ny, nx)`` maps.
        radii: radii of the polar grid of candidate ellipticities (1-D models: ``±radii``).
        n_angles: angles per radius of that grid.
        n_starts: BFGS runs per galaxy, from the best candidates (the log density is
            evaluated at every candidate: the adaptive-moments estimate, ``e = 0`` and the grid).
        maxiter: BFGS iteration limit per start.
        gtol: BFGS gradient tolerance (the basin only; Newton steps give the precision).
        newton_steps: Newton polishing steps after BFGS (default 6 for up to two free
            parameters, else 12).
        tol: convergence threshold on the Newton decrement ``λ²`` (posterior-width units).
        boundary: a fit with ``1 - |e| < boundary`` is flagged ``ON_BOUNDARY``.
        edge_radii: ellipticity moduli probed (16 angles each) after the fit: if the density
            there beats the mode found, the supremum is at the edge and the galaxy is flagged
            ``ON_BOUNDARY`` (``()`` switches the probe off).
        batch_size: galaxies per compiled chunk (bounds memory for large catalogues), or
            ``"auto"`` (default): :func:`auto_batch_size` of the number of free parameters and
            pixels, 512 for the paper's 2-free 10 x 10 stamps and 128 with 6 free. Chunks run
            on two threads; the fastest chunk is the one whose derivative arrays (their size
            grows with free parameters x pixels) stay in cache (``docs/api/fit.md``).
        key: PRNG key for the median initialisation of non-ellipticity sites.
        nan_policy: ``"raise"`` (default) rejects NaN/inf pixels with a typed error;
            ``"flag"`` fits every stamp and flags those galaxies ``NON_FINITE``, leaving the
            rest of the batch untouched.
        method: ``"robust"`` (default): the candidate grid, NumPyro BFGS from the best
            ``n_starts``, Newton polish and the edge probe, for any model. ``"fast"``: for a
            Gaussian observation site with a fixed noise scale only: two starts (moments,
            round), ``iterations`` Levenberg–Marquardt steps on forward-mode Jacobians (the
            last ``exact_steps`` with the exact Hessian) and the same diagnosis (no grid, no
            edge probe); about ten times faster, meant for large catalogues at S/N ≳ 15.
        iterations: steps of ``method="fast"`` (default 8 for up to two free parameters,
            else 16), the last ``exact_steps`` of them with the exact Hessian.
        exact_steps: exact-Hessian (Newton) steps at the end of ``method="fast"``.
        quick: ``(iterations, exact_steps)`` of a shorter first pass of ``method="fast"``:
            every galaxy is fitted with it first and only those it leaves short of
            ``CONVERGED`` (the same test, ``λ² < tol`` at the exact Hessian) are fitted again,
            from their starts, with ``iterations`` and ``exact_steps``. ``"auto"`` (default):
            ``(5, 2)`` for up to two free parameters, else ``(8, 2)``; ``None``: one pass.
            The refits run in chunks of ``min(batch_size, 256)`` whatever their number, so
            they add one compilation, not one per count.
        fallback: with ``method="fast"``, refit every galaxy that did not converge with
            ``method="robust"`` (so the flags are the robust path's).
        coarse_kwargs: with ``method="fast"``, model arguments that override ``model_kwargs``
            in the Gauss–Newton steps, for a cheaper model far from the mode (e.g.
            ``{"quad_order": 4}`` for :func:`~numpyro_shapes.models.galaxy_model`), and in
            the residual-curvature term $\sum_p w_p r_p\,\partial^2\mu_p$ of the exact
            steps (their objective, gradient and Gauss–Newton term are the model's as given).
            The diagnosis uses the model as given, so the mode, its Hessian and its status
            are the model's own. ``"auto"`` (default): the model's own
            ``coarse_kwargs`` attribute (``galaxy_model`` has ``{"quad_order": 4}``), unless
            ``model_kwargs`` sets any of those arguments itself, ``method`` is not ``"fast"``
            or ``exact_steps`` is 0; ``None``: no coarse steps.
        **model_kwargs: fixed arguments of ``model`` (``flux=``, ``prior=``, ``free=``, ...).

    Returns:
        :class:`MapFit` with a leading galaxy axis (length 1 for a single stamp).

    Raises:
        ShapesPrecisionError: x64 is off.
        ShapesValueError / ShapesShapeError: bad images or ``noise_sigma``.
    """
    args = dict(locals())
    return _fit_map(None, args.pop("model"), args.pop("images"), args.pop("noise_sigma"), args.pop("model_kwargs"), **args)[0]


def _fit_with(at_mode, model, images, *, noise_sigma, **kwargs):
    """:func:`_fit_map` with :func:`fit_map`'s arguments and defaults (``kwargs``: its options and the model's)."""
    bound = inspect.signature(fit_map).bind(model, images, noise_sigma=noise_sigma, **kwargs)
    bound.apply_defaults()
    a = dict(bound.arguments)
    return _fit_map(at_mode, a.pop("model"), a.pop("images"), a.pop("noise_sigma"), a.pop("model_kwargs"), **a)


def _fit_map(at_mode, model, images, noise_sigma, model_kwargs, *, radii, n_angles, n_starts, maxiter, gtol, newton_steps,
             tol, boundary, edge_radii, batch_size, key, nan_policy, method, iterations, exact_steps, quick, fallback,
             coarse_kwargs):
    """:func:`fit_map`, plus ``at_mode`` (``method="fast"`` only; see :func:`_fit_one_fast`).

    Returns:
        tuple: ``(MapFit, extra, fast_rows)``: ``extra`` is ``at_mode``'s output per galaxy
        (``None`` without it) and ``fast_rows`` the ``(n,)`` mask of rows whose result (and
        ``extra``) is the fast path's; the others were refitted by the robust fallback and
        their ``extra`` is not theirs.
    """
    require_x64("fit_map")
    if method not in ("robust", "fast"):
        raise ShapesValueError(f"method must be 'robust' or 'fast', got {method!r}")
    if isinstance(coarse_kwargs, str):
        coarse_kwargs = _auto_coarse(coarse_kwargs, model, model_kwargs, method, exact_steps)
    if coarse_kwargs and method != "fast":
        raise ShapesValueError("coarse_kwargs applies to method='fast' only")
    if iterations is not None and (int(iterations) < 1 or not 0 <= int(exact_steps) <= int(iterations)):
        raise ShapesValueError(f"need iterations >= 1 and 0 <= exact_steps <= iterations, got {iterations!r}, {exact_steps!r}")
    if nan_policy not in ("raise", "flag"):
        raise ShapesValueError(f"nan_policy must be 'raise' or 'flag', got {nan_policy!r}")
    if nan_policy == "raise":
        shape = check_image("images", images)
    else:  # non-finite stamps are fitted and come back flagged NON_FINITE
        shape = tuple(jnp.shape(images))
        if len(shape) not in (2, 3) or min(shape) == 0:
            raise ShapesShapeError(f"images must be 2-D or 3-D and non-empty, got shape {shape}")
    images = jnp.asarray(images, dtype=jnp.float64)
    if len(shape) == 2:
        images = images[None]
    n, ny, nx = images.shape
    check_positive("noise_sigma", noise_sigma)
    sig = jnp.asarray(noise_sigma, dtype=jnp.float64)
    if sig.ndim == 1:
        if sig.shape[0] != n:
            raise ShapesShapeError(f"noise_sigma of shape {sig.shape} must have one value per galaxy ({n})")
        sig = sig[:, None, None]
    try:
        sig = jnp.broadcast_to(sig, (n, ny, nx)) if sig.ndim == 3 else sig
        jnp.broadcast_shapes(sig.shape, (n, ny, nx))
    except ValueError:
        raise ShapesShapeError(f"noise_sigma of shape {jnp.shape(noise_sigma)} does not broadcast to images {(n, ny, nx)}") from None
    per_gal = sig.ndim == 3
    if not (isinstance(batch_size, str) and batch_size == "auto"):
        check_integer("batch_size", batch_size, minimum=1, note="or 'auto'")
    key = jax.random.PRNGKey(0) if key is None else key

    # The first stamp, taken on the host: an eager ``images[0]`` compiles a slice for every new n.
    image0 = jax.device_put(np.asarray(images)[0])
    sig0 = jax.device_put(np.asarray(sig)[0]) if per_gal else sig
    spec = _spec_of(model, model_kwargs, image0, sig0, key)
    if isinstance(batch_size, str):
        batch_size = auto_batch_size(len(spec.flat_names), ny * nx)
    few = len(spec.flat_names) <= 2
    if iterations is None:
        iterations = max(8 if few else 16, int(exact_steps))
    if newton_steps is None:
        newton_steps = 6 if few else 12
    settings = dict(
        key=key, radii=tuple(float(r) for r in radii), n_angles=int(n_angles), n_starts=int(n_starts),
        maxiter=int(maxiter), gtol=float(gtol), newton_steps=int(newton_steps), tol=float(tol),
        boundary=float(boundary), edge_radii=tuple(float(r) for r in edge_radii),
    )
    if method == "fast":
        _check_fixed_scale(model, model_kwargs, image0, sig0, key)
        coarse = tuple(sorted(dict(coarse_kwargs or {}).items()))
        if coarse and int(exact_steps) < 1:
            raise ShapesValueError("coarse_kwargs needs exact_steps >= 1 (the exact steps make the mode the model's own)")
        fast = dict(key=key, iterations=int(iterations), tol=float(tol), boundary=float(boundary), exact_steps=int(exact_steps),
                    coarse=coarse)
        if at_mode is not None:
            fast["at_mode"] = at_mode
        passes = [fast]
        q = _quick_schedule(quick, few, int(iterations), int(exact_steps))
        if q is not None:
            passes.insert(0, dict(fast, iterations=q[0], exact_steps=q[1], judge_last=False))
        out, rows = None, np.arange(n)
        # Rows are gathered and scattered on the host: jnp's ``images[rows]`` and ``.at[rows].set``
        # would compile a small program for every new count of rows left to refit.
        host_images, host_sig = np.asarray(images), (np.asarray(sig) if per_gal else None)
        for settings_k in passes:  # each pass refits, from its starts, what the last left unconverged
            refit = out is not None  # fixed-length chunks: one compilation however many rows come back
            imgs, sub = (host_images[rows], host_sig[rows] if per_gal else sig) if refit else (images, sig)
            bs = min(int(batch_size), _REFIT_CHUNK) if refit else int(batch_size)
            got = _run_chunks(_runner(model, model_kwargs, settings_k, per_gal, "fast"), imgs, sub, per_gal, bs, exact=refit)
            out = got if out is None else _set_rows(out, rows, got)
            rows = rows[np.asarray(got[8]) != FitStatus.CONVERGED]
            if not rows.size:
                break
        out, extra = (out[:9], out[9]) if at_mode is not None else (out, None)
        fast_rows = np.ones(n, bool)
        redo = rows
        if fallback and redo.size:
            sub = host_sig[redo] if per_gal else sig
            bs = min(int(batch_size), _FALLBACK_CHUNK)  # fixed length: one compilation for any count
            again = _run_chunks(_runner(model, model_kwargs, settings, per_gal), host_images[redo], sub, per_gal, bs, exact=True)
            out = _set_rows(out, redo, again)
            fast_rows[redo] = False
    else:
        if at_mode is not None:
            raise ShapesValueError("at_mode needs method='fast'")
        out = _run_chunks(_runner(model, model_kwargs, settings, per_gal), images, sig, per_gal, int(batch_size))
        extra, fast_rows = None, np.zeros(n, bool)
    theta, flat, lp, gn, dec, h, nit, best, status = jax.tree_util.tree_map(jax.device_put, out)
    noise_out = sig if per_gal else jnp.broadcast_to(sig, (n,) + sig.shape)
    return MapFit(theta, flat, lp, gn, dec, h, nit, best, status, noise_out, spec), extra, fast_rows


def _auto_coarse(spec: str, model: Callable, model_kwargs: dict, method: str, exact_steps: Any) -> dict | None:
    """``coarse_kwargs="auto"``: the model's ``coarse_kwargs`` attribute where it applies, else ``None``."""
    if spec != "auto":
        raise ShapesValueError(f"coarse_kwargs must be 'auto', None or a dict of model arguments, got {spec!r}")
    own = dict(getattr(model, "coarse_kwargs", None) or {})
    try:
        exact = int(exact_steps)
    except (TypeError, ValueError):
        return None  # the caller's checks report a bad exact_steps
    if not own or method != "fast" or exact < 1 or any(k in model_kwargs for k in own):
        return None
    return own


def _quick_schedule(quick, few: bool, iterations: int, exact_steps: int) -> tuple[int, int] | None:
    """``(iterations, exact_steps)`` of the quick first pass, or ``None`` (no shorter pass to make)."""
    if isinstance(quick, str):
        if quick != "auto":
            raise ShapesValueError(f"quick must be 'auto', None or (iterations, exact_steps), got {quick!r}")
        quick = (5, 2) if few else (8, 2)
    if quick is None:
        return None
    try:
        q_it, q_ex = (int(v) for v in quick)
    except (TypeError, ValueError):
        raise ShapesValueError(f"quick must be 'auto', None or (iterations, exact_steps), got {quick!r}") from None
    if q_it < 1 or not 0 <= q_ex <= q_it:
        raise ShapesValueError(f"quick needs iterations >= 1 and 0 <= exact_steps <= iterations, got {quick!r}")
    return None if (q_it, q_ex) == (iterations, exact_steps) or q_it > iterations else (q_it, q_ex)


#: ``free parameters x pixels x galaxies`` per compiled chunk of :func:`auto_batch_size`.
_AUTO_BATCH_BUDGET = 102_400


def auto_batch_size(n_free: int, n_pixels: int) -> int:
    r"""The default chunk length of :func:`fit_map`: the largest power of two with
    $k\,N_\mathrm{pix}\,B \le 102400$ ($k$ free parameters, $N_\mathrm{pix}$ pixels per stamp),
    between :data:`MIN_CHUNK` and 512.

    The fit's largest arrays, the second derivatives of the mean, hold $k^2 N_\mathrm{pix}$
    numbers per galaxy; a chunk is fastest when they stay in cache. Measured on the 2-core CPU
    (10 x 10 stamps, ``method="fast"``, every chunk length in one process, 2026-12-22): with 2
    free parameters 512 was fastest (14.6k gal/s; 256: 13.9k, 128: 12.6k) and with 6 free 128
    (5.5k gal/s; 64: 5.3k, 256: 4.8k, 512: 3.8k); the robust path was the same at 128 and 512.
    The rule gives 512 and 128 there (``docs/api/fit.md``)."""
    b = _AUTO_BATCH_BUDGET // max(int(n_free) * int(n_pixels), 1)
    return int(min(512, max(MIN_CHUNK, 1 << max(int(b), 1).bit_length() - 1)))


#: Chunk length of the second pass of ``method="fast"`` (the quick pass's unconverged rows).
_REFIT_CHUNK = 256

#: Chunk length of ``method="fast"``'s robust fallback (the few rows the fast passes leave
#: unconverged): one fixed length, so the robust program compiles once whatever their count,
#: and short, because the robust path is slow (44-238 gal/s) and a chunk runs in full.
_FALLBACK_CHUNK = 32

#: Smallest compiled chunk: fewer stamps are padded up to it, so small calls (a handful of
#: fallback refits, a short S/N point) share one compilation instead of compiling per size.
MIN_CHUNK = 32


def chunk_size(n: int, batch_size: int) -> int:
    """Compiled chunk length for ``n`` rows: ``n`` rounded up to a power of two, at least
    :data:`MIN_CHUNK`, at most ``batch_size``. Only ``log2(batch_size / MIN_CHUNK) + 1``
    distinct lengths ever occur, so varying ``n`` does not recompile for every new size."""
    b = max(int(batch_size), 1)
    return min(b, max(MIN_CHUNK, 1 << max(int(n) - 1, 0).bit_length()))


def _chunk_length(n: int, batch_size: int, exact: bool) -> int:
    """The compiled chunk length :func:`map_chunks` uses for ``n`` rows."""
    return max(int(batch_size), 1) if exact else chunk_size(max(int(n), 1), batch_size)


def map_chunks(run: Callable, arrays: tuple, batch_size: int, *, threads: int = 2, exact: bool = False, first_alone: bool = True):
    """``run(*chunk)`` over fixed-length chunks of the leading axis of ``arrays``, concatenated.

    The last (or only) chunk is padded by repeating its last row and the padding is dropped from
    the output, so every call reuses one compilation per :func:`chunk_size`. With more than one
    chunk they are dispatched from ``threads`` threads so both CPU cores work (XLA's CPU backend
    keeps one elementwise kernel on about one core); peak memory stays bounded by ``threads``
    chunks, whatever the catalogue size. ``exact=True`` uses ``batch_size`` itself as the chunk
    length (one compilation for every call, however few rows). ``first_alone=False`` (for a
    ``run`` already compiled for this chunk shape: no tracing left to do) sends the first chunk
    to the threads with the rest.
    """
    n = arrays[0].shape[0]
    if n == 0:  # nothing to chunk: vmap handles the empty batch
        return run(*arrays)
    bs = _chunk_length(n, batch_size, exact)

    # Slicing and padding are done in NumPy, and NumPy arrays reach the device by ``device_put``:
    # eager jnp slices, concatenations and ``jnp.asarray`` (jax >= 0.10 stages a NumPy array
    # through a compiled identity) would compile a small program for every new shape.
    arrays = tuple(np.asarray(a) for a in arrays)

    def pad(a, m):
        return a if m == bs else np.concatenate([a, np.broadcast_to(a[-1:], (bs - m,) + a.shape[1:])])

    def chunk(start):
        parts = [a[start : start + bs] for a in arrays]
        m = parts[0].shape[0]
        out = jax.block_until_ready(run(*(jax.device_put(pad(a, m)) for a in parts)))
        return jax.tree_util.tree_map(lambda a: np.asarray(a)[:m], out)

    starts = list(range(0, n, bs))
    # The first chunk runs alone: it traces and compiles ``run``. NumPyro's effect-handler
    # stack is one global per process, so two threads tracing a model at once corrupt each
    # other; every later chunk has the same shape and only executes the compiled program.
    chunks = [chunk(starts[0])] if first_alone or len(starts) == 1 or threads <= 1 else []
    rest = starts[len(chunks):]
    if rest and threads > 1:
        with ThreadPoolExecutor(max_workers=threads) as pool:
            chunks += list(pool.map(chunk, rest))
    else:
        chunks += [chunk(s) for s in rest]
    return jax.tree_util.tree_map(lambda *a: jax.device_put(np.concatenate(a)), *chunks)


def _set_rows(out, rows: np.ndarray, new):
    """Every leaf of ``out`` with ``leaf[rows]`` replaced by ``new``'s, as host arrays.

    A NumPy scatter: ``out.at[rows].set(new)`` on JAX arrays would compile a program for each
    new ``rows.size`` (the refit passes return a different count of rows at every call)."""

    def put(a, b):
        a = np.array(a)  # a writable host copy
        a[rows] = np.asarray(b)
        return a

    return jax.tree_util.tree_map(put, out, new)


#: Runner calls already traced and compiled: (runner key, chunk length, argument shapes).
_WARM: set = set()


def _run_chunks(run, images, sig, per_gal: bool, batch_size: int, exact: bool = False):
    """Apply a compiled runner chunk by chunk (see :func:`map_chunks`); a shared ``sig`` is closed over.

    The first call of a runner for a chunk shape runs its first chunk alone (it traces the
    model); later calls start every chunk on the threads at once, so a catalogue of a few
    chunks keeps both cores busy from the start."""
    n = images.shape[0]
    bs = _chunk_length(n, batch_size, exact)
    dists = jax.tree_util.tree_map(lambda a: (jnp.shape(a), str(jnp.result_type(a))), run.traced)
    warm = (run.key, bs, images.shape[1:], str(images.dtype), jnp.shape(sig), per_gal, str(jax.tree_util.tree_structure(run.traced)),
            tuple(jax.tree_util.tree_leaves(dists)))
    first_alone = warm not in _WARM
    if per_gal:
        out = map_chunks(run, (images, sig), batch_size, exact=exact, first_alone=first_alone)
    else:
        out = map_chunks(lambda img: run(img, sig), (images,), batch_size, exact=exact, first_alone=first_alone)
    if n:
        _WARM.add(warm)
    return out


_FIXED_SCALE: dict = {}


def _check_fixed_scale(model, kwargs, image, noise_sigma, key) -> None:
    """``method="fast"`` needs a Gaussian observation whose sigma does not depend on the latents,
    and a scalar ``handlers.scale`` (if any) on the image site, which it folds into its pixel
    weights.

    The check traces and differentiates the model once, in one small compiled probe (~0.3 s
    for ``galaxy_model``; run op by op it took 4.5 s at the first call); its answer is cached
    per model, arguments and stamp shape, so repeated calls (chunks, S/N points) pay it once."""
    ck = (id(model), _freeze(kwargs), tuple(jnp.shape(image)), tuple(jnp.shape(noise_sigma)))
    if ck not in _FIXED_SCALE:
        if len(_FIXED_SCALE) >= _MAX_RUNNERS:
            _FIXED_SCALE.pop(next(iter(_FIXED_SCALE)))
        _FIXED_SCALE[ck] = (model, _fast_path_refusal(model, kwargs, image, noise_sigma, key))  # holding the model keeps its id unique
    if _FIXED_SCALE[ck][1] is not None:
        raise ShapesValueError(_FIXED_SCALE[ck][1])


def _fast_path_refusal(model, kwargs, image, noise_sigma, key) -> str | None:
    """Why ``method="fast"`` cannot fit this model (``None`` if it can).

    One small compiled probe (traced once, run once) rather than the same work op by op: the
    model run eagerly under ``jacfwd`` dispatches (and compiles) a few hundred single
    primitives, several seconds at the first call."""
    info: dict = {}

    def probe(image, noise_sigma):
        sites = _latent_sites(model, kwargs, image, noise_sigma, key)
        flat0, unravel = ravel_pytree({k: v["value"] for k, v in sites.items()})
        tr = gaussian_observation(model, unravel(flat0), "image", image=image, noise_sigma=noise_sigma, **kwargs)[3]
        lik_scale = tr["image"].get("scale")
        info["scale_shape"] = None if lik_scale is None else tuple(jnp.shape(lik_scale))

        def scale(tf):
            return gaussian_observation(model, unravel(tf), "image", image=image, noise_sigma=noise_sigma, **kwargs)[1]

        return jnp.any(jax.jacfwd(scale)(flat0) != 0)

    sigma_moves = bool(jit(probe)(image, noise_sigma))
    if info["scale_shape"] not in (None, ()):
        return (f"method='fast' needs a scalar handlers.scale on the observation site 'image', got shape {info['scale_shape']}; "
                "weight pixels with a noise_sigma map or a mask, or use method='robust'")
    if sigma_moves:
        return "method='fast' needs the observation site's sigma to be fixed (it depends on a latent site); use method='robust'"
    return None
