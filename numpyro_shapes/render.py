r"""Pixel-integrated elliptical Gaussian galaxies (and their continuum limit).

The galaxy is the paper's elliptical Gaussian with total flux $S$ and covariance

$$
Q(e, r) = \frac{r^2}{2}\begin{pmatrix} 1+e_1 & e_2 \\ e_2 & 1-e_1 \end{pmatrix},
\qquad \det Q = \frac{r^4}{4}(1-|e|^2),
$$

optionally convolved with a Gaussian PSF, which adds $\sigma_\mathrm{psf}^2 \mathbb{1}$ to $Q$:
$C = Q + \sigma_\mathrm{psf}^2 \mathbb{1}$. The surface brightness is
$I(\mathbf{x}) = S\,\mathcal{N}(\mathbf{x}; \mathbf{x}_c, C)$.

A model pixel is the *integral* of $I$ over the pixel (pixel-edge coordinates: pixel
``[iy, ix]`` covers $x \in [ix, ix+1)$, $y \in [iy, iy+1)$ in units of ``pixel_scale``).
The integral is done exactly along one axis and by Gauss–Legendre quadrature along the other:
with $q$ the quadrature axis and $a$ the analytic one,

$$
P_{ja} = S \int_{q_j}^{q_{j+1}} \mathcal{N}(q; c_q, C_{qq})
\left[\Phi\!\left(\frac{a_{i+1} - m(q)}{s}\right) - \Phi\!\left(\frac{a_i - m(q)}{s}\right)\right] dq,
$$

$$
m(q) = c_a + \frac{C_{qa}}{C_{qq}}(q - c_q), \qquad s^2 = \frac{\det C}{C_{qq}},
$$

which is the bivariate normal probability of the pixel rectangle written as a marginal times a
conditional. The quadrature axis is the one with the larger marginal variance, so the
remaining integrand is as smooth as the profile allows. Everything is pure ``jnp``:
``jit``/``vmap``-able and differentiable to any order (the bias engine takes four derivatives).
The sum over nodes of $\Phi$ at every edge carries its own derivative rule (``_cdf_sums``):
derivatives of $\Phi(u)$ are polynomials in $u$ times $\varphi(u)$, so every order of
derivative reuses one evaluation of $\Phi$ and $\varphi$ per node and edge (a fit's exact
Hessian costs 2× a render instead of 4×; ``docs/api/render.md``). With a free centroid the
second and higher derivatives come instead from the heat equation
$\partial\mathcal{N}/\partial C_{ij} = \tfrac12\partial^2\mathcal{N}/\partial c_i\partial c_j$, which
turns every derivative into a centroid derivative: 15 node sums for all second derivatives
however many parameters are free (``_render_square``).
"""

from __future__ import annotations

import functools
import itertools
import math
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero
from jax.scipy.special import erfc

from ._xla import jit
from .errors import (
    ShapesShapeError,
    ShapesValueError,
    check_ellipticity,
    check_finite,
    check_positive,
    is_concrete,
)

__all__ = [
    "covariance",
    "flux_from_peak",
    "peak_from_flux",
    "stamp_center",
    "gaussian_image",
    "gaussian_image_cov",
    "surface_brightness",
    "quad_order_for",
    "quad_order_for_cov",
    "ContinuumNodes",
    "continuum_nodes",
    "gaussian_continuum",
    "DEFAULT_QUAD_ORDER",
    "MAX_QUAD_ORDER",
]

#: Gauss–Legendre nodes per pixel used when the profile's width cannot be inspected (under
#: ``jit``) and none is given. Enough for the paper's galaxies (r = 1.2 px) at any |e| <= 0.95
#: to 1e-10 of the peak pixel; see :func:`quad_order_for` for narrower profiles.
DEFAULT_QUAD_ORDER = 16
#: Largest node count :func:`quad_order_for` returns.
MAX_QUAD_ORDER = 64

_SQRT2 = math.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


def covariance(e: jax.Array, size: jax.Array, psf_sigma: jax.Array | None = None) -> jax.Array:
    r"""Covariance of the (PSF-convolved) profile, $C = Q(e, r) + \sigma_\mathrm{psf}^2 \mathbb{1}$.

    Args:
        e: ellipticity (distortion) ``(..., 2)``.
        size: the paper's scale length $r$, ``(...)``.
        psf_sigma: Gaussian PSF width, or ``None`` for no PSF.

    Returns:
        ``(..., 2, 2)`` covariance, ordered (x, y).
    """
    e = jnp.asarray(e)
    size = jnp.asarray(size)
    e1, e2 = e[..., 0], e[..., 1]
    half_r2 = 0.5 * size**2
    cxx = half_r2 * (1.0 + e1)
    cyy = half_r2 * (1.0 - e1)
    cxy = half_r2 * e2
    if psf_sigma is not None:
        p2 = jnp.asarray(psf_sigma) ** 2
        cxx = cxx + p2
        cyy = cyy + p2
    row0 = jnp.stack([cxx, cxy], axis=-1)
    row1 = jnp.stack([cxy, cyy], axis=-1)
    return jnp.stack([row0, row1], axis=-2)


@jit(inline_when_traced=True)
def flux_from_peak(e: jax.Array, size: jax.Array, peak: jax.Array = 1.0) -> jax.Array:
    r"""Total flux for peak surface brightness $I_0$: $S_T = 2\pi\sqrt{\det Q}\,I_0 = \pi r^2\sqrt{1-|e|^2}\,I_0$.

    The paper fixes $I_0 = 1$ (intrinsic profile, before any PSF). On concrete arrays one
    compiled program per argument shape (not one per operation); inside a traced program its
    operations inline.
    """
    e = jnp.asarray(e)
    mod2 = jnp.sum(e**2, axis=-1)
    return jnp.pi * jnp.asarray(size) ** 2 * jnp.sqrt(1.0 - mod2) * peak


@jit(inline_when_traced=True)
def peak_from_flux(e: jax.Array, size: jax.Array, flux: jax.Array) -> jax.Array:
    r"""Peak surface brightness $I_0 = S_T / (2\pi\sqrt{\det Q})$ (inverse of :func:`flux_from_peak`)."""
    return flux / flux_from_peak(e, size, 1.0)


