r"""The global-mode screen of the fast path: a grid of ellipticities around the fitted mode.

At low S/N the likelihood of an elliptical galaxy can have more than one local maximum in $e$
(a small, noisy galaxy is almost as well described by another orientation), and a local
optimiser started from the adaptive-moments estimate can end at a secondary one. The robust path
guards against it by fitting several starts; the fast path instead fits once and then *screens*:
with every other parameter held at the mode $\hat\theta$, the objective
$f(e) = -\log p(\hat I \mid e, \hat\nu) - \log p(e, \hat\nu)$ is evaluated on a polar grid of
ellipticities (the round galaxy and :data:`SCREEN_ANGLES` angles on each circle of
:data:`SCREEN_RADII`, every second circle rotated by half a step: 33 points). A grid point
that is a strict local minimum of $f$ over its grid neighbours and lies farther than
:data:`SCREEN_RADIUS` from $\hat e$ marks another basin; where there is none, a far grid point
within :data:`SCREEN_NEAR` of the mode's $f$ may sit beside a basin narrower than the grid's
spacing. That point and its gap $\Delta = f_\text{grid} - f(\hat e)$ are returned; a gap below
the fit's ``screen_gap`` sends the galaxy to a second fast fit started there, and the better of
the two modes wins (:func:`~numpyro_shapes.fit.fit_map`). A second start from the same grid
(:func:`second_rival`) covers the two shapes of ambiguity one start misses: a basin near a
grid point where $f$ rises far less than the mode's own curvature predicts (inside
:data:`SCREEN_RADIUS`, or farther than rule 2's :data:`SCREEN_NEAR` reaches), and a rival on
the far side of the mode from the first start. Beside the grid, the mode's 90°
rotation $-\hat e$ gets a second fit of its own where $f(-\hat e) - f(\hat e)$ is below
:data:`SCREEN_ROTATED_NEAR`: the orientation a small galaxy is most often confused with, which a
grid rival can edge out by a hundredth of a unit and miss. And four points along the mode's
flattest direction (:func:`valley_points`, judged by :func:`valley_rival`) look for a basin at
the far end of a long valley, between the grid's circles; a mode whose least curvature is below
:data:`SCREEN_VALLEY_WIDE` (a wide one) gets a fit from that end whatever they show. The
orientation ring (:func:`ring_points`, :func:`ring_rival`: the circle $|e| = |\hat e|$ at
:data:`SCREEN_RING_ANGLES` angles) looks for the same galaxy in another orientation, finer than
the grid's outer circles, where a highly elliptical galaxy's modes are narrow in angle.

Why a local minimum on the grid, not any low grid value: at S/N 10 the likelihood is broad, and
a fifth of the galaxies have grid points a third of the unit disk away from the mode within one
unit of $f$ (the same basin's slope); only a basin of its own makes a grid local minimum there,
and within half a unit of $f$ only 2% have such a point. A grid value below $f(\hat e)$ proves
$\hat e$ is not the global mode; a gap $\Delta > 0$ is the least that basin's own minimum lies
below the grid point, so the threshold covers the grid's coarseness and, with free nuisance
parameters, their re-optimisation in the other basin (``docs/api/fit.md`` has the measurements
behind the defaults).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._linalg import eigh

#: Radii of the screen's polar grid of ellipticities (with the round galaxy at its centre).
SCREEN_RADII = (0.35, 0.6, 0.8, 0.92)

#: Angles per radius of the polar grid (in the ellipticity plane: 2x the position angle).
SCREEN_ANGLES = 8

#: Every second circle of the grid rotated by half an angle step (interleaved circles).
SCREEN_STAGGER = True

#: A far grid point within this of the mode's objective gets a rival fit where no far grid
#: local minimum does (:func:`rival_basin`, rule 2).
SCREEN_NEAR = 0.5

#: A grid local minimum closer than this to the mode is the mode's own basin.
SCREEN_RADIUS = 0.3

#: A grid point where the objective has risen by less than this fraction of the mode's own
#: quadratic prediction (and by less than :data:`SCREEN_FLAT_RISE`) gets a second rival fit
#: (:func:`second_rival`, rule 3).
SCREEN_FLAT = 0.3

#: The largest rise of rule 3's grid point above the mode.
SCREEN_FLAT_RISE = 1.0

#: Steps along the mode's flattest direction (the eigenvector of $H_{ee}$'s least eigenvalue)
#: at which the screen also evaluates the objective (:func:`valley_points`): a basin at the end
#: of a long, flat valley lies between the grid's circles, where no grid point sees it.
SCREEN_VALLEY_STEPS = (-0.4, -0.2, 0.2, 0.4)

#: Valley points at or beyond this ellipticity are left out (``inf``): the edge of the support.
SCREEN_VALLEY_EDGE = 0.99

#: A mode whose least curvature eigenvalue (of $H_{ee}$) is below this is *wide*: its Laplace
#: standard deviation along the flattest direction, $\lambda_\mathrm{min}^{-1/2}$, exceeds 0.45,
#: so the quadratic model says nothing about the far end of its valley, and the valley's far
#: point on its flatter side gets a second fit whatever its rise (:func:`valley_rival`).
SCREEN_VALLEY_WIDE = 5.0

#: Angles of the orientation ring (:func:`ring_points`): the circle $|e| = |\hat e|$ through the
#: mode, where a highly elliptical galaxy's other orientations lie, finer than the grid's circles.
SCREEN_RING_ANGLES = 16

#: A ring point that is a local minimum of $f$ along the ring, farther than
#: :data:`SCREEN_RADIUS` from the mode, within this of the mode's objective, gets a second fit
#: (:func:`ring_rival`).
SCREEN_RING_NEAR = 0.5

#: The mode's 90° rotation, $-\hat e$ (the orientation a small, noisy galaxy is most often
#: confused with), gets a second fit of its own where its objective is within this of the
#: mode's, beside the grid's rival (``fit.api._resolve_rivals``).
SCREEN_ROTATED_NEAR = 0.5


class ScreenGrid(NamedTuple):
    """A grid of ellipticities and its neighbour table (host arrays; static)."""

    points: np.ndarray  # (m, d) ellipticities
    neighbours: np.ndarray  # (m, w) indices into points; m (a padding slot) where there is none


def screen_grid(dim: int, radii: tuple = SCREEN_RADII, n_angles: int = SCREEN_ANGLES,
                stagger: bool = SCREEN_STAGGER) -> ScreenGrid:
    r"""The screen's grid and each point's neighbours.

    ``dim`` = 2 (site ``e``): the round galaxy and ``n_angles`` points on each circle of
    ``radii``, at angles $2\pi j / n$ (plus $\pi / n$ on every second circle with ``stagger``,
    so that the circles' points interleave and no direction of the ellipticity plane is missed
    by all of them); a point's neighbours are the two adjacent angles on its circle and the
    nearest points on each adjacent circle (three without ``stagger``, two with: the points
    either side of its angle; the centre neighbours the whole first circle).
    ``dim`` = 1 (site ``e1``/``e2``): ``0, ±radii`` in order, each with the two beside it."""
    if dim == 1:
        pts = np.array(sorted([0.0] + [s * r for r in radii for s in (-1.0, 1.0)]))
        m = pts.size
        nbr = np.array([[i - 1 if i > 0 else m, i + 1 if i < m - 1 else m] for i in range(m)], dtype=np.int32)
        return ScreenGrid(pts.reshape(m, 1), nbr)
    n = int(n_angles)
    offset = [np.pi / n * (k % 2) if stagger else 0.0 for k in range(len(radii))]
    pts = [(0.0, 0.0)] + [(r * np.cos(2 * np.pi * j / n + o), r * np.sin(2 * np.pi * j / n + o))
                          for r, o in zip(radii, offset) for j in range(n)]
    m = len(pts)

    def at(ring, j):  # index of angle j on circle ring (0: the centre)
        return 0 if ring == 0 else 1 + (ring - 1) * n + j % n

    def across(ring, j, other):  # the points of circle ``other`` nearest to point j of ``ring``
        if other == 0:
            return [0]
        if not stagger:
            return [at(other, j + d) for d in (-1, 0, 1)]
        # staggered: circle ``other`` is rotated by +-pi/n against ``ring``
        shift = 1 if offset[ring - 1] > offset[other - 1] else 0
        return [at(other, j - 1 + shift), at(other, j + shift)]

    rows = [[at(1, j) for j in range(n)]]
    for ring in range(1, len(radii) + 1):
        for j in range(n):
            nb = [at(ring, j - 1), at(ring, j + 1)] + across(ring, j, ring - 1)
            nb += across(ring, j, ring + 1) if ring < len(radii) else []
            rows.append(nb)
    width = max(len(set(r)) for r in rows)
    nbr = np.array([sorted(set(r)) + [m] * (width - len(set(r))) for r in rows], dtype=np.int32)
    return ScreenGrid(np.array(pts, dtype=np.float64), nbr)


class ScreenResult(NamedTuple):
    """The screen's verdict for one galaxy."""

    gap: jax.Array  # f at the best rival grid point minus f at the mode (inf: no rival basin)
    point: jax.Array  # (d,) that grid point's ellipticity (the mode's where there is none)


