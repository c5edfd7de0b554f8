r"""Stamps as survey users hold them: NumPy/JAX arrays, NumPy masked arrays, ``galsim.Image``
(or a list of them), with per-pixel or per-galaxy masks and inverse-variance weight maps.

Everything reduces to one convention, the pixel noise map $\sigma_p$ of
:func:`~numpyro_shapes.models.pixel_noise`: a pixel that does not count has $\sigma_p = \infty$,
i.e. weight $w_p = 1/\sigma_p^2 = 0$. So

* a mask (``True`` where a pixel is used) sets $\sigma_p = \infty$ where it is ``False``;
* a masked array's mask is such a mask (NumPy's convention is the opposite, ``True`` = bad);
* an inverse-variance weight map gives $\sigma_p = w_p^{-1/2}$, with $w_p = 0$ a bad pixel
  (a FITS ``WEIGHT`` extension).

The values of pixels that do not count are replaced by 0, so a NaN there (common in survey
stamps) is not an error. Fits, noise-bias corrections and posteriors then use only the pixels
that count: their weight enters every sum over pixels, $\sum_p w_p(\cdot)$.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from .errors import ShapesShapeError, ShapesValueError, check_noise_sigma

__all__ = ["Stamps", "as_stamps"]


class Stamps(NamedTuple):
    """Stamps and their pixel noise, ready for a fit (:func:`as_stamps`).

    Attributes:
        images: ``(ny, nx)`` or ``(n, ny, nx)`` float64 pixel values (0 where a pixel does not count).
        noise_sigma: the pixel noise, unchanged when no mask or weight was given; otherwise a map
            ``(ny, nx)`` or ``(n, ny, nx)`` with ``inf`` where a pixel does not count.
        pixel_scale: the images' pixel scale when they carry one (``galsim.Image``), else ``None``.
    """

    images: np.ndarray
    noise_sigma: Any
    pixel_scale: float | None


def _is_galsim_image(x: Any) -> bool:
    return type(x).__name__ == "Image" and hasattr(x, "array") and hasattr(x, "wcs") and hasattr(x, "bounds")


def _galsim_scale(img: Any, name: str) -> float | None:
    """The pixel scale of a ``galsim.Image`` whose WCS is a simple pixel scale (``None``: no WCS)."""
    wcs = img.wcs
    if wcs is None:
        return None
    if not wcs.isPixelScale():
        raise ShapesValueError(
            f"{name} is a galsim.Image with a {type(wcs).__name__}, not a simple pixel scale; "
            "this package models square pixels of one scale: resample the stamp, or pass "
            "image.array with pixel_scale= set to its local scale"
        )
    return float(wcs.scale)


def _images_array(images: Any, name: str) -> tuple[np.ndarray, np.ndarray | None, float | None]:
    """``(values, used, pixel_scale)`` of an array, a masked array, a galsim.Image or a list of them."""
    if _is_galsim_image(images):
        return np.asarray(images.array, dtype=np.float64), None, _galsim_scale(images, name)
    if isinstance(images, (list, tuple)) and images and all(_is_galsim_image(im) for im in images):
        shapes = {tuple(im.array.shape) for im in images}
        if len(shapes) != 1:
            raise ShapesShapeError(f"{name}: the galsim.Images must share one shape, got {sorted(shapes)}")
        scales = {_galsim_scale(im, f"{name}[{i}]") for i, im in enumerate(images)}
        if len(scales) != 1:
            raise ShapesValueError(f"{name}: the galsim.Images must share one pixel scale, got {sorted(scales, key=str)}")
        return np.stack([np.asarray(im.array, dtype=np.float64) for im in images]), None, scales.pop()
    if isinstance(images, np.ma.MaskedArray):
        used = ~np.ma.getmaskarray(images)
        return np.asarray(images.filled(0.0), dtype=np.float64), used, None
    try:
        return np.asarray(images, dtype=np.float64), None, None
    except (TypeError, ValueError):
        raise ShapesValueError(
            f"{name} must be an array image[y, x] / images[n, y, x], a numpy masked array, a galsim.Image "
            f"or a list of galsim.Images; got {type(images).__name__}"
        ) from None


def _map(name: str, x: Any, shape: tuple[int, ...]) -> np.ndarray:
    """``x`` as an array broadcast to the images' shape (a per-pixel or per-galaxy map)."""
    a = np.asarray(x)
    try:
        if np.broadcast_shapes(a.shape, shape) == shape:
            return np.broadcast_to(a, shape)
    except ValueError:
        pass
    raise ShapesShapeError(
        f"{name} of shape {a.shape} does not broadcast to the images {shape} "
        "(a (ny, nx) map for every galaxy, or (n, ny, nx) maps, one per galaxy)"
    )