def stamp_center(shape: Sequence[int], pixel_scale: float = 1.0) -> jax.Array:
    """Default centroid ``(x, y) = (nx/2, ny/2) * pixel_scale`` in pixel-edge coordinates.

    For an even stamp this is the corner shared by the four central pixels (GalSim's
    ``image.true_center``); for an odd stamp, the centre of the central pixel.
    """
    ny, nx = shape
    return jnp.array([0.5 * nx * pixel_scale, 0.5 * ny * pixel_scale])


def surface_brightness(
    x: jax.Array,
    y: jax.Array,
    e: jax.Array,
    size: jax.Array,
    flux: jax.Array,
    *,
    center: jax.Array = (0.0, 0.0),
    psf_sigma: jax.Array | None = None,
) -> jax.Array:
    r"""Surface brightness $I(x, y) = S\,\mathcal{N}((x, y); \mathbf{x}_c, C)$ at points (broadcast)."""
    c = covariance(e, size, psf_sigma)
    det = c[..., 0, 0] * c[..., 1, 1] - c[..., 0, 1] ** 2
    dx = x - center[0]
    dy = y - center[1]
    chi2 = (c[..., 1, 1] * dx**2 - 2.0 * c[..., 0, 1] * dx * dy + c[..., 0, 0] * dy**2) / det
    return flux * jnp.exp(-0.5 * chi2) / (2.0 * jnp.pi * jnp.sqrt(det))


def _integrand_width(e, size, psf_sigma, pixel_scale) -> float:
    """Smallest length scale (pixels) of the quadrature integrand, for concrete inputs."""
    # Pure numpy on purpose: jnp ops inside an outer jit trace are staged even on constants.
    e = np.asarray(e, float).reshape(-1, 2)
    half_r2 = 0.5 * np.asarray(size, float).reshape(-1) ** 2 / float(pixel_scale) ** 2
    p2 = 0.0 if psf_sigma is None else float(np.min(np.asarray(psf_sigma, float))) ** 2 / float(pixel_scale) ** 2
    cxx = half_r2 * (1.0 + e[:, 0]) + p2
    cyy = half_r2 * (1.0 - e[:, 0]) + p2
    cxy = half_r2 * e[:, 1] + 0.0 * cxx
    cqq = np.maximum(cxx, cyy)
    det = cxx * cyy - cxy**2
    # Marginal width along q, and the scale over which the conditional erf sweeps across an
    # edge: s / |dm/dq| = sqrt(det C_qq) / |C_qa|.
    sweep = np.sqrt(np.maximum(det, 0.0) * cqq) / np.maximum(np.abs(cxy), 1e-300)
    return float(np.min(np.minimum(np.sqrt(cqq), sweep)))


def quad_order_for(
    e: jax.Array, size: jax.Array, *, psf_sigma: float | None = None, pixel_scale: float = 1.0
) -> int:
    """Gauss–Legendre nodes per pixel that render this profile to <= 1e-10 of its peak pixel.

    The rule ``ceil(1.5 / w) + 6`` (``w`` the narrowest scale of the integrand, in pixels),
    capped at :data:`MAX_QUAD_ORDER`, was calibrated against 4x more nodes over
    |e| <= 0.95, size >= 0.5 px (``tests/test_render.py`` proves it on that domain).

    Args:
        e: concrete ellipticity (any batch shape, ``(..., 2)``); the worst galaxy decides.
        size: concrete size(s).
        psf_sigma: Gaussian PSF width, or ``None``.
        pixel_scale: pixel size in the units of ``size``.
    """
    w = _integrand_width(e, size, psf_sigma, pixel_scale)
    return int(min(MAX_QUAD_ORDER, math.ceil(1.5 / w) + 6))


def _shift_coefficients(c_f: jax.Array, c_p: jax.Array, alpha: jax.Array, beta: jax.Array) -> jax.Array:
    r"""Coefficients of the derivative of :func:`_cdf_sums` when $u$ moves by $du = \alpha + \beta u$.

    $d\Phi(u) = (\alpha + \beta u)\,\varphi(u)$ and
    $d[u^n\varphi(u)] = (n u^{n-1} - u^{n+1})(\alpha + \beta u)\,\varphi(u)$, so a sum
    $c_F\Phi + \sum_{n<N} c_n u^n\varphi$ has derivative $\sum_{n<N+2} c'_n u^n\varphi$ with

    $$c'_0 \mathrel{+}= \alpha c_F,\quad c'_1 \mathrel{+}= \beta c_F,\qquad
    c'_{n-1} \mathrel{+}= n\alpha c_n,\quad c'_n \mathrel{+}= n\beta c_n,\quad
    c'_{n+1} \mathrel{-}= \alpha c_n,\quad c'_{n+2} \mathrel{-}= \beta c_n .$$
    """
    deg = c_p.shape[0]
    out = [jnp.zeros_like(c_f) for _ in range(deg + 2)]
    out[0] = out[0] + alpha * c_f
    out[1] = out[1] + beta * c_f
    for n in range(deg):
        cn = c_p[n]
        if n >= 1:
            out[n - 1] = out[n - 1] + (n * alpha) * cn
            out[n] = out[n] + (n * beta) * cn
        out[n + 1] = out[n + 1] - alpha * cn
        out[n + 2] = out[n + 2] - beta * cn
    return jnp.stack(out)


def _cdf_sums_plain(c_f: jax.Array, c_p: jax.Array, m: jax.Array, s: jax.Array, edges: jax.Array) -> jax.Array:
    r"""$C_{ji} = \sum_k \big[c_{F,jk}\,\Phi(u_{jki}) + \sum_n c_{n,jk}\,u_{jki}^n\,\varphi(u_{jki})\big]$, $u_{jki} = (a_i - m_{jk})/s$.

    The one expensive piece of the renderer: ``(n, order, n + 1)`` values of $\Phi$ (and, for
    derivatives, $\varphi$) contracted over the quadrature nodes $k$. Its derivative in
    $m$ and $s$ is the same kind of sum ($du = \alpha + \beta u$ with $\alpha = -dm/s$,
    $\beta = -ds/s$; :func:`_shift_coefficients`), so the JVP rule calls it again with new
    coefficients: every order of derivative reuses the same $\Phi$, $\varphi$ and powers of $u$
    (one $\Phi$ and one $\varphi$ per node and edge) instead of differentiating ``erf`` through
    every tangent. The coefficients' own dependence on the parameters (the marginal density
    and the Gauss–Legendre weights, ``(n, order)`` numbers) is left to JAX.

    Args:
        c_f: ``(n, order)`` coefficients of $\Phi$.
        c_p: ``(N, n, order)`` coefficients of $u^n\varphi$, $n < N$ (``N = 0``: none).
        m: ``(n, order)`` conditional means at the nodes.
        s: conditional standard deviation (scalar).
        edges: ``(n + 1,)`` pixel edges $a_i$ along the analytic axis.

    Returns:
        ``(n, n + 1)``.
    """
    u = (edges - m[..., None]) / s
    phi = jnp.exp(-0.5 * u * u) * _INV_SQRT_2PI if c_p.shape[0] else None
    return _contract(c_f, c_p, u, 0.5 * erfc(-u / _SQRT2), phi)