def rival_basin(f_grid: jax.Array, f_mode: jax.Array, e_mode: jax.Array, grid: ScreenGrid,
                radius: float = SCREEN_RADIUS, near: float = SCREEN_NEAR) -> ScreenResult:
    r"""The best start for a rival fit on the grid, away from the mode.

    Two rules, in order. (1) The best strict local minimum of $f$ over its grid neighbours
    farther than ``radius`` from $\hat e$: another basin. (2) Where there is none, the best grid
    point farther than ``radius`` if its $f$ is within ``near`` of the mode's: a basin narrower
    than the grid's spacing can lie between grid points and make no grid local minimum of its
    own, but it lowers $f$ at the grid points beside it, so a far point almost as good as the
    mode is worth a fit (at S/N 10 about 2% of the galaxies have one; most such fits return
    to the mode).

    Args:
        f_grid: ``(m,)`` the objective at the grid points (other parameters at the mode;
            non-finite values count as ``+inf``).
        f_mode: the objective at the mode, under the same model as ``f_grid``.
        e_mode: ``(d,)`` the mode's ellipticity.
        grid: the grid (:func:`screen_grid`).
        radius: grid points within this distance of ``e_mode`` are the mode's own basin.
        near: the gap under which rule (2) applies.

    Returns:
        ScreenResult: $\Delta = f_\text{grid} - f(\hat e)$ at the point chosen (``inf`` if
        neither rule finds one), and that point.
    """
    f = jnp.where(jnp.isfinite(f_grid), f_grid, jnp.inf)
    padded = jnp.concatenate([f, jnp.full((1,), jnp.inf, f.dtype)])
    local_min = f < jnp.min(padded[grid.neighbours], axis=1)
    far = jnp.linalg.norm(jnp.asarray(grid.points) - e_mode, axis=-1) > radius
    score = jnp.where(local_min & far & jnp.isfinite(f), f, jnp.inf)
    j = jnp.argmin(score)
    any_far = jnp.where(far, f, jnp.inf)
    k = jnp.argmin(any_far)
    use_near = ~jnp.isfinite(score[j]) & (any_far[k] - f_mode < near)
    i = jnp.where(use_near, k, j)
    found = jnp.isfinite(score[j]) | use_near
    gap = jnp.where(found, f[i] - f_mode, jnp.inf)
    point = jnp.where(found, jnp.asarray(grid.points)[i], e_mode)
    return ScreenResult(gap, point)


