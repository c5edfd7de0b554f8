r"""The global-mode screen of the fast path: a grid of ellipticities around the fitted mode.

At low S/N the likelihood of an elliptical galaxy can have more than one local maximum in $e$
(a small, noisy galaxy is almost as well described by another orientation), and a local
optimiser started from the adaptive-moments estimate can end at a secondary one. The robust path
guards against it by fitting several starts; the fast path instead fits once and then *screens*:
with every other parameter held at the mode $\hat\theta$, the objective
$f(e) = -\log p(\hat I \mid e, \hat\nu) - \log p(e, \hat\nu)$ is evaluated on a polar grid of
ellipticities (the round galaxy and :data:`SCREEN_ANGLES` angles on each circle of
:data:`SCREEN_RADII`: 25 points). A grid point that is a strict
local minimum of $f$ over its grid neighbours and lies farther than
:data:`SCREEN_RADIUS` from $\hat e$ marks another basin. The best such point and its gap
$\Delta = f_\text{grid} - f(\hat e)$ are returned; a gap below the fit's ``screen_gap`` sends the
galaxy to a second fast fit started there, and the better of the two modes wins
(:func:`~numpyro_shapes.fit.fit_map`).

Why a local minimum on the grid, not any low grid value: at S/N 10 the likelihood is broad, and
a fifth of the galaxies have grid points a third of the unit disk away from the mode within one
unit of $f$ (the same basin's slope); only a basin of its own makes a grid local minimum there.
A grid value below $f(\hat e)$ proves $\hat e$ is not the global mode; a gap $\Delta > 0$ is the
least that basin's own minimum lies below the grid point, so the threshold covers the grid's
coarseness and, with free nuisance parameters, their re-optimisation in the other basin
(``docs/api/fit.md`` has the measurements behind the defaults).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

#: Radii of the screen's polar grid of ellipticities (with the round galaxy at its centre).
SCREEN_RADII = (0.35, 0.65, 0.88)

#: Angles per radius of the polar grid (in the ellipticity plane: 2x the position angle).
SCREEN_ANGLES = 8

#: A grid local minimum closer than this to the mode is the mode's own basin.
SCREEN_RADIUS = 0.3


class ScreenGrid(NamedTuple):
    """A grid of ellipticities and its neighbour table (host arrays; static)."""

    points: np.ndarray  # (m, d) ellipticities
    neighbours: np.ndarray  # (m, w) indices into points; m (a padding slot) where there is none


def screen_grid(dim: int, radii: tuple = SCREEN_RADII, n_angles: int = SCREEN_ANGLES) -> ScreenGrid:
    """The screen's grid and each point's neighbours.

    ``dim`` = 2 (site ``e``): the round galaxy and ``n_angles`` points on each circle of
    ``radii``; a point's neighbours are the two adjacent angles on its circle and the three
    nearest angles on each adjacent circle (the centre neighbours the whole first circle).
    ``dim`` = 1 (site ``e1``/``e2``): ``0, ±radii`` in order, each with the two beside it."""
    if dim == 1:
        pts = np.array(sorted([0.0] + [s * r for r in radii for s in (-1.0, 1.0)]))
        m = pts.size
        nbr = np.array([[i - 1 if i > 0 else m, i + 1 if i < m - 1 else m] for i in range(m)], dtype=np.int32)
        return ScreenGrid(pts.reshape(m, 1), nbr)
    a = 2.0 * np.pi * np.arange(n_angles) / n_angles
    pts = [(0.0, 0.0)] + [(r * np.cos(t), r * np.sin(t)) for r in radii for t in a]
    m = len(pts)

    def at(ring, j):  # index of angle j on circle ring (0: the centre)
        return 0 if ring == 0 else 1 + (ring - 1) * n_angles + j % n_angles

    rows = [[at(1, j) for j in range(n_angles)]]
    for ring in range(1, len(radii) + 1):
        for j in range(n_angles):
            nb = [at(ring, j - 1), at(ring, j + 1)]
            nb += [0] if ring == 1 else [at(ring - 1, j + d) for d in (-1, 0, 1)]
            nb += [at(ring + 1, j + d) for d in (-1, 0, 1)] if ring < len(radii) else []
            rows.append(nb)
    width = max(len(r) for r in rows)
    nbr = np.array([sorted(set(r)) + [m] * (width - len(set(r))) for r in rows], dtype=np.int32)
    return ScreenGrid(np.array(pts, dtype=np.float64), nbr)


class ScreenResult(NamedTuple):
    """The screen's verdict for one galaxy."""

    gap: jax.Array  # f at the best rival grid point minus f at the mode (inf: no rival basin)
    point: jax.Array  # (d,) that grid point's ellipticity (the mode's where there is none)


def rival_basin(f_grid: jax.Array, f_mode: jax.Array, e_mode: jax.Array, grid: ScreenGrid,
                radius: float = SCREEN_RADIUS) -> ScreenResult:
    r"""The best grid local minimum of ``f`` away from the mode.

    Args:
        f_grid: ``(m,)`` the objective at the grid points (other parameters at the mode;
            non-finite values count as ``+inf``).
        f_mode: the objective at the mode, under the same model as ``f_grid``.
        e_mode: ``(d,)`` the mode's ellipticity.
        grid: the grid (:func:`screen_grid`).
        radius: grid points within this distance of ``e_mode`` are the mode's own basin.

    Returns:
        ScreenResult: $\Delta = \min f_\text{grid} - f(\hat e)$ over the strict local minima
        farther than ``radius`` from $\hat e$ (``inf`` if there are none), and that point.
    """
    f = jnp.where(jnp.isfinite(f_grid), f_grid, jnp.inf)
    padded = jnp.concatenate([f, jnp.full((1,), jnp.inf, f.dtype)])
    local_min = f < jnp.min(padded[grid.neighbours], axis=1)
    far = jnp.linalg.norm(jnp.asarray(grid.points) - e_mode, axis=-1) > radius
    score = jnp.where(local_min & far & jnp.isfinite(f), f, jnp.inf)
    j = jnp.argmin(score)
    gap = jnp.where(jnp.isfinite(score[j]), score[j] - f_mode, jnp.inf)
    point = jnp.where(jnp.isfinite(score[j]), jnp.asarray(grid.points)[j], e_mode)
    return ScreenResult(gap, point)