def _contract(c_f: jax.Array, c_p: jax.Array, u: jax.Array, cdf: jax.Array, phi: jax.Array | None) -> jax.Array:
    r"""$\sum_k [c_F\,\Phi + \sum_n c_n u^n\varphi]$ given $u$, $\Phi(u)$, $\varphi(u)$ (``phi`` unused when ``c_p`` is empty).

    The plain sum (no $\varphi$ terms: a render) is written as a product and a reduction, which
    XLA:CPU fuses with the evaluation of $\Phi$ into one loop; as an ``einsum`` it becomes a
    batched product of tiny matrices, 2.4x slower on the 2-core CPU. The derivative sums keep
    the ``einsum``: there the coefficients carry the tangent axis and one $\Phi$, $\varphi$
    serves every tangent (measured in ``docs/api/render.md``)."""
    deg = c_p.shape[0]
    if not deg:
        return jnp.sum(c_f[..., None] * cdf, axis=1)
    poly = c_p[deg - 1][..., None]
    for k in range(deg - 2, -1, -1):  # Horner: sum_n c_n u^n
        poly = poly * u + c_p[k][..., None]
    return jnp.einsum("jk,jki->ji", c_f, cdf) + jnp.sum(poly * phi, axis=1)


#: $\operatorname{erfc}(x) = e^{-x^2} P(t)/Q(t)$, $t = 2/(2 + x)$, $x \ge 0$: a degree-7/7 rational
#: fit of $e^{x^2}\operatorname{erfc}(x)$ weighted by $\operatorname{erfc}(x)$ (absolute error), by
#: iterated linear least squares in 50-digit arithmetic (``tools/erfc_rational.py``). Largest
#: absolute error of $\operatorname{erfc}$ on $[0, 9]$ 8.9e-16 (against mpmath); beyond 9,
#: $\operatorname{erfc} < 5\times 10^{-37}$ and the formula gives $0$ to rounding.
_ERFC_P = (
    -3.2048716289814944e-06, 0.2821666536520451, 0.3880688154532241, 0.8173443786559226,
    0.8615864759158482, 0.9439210686377517, 0.5561957858006358, 0.5509009695577278,
)
_ERFC_Q = (
    1.0, 0.37829046901551255, 1.6277753789501164, 0.538807938716292,
    0.6497688012229433, 0.14732032383817406, 0.053842930086233594, 0.004375100972254497,
)


def _horner(coef: Sequence[float], t: jax.Array) -> jax.Array:
    r = coef[-1]
    for c in coef[-2::-1]:
        r = r * t + c
    return r


def _pdf_and_cdf(u: jax.Array) -> tuple[jax.Array, jax.Array]:
    r"""$\varphi(u)$ and $\Phi(u)$ from one ``exp``: $\Phi(u) = \tfrac12\operatorname{erfc}(-u/\sqrt2)$
    with $\operatorname{erfc}(x) = e^{-x^2}P(t)/Q(t)$ (:data:`_ERFC_P`, :data:`_ERFC_Q`) and
    $e^{-x^2} = e^{-u^2/2} = \sqrt{2\pi}\,\varphi(u)$, so $\Phi$ and $\varphi$ share the
    exponential (``jax.scipy.special.erfc`` evaluates three rational branches and its own
    exponential). Absolute error of $\Phi$ below 4e-16 against mpmath (3.5 ulp at
    $\Phi = 1/2$; ``tests/test_render.py``)."""
    g = jnp.exp(-0.5 * u * u)
    t = 2.0 / (2.0 + jnp.abs(u) * (1.0 / _SQRT2))
    half_erfc = (0.5 * g) * (_horner(_ERFC_P, t) / _horner(_ERFC_Q, t))
    return g * _INV_SQRT_2PI, jnp.where(u < 0, half_erfc, 1.0 - half_erfc)


def _cdf_sums_fast(c_f: jax.Array, c_p: jax.Array, m: jax.Array, s: jax.Array, edges: jax.Array) -> jax.Array:
    r""":func:`_cdf_sums_plain` with $\Phi$ and $\varphi$ from :func:`_pdf_and_cdf` (one ``exp``
    and one rational function per node and edge; equal to rounding, 4e-16 of the flux)."""
    u = (edges - m[..., None]) / s
    phi, cdf = _pdf_and_cdf(u)
    if c_p.shape[0]:  # a derivative sum: Phi and phi are computed once for all its tangents, not fused into each
        u, phi, cdf = jax.lax.optimization_barrier((u, phi, cdf))
    return _contract(c_f, c_p, u, cdf, phi)


_cdf_sums = jax.custom_jvp(_cdf_sums_fast)


@_cdf_sums.defjvp
def _cdf_sums_jvp(primals, tangents):
    c_f, c_p, m, s, edges = primals
    dc_f, dc_p, dm, ds, _ = tangents
    moved = _shift_coefficients(c_f, c_p, -dm / s, -ds / s).at[: c_p.shape[0]].add(dc_p)
    return _cdf_sums(c_f, c_p, m, s, edges), _cdf_sums(dc_f, moved, m, s, edges)


class _Frame(NamedTuple):
    """The quadrature frame of a render: ``swap`` (quadrature along x), the marginal variance
    ``cqq`` and centroid ``cq`` along the quadrature axis, the centroid ``ca`` along the
    analytic one, the conditional width ``s`` and slope, and Gauss–Legendre nodes ``t`` and
    weights ``w`` on [0, 1]."""

    swap: jax.Array
    cqq: jax.Array
    cq: jax.Array
    ca: jax.Array
    s: jax.Array
    slope: jax.Array
    t: jax.Array
    w: jax.Array


