"""Typed errors and boundary validation shared by every module.

Public functions validate their inputs *outside* ``jit`` and raise one of the
errors below, naming the argument and the allowed range. Under ``jit`` nothing
raises: batched code reports problems through per-galaxy status codes instead.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "ShapesError",
    "ShapesValueError",
    "ShapesShapeError",
    "ShapesPrecisionError",
    "PSFFitWarning",
    "is_concrete",
    "require_x64",
    "check_finite",
    "check_positive",
    "check_noise_sigma",
    "check_ellipticity",
    "check_image",
]


class ShapesError(Exception):
    """Base class of every error raised by ``numpyro_shapes``."""


class ShapesValueError(ShapesError, ValueError):
    """An argument's value is outside its allowed range (names the argument)."""


class ShapesShapeError(ShapesValueError):
    """An array argument has the wrong number of dimensions or a mismatched shape."""


class ShapesPrecisionError(ShapesError, RuntimeError):
    """A float64-only computation was asked for while JAX runs in float32."""


class PSFFitWarning(UserWarning):
    """A PSF mixture fitted to an image (:func:`~numpyro_shapes.psf.fit_psf_image`) misses it by
    more than the residual limit, or its optimiser did not converge: the result is returned,
    with its ``residual`` and ``converged``, for the caller to flag."""


def is_concrete(*xs: Any) -> bool:
    """True when none of ``xs`` is a JAX tracer (so values can be inspected)."""
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(xs))


def require_x64(what: str) -> None:
    """Raise :class:`ShapesPrecisionError` unless ``jax_enable_x64`` is on.

    Args:
        what: the computation that needs float64, used in the message.
    """
    if not jax.config.jax_enable_x64:
        raise ShapesPrecisionError(
            f"{what} needs float64, but JAX is running in float32. Turn x64 on before "
            "creating any arrays: `jax.config.update('jax_enable_x64', True)` "
            "(or `numpyro.enable_x64()`, or the environment variable JAX_ENABLE_X64=1)."
        )


def check_finite(name: str, x: Any) -> None:
    """Raise if a concrete array ``x`` holds NaN or inf."""
    if not is_concrete(x):
        return
    a = np.asarray(x)
    if not np.all(np.isfinite(a)):
        n_bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
        raise ShapesValueError(f"{name} must be finite, but {n_bad} of its {a.size} values are NaN or inf")


def check_integer(name: str, x: Any, *, minimum: int, note: str | None = None) -> int:
    """``int(x)``; raise unless ``x`` is an integer (``3`` or ``3.0``, not a bool) ``>= minimum``.
    ``note`` says why the bound, in the message."""
    try:
        ok = not isinstance(x, bool) and int(x) == x and int(x) >= minimum
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        why = f" ({note})" if note else ""
        raise ShapesValueError(f"{name} must be an integer >= {minimum}{why}, got {x!r}")
    return int(x)


def check_positive(name: str, x: Any, *, allow_none: bool = False) -> None:
    """Raise unless every value of a concrete ``x`` is finite and > 0."""
    if x is None:
        if allow_none:
            return
        raise ShapesValueError(f"{name} must be given (> 0), got None")
    if not is_concrete(x):
        return
    a = np.asarray(x, dtype=float)
    if not np.all(np.isfinite(a)) or not np.all(a > 0):
        bad = a[~(np.isfinite(a) & (a > 0))]
        raise ShapesValueError(f"{name} must be finite and > 0, got {bad.ravel()[:5].tolist()}")


def check_noise_sigma(name: str, x: Any) -> None:
    r"""Raise unless every value of a concrete pixel-noise ``x`` is > 0 and not NaN.

    ``inf`` is allowed: a pixel with $\sigma_p = \infty$ has weight $w_p = 1/\sigma_p^2 = 0$
    and does not count (the survey convention for a bad pixel, ``docs/survey.md``)."""
    if x is None:
        raise ShapesValueError(f"{name} must be given (> 0; inf marks a pixel of zero weight), got None")
    if not is_concrete(x):
        return
    a = np.asarray(x, dtype=float)
    bad = np.isnan(a) | ~(a > 0)
    if np.any(bad):
        raise ShapesValueError(
            f"{name} must be > 0 (inf marks a pixel of zero weight), got {a[bad].ravel()[:5].tolist()}"
        )


def check_ellipticity(name: str, e: Any, *, max_abs: float = 1.0) -> None:
    """Raise unless a concrete ``e[..., 2]`` is finite with ``|e| < max_abs``."""
    if not is_concrete(e):
        return
    a = np.asarray(e, dtype=float)
    if a.ndim == 0 or a.shape[-1] != 2:
        raise ShapesShapeError(f"{name} must have a trailing axis of length 2 (e1, e2), got shape {a.shape}")
    check_finite(name, a)
    mod = np.sqrt(np.sum(a**2, axis=-1))
    if np.any(mod >= max_abs):
        raise ShapesValueError(
            f"{name} must lie inside the unit disk, |e| < {max_abs}; got |e| = {float(mod.max()):.6g}"
        )


def check_image(name: str, image: Any, *, batch: bool | None = None) -> tuple[int, ...]:
    """Validate a stamp ``(ny, nx)`` or batch ``(n, ny, nx)``; returns its shape.

    Args:
        name: argument name for messages.
        image: the array.
        batch: ``True`` requires 3-D, ``False`` requires 2-D, ``None`` allows either.
    """
    shape = tuple(jnp.shape(image))
    allowed = {True: (3,), False: (2,), None: (2, 3)}[batch]
    if len(shape) not in allowed:
        want = " or ".join(f"{d}-D" for d in allowed)
        raise ShapesShapeError(f"{name} must be {want} (image[y, x] or images[n, y, x]), got shape {shape}")
    if min(shape) == 0:
        raise ShapesShapeError(f"{name} must not be empty, got shape {shape}")
    check_finite(name, image)
    return shape