def second_rival(f_grid: jax.Array, f_mode: jax.Array, e_mode: jax.Array, curvature: jax.Array, grid: ScreenGrid,
                 first: ScreenResult, radius: float = SCREEN_RADIUS, near: float = SCREEN_NEAR,
                 flat: float = SCREEN_FLAT, flat_rise: float = SCREEN_FLAT_RISE) -> ScreenResult:
    r"""A second start for a rival fit, beside :func:`rival_basin`'s ``first``.

    Two rules: (4) where it finds a point, else (3). (3) A grid point $e_j$ farther than
    ``radius / 3`` from $\hat e$ (closer, the prediction is not yet informative) whose rise
    $\Delta_j = f(e_j) - f(\hat e)$ is below ``flat_rise`` and below ``flat`` times the mode's
    quadratic prediction

    $$q_j = \tfrac12\,(e_j - \hat e)^\top H_{ee}\,(e_j - \hat e),$$

    $H_{ee}$ the ellipticity block of $-\nabla^2 \log p$ at the mode (the other parameters held,
    as on the grid): the mode's basin flattens towards $e_j$ far more than its curvature says,
    as it does where a second basin lies near $e_j$; of those, the point of least ratio
    $\Delta_j / q_j$. Rule (1) treats such a point within ``radius`` as the mode's own basin, and
    rule (2) takes a far one only within ``near`` of the mode, while the grid point nearest a
    rival basin can sit higher than that above it. (4) Where ``first`` is a start, the best
    grid point farther than ``radius`` within ``near`` of the mode's $f$ on the other side of
    the mode from it (its direction from $\hat e$ more than 90° from ``first``'s): a shallow
    likelihood ridge at nearly constant $\lvert e\rvert$ has rivals in both directions of
    orientation, and one fit goes one way. (4) comes first: its point is the other end of the
    ridge that ``first`` started along, which rule (3)'s flattest point need not be.

    Args:
        f_grid: ``(m,)`` the objective at the grid points (as for :func:`rival_basin`).
        f_mode: the objective at the mode.
        e_mode: ``(d,)`` the mode's ellipticity.
        curvature: ``(d, d)`` $H_{ee}$ at the mode.
        grid: the grid (:func:`screen_grid`).
        first: :func:`rival_basin`'s result for the same galaxy.
        radius: as for :func:`rival_basin`.
        near: as for :func:`rival_basin` (rule 4's limit on the rise).
        flat: the ratio $\Delta_j / q_j$ under which rule (3) applies.
        flat_rise: the rise $\Delta_j$ under which rule (3) applies.

    Returns:
        ScreenResult: the gap at the point chosen (``inf`` if the rule that applies finds
        none) and that point.
    """
    f = jnp.where(jnp.isfinite(f_grid), f_grid, jnp.inf)
    points = jnp.asarray(grid.points)
    step = points - e_mode
    dist = jnp.linalg.norm(step, axis=-1)
    rise = f - f_mode
    flat3 = flat_rival(f_grid, f_mode, e_mode, curvature, points, radius=radius, flat=flat, flat_rise=flat_rise)
    towards = first.point - e_mode
    opposite = (step @ towards < 0) & jnp.isfinite(first.gap)
    other = jnp.where((dist > radius) & opposite & (rise < near), f, jnp.inf)
    k = jnp.argmin(other)
    use_other = jnp.isfinite(other[k])
    return ScreenResult(jnp.where(use_other, rise[k], flat3.gap), jnp.where(use_other, points[k], flat3.point))


