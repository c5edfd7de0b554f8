"""Moment estimates of a stamp (unweighted and adaptive), the fit's starting values."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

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

    def update(_, m):
        mx, my, mxx, myy, mxy = m
        tot, cx, cy, qxx, qyy, qxy = weighted(mx, my, mxx, myy, mxy)
        qxx, qyy, qxy = 2.0 * qxx, 2.0 * qyy, 2.0 * qxy  # M <- 2 Q_W
        good = (tot > 0) & (jnp.abs(cx - 0.5 * nx) < 0.5 * nx) & (jnp.abs(cy - 0.5 * ny) < 0.5 * ny)
        good = good & (qxx > 0.25) & (qyy > 0.25) & (qxx < lim) & (qyy < lim) & (qxx * qyy - qxy * qxy > 1e-2 * qxx * qyy)
        good = good & jnp.isfinite(qxx + qyy + qxy + cx + cy)
        return tuple(jnp.where(good, a, b) for a, b in ((cx, mx), (cy, my), (qxx, mxx), (qyy, myy), (qxy, mxy)))

    # a loop, not n_iter unrolled copies: one copy of the update to trace and compile
    dtype = jnp.result_type(image, float)
    m0 = tuple(jnp.asarray(v, dtype) for v in (mx, my, mxx, myy, mxy))
    mx, my, mxx, myy, mxy = jax.lax.fori_loop(0, int(n_iter), update, m0)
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
