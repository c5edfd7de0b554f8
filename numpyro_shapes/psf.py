r"""PSFs as Gaussian mixtures: fitted to a PSF image (a star stamp), or a Moffat profile.

A PSF is a :class:`~numpyro_shapes.profiles.PSFMixture`, a sum of $L$ elliptical Gaussians
with amplitudes $b_j$ ($\sum_j b_j = 1$), covariances $P_j$ (ordered (x, y), units of
``pixel_scale`` squared) and offsets $\mathbf{o}_j$ from the centroid,

$$
\mathrm{PSF}(\mathbf{x}) = \sum_{j=1}^{L} b_j\,\mathcal{N}(\mathbf{x};\ \mathbf{o}_j,\ P_j).
$$

It is the PSF *before* the pixel: a galaxy mixture convolved with it is a mixture again
(covariances add, amplitudes multiply) and every term is integrated over the pixels exactly
(:func:`~numpyro_shapes.profiles.mixture_image`, ``galaxy_model(psf=...)``). So a PSF image,
which is the PSF convolved with the pixel, is fitted here by the pixel-integrated mixture
(:func:`psf_image`), and what is returned is the pre-pixel PSF.

* :func:`fit_psf_image`: least squares of the pixel-integrated mixture on a star stamp,
  normalised to unit sum; :class:`PSFFit` with the mixture, its residual (max over pixels of
  $|\text{model} - \text{image}|$ over the image's peak) and convergence; a residual above
  :data:`PSF_RESIDUAL_LIMIT` warns (:class:`~numpyro_shapes.errors.PSFFitWarning`).
* :func:`moffat_psf`: a circular (or sheared) Gaussian-mixture approximation of the Moffat
  profile $I(r) \propto (1 + r^2/\alpha^2)^{-\beta}$ (GalSim's ``galsim.Moffat(beta, fwhm=)``,
  untruncated), fitted to the radial profile at the first call for each ``(beta,
  n_components)`` (:func:`moffat_mixture`).

The maths, the parametrisation and the measured accuracy: ``docs/api/psf.md``.
"""

from __future__ import annotations

import functools
import math
import warnings
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._xla import jit
from .errors import (
    PSFFitWarning,
    ShapesShapeError,
    ShapesValueError,
    check_ellipticity,
    check_finite,
    check_integer,
    check_positive,
    is_concrete,
    require_x64,
)
from .inputs import _galsim_scale, _is_galsim_image
from .profiles import Mixture, PSFMixture, shape_matrix
from .render import MAX_QUAD_ORDER, _check_shape, gaussian_image_cov, quad_order_for_cov

__all__ = [
    "PSF_RESIDUAL_LIMIT",
    "DEFAULT_PSF_COMPONENTS",
    "DEFAULT_MOFFAT_COMPONENTS",
    "PSFFit",
    "fit_psf_image",
    "psf_image",
    "centred_psf",
    "moffat_fwhm_to_alpha",
    "moffat_mixture",
    "moffat_psf",
]

#: Largest residual, $\max_i |\text{model}_i - \text{image}_i| / \max_i \text{image}_i$, that
#: :func:`fit_psf_image` accepts without a :class:`~numpyro_shapes.errors.PSFFitWarning`.
PSF_RESIDUAL_LIMIT = 1e-2
#: Gaussians fitted to a PSF image by default (:func:`fit_psf_image`).
DEFAULT_PSF_COMPONENTS = 3
#: Gaussians of :func:`moffat_psf` by default.
DEFAULT_MOFFAT_COMPONENTS = 4

#: Gauss–Legendre orders the image fit compiles for (the rule of
#: :func:`~numpyro_shapes.render.quad_order_for_cov`, rounded up to one of these), so that a
#: few programs serve every PSF width.
_FIT_ORDERS = (12, 24, 48, MAX_QUAD_ORDER)


class PSFFit(NamedTuple):
    """The result of :func:`fit_psf_image`.

    Attributes:
        psf: the fitted pre-pixel PSF, amplitudes summing to 1, covariances and offsets in
            units of ``pixel_scale`` (squared), offsets ``(x, y)`` from the stamp centre (the
            package's default centroid: :func:`~numpyro_shapes.render.stamp_center`).
        residual: $\\max_i |\\text{model}_i - \\text{image}_i| / \\max_i \\text{image}_i$ over the
            stamp (the image normalised to unit sum, the model the pixel-integrated mixture).
        rms_residual: the root mean square of the same differences over the pixels, over the peak.
        converged: the optimiser met its stopping test within ``maxiter`` with a finite cost (a
            converged fit may still be a poor one: compare ``residual`` with the limit).
        flux: the star's total flux in the image's units: the sum of the image times the fitted
            mixture's total amplitude (the mixture's extrapolation of the flux outside the stamp).
        centroid: the flux-weighted centroid of the mixture, $\\sum_j b_j\\mathbf{o}_j$, ``(x, y)``
            from the stamp centre (units of ``pixel_scale``); :func:`centred_psf` removes it.
        iterations: optimiser trial steps of the start kept, over its quadrature orders.
    """

    psf: PSFMixture
    residual: float
    rms_residual: float
    converged: bool
    flux: float
    centroid: np.ndarray
    iterations: int


# --------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------


def _render(amps: jax.Array, covs: jax.Array, centers: jax.Array, ny: int, nx: int, order: int,
            pixel_scale: float = 1.0) -> jax.Array:
    """$\\sum_j b_j \\int_\\text{pixel} \\mathcal N(\\mathbf x; \\mathbf c_j, P_j)$, one static order."""

    def one(cov, cen):
        return gaussian_image_cov(cov, jnp.ones((), cov.dtype), shape=(ny, nx), center=cen, pixel_scale=pixel_scale,
                                  quad_order=order)

    return jnp.tensordot(amps, jax.vmap(one)(covs, centers), axes=(0, 0))