def flat_rival(f_points: jax.Array, f_mode: jax.Array, e_mode: jax.Array, curvature: jax.Array, points: jax.Array,
               radius: float = SCREEN_RADIUS, flat: float = SCREEN_FLAT, flat_rise: float = SCREEN_FLAT_RISE) -> ScreenResult:
    r"""Rule (3) of :func:`second_rival` over any set of points: of the points $e_j$ farther than
    ``radius / 3`` from $\hat e$ whose rise $\Delta_j = f(e_j) - f(\hat e)$ is below
    ``flat_rise`` and below ``flat`` times $q_j = \tfrac12 (e_j - \hat e)^\top H_{ee} (e_j - \hat e)$,
    the one of least ratio $\Delta_j / q_j$.

    Args:
        f_points: ``(m,)`` the objective at ``points`` (non-finite values count as ``+inf``).
        f_mode: the objective at the mode.
        e_mode: ``(d,)`` the mode's ellipticity.
        curvature: ``(d, d)`` $H_{ee}$ at the mode.
        points: ``(m, d)`` the ellipticities.
        radius: as for :func:`rival_basin`.
        flat: the ratio $\Delta_j / q_j$ under which a point qualifies.
        flat_rise: the rise $\Delta_j$ under which a point qualifies.

    Returns:
        ScreenResult: the rise at the point chosen (``inf`` if none qualifies) and that point
        (the mode's ellipticity where none does).
    """
    f = jnp.where(jnp.isfinite(f_points), f_points, jnp.inf)
    points = jnp.asarray(points)
    rise = f - f_mode
    flat_point, q = _flat_points(rise, points, e_mode, curvature, radius, flat, flat_rise)
    ratio = jnp.where(flat_point, rise / jnp.where(q > 0, q, 1.0), jnp.inf)
    i = jnp.argmin(ratio)
    found = jnp.isfinite(ratio[i])
    return ScreenResult(jnp.where(found, rise[i], jnp.inf), jnp.where(found, points[i], e_mode))


def _flat_points(rise: jax.Array, points: jax.Array, e_mode: jax.Array, curvature: jax.Array, radius: float,
                 flat: float, flat_rise: float) -> tuple[jax.Array, jax.Array]:
    r"""Rule 3's test: which points lie farther than ``radius / 3`` from $\hat e$ with a rise
    below ``flat_rise`` and below ``flat`` times their quadratic prediction
    $q_j = \tfrac12 (e_j - \hat e)^\top H_{ee} (e_j - \hat e)$; returns ``(mask, q)``."""
    step = points - e_mode
    dist = jnp.linalg.norm(step, axis=-1)
    q = 0.5 * jnp.einsum("ji,ik,jk->j", step, curvature, step)
    return (dist > radius / 3) & (q > 0) & (rise < flat * q) & (rise < flat_rise), q