def _quadrature_frame(cxx, cyy, cxy, cx, cy, order: int) -> _Frame:
    r"""Quadrature along the wider axis, the other done exactly with erf:
    $s^2 = \det C / C_{qq}$, slope $= C_{qa}/C_{qq}$."""
    swap = cxx > cyy  # True: quadrature along x
    cqq = jnp.where(swap, cxx, cyy)
    t, w = np.polynomial.legendre.leggauss(order)
    dtype = jnp.result_type(cqq)
    return _Frame(swap, cqq, jnp.where(swap, cx, cy), jnp.where(swap, cy, cx), jnp.sqrt((cxx * cyy - cxy**2) / cqq),
                  cxy / cqq, jnp.asarray(0.5 * (t + 1.0), dtype=dtype), jnp.asarray(0.5 * w, dtype=dtype))


@jit(static_argnums=(2, 3, 4))
def _render_square_direct(cov: jax.Array, center: jax.Array, n: int, order: int, custom_derivatives: bool = True) -> jax.Array:
    """Unit-flux pixel integrals on an ``n x n`` grid of unit pixels, ``[y, x]``; with
    ``custom_derivatives``, differentiated by the node-sum rule of :func:`_cdf_sums` at every order."""
    swap, cqq, cq, ca, s, slope, t, w = _quadrature_frame(cov[0, 0], cov[1, 1], cov[0, 1], center[0], center[1], order)
    edges = jnp.arange(n + 1, dtype=cov.dtype)
    q = jnp.arange(n, dtype=cov.dtype)[:, None] + t[None, :]  # (n, order)
    dens = jnp.exp(-0.5 * (q - cq) ** 2 / cqq) / jnp.sqrt(2.0 * jnp.pi * cqq)
    m = ca + slope * (q - cq)
    # sum over nodes of w dens Phi((a_i - m)/s) at every edge a_i; pixels are edge differences
    cdf_sums = _cdf_sums if custom_derivatives else _cdf_sums_plain
    cum = cdf_sums(dens * w, jnp.zeros((0,) + q.shape, cov.dtype), m, s, edges)  # (n, n + 1)
    p_qa = cum[:, 1:] - cum[:, :-1]
    return jnp.where(swap, p_qa.T, p_qa)


def _render_square(cov: jax.Array, center: jax.Array, n: int, order: int, custom_derivatives: bool = True) -> jax.Array:
    """Unit-flux pixel integrals on an ``n x n`` grid of unit pixels, ``[y, x]``.

    With ``custom_derivatives``: the value and first derivatives by the node-sum rule
    (:func:`_cdf_sums`); second and higher derivatives by the same rule when the centroid is
    fixed (its tangent is a symbolic zero), else from the heat equation
    (:func:`_heat_partials`), whose node sums do not grow with the number of tangents. Both
    are exact derivatives of the same quadrature (``docs/api/render.md``)."""
    if not custom_derivatives:
        return _render_square_direct(cov, center, n, order, False)
    return _render_ruled(cov, center, n, order)


#: Derivative in the render inputs $x = (C_{xx}, C_{yy}, C_{xy}, c_x, c_y)$ as a centroid
#: derivative (heat equation): ``(factor, a, b)`` for $\text{factor}\cdot\partial_{c_x}^a\partial_{c_y}^b$.
_HEAT_OPS = ((0.5, 2, 0), (0.5, 0, 2), (1.0, 1, 1), (1.0, 1, 0), (1.0, 0, 1))


def _hermite(n_max: int, z: jax.Array) -> list[jax.Array]:
    r"""Probabilists' Hermite polynomials $\mathrm{He}_0 \ldots \mathrm{He}_{n_\max}$ at $z$
    ($\mathrm{He}_{k+1} = z\,\mathrm{He}_k - k\,\mathrm{He}_{k-1}$)."""
    out = [jnp.ones_like(z), z]
    for k in range(1, n_max):
        out.append(z * out[k] - k * out[k - 1])
    return out[: n_max + 1]


def _centroid_derivatives(x: jax.Array, n: int, order: int, max_order: int) -> dict:
    r"""$\{(a, b): \partial_{c_x}^a\partial_{c_y}^b P\}$ (``image[y, x]``) for $a + b \le$ ``max_order``.

    In the quadrature frame (axis $q$, analytic axis $a$, $z = (q - c_q)/\sigma_q$,
    $u = (a_i - m(q))/s$, $\rho$ the marginal density at the nodes, $W$ their weights) the
    cumulative node sum is $\sum_k W\rho\,\Phi(u)$, and
    $\partial_{c_q} = $ (on $\rho$: $\mathrm{He}$ factors) $+$ (on $u$: slope$/s$),
    $\partial_{c_a} = -\tfrac1s\,\partial_u$, so

    $$D_q^\alpha D_a^\gamma\,\mathrm{cum} = \sum_{l\le\alpha}\binom{\alpha}{l}
    \Big(\frac{\mathrm{slope}}{s}\Big)^{l}\Big(-\frac1s\Big)^{\gamma} M_{\alpha-l,\,l+\gamma},
    \qquad M_{p,r} = \sum_k W\rho\,\frac{\mathrm{He}_p(z)}{\sigma_q^p}\,\Phi^{(r)}(u),$$

    with $\Phi^{(r)}(u) = (-1)^{r-1}\mathrm{He}_{r-1}(u)\,\varphi(u)$. Pixels are differences
    of cum over the edges. The nodes are fixed, so these are exact derivatives of the
    quadrature, not of the integral."""
    swap, cqq, cq, ca, s, slope, t, w = _quadrature_frame(x[0], x[1], x[2], x[3], x[4], order)
    sq = jnp.sqrt(cqq)
    edges = jnp.arange(n + 1, dtype=x.dtype)
    q = t[:, None] + jnp.arange(n, dtype=x.dtype)[None, :]  # (order, n): the node axis first
    z = (q - cq) / sq
    rho_w = w[:, None] * jnp.exp(-0.5 * z * z) / jnp.sqrt(2.0 * jnp.pi * cqq)
    u = (edges - (ca + slope * (q - cq))[..., None]) / s  # (order, n, n + 1)
    phi, cdf = _pdf_and_cdf(u)
    u, phi, cdf = jax.lax.optimization_barrier((u, phi, cdf))  # one Phi, phi for every sum
    he_z = _hermite(max_order, z)
    he_u = _hermite(max_order - 1, u) if max_order > 1 else [jnp.ones_like(u)]
    a_p = [rho_w * he_z[p] / sq**p for p in range(max_order + 1)]
    b_r = [cdf] + [(-1.0) ** (r - 1) * he_u[r - 1] * phi for r in range(1, max_order + 1)]
    m_pr = {(p, r): jnp.sum(a_p[p][..., None] * b_r[r], axis=0)
            for p in range(max_order + 1) for r in range(max_order + 1 - p)}
    d_qa = {}
    for al in range(max_order + 1):
        for ga in range(max_order + 1 - al):
            cum = sum(math.comb(al, l) * (slope / s) ** l * (-1.0 / s) ** ga * m_pr[al - l, l + ga] for l in range(al + 1))
            d_qa[al, ga] = cum[:, 1:] - cum[:, :-1]
    return {(a, b): jnp.where(swap, d_qa[a, b].T, d_qa[b, a]) for (a, b) in d_qa}