def _check_psf(name: str, psf: Any) -> PSFMixture:
    if not isinstance(psf, PSFMixture):
        raise ShapesValueError(f"{name} must be a PSFMixture (numpyro_shapes.profiles.PSFMixture), got {type(psf).__name__}")
    if is_concrete(psf):
        b, p = np.asarray(psf.amplitudes), np.asarray(psf.covariances)
        if b.ndim != 1 or b.shape[0] < 1 or p.shape != (b.shape[0], 2, 2):
            raise ShapesShapeError(f"{name}: amplitudes must be (L,) and covariances (L, 2, 2), got {b.shape} and {p.shape}")
        if psf.offsets is not None and np.shape(psf.offsets) != (b.shape[0], 2):
            raise ShapesShapeError(f"{name}: offsets must be (L, 2) or None, got {np.shape(psf.offsets)}")
        check_finite(f"{name}.amplitudes", b)
        check_finite(f"{name}.covariances", p)
        if psf.offsets is not None:
            check_finite(f"{name}.offsets", psf.offsets)
    return psf


def psf_image(
    psf: PSFMixture,
    flux: jax.Array = 1.0,
    *,
    shape: Sequence[int] = (25, 25),
    center: jax.Array | None = None,
    pixel_scale: float = 1.0,
    quad_order: int | None = None,
) -> jax.Array:
    r"""The pixel-integrated PSF (a star of flux $S$), ``image[y, x]``:

    $$P_{yx} = S \sum_j b_j \int_\text{pixel} \mathcal{N}(\mathbf{x};\ \mathbf{x}_c + \mathbf{o}_j,\ P_j)\, d^2x .$$

    Args:
        psf: :class:`~numpyro_shapes.profiles.PSFMixture`.
        flux: $S$.
        shape: ``(ny, nx)``.
        center: $\mathbf{x}_c$, ``(x, y)`` in pixel-edge coordinates (units of ``pixel_scale``);
            default the stamp centre.
        pixel_scale: pixel size (> 0).
        quad_order: Gauss–Legendre nodes per pixel (static); default from the narrowest
            component (:func:`~numpyro_shapes.render.quad_order_for_cov`) when ``psf`` is
            concrete, else :data:`~numpyro_shapes.render.DEFAULT_QUAD_ORDER`.

    Returns:
        ``(ny, nx)`` pixel fluxes.
    """
    ny, nx = _check_shape(shape)
    check_positive("pixel_scale", pixel_scale)
    psf = _check_psf("psf", psf)
    covs = jnp.asarray(psf.covariances)
    if quad_order is None and is_concrete(psf):
        quad_order = quad_order_for_cov(np.asarray(covs), pixel_scale=pixel_scale)
    c0 = jnp.array([0.5 * nx * pixel_scale, 0.5 * ny * pixel_scale], covs.dtype) if center is None else jnp.asarray(center)
    offs = jnp.zeros((covs.shape[0], 2), covs.dtype) if psf.offsets is None else jnp.asarray(psf.offsets, covs.dtype)
    img = _render(jnp.asarray(psf.amplitudes, covs.dtype), covs, c0 + offs, ny, nx, quad_order, pixel_scale)
    return flux * img


def centred_psf(psf: PSFMixture) -> PSFMixture:
    r"""The same PSF moved so that its flux-weighted centroid is at the origin:
    $\mathbf{o}_j \leftarrow \mathbf{o}_j - \sum_k b_k\mathbf{o}_k / \sum_k b_k$ (a star fitted
    off the stamp centre, used for galaxies whose own centroid is the model's)."""
    psf = _check_psf("psf", psf)
    if psf.offsets is None:
        return psf
    b = jnp.asarray(psf.amplitudes)
    o = jnp.asarray(psf.offsets)
    return PSFMixture(psf.amplitudes, psf.covariances, o - jnp.sum(b[:, None] * o, axis=0) / jnp.sum(b))


# --------------------------------------------------------------------------------------
# Fitting a PSF image
# --------------------------------------------------------------------------------------


#: Smallest diagonal of a component's Cholesky factor in the image fit (pixels): a component
#: that would collapse onto a point stays a resolvable Gaussian for the quadrature.
_MIN_WIDTH = 0.05


class _Layout(NamedTuple):
    """Static layout of the parameter vector of the image fit."""

    n: int  # components
    per_component: bool  # one centre per component (else one common centre)
    fixed_center: bool  # the centre is given, not fitted
    max_width: float = math.inf  # the bound W on the Cholesky factor's entries (pixels)


def _max_width(ny: int, nx: int) -> float:
    r"""The widest a component may be: $W = \tfrac12\max(n_y, n_x)$ pixels (an rms width of half
    the stamp's longer side).

    The stamp constrains a component only through the light it puts on the stamp. A component
    much wider than the stamp adds a near-constant level $b/(2\pi\sigma^2)$ to its pixels, and
    the fit can trade $b \propto \sigma^2$ without end: a 3-Gaussian fit to an Airy star
    (whose wings fall as $r^{-3}$, beyond a 33-pixel stamp) ran to $\sigma^2 \approx 10^{20}$
    with $b \approx 10^{13}$, and the mixture normalised to unit sum was that invisible
    component, not the PSF. With the entries of its Cholesky factor bounded by $W$
    ($\sigma_x \le W$, $\sigma_y \le \sqrt2\,W$), a component keeps at least a third of its
    light within $\pm W$ of its centre, so the light it extrapolates beyond the stamp stays
    commensurate with what the stamp shows."""
    return 0.5 * float(max(ny, nx))


def _bounded(t, lo: float, hi: float):
    r"""$lo + (hi - lo)\,\mathrm{sigmoid}(t)$: $\approx lo + hi\,e^t$ while far below ``hi``
    (the log-width steps of the trust region), never above ``hi``."""
    return lo + (hi - lo) * jax.nn.sigmoid(t)