def valley_rival(f_points: jax.Array, f_mode: jax.Array, e_mode: jax.Array, curvature: jax.Array, points: jax.Array,
                 inside: jax.Array, steps: tuple = SCREEN_VALLEY_STEPS, wide: float = SCREEN_VALLEY_WIDE) -> ScreenResult:
    r"""The valley probe's start: rule 3 (:func:`flat_rival`) over the :func:`valley_points`, and
    for a *wide* mode (least eigenvalue $\lambda_\mathrm{min}$ of $H_{ee}$ below ``wide``) where
    rule 3 finds nothing, the farthest valley point inside the support on the valley's flatter
    side: the side of the point of least ratio $\Delta_s / q_s$ (rise over the quadratic
    prediction $q_s = \tfrac12 s^2 \lambda_\mathrm{min}$).

    A valley that bends away from $v_\mathrm{min}$ leaves its straight-line points on its
    stiff wall, where they rise by more than rule 3's :data:`SCREEN_FLAT` of $q_s$ however low
    the barrier to a second mode at its end; a fit started at the far point follows the valley
    wherever it bends. It costs a second fit for the few modes that wide (``docs/api/fit.md``).

    Args:
        f_points: ``(m,)`` the objective at ``points`` (non-finite values count as ``+inf``).
        f_mode: the objective at the mode.
        e_mode: ``(d,)`` the mode's ellipticity.
        curvature: ``(d, d)`` $H_{ee}$ at the mode.
        points: ``(m, d)`` the valley points ($\hat e + s\,v_\mathrm{min}$, ``steps`` order).
        inside: ``(m,)`` which points lie inside the support (:func:`valley_points`).
        steps: the signed distances $s$ of ``points``.
        wide: the least eigenvalue under which a mode is wide.

    Returns:
        ScreenResult: rule 3's point and rise where it finds one; else, for a wide mode, the far
        point and its rise; else ``inf`` and the mode.
    """
    flat = flat_rival(f_points, f_mode, e_mode, curvature, points)
    f = jnp.where(inside & jnp.isfinite(f_points), f_points, jnp.inf)
    s = jnp.asarray(steps, e_mode.dtype)
    lam_min = jnp.min(eigh(curvature)[0])
    q = 0.5 * s * s * lam_min
    ratio = jnp.where(jnp.isfinite(f) & (q > 0), (f - f_mode) / jnp.where(q > 0, q, 1.0), jnp.inf)
    side = jnp.sign(s[jnp.argmin(ratio)])
    reach = jnp.where(jnp.isfinite(f) & (jnp.sign(s) == side), jnp.abs(s), -1.0)
    j = jnp.argmax(reach)
    use = ~jnp.isfinite(flat.gap) & (lam_min < wide) & jnp.isfinite(ratio[jnp.argmin(ratio)]) & (reach[j] > 0)
    return ScreenResult(jnp.where(use, f[j] - f_mode, flat.gap), jnp.where(use, points[j], flat.point))


def ring_points(e_mode: jax.Array, n_angles: int = SCREEN_RING_ANGLES) -> jax.Array:
    r"""The orientation ring: $e_k = |\hat e|\,(\cos(\hat\phi + 2\pi k/K), \sin(\hat\phi + 2\pi k/K))$
    for $k = 1, \ldots, K - 1$, $K$ = ``n_angles`` ($\hat\phi$ the mode's angle in the
    ellipticity plane, twice its position angle; $k = 0$ is the mode itself).

    Args:
        e_mode: ``(2,)`` the mode's ellipticity.
        n_angles: $K$.

    Returns:
        ``(K - 1, 2)`` ellipticities, in order around the ring.
    """
    m = jnp.linalg.norm(e_mode)
    phi = jnp.arctan2(e_mode[1], e_mode[0])
    ang = phi + 2.0 * jnp.pi * jnp.arange(1, n_angles, dtype=e_mode.dtype) / n_angles
    return m * jnp.stack([jnp.cos(ang), jnp.sin(ang)], axis=-1)