def _input_tensor(d_c: dict, k: int, n: int) -> jax.Array:
    """``(5,)*k + (n, n)``: every k-th partial derivative in $x$ from the centroid derivatives."""
    ent = [math.prod(_HEAT_OPS[i][0] for i in idx)
           * d_c[sum(_HEAT_OPS[i][1] for i in idx), sum(_HEAT_OPS[i][2] for i in idx)]
           for idx in itertools.product(range(5), repeat=k)]
    return jnp.stack(ent).reshape((5,) * k + (n, n))


@functools.partial(jax.custom_jvp, nondiff_argnums=(1, 2, 3))
def _heat_partials(x: jax.Array, n: int, order: int, k: int) -> jax.Array:
    r"""All $k$-th partials of the render in $x = (C_{xx}, C_{yy}, C_{xy}, c_x, c_y)$:
    $\partial/\partial C_{xx} = \tfrac12\partial_{c_x}^2$, $\partial/\partial C_{yy} = \tfrac12\partial_{c_y}^2$,
    $\partial/\partial C_{xy} = \partial_{c_x}\partial_{c_y}$ (the heat equation
    $\partial\mathcal{N}/\partial C_{ij} = \tfrac12\,\partial^2\mathcal{N}/\partial c_i\partial c_j$,
    pointwise, hence for the quadrature), so they are centroid derivatives of order $\le 2k$.
    Its own derivative is the next partial, to any order."""
    return _input_tensor(_centroid_derivatives(x, n, order, 2 * k), k, n)


@_heat_partials.defjvp
def _heat_partials_jvp(n, order, k, primals, tangents):
    (x,), (dx,) = primals, tangents
    return _heat_partials(x, n, order, k), jnp.tensordot(dx, _heat_partials(x, n, order, k + 1), axes=(0, 0))


def _inputs(cov: jax.Array, center: jax.Array) -> jax.Array:
    return jnp.stack([cov[0, 0], cov[1, 1], cov[0, 1], center[0], center[1]])


def _render_of_inputs(x: jax.Array, n: int, order: int) -> jax.Array:
    cov = jnp.stack([jnp.stack([x[0], x[2]]), jnp.stack([x[2], x[1]])])
    return _render_square_direct(cov, x[3:], n, order, True)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1, 2))
def _first_partials(x: jax.Array, n: int, order: int) -> jax.Array:
    r"""``(5, n, n)``: $\partial P/\partial x_i$ by the node-sum rule (one $\Phi$, $\varphi$ for
    the five tangents); its derivative, $\partial_x^2 P\cdot x_t$, from the heat equation
    (:func:`_heat_partials`, and so on to any order)."""
    return jnp.moveaxis(jax.jacfwd(lambda y: _render_of_inputs(y, n, order))(x), -1, 0)


@_first_partials.defjvp
def _first_partials_jvp(n, order, primals, tangents):
    (x,), (xt,) = primals, tangents
    return _first_partials(x, n, order), jnp.tensordot(xt, _heat_partials(x, n, order, 2), axes=(0, 0))


@functools.partial(jax.custom_jvp, nondiff_argnums=(1, 2))
def _render_value(x: jax.Array, n: int, order: int) -> jax.Array:
    """$P(x)$ by the node-sum rule, differentiated through :func:`_first_partials`."""
    return _render_of_inputs(x, n, order)


@_render_value.defjvp
def _render_value_jvp(n, order, primals, tangents):
    (x,), (xt,) = primals, tangents
    return _render_value(x, n, order), jnp.tensordot(xt, _first_partials(x, n, order), axes=(0, 0))


@functools.partial(jax.custom_jvp, nondiff_argnums=(2, 3))
def _render_ruled(cov: jax.Array, center: jax.Array, n: int, order: int) -> jax.Array:
    return _render_square_direct(cov, center, n, order, True)


def _render_ruled_jvp(n, order, primals, tangents):
    r"""$(P,\ \partial_x P\cdot dx)$ as :func:`_render_value` and a contraction of
    :func:`_first_partials`, both functions of the primals alone.

    The tangent is a linear function of ``dx`` outside any ``custom_jvp`` call: reverse mode
    linearises this rule with the tangents unknown, and JAX (>= 0.11) gives every output of a
    ``custom_jvp`` call that takes an unknown input an unknown value, which neither a primal
    output nor a transpose accepts. Differentiated again, the second partials come from the
    heat equation's node sums, which do not grow with the number of tangents."""
    cov, center = primals
    dcov, dcenter = (jnp.zeros_like(p) if type(t) is SymbolicZero else t for p, t in zip(primals, tangents))
    if type(tangents[1]) is SymbolicZero:
        # a fixed centroid: the node-sum rule at every order (fewer sums than the heat
        # equation's for tangents in the covariance alone)
        return jax.jvp(lambda c: _render_square_direct(c, center, n, order, True), (cov,), (dcov,))
    x = _inputs(cov, center)
    return _render_value(x, n, order), jnp.tensordot(_inputs(dcov, dcenter), _first_partials(x, n, order), axes=(0, 0))


_render_ruled.defjvp(_render_ruled_jvp, symbolic_zeros=True)