def _unpack(theta: jax.Array, lay: _Layout, center: jax.Array):
    r"""$\theta = (\log b_j,\ t_{11,j},\ t_{21,j},\ t_{22,j},\ \mathbf{c})$ to amplitudes,
    covariances $P_j = \ell_j\ell_j^\top$ and centres (pixel units), with
    $\ell_{11} = w_0 + (W - w_0)\,\sigma(t_{11})$, $\ell_{22}$ alike, and
    $\ell_{21} = W \tanh(t_{21}/W)$: positive-definite, no narrower than $w_0$ =
    ``_MIN_WIDTH`` and no wider than $W$ (:func:`_max_width`); $\ell_{21} \approx t_{21}$ in
    pixels while $|\ell_{21}| \ll W$, so the trust region's steps keep their size."""
    n, hi = lay.n, lay.max_width
    b = jnp.exp(theta[:n])
    if math.isinf(hi):
        a, c, d = _MIN_WIDTH + jnp.exp(theta[n:2 * n]), theta[2 * n:3 * n], _MIN_WIDTH + jnp.exp(theta[3 * n:4 * n])
    else:
        a = _bounded(theta[n:2 * n], _MIN_WIDTH, hi)
        c = hi * jnp.tanh(theta[2 * n:3 * n] / hi)
        d = _bounded(theta[3 * n:4 * n], _MIN_WIDTH, hi)
    covs = jnp.stack([jnp.stack([a * a, a * c], -1), jnp.stack([a * c, c * c + d * d], -1)], -2)
    if lay.fixed_center:
        centers = jnp.broadcast_to(center, (n, 2))
    elif lay.per_component:
        centers = theta[4 * n:].reshape(n, 2)
    else:
        centers = jnp.broadcast_to(theta[4 * n:4 * n + 2], (n, 2))
    return b, covs, centers


def _pack(b, covs, centers, lay: _Layout) -> np.ndarray:
    """The inverse of :func:`_unpack` (widths outside ``(w_0, W)`` moved just inside)."""
    hi = lay.max_width
    a = np.sqrt(covs[:, 0, 0])
    c = covs[:, 0, 1] / a
    d = np.sqrt(covs[:, 1, 1] - c * c)
    if math.isinf(hi):
        ta, tc, td = np.log(np.maximum(a - _MIN_WIDTH, 1e-6)), c, np.log(np.maximum(d - _MIN_WIDTH, 1e-6))
    else:
        def logit(v):
            u = np.clip((v - _MIN_WIDTH) / (hi - _MIN_WIDTH), 1e-9, 1.0 - 1e-9)
            return np.log(u) - np.log1p(-u)

        ta, tc, td = logit(a), hi * np.arctanh(np.clip(c / hi, -1.0 + 1e-9, 1.0 - 1e-9)), logit(d)
    parts = [np.log(b), ta, tc, td]
    if not lay.fixed_center:
        parts.append(centers.reshape(-1) if lay.per_component else centers[0])
    return np.concatenate(parts)


#: Longest step of the image fit in any parameter (log-amplitude, log-width, pixels).
_MAX_STEP = 1.0


class _LMState(NamedTuple):
    theta: jax.Array
    r: jax.Array
    jac: jax.Array
    cost: jax.Array
    lam: jax.Array
    nu: jax.Array
    it: jax.Array
    done: jax.Array


def _levenberg_marquardt(residual, theta0, maxiter, ftol):
    r"""Minimise $\tfrac12\lVert r(\theta)\rVert^2$ by Levenberg–Marquardt: steps
    $(J^\top J + \lambda D)\,\delta = -J^\top r$, $D = \mathrm{diag}\,J^\top J$ (forward-mode
    $J$), with Nielsen's update of $\lambda$ from the gain ratio $\rho$ (actual over predicted
    decrease): $\lambda \leftarrow \lambda\max(\tfrac13, 1 - (2\rho - 1)^3)$ on a step that
    lowers the cost, $\lambda \leftarrow \nu\lambda$, $\nu \leftarrow 2\nu$ on one that does not.
    A step longer than :data:`_MAX_STEP` in any coordinate is shortened to it (a trust region
    in the log-widths, log-amplitudes and pixel coordinates: a component cannot leap to a width
    where it no longer touches the stamp). Done (converged) when an accepted step lowers the
    cost by less than ``ftol`` of itself, or no step lowers it however short
    ($\lambda > 10^{12}$: a minimum to rounding)."""

    def with_value(t):
        r = residual(t)
        return r, r

    def lin(theta):
        jac, r = jax.jacfwd(with_value, has_aux=True)(theta)
        return r, jac

    r0, j0 = lin(theta0)
    dtype = r0.dtype
    cost0 = 0.5 * jnp.sum(r0 * r0)
    s0 = _LMState(theta0, r0, j0, cost0, jnp.asarray(1e-3, dtype), jnp.asarray(2.0, dtype), jnp.asarray(0),
                  ~jnp.isfinite(cost0))

    def cond(s):
        return (~s.done) & (s.it < maxiter)

    def body(s):
        h = s.jac.T @ s.jac
        g = s.jac.T @ s.r
        dg = jnp.diag(h)
        dg = jnp.maximum(dg, 1e-12 * jnp.max(dg) + 1e-300)
        step = jnp.linalg.solve(h + s.lam * jnp.diag(dg), -g)
        step = step * jnp.minimum(1.0, _MAX_STEP / jnp.max(jnp.abs(step)))
        theta = s.theta + step
        r, jac = lin(theta)
        cost = 0.5 * jnp.sum(r * r)
        predicted = -jnp.dot(g, step) - 0.5 * jnp.dot(step, h @ step)  # the quadratic model's decrease
        ok = jnp.isfinite(cost) & (cost < s.cost)
        rho = (s.cost - cost) / jnp.maximum(predicted, 1e-300)
        small = ok & (s.cost - cost <= ftol * s.cost)
        stuck = (~ok) & (s.lam > 1e12)
        lam = jnp.where(ok, s.lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * jnp.clip(rho, 0.0, 1.0) - 1.0) ** 3), s.lam * s.nu)
        return _LMState(
            jnp.where(ok, theta, s.theta), jnp.where(ok, r, s.r), jnp.where(ok, jac, s.jac),
            jnp.where(ok, cost, s.cost), jnp.maximum(lam, 1e-15), jnp.where(ok, 2.0, 2.0 * s.nu),
            s.it + 1, small | stuck,
        )

    return jax.lax.while_loop(cond, body, s0)


@functools.lru_cache(maxsize=None)
def _solver(ny: int, nx: int, lay: _Layout, order: int):
    """The compiled image fit for one stamp shape, parameter layout and quadrature order."""

    def run(theta0, target, center, maxiter, ftol, weight):
        # weight: the relative weights w~ of fit_psf_image (ones without a weight map, which
        # leaves every term as it is: a product with 1 is exact); used: the pixels with w~ > 0
        root, used = jnp.sqrt(weight), (weight > 0).astype(target.dtype)

        def model(theta):
            b, covs, centers = _unpack(theta, lay, center)
            return _render(b, covs, centers, ny, nx, order)

        def residual(theta):
            m = model(theta)
            return jnp.concatenate([(root * (m - target)).reshape(-1), (jnp.sum(used * m) - jnp.sum(target))[None]])

        s = _levenberg_marquardt(residual, theta0, maxiter, ftol)
        return s.theta, s.it, s.done, model(s.theta)

    return jit(run)


