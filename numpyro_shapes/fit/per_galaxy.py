r"""Model arguments with one value per galaxy, e.g. a PSF per object.

A survey's PSF differs from object to object (it varies across the focal plane and from
exposure to exposure), so the model of galaxy $i$ is $\mu_i(\theta) = \mathcal{M}(\theta;
a_i)$ with its own fixed arguments $a_i$. :func:`per_galaxy` marks such an argument:
``fit_map(galaxy_model, images, psf=per_galaxy(stars))`` with ``stars`` a
:class:`~numpyro_shapes.pixel_psf.PixelPSF` whose image has a leading galaxy axis
(``(n, py, px)``), or any pytree of arrays whose leaves all have a leading axis of length
``n``. Galaxy $i$ is fitted with the slice ``tree_map(lambda a: a[i], value)``:

$$
\hat\theta_i = \arg\max_\theta \left[\log p(d_i \mid \theta, a_i) + \log p(\theta)\right].
$$

The slices are arguments of the compiled fit, batched with the images (``vmap`` over the
galaxy axis of both), so one compilation serves every galaxy and every later call with the
same shapes. The fit keeps the marked argument in its :class:`~numpyro_shapes.fit.FitSpec`,
and :func:`~numpyro_shapes.bias.correct` evaluates each galaxy's bias terms with its own
slice, as it does with its own noise.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np

from ..errors import ShapesShapeError, ShapesValueError


class PerGalaxy:
    """A model argument with one value per galaxy (see :func:`per_galaxy`): ``value``, a pytree
    whose array leaves all have the galaxy axis first."""

    __slots__ = ("value",)

    def __init__(self, value: Any):
        self.value = value

    def __repr__(self) -> str:
        shapes = [tuple(np.shape(a)) for a in jax.tree_util.tree_leaves(self.value)]
        return f"PerGalaxy({type(self.value).__name__}, leaves {shapes})"

    def count(self) -> int:
        """Galaxies the value holds (the length of its leaves' first axis)."""
        return int(np.shape(jax.tree_util.tree_leaves(self.value)[0])[0])

    def row(self, i: int) -> Any:
        """Galaxy ``i``'s value (every leaf at index ``i`` of its first axis)."""
        return jax.tree_util.tree_map(lambda a: a[i], self.value)

    def take(self, rows: np.ndarray) -> "PerGalaxy":
        """The galaxies ``rows`` (an index array), in that order."""
        rows = np.asarray(rows)
        return PerGalaxy(jax.tree_util.tree_map(lambda a: np.asarray(a)[rows], self.value))


def per_galaxy(value: Any) -> PerGalaxy:
    """Mark a model argument as one value per galaxy, along the first axis of each array leaf.

    Args:
        value: an array ``(n, ...)`` or a pytree of them (e.g. a
            :class:`~numpyro_shapes.pixel_psf.PixelPSF` of ``(n, py, px)`` star images:
            galaxy ``i`` is seen through star ``i``), or a list of ``n`` values of one
            structure and shape (e.g. ``[pixel_psf(star) for star in stars]``), stacked.

    Returns:
        :class:`PerGalaxy`, to pass as that argument of :func:`~numpyro_shapes.fit.fit_map`
        (and :func:`~numpyro_shapes.bias.fit_and_correct`).

    Raises:
        ShapesShapeError: a leaf that is not an array with a leading axis, or leaves whose
            leading axes differ.
        ShapesValueError: no array leaves, or non-finite values.
    """
    if isinstance(value, PerGalaxy):
        return value
    if isinstance(value, list):  # one value per galaxy, each of the same structure: stacked
        if not value:
            raise ShapesValueError("per_galaxy needs at least one galaxy's value, got an empty list")
        trees = {str(jax.tree_util.tree_structure(v)) for v in value}
        if len(trees) != 1:
            raise ShapesShapeError(f"per_galaxy: the list's values must share one structure, got {sorted(trees)}")
        try:
            value = jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(x) for x in a]), *value)
        except ValueError as err:
            raise ShapesShapeError(f"per_galaxy: the list's values must have the same shapes to be stacked ({err})") from None
    leaves = jax.tree_util.tree_leaves(value)
    if not leaves:
        raise ShapesValueError(f"per_galaxy needs arrays with a leading galaxy axis, got {value!r}")
    lengths = set()
    for a in leaves:
        if not isinstance(a, (np.ndarray, jax.Array)) or np.ndim(a) < 1:
            raise ShapesShapeError(f"per_galaxy needs every leaf to be an array with a leading galaxy axis, got {type(a).__name__} of shape {np.shape(a)}")
        if isinstance(a, jax.core.Tracer):
            raise ShapesValueError("per_galaxy takes concrete arrays (the fit batches them itself), not traced values")
        if not np.all(np.isfinite(np.asarray(a))):
            raise ShapesValueError("per_galaxy values must be finite")
        lengths.add(int(np.shape(a)[0]))
    if len(lengths) != 1:
        raise ShapesShapeError(f"per_galaxy leaves must share their leading (galaxy) axis, got lengths {sorted(lengths)}")
    return PerGalaxy(jax.tree_util.tree_map(np.asarray, value))


def split_per_galaxy(kwargs: dict) -> tuple[dict, dict]:
    """``(shared, per)``: the model arguments that are the same for every galaxy, and the
    :class:`PerGalaxy` ones, ``{name: PerGalaxy}``."""
    per = {k: v for k, v in kwargs.items() if isinstance(v, PerGalaxy)}
    return {k: v for k, v in kwargs.items() if k not in per}, per


def row_kwargs(kwargs: dict, i: int = 0) -> dict:
    """The model arguments of galaxy ``i``: each :class:`PerGalaxy` argument replaced by its row."""
    return {k: (v.row(i) if isinstance(v, PerGalaxy) else v) for k, v in kwargs.items()}


def take_kwargs(kwargs: dict, rows: np.ndarray) -> dict:
    """The model arguments of the galaxies ``rows``: each :class:`PerGalaxy` argument taken at them."""
    return {k: (v.take(rows) if isinstance(v, PerGalaxy) else v) for k, v in kwargs.items()}


def check_per_galaxy(kwargs: dict, n: int) -> None:
    """Every :class:`PerGalaxy` argument holds ``n`` galaxies (a typed error naming it if not)."""
    for k, v in kwargs.items():
        if isinstance(v, PerGalaxy) and v.count() != n:
            raise ShapesShapeError(f"{k} is per_galaxy with {v.count()} values along its first axis, but there are {n} images")


def per_galaxy_leaves(kwargs: dict) -> tuple[tuple, Any]:
    """``(leaves, treedef)`` of the :class:`PerGalaxy` arguments' values (``{name: value}``),
    each leaf with its galaxy axis first: the per-row arguments of a compiled program."""
    _, per = split_per_galaxy(kwargs)
    leaves, tree = jax.tree_util.tree_flatten({k: v.value for k, v in per.items()})
    return tuple(leaves), tree


def refuse_per_galaxy(kwargs: dict, where: str) -> None:
    """A typed error naming the :class:`PerGalaxy` arguments, for a function that does not take them."""
    _, per = split_per_galaxy(kwargs)
    if per:
        raise ShapesValueError(f"{where} does not take per_galaxy model arguments ({', '.join(sorted(per))}) yet: "
                               "call it once per group of galaxies that share them (e.g. one star per call)")