def gaussian_image(
    e: jax.Array,
    size: jax.Array,
    flux: jax.Array,
    *,
    shape: Sequence[int] = (10, 10),
    center: jax.Array | None = None,
    psf_sigma: jax.Array | None = None,
    pixel_scale: float = 1.0,
    quad_order: int | None = None,
    custom_derivatives: bool = True,
    compute_dtype: str | None = None,
    positive_flux: bool = True,
) -> jax.Array:
    r"""Pixel-integrated elliptical Gaussian image ``image[y, x]``.

    $$P_{yx} = \int_\text{pixel} S\,\mathcal{N}(\mathbf{x}; \mathbf{x}_c, Q(e, r) + \sigma_\mathrm{psf}^2\mathbb{1})\, d^2x$$

    Matches ``galsim.Gaussian(sigma=(r/√2)(1-|e|²)^{1/4}, flux=S).shear(e1=e1, e2=e2)``
    drawn with ``method='real_space'`` (``tests/test_render.py``). Write for one galaxy and
    ``jax.vmap`` for many.

    Args:
        e: ellipticity (distortion) ``(2,)``, ``|e| < 1``.
        size: scale length $r$ (> 0), same units as ``pixel_scale``.
        flux: total flux $S$: > 0 when concrete (see ``positive_flux``); traced values are not
            checked.
        shape: ``(ny, nx)``.
        center: centroid ``(x, y)`` in pixel-edge coordinates (units of ``pixel_scale``);
            default :func:`stamp_center`.
        psf_sigma: width of a Gaussian PSF (> 0), or ``None``.
        pixel_scale: pixel size (> 0).
        quad_order: Gauss–Legendre nodes per pixel (static). Default: chosen from the
            profile's width by :func:`quad_order_for` when the arguments are concrete, else
            :data:`DEFAULT_QUAD_ORDER`.
        custom_derivatives: differentiate with the renderer's own rule (default: every
            derivative order reuses the same erf/exp values; a second derivative costs about
            2 renders instead of 4). ``False``: JAX's autodiff of the same formula (equal to
            rounding), for ``jax.experimental.jet``, which does not handle ``custom_jvp``
            functions.
        compute_dtype: floating type the pixel integrals are computed in (``None``: that of
            the arguments). ``"float32"`` is good to ~1e-7 of the peak pixel and cheaper
            (on the 2-core CPU it made the fast fit's Gauss–Newton steps only a few percent
            faster; ``docs/api/render.md``): an approximation for the far-from-the-mode steps of a fit
            (``fit_map(coarse_kwargs={"render_dtype": "float32"})``), not a model to fit.
            The result has the arguments' type either way.
        positive_flux: refuse a concrete ``flux <= 0`` (default). The models pass ``False``:
            the image is linear in the flux, and a latent flux site with a prior over the reals
            may take, and be fitted at, a negative value (a faint object's measured flux).

    Returns:
        ``(ny, nx)`` array of pixel fluxes.

    Raises:
        ShapesValueError: for |e| >= 1, size <= 0, flux <= 0 (``positive_flux``), psf_sigma <= 0, pixel_scale <= 0,
            non-finite values or a bad ``shape`` (only for concrete arguments; under ``jit``
            an invalid galaxy gives NaN pixels, which the fitter flags).
    """
    ny, nx = _check_shape(shape)
    if not (isinstance(pixel_scale, (int, float)) and pixel_scale > 0):
        check_positive("pixel_scale", pixel_scale)
    if is_concrete(e, size, flux, center, psf_sigma):
        check_ellipticity("e", e)
        check_positive("size", size)
        if positive_flux:
            check_positive("flux", flux)
        else:
            check_finite("flux", flux)
        check_positive("psf_sigma", psf_sigma, allow_none=True)
        if center is not None:
            check_finite("center", center)
            if np.shape(center) != (2,):
                raise ShapesShapeError(f"center must be (x, y), shape (2,), got {np.shape(center)}")
        if np.shape(e) != (2,):
            raise ShapesShapeError(f"e must have shape (2,) for one galaxy (vmap for many), got {np.shape(e)}")
        if quad_order is None:
            quad_order = quad_order_for(e, size, psf_sigma=psf_sigma, pixel_scale=pixel_scale)
    _check_options(quad_order, compute_dtype)
    return _gaussian_image(e, size, flux, center, psf_sigma, pixel_scale, shape=(ny, nx), quad_order=quad_order,
                           custom_derivatives=bool(custom_derivatives), compute_dtype=compute_dtype)


@functools.partial(jit, static_argnames=("shape", "quad_order", "custom_derivatives", "compute_dtype"),
                   inline_when_traced=True)
def _gaussian_image(e, size, flux, center, psf_sigma, pixel_scale, *, shape, quad_order, custom_derivatives,
                    compute_dtype):
    """:func:`gaussian_image` once its arguments are checked: one compiled program per static
    setting when called on concrete arrays, the same operations inline in a traced program."""
    ny, nx = shape
    e = jnp.asarray(e)
    out_dtype = jnp.result_type(e, jnp.asarray(size), float)
    img = _render_pixels(covariance(e, size, psf_sigma), center, ny, nx, pixel_scale, quad_order, custom_derivatives,
                         compute_dtype, out_dtype)
    # Under jit nothing above raises: an invalid galaxy must still give NaN pixels (size <= 0
    # or psf_sigma <= 0 would otherwise render as |size|, |psf_sigma|, and |e| = 1 as a finite
    # degenerate line).
    valid = (jnp.sum(e**2) < 1.0) & (jnp.asarray(size) > 0)
    if psf_sigma is not None:
        valid = valid & (jnp.asarray(psf_sigma) > 0)
    return jnp.where(valid, flux * img, jnp.nan)


def _cov_width(cxx, cyy, cxy) -> float:
    """Smallest length scale (pixels) of the quadrature integrand for covariances in pixel units
    (numpy; the same measure as :func:`_integrand_width`)."""
    cxx, cyy, cxy = (np.asarray(v, float).reshape(-1) for v in (cxx, cyy, cxy))
    cqq = np.maximum(cxx, cyy)
    det = cxx * cyy - cxy**2
    sweep = np.sqrt(np.maximum(det, 0.0) * cqq) / np.maximum(np.abs(cxy), 1e-300)
    return float(np.min(np.minimum(np.sqrt(cqq), sweep)))