def _as_image(image: Any, pixel_scale: float | None) -> tuple[np.ndarray, float]:
    """The pixel values (float64) and the pixel scale of an array or a ``galsim.Image``."""
    scale = None
    if _is_galsim_image(image):
        scale = _galsim_scale(image, "image")
        image = image.array
    try:
        arr = np.asarray(image, dtype=np.float64)
    except (TypeError, ValueError):
        raise ShapesValueError(f"image must be a 2-D array image[y, x] or a galsim.Image, got {type(image).__name__}") from None
    if pixel_scale is not None:
        check_positive("pixel_scale", pixel_scale)
        if scale is not None and not np.isclose(float(pixel_scale), scale, rtol=1e-12, atol=0.0):
            raise ShapesValueError(f"pixel_scale={pixel_scale!r} differs from the galsim.Image's pixel scale {scale!r}")
        scale = float(pixel_scale)
    return arr, 1.0 if scale is None else scale


def _adaptive_moments(img: np.ndarray, iterations: int = 40) -> tuple[np.ndarray, np.ndarray]:
    r"""Centroid and covariance (pixel units, pre-pixel) of a stamp by Gaussian-weighted moments:
    with weight $W = \mathcal N(\mathbf x; \boldsymbol\mu, C_w)$ the weighted covariance of a
    Gaussian of covariance $C$ is $(C^{-1} + C_w^{-1})^{-1}$, so the fixed point of
    $C_w \leftarrow 2 M_w$ is $C_w = C$; the pixel's $\tfrac1{12}\mathbb 1$ is then removed.
    The positive part of the image is used (a noisy background does not pull the moments)."""
    ny, nx = img.shape
    y, x = np.mgrid[0:ny, 0:nx] + 0.5
    pos = np.clip(img, 0.0, None)
    tot = pos.sum()
    mu = np.array([np.sum(pos * x), np.sum(pos * y)]) / tot
    cw = np.eye(2) * (max(ny, nx) / 4.0) ** 2
    for _ in range(iterations):
        dx, dy = x - mu[0], y - mu[1]
        inv = np.linalg.inv(cw)
        w = pos * np.exp(-0.5 * (inv[0, 0] * dx * dx + 2 * inv[0, 1] * dx * dy + inv[1, 1] * dy * dy))
        sw = w.sum()
        if not sw > 0:
            break
        mu_new = np.array([np.sum(w * x), np.sum(w * y)]) / sw
        dx, dy = x - mu_new[0], y - mu_new[1]
        m = np.array([[np.sum(w * dx * dx), np.sum(w * dx * dy)], [np.sum(w * dx * dy), np.sum(w * dy * dy)]]) / sw
        cw_new = 2.0 * m
        if not (np.all(np.isfinite(cw_new)) and np.linalg.det(cw_new) > 0 and cw_new[0, 0] > 0):
            break
        mu, cw = mu_new, cw_new
    cov = cw - np.eye(2) / 12.0
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    vals = np.maximum(vals, 0.05)
    return mu, (vecs * vals) @ vecs.T


def _start_amplitudes(img: np.ndarray, mu: np.ndarray, covs: np.ndarray, used: np.ndarray | None = None) -> np.ndarray:
    r"""Linear least squares for the amplitudes of Gaussians of given shapes (the fit's start):
    each pixel-integrated component approximated by $\mathcal N(\mathbf x_i; \boldsymbol\mu,
    P_j + \tfrac1{12}\mathbb 1)$ at the pixel centres; amplitudes below $10^{-3}$ of the largest
    raised to it. ``used``: the pixels that count (default all)."""
    ny, nx = img.shape
    y, x = np.mgrid[0:ny, 0:nx] + 0.5
    dx, dy = (x - mu[0]).ravel(), (y - mu[1]).ravel()
    basis = []
    for c in covs:
        c = c + np.eye(2) / 12.0
        inv = np.linalg.inv(c)
        q = inv[0, 0] * dx * dx + 2.0 * inv[0, 1] * dx * dy + inv[1, 1] * dy * dy
        basis.append(np.exp(-0.5 * q) / (2.0 * np.pi * np.sqrt(np.linalg.det(c))))
    a = np.stack(basis, axis=1)
    rows = np.ones(img.size, bool) if used is None else np.asarray(used, bool).ravel()
    b = np.linalg.lstsq(a[rows], img.ravel()[rows], rcond=None)[0]
    if not (np.all(np.isfinite(b)) and np.max(b) > 0):
        return np.full(len(covs), 1.0 / len(covs))
    return np.maximum(b, 1e-3 * np.max(b))


def _order_for(covs: np.ndarray) -> int:
    try:
        need = quad_order_for_cov(covs)
    except ZeroDivisionError:  # a degenerate component: the most nodes
        need = MAX_QUAD_ORDER
    return next(o for o in _FIT_ORDERS if o >= need) if need <= _FIT_ORDERS[-1] else _FIT_ORDERS[-1]


#: The default starts of :func:`fit_psf_image` (two or more components): width factors
#: log-spaced over these ranges, the fit of lower cost kept.
_WIDTH_RANGES = ((0.4, 5.0), (0.3, 10.0))


class _Run(NamedTuple):
    """One start of the image fit, to its end (pixel units)."""

    b: np.ndarray
    covs: np.ndarray
    centers: np.ndarray
    model: np.ndarray
    cost: float
    converged: bool
    iterations: int