def ring_rival(f_points: jax.Array, f_mode: jax.Array, e_mode: jax.Array, curvature: jax.Array, points: jax.Array,
               near: float = SCREEN_RING_NEAR, radius: float = SCREEN_RADIUS) -> ScreenResult:
    r"""The orientation ring's start: the ring point of least rise $\Delta_k = f(e_k) - f(\hat e)$
    among those that are local minima of $f$ along the ring (the mode, $k = 0$, in the
    sequence), farther than ``radius`` from $\hat e$ and with $\Delta_k <$ ``near``; where none is,
    of the points that pass rule 3's test (:func:`flat_rival`: farther than ``radius / 3``,
    $\Delta_k$ below :data:`SCREEN_FLAT` of the quadratic prediction $q_k$ and below
    :data:`SCREEN_FLAT_RISE`) the one of least rise. (Not rule 3's least ratio: on the far side
    of the ring $q_k$ is the quadratic model far outside its range, tens of units, and the
    least ratio falls there, beside the mode's rotation, not beside the basin next to the mode.)

    At low S/N a highly elliptical galaxy is confused in orientation alone: its other modes lie
    near the circle $|e| = |\hat e|$ at other angles, and its modes are narrower in angle than the
    grid's outer circles are spaced (``docs/api/fit.md``). The ring samples that circle every
    $2\pi/K$ in the ellipticity plane: a basin of its own is a local minimum there, and one
    beside the mode's own slope a point that rose much less than the quadratic prediction.

    Args:
        f_points: ``(K - 1,)`` the objective at ``points`` (non-finite values count as ``+inf``).
        f_mode: the objective at the mode.
        e_mode: ``(2,)`` the mode's ellipticity.
        curvature: ``(2, 2)`` $H_{ee}$ at the mode.
        points: ``(K - 1, 2)`` :func:`ring_points`.
        near: the largest rise of a local minimum that qualifies.
        radius: the least distance from the mode of a local minimum that qualifies.

    Returns:
        ScreenResult: the rise at the point chosen (``inf`` if none qualifies) and that point
        (the mode's ellipticity where none does).
    """
    f = jnp.where(jnp.isfinite(f_points), f_points, jnp.inf)
    rise = jnp.concatenate([jnp.zeros((1,), f.dtype), f - f_mode])  # around the ring from the mode
    local = (rise < jnp.roll(rise, 1)) & (rise < jnp.roll(rise, -1))
    dist = jnp.linalg.norm(points - e_mode, axis=-1)
    ok = local[1:] & (dist > radius) & (rise[1:] < near)
    flat, _ = _flat_points(rise[1:], points, e_mode, curvature, radius, SCREEN_FLAT, SCREEN_FLAT_RISE)
    score = jnp.where(ok, rise[1:], jnp.where(flat & ~jnp.any(ok), rise[1:], jnp.inf))
    i = jnp.argmin(score)
    found = jnp.isfinite(score[i])
    return ScreenResult(jnp.where(found, rise[1:][i], jnp.inf), jnp.where(found, points[i], e_mode))


def valley_points(e_mode: jax.Array, curvature: jax.Array, steps: tuple = SCREEN_VALLEY_STEPS,
                  edge: float = SCREEN_VALLEY_EDGE) -> tuple[jax.Array, jax.Array]:
    r"""Points along the mode's flattest direction, $e_s = \hat e + s\,v_\mathrm{min}$.

    $v_\mathrm{min}$ is the unit eigenvector of the least eigenvalue of $H_{ee}$ (the
    ellipticity block of $-\nabla^2 \log p$ at the mode): the direction in which the mode's
    basin is widest. Where it is much flatter than the other (at S/N 10 the eigenvalues can
    differ tenfold), a second basin at its far end lies between the grid's circles; the
    objective at these points, judged by :func:`flat_rival`, finds it.

    Args:
        e_mode: ``(d,)`` the mode's ellipticity.
        curvature: ``(d, d)`` $H_{ee}$ at the mode.
        steps: the signed distances $s$ along $v_\mathrm{min}$.
        edge: points with $\lvert e_s\rvert \ge$ ``edge`` are marked outside.

    Returns:
        ``(points, inside)``: ``(len(steps), d)`` ellipticities and a ``(len(steps),)`` mask of
        those inside ``edge`` (with a finite direction).
    """
    w, v = eigh(curvature)
    v_min = v[:, jnp.argmin(w)]
    s = jnp.asarray(steps, e_mode.dtype)
    points = e_mode + s[:, None] * v_min
    inside = (jnp.linalg.norm(points, axis=-1) < edge) & jnp.all(jnp.isfinite(points), axis=-1)
    return jnp.where(inside[:, None], points, e_mode), inside