def quad_order_for_cov(cov: jax.Array, *, pixel_scale: float = 1.0) -> int:
    """Gauss–Legendre nodes per pixel for a Gaussian of covariance ``cov`` (``(..., 2, 2)``,
    ordered (x, y), units of ``pixel_scale``; the narrowest decides): the rule of
    :func:`quad_order_for`, ``ceil(1.5 / w) + 6`` capped at :data:`MAX_QUAD_ORDER`.

    Raises:
        ShapesShapeError: ``cov`` is not ``(..., 2, 2)``.
        ShapesValueError: ``pixel_scale`` is not > 0, or a covariance is not finite and
            symmetric positive definite (C_xx > 0, det C > 0): a degenerate profile has
            no width to choose an order from.
    """
    check_positive("pixel_scale", pixel_scale)
    if np.ndim(cov) < 2 or np.shape(cov)[-2:] != (2, 2):
        raise ShapesShapeError(f"cov must have shape (..., 2, 2), got {np.shape(cov)}")
    check_finite("cov", cov)
    c = np.asarray(cov, float).reshape(-1, 2, 2) / float(pixel_scale) ** 2
    det = c[:, 0, 0] * c[:, 1, 1] - c[:, 0, 1] * c[:, 1, 0]
    # symmetric to rounding (a covariance built by matrix products differs in its last digits)
    skew = np.abs(c[:, 0, 1] - c[:, 1, 0]) > 1e-12 * (np.abs(c[:, 0, 0]) + np.abs(c[:, 1, 1]))
    bad = skew | ~(c[:, 0, 0] > 0) | ~(det > 0)
    if bad.any():
        raise ShapesValueError(f"cov must be symmetric positive definite (C_xx > 0, det C > 0), got {c[bad][0].tolist()} "
                               "(in pixel units)")
    w = _cov_width(c[:, 0, 0], c[:, 1, 1], c[:, 0, 1])
    return int(min(MAX_QUAD_ORDER, math.ceil(1.5 / w) + 6))


def gaussian_image_cov(
    cov: jax.Array,
    flux: jax.Array,
    *,
    shape: Sequence[int] = (10, 10),
    center: jax.Array | None = None,
    pixel_scale: float = 1.0,
    quad_order: int | None = None,
    custom_derivatives: bool = True,
    compute_dtype: str | None = None,
) -> jax.Array:
    r"""Pixel-integrated Gaussian of a given covariance, ``image[y, x]``:
    $P_{yx} = \int_\text{pixel} S\,\mathcal{N}(\mathbf{x}; \mathbf{x}_c, C)\, d^2x$.

    The same integrator (and derivative rules, to any order) as :func:`gaussian_image`, which
    is this function at $C = Q(e, r) + \sigma_\mathrm{psf}^2\mathbb{1}$; used for the
    components of a Gaussian mixture (:func:`numpyro_shapes.profiles.mixture_image`).

    Args:
        cov: ``(2, 2)`` symmetric positive-definite covariance, ordered (x, y), in units of
            ``pixel_scale`` squared.
        flux: total flux $S$.
        shape: ``(ny, nx)``.
        center: centroid ``(x, y)`` in pixel-edge coordinates (units of ``pixel_scale``);
            default :func:`stamp_center`.
        pixel_scale: pixel size (> 0).
        quad_order: Gauss–Legendre nodes per pixel (static); default from
            :func:`quad_order_for_cov` when ``cov`` is concrete, else :data:`DEFAULT_QUAD_ORDER`.
        custom_derivatives: as in :func:`gaussian_image`.
        compute_dtype: as in :func:`gaussian_image`.

    Returns:
        ``(ny, nx)`` pixel fluxes; NaN where ``cov`` is not positive definite (under ``jit``).

    Raises:
        ShapesValueError: for a concrete ``cov`` that is not a finite, symmetric,
            positive-definite ``(2, 2)`` matrix, a non-finite flux or a bad ``shape``.
    """
    ny, nx = _check_shape(shape)
    if not (isinstance(pixel_scale, (int, float)) and pixel_scale > 0):
        check_positive("pixel_scale", pixel_scale)
    if is_concrete(cov, flux, center):
        if np.shape(cov) != (2, 2):
            raise ShapesShapeError(f"cov must have shape (2, 2) for one Gaussian (vmap for many), got {np.shape(cov)}")
        check_finite("cov", cov)
        c = np.asarray(cov, float)
        if c[0, 1] != c[1, 0] or not (c[0, 0] > 0 and c[0, 0] * c[1, 1] - c[0, 1] ** 2 > 0):
            raise ShapesValueError(f"cov must be symmetric positive definite, got {c.tolist()}")
        check_finite("flux", flux)
        if center is not None:
            check_finite("center", center)
            if np.shape(center) != (2,):
                raise ShapesShapeError(f"center must be (x, y), shape (2,), got {np.shape(center)}")
        if quad_order is None:
            quad_order = quad_order_for_cov(c, pixel_scale=pixel_scale)
    _check_options(quad_order, compute_dtype)
    return _gaussian_image_cov(cov, flux, center, pixel_scale, shape=(ny, nx), quad_order=quad_order,
                               custom_derivatives=bool(custom_derivatives), compute_dtype=compute_dtype)


@functools.partial(jit, static_argnames=("shape", "quad_order", "custom_derivatives", "compute_dtype"),
                   inline_when_traced=True)
def _gaussian_image_cov(cov, flux, center, pixel_scale, *, shape, quad_order, custom_derivatives, compute_dtype):
    """:func:`gaussian_image_cov` once its arguments are checked (as :func:`_gaussian_image`)."""
    ny, nx = shape
    cov = jnp.asarray(cov)
    img = _render_pixels(cov, center, ny, nx, pixel_scale, quad_order, custom_derivatives, compute_dtype,
                         jnp.result_type(cov, float))
    valid = (cov[0, 0] > 0) & (cov[0, 0] * cov[1, 1] - cov[0, 1] * cov[1, 0] > 0)
    return jnp.where(valid, flux * img, jnp.nan)


def _render_pixels(cov, center, ny: int, nx: int, pixel_scale, quad_order, custom_derivatives, compute_dtype,
                   out_dtype) -> jax.Array:
    """The unit-flux pixel integrals of one Gaussian of covariance ``cov`` (physical units) on an
    ``(ny, nx)`` stamp: ``quad_order`` (default :data:`DEFAULT_QUAD_ORDER`) and ``compute_dtype``
    checked, coordinates in pixels, computed in ``compute_dtype`` and returned as ``out_dtype``."""
    if quad_order is None:
        quad_order = DEFAULT_QUAD_ORDER
    quad_order = int(quad_order)
    dtype = out_dtype if compute_dtype is None else jnp.dtype(compute_dtype)
    cov_pix = (cov / pixel_scale**2).astype(dtype)
    if center is None:
        c_pix = jnp.array([0.5 * nx, 0.5 * ny], dtype=dtype)
    else:
        c_pix = (jnp.asarray(center) / pixel_scale).astype(dtype)
    n = max(ny, nx)
    return _render_square(cov_pix, c_pix, n, quad_order, bool(custom_derivatives))[:ny, :nx].astype(out_dtype)