def _fit_from(d: np.ndarray, mu: np.ndarray, covs0: np.ndarray, lay: _Layout, maxiter: int, ftol: float,
              weight: np.ndarray, start: tuple | None = None) -> _Run:
    """Levenberg–Marquardt from one start, continued at a higher quadrature order while the
    solution is narrower than the order it was fitted with allows (``weight``: the relative
    pixel weights, zero where a pixel does not count; ``start``: the amplitudes and centres to
    start from, else amplitudes by linear least squares and every centre at ``mu``)."""
    ny, nx = d.shape
    n = lay.n
    used = weight > 0
    b0, centers0 = (_start_amplitudes(d, mu, covs0, used), np.broadcast_to(mu, (n, 2))) if start is None else start
    theta = _pack(b0, covs0, centers0, lay)
    order = _order_for(covs0)
    target, cen, w = jnp.asarray(d), jnp.asarray(mu), jnp.asarray(weight)
    iterations = 0
    while True:
        theta, it, conv, model = _solver(ny, nx, lay, order)(jnp.asarray(theta), target, cen, maxiter, ftol, w)
        iterations += int(it)
        b, covs, centers = (np.asarray(v) for v in _unpack(jnp.asarray(theta), lay, cen))
        need = _order_for(covs) if np.all(np.isfinite(covs)) else order
        if need <= order:
            break
        order = need
    model = np.asarray(model)
    diff = np.where(used, model - d, 0.0)
    cost = float(np.sum(weight * diff * diff) + np.sum(diff) ** 2)
    return _Run(b, covs, centers, model, cost if np.isfinite(cost) else math.inf, bool(conv), iterations)


def _run_residual(run: _Run, d: np.ndarray, used: np.ndarray) -> float:
    r"""$\max_i|m_i - d_i| / \max_i d_i$ of a run over the pixels that count (inf if not finite)."""
    r = float(np.max(np.abs((run.model - d)[used])) / d.max()) if np.isfinite(run.cost) else math.inf
    return r if np.isfinite(r) else math.inf


def _default_starts(n: int) -> list[np.ndarray]:
    return [np.ones(1)] if n == 1 else [np.geomspace(lo, hi, n) for lo, hi in _WIDTH_RANGES]


def _added_component(d: np.ndarray, fewer: _Run, cov: np.ndarray, used: np.ndarray) -> tuple:
    r"""The start of an $L$-Gaussian fit from the $(L-1)$-Gaussian one: its components, plus the
    one that best fits what they leave, $r = d - m$: of candidates $f\,C$
    ($f$ log-spaced over $[0.1, 30]$, $C$ the adaptive-moments covariance), the one with the
    largest $\langle r, g\rangle^2/\langle g, g\rangle$ at a positive amplitude
    $\langle r, g\rangle/\langle g, g\rangle$ ($g$ its pixel-centre image,
    :func:`_start_amplitudes`'s approximation), centred at the flux-weighted centre.

    Returns:
        ``(amplitudes, covariances, centres)`` of the start."""
    mu = np.sum(fewer.b[:, None] * fewer.centers, axis=0) / np.sum(fewer.b)
    r = np.where(used, d - fewer.model, 0.0)
    ny, nx = d.shape
    y, x = np.mgrid[0:ny, 0:nx] + 0.5
    dx, dy = x - mu[0], y - mu[1]
    best = None
    for f in np.geomspace(0.1, 30.0, 16):
        c = f * cov + np.eye(2) / 12.0
        inv = np.linalg.inv(c)
        g = np.where(used, np.exp(-0.5 * (inv[0, 0] * dx * dx + 2 * inv[0, 1] * dx * dy + inv[1, 1] * dy * dy))
                     / (2 * np.pi * np.sqrt(np.linalg.det(c))), 0.0)
        rg, gg = float(np.sum(r * g)), float(np.sum(g * g))
        if rg > 0 and gg > 0 and (best is None or rg * rg / gg > best[0]):
            best = (rg * rg / gg, rg / gg, f)
    amp, f = (1e-3 * float(np.max(fewer.b)), 1.0) if best is None else (max(best[1], 1e-3 * float(np.max(fewer.b))), best[2])
    return (np.append(fewer.b, amp), np.concatenate([fewer.covs, (f * cov)[None]]),
            np.concatenate([fewer.centers, mu[None]]))


def _fit_components(d: np.ndarray, mu: np.ndarray, cov: np.ndarray, n: int, per_component: bool, fixed_center: bool,
                    maxiter: int, ftol: float, weight: np.ndarray, starts: list, residual_limit: float) -> _Run:
    """The best (lowest-cost) of the fits from ``starts``; where it did not converge or misses the
    image by more than ``residual_limit``, also the fit started from the $(n-1)$-Gaussian fit
    (found the same way) plus one component (:func:`_added_component`). Levenberg–Marquardt
    accepts only steps that lower the cost, so that start makes the $n$-Gaussian fit no worse than
    the $(n-1)$-Gaussian one: more components never fit worse (from the fixed starts alone, a
    5-Gaussian fit to an Airy star stopped at 0.34 of the peak, the 3-Gaussian one at 0.026)."""
    ny, nx = d.shape
    used = weight > 0
    lay = _Layout(n, per_component, fixed_center, _max_width(ny, nx))
    best = None
    for factors in starts:
        run = _fit_from(d, mu, factors[:, None, None] * cov[None], lay, maxiter, ftol, weight)
        if best is None or run.cost < best.cost or not np.isfinite(best.cost):
            best = run
    if n > 1 and (not best.converged or _run_residual(best, d, used) > residual_limit):
        fewer = _fit_components(d, mu, cov, n - 1, per_component, fixed_center, maxiter, ftol, weight, _default_starts(n - 1),
                                residual_limit)
        if np.isfinite(fewer.cost):
            b0, covs0, centers0 = _added_component(d, fewer, cov, used)
            run = _fit_from(d, mu, covs0, lay, maxiter, ftol, weight, start=(b0, centers0))
            if run.cost < best.cost or not np.isfinite(best.cost):
                best = run._replace(iterations=run.iterations + fewer.iterations)
    return best