def as_stamps(images: Any, *, noise_sigma: Any = None, weight: Any = None, mask: Any = None, name: str = "images") -> Stamps:
    r"""Stamps, masks and weights as one array of pixel values and one pixel-noise map.

    Args:
        images: ``(ny, nx)`` / ``(n, ny, nx)`` array, a ``numpy.ma.MaskedArray`` (its masked
            pixels do not count), a ``galsim.Image`` or a list of ``galsim.Image`` of one shape
            (their arrays, and their pixel scale if their WCS is a simple pixel scale).
        noise_sigma: pixel noise ``σ`` (> 0; ``inf``: zero weight): a scalar, ``(n,)`` per
            galaxy, a ``(ny, nx)`` map or ``(n, ny, nx)`` maps.
        weight: alternative to ``noise_sigma``: inverse-variance map(s) $w_p = 1/\sigma_p^2$
            (``(ny, nx)`` or ``(n, ny, nx)``, finite, ``>= 0``; 0 marks a bad pixel).
        mask: boolean map(s) ``(ny, nx)`` or ``(n, ny, nx)``, ``True`` where a pixel counts.
        name: the images' argument name, for messages.

    Returns:
        Stamps: the pixel values (0 where a pixel does not count) and the noise: unchanged
        without ``mask``, ``weight`` or a masked array, else a map with $\sigma_p = \infty$ where a
        pixel does not count.

    Raises:
        ShapesValueError: both or neither of ``noise_sigma`` and ``weight``; a weight < 0 or not
            finite; a ``noise_sigma`` <= 0 or NaN; a galsim.Image whose WCS is not a pixel scale.
        ShapesShapeError: a mask or weight map that does not broadcast to the images.
    """
    values, used, scale = _images_array(images, name)
    if values.ndim not in (2, 3) or values.size == 0:
        raise ShapesShapeError(f"{name} must be 2-D or 3-D and non-empty (image[y, x] or images[n, y, x]), got shape {values.shape}")
    if (noise_sigma is None) == (weight is None):
        raise ShapesValueError("give exactly one of noise_sigma (pixel noise sigma) and weight (inverse variance 1/sigma^2)")
    shape = values.shape
    if weight is not None:
        w = np.asarray(weight, dtype=np.float64)
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ShapesValueError(f"weight must be finite and >= 0 (0 marks a bad pixel), got {w[~(np.isfinite(w) & (w >= 0))].ravel()[:5].tolist()}")
        w = _map("weight", w, shape)
        with np.errstate(divide="ignore"):
            sigma = np.where(w > 0, 1.0 / np.sqrt(np.where(w > 0, w, 1.0)), np.inf)
    else:
        check_noise_sigma("noise_sigma", noise_sigma)
        sigma = noise_sigma
    if mask is not None:
        m = np.asarray(mask)
        if m.dtype != bool:
            raise ShapesValueError(f"mask must be boolean (True where a pixel is used), got dtype {m.dtype}")
        m = _map("mask", m, shape)
        used = m if used is None else (used & m)
    if used is None and weight is None and np.all(np.isfinite(np.asarray(sigma, dtype=np.float64))):
        return Stamps(values, noise_sigma, scale)
    sig = np.asarray(sigma, dtype=np.float64)
    if sig.ndim == 1 and values.ndim == 3:  # one value per galaxy
        if sig.shape[0] != shape[0]:
            raise ShapesShapeError(f"noise_sigma of shape {sig.shape} must have one value per galaxy ({shape[0]})")
        sig = sig[:, None, None]
    sig = np.array(_map("noise_sigma", sig, shape), dtype=np.float64)
    if used is not None:
        sig[~used] = np.inf
    values = np.where(np.isfinite(sig), values, 0.0)
    return Stamps(values, sig, scale)