def _check_options(quad_order, compute_dtype) -> None:
    """Raise unless ``quad_order`` (None: the default) is an int >= 1 and ``compute_dtype``
    (None: the arguments' type) a floating type: the static settings of a render."""
    if quad_order is not None and int(quad_order) < 1:
        raise ShapesValueError(f"quad_order must be >= 1, got {quad_order}")
    try:
        ok = compute_dtype is None or jnp.issubdtype(jnp.dtype(compute_dtype), jnp.floating)
    except TypeError:
        ok = False
    if not ok:
        raise ShapesValueError(f"compute_dtype must be a floating type (e.g. 'float32'), got {compute_dtype!r}")


def _check_shape(shape: Sequence[int]) -> tuple[int, int]:
    try:
        ny, nx = (int(v) for v in shape)
    except (TypeError, ValueError):
        raise ShapesShapeError(f"shape must be (ny, nx), got {shape!r}") from None
    if ny < 1 or nx < 1:
        raise ShapesShapeError(f"shape must have ny, nx >= 1, got {shape!r}")
    return ny, nx


# --------------------------------------------------------------------------------------
# Continuum limit
# --------------------------------------------------------------------------------------


class ContinuumNodes(NamedTuple):
    """Gauss–Hermite nodes and weights for integrals over the plane (see :func:`continuum_nodes`)."""

    x: jax.Array  # (k,) node x positions
    y: jax.Array  # (k,) node y positions
    log_weight: jax.Array  # (k,) log W_k with ∫ f d²x ≈ Σ_k W_k f(x_k)


def continuum_nodes(
    e: jax.Array,
    size: jax.Array,
    *,
    center: jax.Array = (0.0, 0.0),
    psf_sigma: jax.Array | None = None,
    order: int = 16,
) -> ContinuumNodes:
    r"""Tensor Gauss–Hermite rule exact for $\int p(\mathbf{x})\,e^{-(\mathbf{x}-\mathbf{x}_c)^\top C^{-1}(\mathbf{x}-\mathbf{x}_c)}\,d^2x$.

    Products of two derivatives of the profile (at the same parameters) are polynomials times
    $\exp(-\mathbf{x}^\top C^{-1}\mathbf{x}) = \exp(-\tfrac12 \mathbf{x}^\top (C/2)^{-1}\mathbf{x})$, so
    with $\mathbf{x} = \mathbf{x}_c + L\mathbf{z}$, $LL^\top = C/2$, and probabilists' Hermite nodes
    $\mathbf{z}_k$ (weights $\omega_k$, $\sum\omega_k = 1$) the weights are
    $W_k = \omega_k / \mathcal{N}(\mathbf{x}_k; \mathbf{x}_c, C/2)$. With ``order`` nodes per axis
    the rule is exact for polynomials of degree $\le 2\,\mathrm{order} - 1$ per axis; 4th
    derivatives need degree 16, so ``order >= 9``.

    The nodes are built from ``stop_gradient`` of the arguments: they are a fixed grid, and
    derivatives of quantities evaluated on them are derivatives of the profile alone.
    """
    e, size = jax.lax.stop_gradient((jnp.asarray(e), jnp.asarray(size)))
    center = jax.lax.stop_gradient(jnp.asarray(center, dtype=e.dtype))
    c = covariance(e, size, None if psf_sigma is None else jax.lax.stop_gradient(psf_sigma))
    half = 0.5 * c
    chol = jnp.linalg.cholesky(half)
    z, w = np.polynomial.hermite_e.hermegauss(order)
    w = w / w.sum()
    zz1, zz2 = np.meshgrid(z, z, indexing="ij")
    z2 = jnp.asarray(np.stack([zz1.ravel(), zz2.ravel()]), dtype=e.dtype)  # (2, k)
    log_omega = jnp.asarray(np.log(np.outer(w, w).ravel()), dtype=e.dtype)
    pts = center[:, None] + chol @ z2
    det_half = half[0, 0] * half[1, 1] - half[0, 1] ** 2
    log_n = -0.5 * jnp.sum(z2**2, axis=0) - jnp.log(2.0 * jnp.pi) - 0.5 * jnp.log(det_half)
    return ContinuumNodes(x=pts[0], y=pts[1], log_weight=log_omega - log_n)


def gaussian_continuum(
    e: jax.Array,
    size: jax.Array,
    flux: jax.Array,
    *,
    center: jax.Array = (0.0, 0.0),
    psf_sigma: jax.Array | None = None,
    pixel_scale: float = 1.0,
    order: int = 16,
    nodes: ContinuumNodes | None = None,
) -> jax.Array:
    r"""The galaxy in the continuum (zero pixel size) limit, as a vector of pseudo-pixels.

    Returns $\mu_k = a\,\sqrt{W_k}\,I(\mathbf{x}_k)$ ($a$ = ``pixel_scale``) on the nodes of
    :func:`continuum_nodes`, so that for any two parameter derivatives

    $$\sum_k \partial^{\alpha}\mu_k\,\partial^{\beta}\mu_k = a^2 \int \partial^{\alpha} I\,\partial^{\beta} I\; d^2x
    = \lim_{\text{pixel}\to 0}\ \sum_{\text{pixels}} \partial^{\alpha} P_i\,\partial^{\beta} P_i \times \frac{a^2}{(\text{pixel area})},$$

    i.e. every Gaussian-noise bias term and the S/N computed from ``mu`` are their continuum
    limits at fixed S/N. Treat ``mu`` as an image with the same per-pixel noise ``sigma_n``.
    The nodes default to those at ``stop_gradient`` of the arguments (exact derivatives there).
    """
    if nodes is None:
        nodes = continuum_nodes(e, size, center=center, psf_sigma=psf_sigma, order=order)
    i = surface_brightness(nodes.x, nodes.y, e, size, flux, center=center, psf_sigma=psf_sigma)
    return pixel_scale * jnp.exp(0.5 * nodes.log_weight) * i