def fit_psf_image(
    image: Any,
    *,
    n_components: int = DEFAULT_PSF_COMPONENTS,
    pixel_scale: float | None = None,
    center: jax.Array | None = None,
    common_center: bool = True,
    maxiter: int = 300,
    ftol: float = 1e-12,
    width_factors: Sequence[float] | None = None,
    residual_limit: float = PSF_RESIDUAL_LIMIT,
    weight: Any = None,
) -> PSFFit:
    r"""Fit a sum of elliptical Gaussians, integrated over the pixels, to a PSF image.

    The image $D$ (a star stamp, or ``galsim.Moffat(...).drawImage(...)``, which includes the
    pixel) is normalised to unit sum, $d = D / \sum_i D_i$, and with the model pixels
    $m_i(\theta) = \sum_{j=1}^{L} b_j \int_{\text{pixel } i} \mathcal N(\mathbf x;\ \mathbf c_j,\ P_j)\,d^2x$

    $$\min_\theta\ \sum_i \tilde w_i\big[m_i(\theta) - d_i\big]^2 + \Big[\sum_{i:\,w_i>0} m_i(\theta) - 1\Big]^2$$

    with $\tilde w_i = 1$ without a ``weight`` map, else $\tilde w_i = w_i / \bar w$, the map
    divided by its mean over the pixels that count (a scale-free weighting: uniform weights are
    the unweighted fit; for a noisy star with $w_i = 1/\sigma_i^2$ the weighted least squares
    is the maximum-likelihood mixture under Gaussian pixel noise), and $d$ normalised over
    those pixels. A pixel of weight 0 (a cosmic ray, a neighbour, a bad column) does not count;
    its value may be NaN. It
    is solved by Levenberg–Marquardt on forward-mode Jacobians of the exact pixel integrals
    (:func:`~numpyro_shapes.render.gaussian_image_cov`), in
    $\theta = (\log b_j,\ \log\ell_{11,j},\ \ell_{21,j},\ \log\ell_{22,j},\ \mathbf c)$ with
    $P_j = \ell_j\ell_j^\top$, $\ell_j = \begin{pmatrix}\ell_{11} & 0\\ \ell_{21} & \ell_{22}\end{pmatrix}$
    (positive amplitudes, positive-definite covariances) and one centre $\mathbf c$ for every
    component (``common_center``), one per component, or none (``center`` given). The last
    term keeps the stamp's flux: the faint wings cover many pixels, each below the residual,
    and without it a 3-Gaussian fit to a Moffat star left 0.3 % of the flux out, which the
    unit-flux normalisation then put into the core. The starts are deterministic: adaptive
    moments (centroid and covariance $C$), components $f_j C$ with ``width_factors`` $f_j$,
    amplitudes by linear least squares; by default two starts (log-spaced $f_j$ over
    $[0.4, 5]$ and $[0.3, 10]$), the lower cost kept. The quadrature order follows the
    narrowest component (:func:`~numpyro_shapes.render.quad_order_for_cov`; the fit is continued
    at a higher order when the solution is narrower than the start).

    The image determines the PSF only where it is sampled: a star of FWHM below about 2 pixels
    (under Nyquist) is matched to its residual by mixtures that differ between the pixel
    centres, which a galaxy convolved with them shows (``docs/api/psf.md``); fit an
    oversampled PSF image then (``pixel_scale`` a fraction of the galaxy's pixel). The
    residual includes the image's own noise: a noisy star reaches the limit sooner.

    Because the model is pixel-integrated, the mixture returned is the PSF *before* the pixel,
    which is what a galaxy is convolved with before its own pixel integration:
    ``mixture_image(e, s, S, m, psf=fit.psf)`` and ``galaxy_model(psf=fit.psf)``.

    Args:
        image: ``(ny, nx)`` PSF image (NumPy or JAX array, or a ``galsim.Image``, whose pixel
            scale is used).
        n_components: $L \ge 1$.
        pixel_scale: pixel size; default the ``galsim.Image``'s, else 1. Covariances and
            offsets are returned in its units.
        center: the PSF's centre ``(x, y)``, pixel-edge coordinates (units of ``pixel_scale``),
            held fixed; default: fitted.
        common_center: one fitted centre for every component (default); ``False``: one each
            (an asymmetric PSF).
        maxiter: Levenberg–Marquardt trial steps at most (per start and quadrature order).
        ftol: converged when an accepted step lowers the cost by less than this fraction.
        width_factors: one start's $f_j$ (``n_components`` of them); default two starts,
            log-spaced over $[0.4, 5]$ and $[0.3, 10]$ (1 for one component).
        residual_limit: a fit whose ``residual`` exceeds this warns.
        weight: optional ``(ny, nx)`` inverse-variance map $w_i \ge 0$ of the image (0: the
            pixel does not count); default: every pixel, equal weights.

    Returns:
        :class:`PSFFit`: the mixture (amplitudes normalised to unit sum; offsets from the stamp
        centre, so that ``psf_image(fit.psf, fit.flux, shape=image.shape)`` reproduces the
        image), ``residual`` $= \max_i|m_i - d_i| / \max_i d_i$ and ``rms_residual`` (over the
        pixels that count), ``converged``, ``flux``.

    Warns:
        PSFFitWarning: ``residual > residual_limit`` or the optimiser did not converge.

    Raises:
        ShapesShapeError: ``image`` not 2-D or empty; ``center`` not ``(x, y)``.
        ShapesValueError: NaN/inf pixels (where they count), a total flux <= 0,
            ``n_components`` < 1, ``maxiter`` < 1, a bad ``pixel_scale``, ``width_factors``,
            ``residual_limit`` or ``weight`` (NaN, negative, or no positive weight).
        ShapesShapeError: also a ``weight`` map of another shape than the image.
        ShapesPrecisionError: x64 is off.
    """
    require_x64("fit_psf_image")
    img, scale = _as_image(image, pixel_scale)
    if img.ndim != 2:
        raise ShapesShapeError(f"image must be 2-D (image[y, x]), got shape {img.shape}")
    if img.size == 0:
        raise ShapesShapeError(f"image must not be empty, got shape {img.shape}")
    if weight is None:
        w = np.ones(img.shape)
    else:
        w = np.asarray(weight, dtype=np.float64)
        if w.shape != img.shape:
            raise ShapesShapeError(f"weight must have the image's shape {img.shape} (an inverse-variance map), got {w.shape}")
        check_finite("weight", w)
        if np.any(w < 0) or not np.any(w > 0):
            raise ShapesValueError("weight must be >= 0 everywhere (0: a pixel that does not count) with at least one "
                                   f"positive value; got min {w.min()!r}, max {w.max()!r}")
    used = w > 0
    check_finite("image", img[used] if weight is not None else img)
    img = np.where(used, img, 0.0)
    w = w / np.mean(w[used])
    total = float(img.sum())
    if not total > 0:
        raise ShapesValueError(f"image must have a total flux > 0 (a PSF image), got sum {total!r}")
    n = check_integer("n_components", n_components, minimum=1)
    maxiter = check_integer("maxiter", maxiter, minimum=1)
    check_positive("ftol", ftol)
    check_positive("residual_limit", residual_limit)
    if width_factors is None:
        starts = _default_starts(n)
    else:
        factors = np.asarray(width_factors, float)
        if factors.shape != (n,):
            raise ShapesShapeError(f"width_factors must hold n_components = {n} values, got shape {factors.shape}")
        check_positive("width_factors", factors)
        starts = [factors]
    ny, nx = img.shape
    d = img / total
    mu, cov = _adaptive_moments(d)
    if center is not None:
        check_finite("center", center)
        if np.shape(center) != (2,):
            raise ShapesShapeError(f"center must be (x, y), shape (2,), got {np.shape(center)}")
        mu = np.asarray(center, float) / scale
    best = _fit_components(d, mu, cov, n, bool(not common_center), center is not None, maxiter, ftol, w, starts,
                           residual_limit)
    b, covs, centers, model, conv, iterations = best.b, best.covs, best.centers, best.model, best.converged, best.iterations
    finite = bool(np.isfinite(best.cost) and np.all(np.isfinite(covs)) and np.all(np.isfinite(b)))
    peak = float(d.max())
    diff = (model - d)[used]
    residual = float(np.max(np.abs(diff)) / peak) if finite else math.inf
    rms = float(np.sqrt(np.mean(diff * diff)) / peak) if finite else math.inf
    converged = bool(conv) and finite
    amp = b.sum()
    stamp_center = np.array([0.5 * nx, 0.5 * ny])
    offsets = (centers - stamp_center) * scale
    psf = PSFMixture(jnp.asarray(b / amp), jnp.asarray(covs * scale**2), jnp.asarray(offsets))
    fit = PSFFit(psf=psf, residual=residual, rms_residual=rms, converged=converged, flux=float(amp * total),
                 centroid=np.sum((b / amp)[:, None] * offsets, axis=0), iterations=iterations)
    if not converged or residual > residual_limit:
        why = [] if converged else [f"did not converge in {maxiter} steps" if finite else "has a non-finite model"]
        if residual > residual_limit:
            why.append(f"misses the image by {residual:.3g} of its peak (> {residual_limit:g})")
        warnings.warn(
            f"fit_psf_image: the {n}-Gaussian fit " + " and ".join(why)
            + "; more components (n_components), common_center=False for an asymmetric PSF, or a cleaner star",
            PSFFitWarning, stacklevel=2,
        )
    return fit


