r"""A PSF given as an image (a star), convolved with the galaxy by FFT.

A Gaussian mixture (:mod:`numpyro_shapes.psf`) cannot follow a PSF with rings (an Airy or an
optical PSF: ``docs/api/psf.md``); this module uses the star's pixels themselves. The galaxy
is the same Gaussian mixture as everywhere else (:mod:`numpyro_shapes.profiles`), whose Fourier
transform is exact, so only the star is sampled:

$$
\tilde g(\mathbf k) = S \sum_k a_k\, e^{-\frac12 \mathbf k^\top C_k \mathbf k}\,
   e^{-i\mathbf k\cdot\mathbf x_c}, \qquad C_k = v_k s^2 A(e),
$$

and the model pixel is the galaxy ⊗ PSF ⊗ pixel box, evaluated at the pixel's centre,

$$
I_{yx} = q^2\,\mathrm{DFT}^{-1}\!\Big[\tilde g(\mathbf k)\;\tilde\star(\mathbf k)\;
 \frac{\operatorname{sinc}(k_x s_p/2\pi)\operatorname{sinc}(k_y s_p/2\pi)}
      {\operatorname{sinc}(k_x d/2\pi)\operatorname{sinc}(k_y d/2\pi)}\Big]_{qy,\,qx} .
$$

Here the star image is sampled at pixel $d = s_p / q$ ($s_p$ the galaxy's ``pixel_scale``,
$q$ the integer ``oversample``), normalised to unit sum and centred on its stamp (its origin,
the PSF's, is the stamp centre, as for ``galsim.InterpolatedImage``); $\tilde\star$ is its
discrete Fourier transform on a zero-padded grid of $M \ge qn + p$ samples per axis ($n$
stamp pixels, $p$ star pixels). The transform is circular: what reaches the stamp from the
galaxy's periodic images is its surface brightness beyond the stamp's half-width plus the
star's half-width from its centre ($n/2 + p/2q$ pixels), where a mixture's Gaussian tails have
died away (for the exponential of half-light radius 2.4 px on a 20 px stamp with a 32 px star,
the render changes by 1e-14 of the peak on a grid four times as wide; a galaxy of half-light
radius half the stamp's width wraps by 2e-3 of the peak, ``docs/api/psf.md``). A star image is the PSF
already convolved with its own pixel box (of side $d$); the sinc ratio replaces that box by the
galaxy's (side $s_p$), and for $q = 1$ is 1. The formula is exact when the star is
band-limited at its sampling (the Nyquist frequency $\pi/d$): an Airy PSF of FWHM 2 galaxy
pixels is not at $q = 1$ (its cut-off is $2\pi D/\lambda \approx 3.2 > \pi$), and is at $q = 2$.

Everything is differentiable (``jax.jacfwd`` through the FFT), so the fitter, the bias
engine and NUTS use it as they use a mixture PSF: ``galaxy_model(..., psf=pixel_psf(star))``.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._xla import jit
from .errors import ShapesShapeError, ShapesValueError, check_ellipticity, check_finite, check_positive, is_concrete
from .profiles import Mixture, shape_matrix
from .render import _check_shape

__all__ = ["PixelPSF", "pixel_psf", "pixel_psf_image", "check_pixel_psf", "fft_grid_size"]


@jax.tree_util.register_pytree_node_class
class PixelPSF:
    """A PSF as an image: ``image[y, x]`` (``(p_y, p_x)``, unit sum, origin at the stamp centre)
    sampled at the galaxy's pixel scale divided by ``oversample`` (an int, static).

    Build it with :func:`pixel_psf`, which checks and normalises the star."""

    def __init__(self, image: jax.Array, oversample: int = 1):
        self.image = image
        self.oversample = oversample

    def tree_flatten(self):
        return (self.image,), (self.oversample,)

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(children[0], aux[0])

    def __repr__(self) -> str:
        return f"PixelPSF(image shape {tuple(np.shape(self.image))}, oversample={self.oversample})"


def pixel_psf(image: Any, oversample: int = 1) -> PixelPSF:
    """A :class:`PixelPSF` from a star image.

    Args:
        image: the star ``image[y, x]`` (2-D array or ``galsim.Image``), centred on its stamp,
            sampled at ``pixel_scale / oversample`` of the galaxies it is used with. It is
            normalised to unit sum (its flux does not matter); sky must be subtracted.
        oversample: galaxy pixel / star pixel, an integer >= 1 (a star drawn at half the galaxy
            pixel: 2).

    Returns:
        The :class:`PixelPSF`.

    Raises:
        ShapesShapeError: ``image`` not 2-D or empty.
        ShapesValueError: NaN/inf pixels, a total flux that is not > 0, or ``oversample`` not a
            positive integer.
    """
    if hasattr(image, "array") and not isinstance(image, (np.ndarray, jax.Array)):
        image = image.array  # a galsim.Image
    if isinstance(oversample, bool) or not float(oversample).is_integer() or int(oversample) < 1:
        raise ShapesValueError(f"oversample must be an integer >= 1 (galaxy pixel / star pixel), got {oversample!r}")
    img = np.asarray(image, dtype=float)
    if img.ndim != 2 or img.size == 0:
        raise ShapesShapeError(f"image must be a non-empty 2-D star image [y, x], got shape {img.shape}")
    check_finite("image", img)
    total = float(img.sum())
    if not total > 0.0:
        raise ShapesValueError(f"image (the star) must have a total flux > 0, got {total!r}")
    return PixelPSF(jnp.asarray(img / total), int(oversample))


def check_pixel_psf(name: str, psf: Any) -> PixelPSF:
    """``psf`` if it is a usable :class:`PixelPSF` (2-D, finite when concrete), else a typed error."""
    if not isinstance(psf, PixelPSF):
        raise ShapesValueError(f"{name} must be a PixelPSF (numpyro_shapes.pixel_psf.pixel_psf), got {type(psf).__name__}")
    if np.ndim(psf.image) != 2 or np.size(psf.image) == 0:
        raise ShapesShapeError(f"{name}.image must be a non-empty 2-D array, got shape {np.shape(psf.image)}")
    if isinstance(psf.oversample, bool) or not isinstance(psf.oversample, (int, np.integer)) or psf.oversample < 1:
        raise ShapesValueError(f"{name}.oversample must be an integer >= 1, got {psf.oversample!r}")
    if is_concrete(psf):
        check_finite(f"{name}.image", psf.image)
    return psf


def fft_grid_size(n: int, p: int, oversample: int) -> int:
    """Samples per axis of the FFT grid: the smallest even ``M >= q n + p`` whose only prime
    factors are 2, 3 and 5 (a fast transform): a periodic image of the galaxy is then at least
    the stamp's half-width plus the star's from every pixel (the module's docstring)."""
    m = oversample * n + p
    m += m % 2
    while True:
        r = m
        for f in (2, 3, 5):
            while r % f == 0:
                r //= f
        if r == 1:
            return m
        m += 2


def pixel_psf_image(
    e: jax.Array,
    size: jax.Array,
    flux: jax.Array,
    mixture: Mixture,
    psf: PixelPSF,
    *,
    shape: Sequence[int] = (10, 10),
    center: jax.Array | None = None,
    pixel_scale: float = 1.0,
) -> jax.Array:
    r"""Pixel-integrated Gaussian-mixture galaxy ⊗ an image PSF, ``image[y, x]``: the module's
    equation (galaxy exact in Fourier, star by DFT, pixel box by the sinc ratio).

    Args:
        e: ellipticity (distortion) ``(2,)``, ``|e| < 1``.
        size: half-light radius $s$ (> 0, units of ``pixel_scale``) of ``mixture``.
        flux: total flux $S$.
        mixture: the galaxy's :class:`~numpyro_shapes.profiles.Mixture`.
        psf: :class:`PixelPSF` (its star sampled at ``pixel_scale / psf.oversample``).
        shape: ``(ny, nx)``.
        center: centroid ``(x, y)`` in pixel-edge coordinates (units of ``pixel_scale``);
            default the stamp centre.
        pixel_scale: the galaxy's pixel size (> 0).

    Returns:
        ``(ny, nx)`` pixel fluxes (NaN for an invalid galaxy under ``jit``).

    Raises:
        ShapesValueError: |e| >= 1, size <= 0, non-finite flux (concrete arguments), a ``psf``
            that is not a :class:`PixelPSF`, or ``mixture`` not a ``Mixture``.
        ShapesShapeError: bad ``shape`` or ``e`` not ``(2,)``.
    """
    ny, nx = _check_shape(shape)
    check_positive("pixel_scale", pixel_scale)
    check_pixel_psf("psf", psf)
    if not isinstance(mixture, Mixture):
        raise ShapesValueError(f"mixture must be a Mixture (e.g. profile_mixture('exp')), got {type(mixture).__name__}")
    if is_concrete(e, size, flux, center):
        if np.shape(e) != (2,):
            raise ShapesShapeError(f"e must have shape (2,) for one galaxy (vmap for many), got {np.shape(e)}")
        check_ellipticity("e", e)
        check_positive("size", size)
        check_finite("flux", flux)
    return _pixel_psf_image(e, size, flux, mixture, psf, center, pixel_scale, shape=(ny, nx))


def _sinc_ratio(k: jax.Array, pixel_scale: float, star_pixel: float) -> jax.Array:
    """$\\operatorname{sinc}(k s_p / 2\\pi) / \\operatorname{sinc}(k d / 2\\pi)$ (``jnp.sinc`` is $\\sin \\pi x / \\pi x$)."""
    return jnp.sinc(k * pixel_scale / (2.0 * math.pi)) / jnp.sinc(k * star_pixel / (2.0 * math.pi))


@functools.partial(jit, static_argnames=("shape",), inline_when_traced=True)
def _pixel_psf_image(e, size, flux, mixture, psf, center, pixel_scale, *, shape):
    """:func:`pixel_psf_image` once its arguments are checked."""
    ny, nx = shape
    q = psf.oversample
    star = jnp.asarray(psf.image)
    py, px = star.shape
    my, mx = fft_grid_size(ny, py, q), fft_grid_size(nx, px, q)
    d = pixel_scale / q
    dtype = jnp.result_type(star, jnp.asarray(size), float)
    ky = (2.0 * math.pi * jnp.fft.fftfreq(my, d)).astype(dtype)[:, None]
    kx = (2.0 * math.pi * jnp.fft.rfftfreq(mx, d)).astype(dtype)[None, :]

    # the star: DFT of its samples, moved so that its stamp centre is the grid's origin
    cy, cx = 0.5 * (py - 1) * d, 0.5 * (px - 1) * d
    star_k = jnp.fft.rfft2(star.astype(dtype), s=(my, mx)) * jnp.exp(1j * (kx * cx + ky * cy))
    box = _sinc_ratio(kx, pixel_scale, d) * _sinc_ratio(ky, pixel_scale, d) if q > 1 else 1.0

    # the galaxy, exact in Fourier; grid sample q*(j, i) is the centre of stamp pixel (j, i)
    e = jnp.asarray(e, dtype)
    a = jnp.asarray(mixture.amplitudes, dtype)
    v = jnp.asarray(mixture.variances, dtype)
    cov = shape_matrix(e) * jnp.asarray(size, dtype) ** 2  # (2, 2), x-y ordered, times v_k
    quad = kx * kx * cov[0, 0] + 2.0 * kx * ky * cov[0, 1] + ky * ky * cov[1, 1]
    gal = jnp.tensordot(a, jnp.exp(-0.5 * v[:, None, None] * quad[None]), axes=(0, 0))
    c0 = jnp.array([0.5 * nx * pixel_scale, 0.5 * ny * pixel_scale], dtype) if center is None else jnp.asarray(center, dtype)
    x0, y0 = c0[0] - 0.5 * pixel_scale, c0[1] - 0.5 * pixel_scale
    gal_k = gal * jnp.exp(-1j * (kx * x0 + ky * y0))

    full = jnp.fft.irfft2(gal_k * star_k * box, s=(my, mx))
    img = (q * q) * full[0:q * ny:q, 0:q * nx:q]
    valid = (jnp.sum(e**2) < 1.0) & (jnp.asarray(size) > 0)
    return jnp.where(valid, jnp.asarray(flux, dtype) * img, jnp.nan)