# --------------------------------------------------------------------------------------
# Moffat
# --------------------------------------------------------------------------------------


def moffat_fwhm_to_alpha(beta: float, fwhm: float) -> float:
    r"""Moffat scale radius $\alpha = \mathrm{FWHM} / (2\sqrt{2^{1/\beta} - 1})$."""
    return fwhm / (2.0 * math.sqrt(2.0 ** (1.0 / beta) - 1.0))


#: Radii (units of the FWHM) of the Moffat fit: surface brightness on [_R_MIN, _R_SB], enclosed
#: flux on [_R_MIN, _R_FLUX] (log-spaced).
_R_MIN, _R_SB, _R_FLUX = 1e-3, 20.0, 200.0


def _moffat_radial(beta: float, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit-flux, unit-FWHM Moffat: surface brightness and enclosed flux at radii ``r``."""
    a2 = moffat_fwhm_to_alpha(beta, 1.0) ** 2
    u = 1.0 + r * r / a2
    return (beta - 1.0) / (math.pi * a2) * u ** (-beta), -np.expm1((1.0 - beta) * np.log(u))


def _moffat_system(beta: float, k: int):
    """Residual and Jacobian of the Moffat objective in $x = (z, \\log v)$, $a = \\mathrm{softmax}(z)$."""
    t = np.linspace(0.0, 1.0, 400)
    r_sb = np.exp(np.log(_R_MIN) + t * (np.log(_R_SB) - np.log(_R_MIN)))
    r_fl = np.exp(np.log(_R_MIN) + t * (np.log(_R_FLUX) - np.log(_R_MIN)))
    dl_sb = (np.log(_R_SB) - np.log(_R_MIN)) / (t.size - 1)
    dl_fl = (np.log(_R_FLUX) - np.log(_R_MIN)) / (t.size - 1)
    i_true, _ = _moffat_radial(beta, r_sb)
    _, f_true = _moffat_radial(beta, r_fl)
    w_sb = np.sqrt(2.0 * math.pi * r_sb**2 * dl_sb)  # (int (M - I)^2 2 pi R dR)^(1/2) on ln R
    w_fl = np.sqrt(dl_fl)

    def fun(x):
        z, lv = x[:k], x[k:]
        a = np.exp(z - z.max())
        a /= a.sum()
        v = np.exp(lv)
        e_sb = np.exp(-0.5 * r_sb[:, None] ** 2 / v)  # (n, k)
        g = e_sb / (2.0 * math.pi * v)
        m = g @ a
        e_fl = np.exp(-0.5 * r_fl[:, None] ** 2 / v)
        h = 1.0 - e_fl
        f = h @ a
        res = np.concatenate([w_sb * (m - i_true), w_fl * (f - f_true), [np.mean(z)]])
        j_sb = np.concatenate([a * (g - m[:, None]), a * g * (0.5 * r_sb[:, None] ** 2 / v - 1.0)], axis=1) * w_sb[:, None]
        j_fl = np.concatenate([a * (h - f[:, None]), -a * e_fl * (0.5 * r_fl[:, None] ** 2 / v)], axis=1) * w_fl
        gauge = np.concatenate([np.full(k, 1.0 / k), np.zeros(k)])[None]
        return res, np.concatenate([j_sb, j_fl, gauge])

    return fun


def _lm_numpy(fun, x0: np.ndarray, maxiter: int = 2000, ftol: float = 1e-15) -> tuple[np.ndarray, float]:
    """Levenberg–Marquardt in NumPy (the Moffat table: no compilation), as :func:`_levenberg_marquardt`."""
    x = x0.copy()
    r, j = fun(x)
    cost = 0.5 * r @ r
    lam = 1e-3
    for _ in range(maxiter):
        h = j.T @ j
        g = j.T @ r
        dg = np.maximum(np.diag(h), 1e-12 * np.max(np.diag(h)) + 1e-300)
        try:
            step = np.linalg.solve(h + lam * np.diag(dg), -g)
        except np.linalg.LinAlgError:
            lam *= 4.0
            continue
        xn = x + step
        rn, jn = fun(xn)
        cn = 0.5 * rn @ rn
        if np.isfinite(cn) and cn < cost:
            small = cost - cn <= ftol * cost
            x, r, j, cost, lam = xn, rn, jn, cn, max(lam / 3.0, 1e-12)
            if small:
                break
        else:
            lam *= 4.0
            if lam > 1e10:
                break
    return x, float(cost)


@functools.lru_cache(maxsize=64)
def _moffat_table(beta: float, k: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
    fun = _moffat_system(beta, k)
    a2 = moffat_fwhm_to_alpha(beta, 1.0) ** 2
    best = None
    # deterministic starts: variances log-spaced around the core (alpha^2), several spreads
    for lo, hi in ((0.05, 5.0), (0.02, 20.0), (0.1, 50.0), (0.01, 200.0)):
        v0 = a2 * (np.sqrt(lo * hi) * np.ones(1) if k == 1 else np.geomspace(lo, hi, k))
        x, cost = _lm_numpy(fun, np.concatenate([np.zeros(k), np.log(v0)]))
        if best is None or cost < best[1]:
            best = (x, cost)
    x = best[0]
    a = np.exp(x[:k] - x[:k].max())
    a /= a.sum()
    v = np.exp(x[k:])
    idx = np.argsort(v)
    return tuple(float(t) for t in a[idx]), tuple(float(t) for t in v[idx])


def _check_beta(beta) -> float:
    try:
        b = float(beta)
    except (TypeError, ValueError):
        raise ShapesValueError(f"beta must be a number > 1, got {beta!r}") from None
    if not (math.isfinite(b) and b > 1.0):
        raise ShapesValueError(f"beta must be finite and > 1 (a Moffat profile with beta <= 1 has infinite flux), got {beta!r}")
    return b


def moffat_mixture(beta: float, n_components: int = DEFAULT_MOFFAT_COMPONENTS) -> Mixture:
    r"""The circular Moffat profile of unit flux and unit FWHM as $K$ concentric Gaussians.

    $$I(R) = \frac{\beta - 1}{\pi\alpha^2}\Big(1 + \frac{R^2}{\alpha^2}\Big)^{-\beta},
    \quad \alpha = \frac{1}{2\sqrt{2^{1/\beta}-1}},
    \qquad M(R) = \sum_k \frac{a_k}{2\pi v_k} e^{-R^2/2v_k},\ \sum_k a_k = 1,$$

    fitted (Levenberg–Marquardt in $(\mathrm{softmax}^{-1} a, \log v)$, four deterministic
    starts, the best kept) to

    $$\chi^2 = \int_{10^{-3}}^{20} [M - I]^2\, 2\pi R\, dR
    + \int_{10^{-3}}^{200} [F_M(R) - F(R)]^2\, d\ln R,$$

    with $F(R) = 1 - (1 + R^2/\alpha^2)^{1-\beta}$ and $F_M$ the enclosed fluxes: the
    flux-weighted surface-brightness residual (an image's squared error, whatever it is
    convolved with) and where the wings' flux lies. Cached per ``(beta, n_components)``; a
    fit takes milliseconds.

    Args:
        beta: Moffat index (> 1).
        n_components: $K \ge 1$.

    Returns:
        :class:`~numpyro_shapes.profiles.Mixture`, variances $v_k$ in units of the FWHM squared,
        ascending.

    Raises:
        ShapesValueError: ``beta <= 1`` or not finite; ``n_components < 1``.
    """
    b = _check_beta(beta)
    k = check_integer("n_components", n_components, minimum=1)
    amp, var = _moffat_table(b, k)
    dtype = jnp.result_type(float)
    return Mixture(jnp.asarray(amp, dtype=dtype), jnp.asarray(var, dtype=dtype))


def moffat_psf(
    beta: float,
    fwhm: float,
    *,
    n_components: int = DEFAULT_MOFFAT_COMPONENTS,
    e: jax.Array = (0.0, 0.0),
) -> PSFMixture:
    r"""A Moffat PSF, ``galsim.Moffat(beta, fwhm=fwhm).shear(e1=e[0], e2=e[1])``, as a
    :class:`~numpyro_shapes.profiles.PSFMixture`:
    $b_k = a_k$, $P_k = v_k\,\mathrm{FWHM}^2 A(e)$ with $(a_k, v_k)$ from :func:`moffat_mixture`
    and $A(e)$ GalSim's area-preserving shear by the distortion $e$
    (:func:`~numpyro_shapes.profiles.shape_matrix`), so ``fwhm`` is the FWHM of the
    circularised profile. Untruncated (GalSim's ``trunc=0``); the accuracy of the mixture and
    the flux it moves in from the far wings: ``docs/api/psf.md``.

    Args:
        beta: Moffat index (> 1; concrete).
        fwhm: full width at half maximum (> 0), units of ``pixel_scale``.
        n_components: Gaussians ($\ge 1$).
        e: ellipticity (distortion) of the PSF, ``(2,)``, $|e| < 1$.

    Returns:
        :class:`~numpyro_shapes.profiles.PSFMixture` (``offsets`` ``None``: centred).

    Raises:
        ShapesValueError: ``beta <= 1``, ``fwhm <= 0``, ``n_components < 1``, ``|e| >= 1``.
    """
    mix = moffat_mixture(beta, n_components)
    check_positive("fwhm", fwhm)
    check_ellipticity("e", e)
    if is_concrete(e) and np.shape(e) != (2,):
        raise ShapesShapeError(f"e must have shape (2,), got {np.shape(e)}")
    dtype = mix.variances.dtype
    a_e = shape_matrix(jnp.asarray(e, dtype=dtype))
    covs = (mix.variances * jnp.asarray(fwhm, dtype=dtype) ** 2)[:, None, None] * a_e[None]
    return PSFMixture(mix.amplitudes, covs, None)
