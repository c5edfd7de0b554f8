"""The fast path's global-mode screen (``fit_map(method="fast", screen_gap=...)``, fit/screen.py):
the grid, the rival-basin rule, the issue's reproducer, and the MULTIMODAL flag."""

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest

from numpyro_shapes import FitStatus, UniformDisk, fit_map, galaxy_model, sims
from numpyro_shapes.errors import ShapesValueError
from numpyro_shapes.fit import (SCREEN_FLAT, SCREEN_FLAT_RISE, SCREEN_NEAR, SCREEN_RADIUS, SCREEN_RING_ANGLES, SCREEN_RING_NEAR,
                                SCREEN_VALLEY_STEPS, SCREEN_VALLEY_WIDE, flat_rival, ring_points, ring_rival, rival_basin, screen_grid,
                                second_rival, valley_points, valley_rival)

pytestmark = pytest.mark.xdist_group("fast_fits")


@pytest.mark.parametrize("dim, kw, size", [(1, {}, 9), (2, {}, 33), (2, dict(radii=(0.35, 0.65, 0.88), stagger=False), 25)])
def test_screen_grid_neighbours_are_symmetric_and_local(dim, kw, size):
    g = screen_grid(dim, **kw)
    m = g.points.shape[0]
    assert m == size
    for i in range(m):
        near = []
        for j in g.neighbours[i]:
            if j < m:
                assert i in g.neighbours[j]  # a symmetric relation
                assert 0 < np.linalg.norm(g.points[i] - g.points[j]) < 0.75
                near.append(j)
        if dim == 2 and i > 0:  # the nearest point of each adjacent circle is a neighbour
            r = np.linalg.norm(g.points, axis=1)
            for other in {np.round(r[j], 6) for j in near} - {np.round(r[i], 6)}:
                ring = np.flatnonzero(np.isclose(r, other))
                assert ring[np.argmin(np.linalg.norm(g.points[ring] - g.points[i], axis=1))] in near


def test_rival_basin_finds_the_far_local_minimum_and_only_it():
    g = screen_grid(2)
    pts = g.points
    mode, rival = pts[1], pts[1 + 8 + 4]  # (0.35, 0) on the first circle, a point opposite it on the second
    # two wells: the mode's (deeper) and a rival's 0.5 above it
    f = np.minimum(10 * np.sum((pts - mode) ** 2, -1), 0.5 + 10 * np.sum((pts - rival) ** 2, -1))
    res = rival_basin(jnp.asarray(f), 0.0, jnp.asarray(mode), g)
    np.testing.assert_allclose(res.point, rival, atol=1e-12)
    np.testing.assert_allclose(res.gap, 0.5)
    # one well: no rival basin (the only local minimum is the mode's own)
    res1 = rival_basin(jnp.asarray(10 * np.sum((pts - mode) ** 2, -1)), 0.0, jnp.asarray(mode), g)
    assert np.isinf(res1.gap)
    np.testing.assert_allclose(res1.point, mode)
    # a basin between grid points: two far neighbours of equal f within SCREEN_NEAR of the mode's
    # (neither a strict local minimum) give a rival start at one of them; farther up, none
    ridge = 10 * np.sum((pts - mode) ** 2, -1)
    a, b = 1 + 8 + 4, int(g.neighbours[1 + 8 + 4][0])
    assert np.linalg.norm(pts[b] - mode) > SCREEN_RADIUS
    for level, found in ((0.5 * SCREEN_NEAR, True), (2 * SCREEN_NEAR, False)):
        f2 = ridge.copy()
        f2[[a, b]] = level
        res2 = rival_basin(jnp.asarray(f2), 0.0, jnp.asarray(mode), g)
        if found:
            np.testing.assert_allclose(res2.gap, level)
            assert any(np.allclose(res2.point, pts[k]) for k in (a, b))
        else:
            assert np.isinf(res2.gap)
    # the grid's local minimum at the mode, seen from a mode estimate within SCREEN_RADIUS of it,
    # is that mode's own basin: the rival is still the far one
    near = mode + np.array([0.0, 0.9 * SCREEN_RADIUS])
    np.testing.assert_allclose(rival_basin(jnp.asarray(f), 0.0, jnp.asarray(near), g).point, rival, atol=1e-12)


def test_second_rival_takes_a_flat_near_point_then_the_far_side():
    g = screen_grid(2)
    pts = g.points
    mode = np.array([0.45, 0.45])
    h = 40.0 * np.eye(2)  # the mode's curvature: f = 20 |e - mode|^2 near it
    bowl = 0.5 * np.einsum("ji,ik,jk->j", pts - mode, h, pts - mode)
    near = np.flatnonzero((np.linalg.norm(pts - mode, axis=1) <= SCREEN_RADIUS) & (np.linalg.norm(pts - mode, axis=1) > SCREEN_RADIUS / 3))
    assert near.size >= 2
    none = rival_basin(jnp.asarray(bowl), 0.0, jnp.asarray(mode), g)
    assert np.isinf(none.gap)
    # a quadratic bowl: no grid point is flat, and with no first rival there is no far side
    res = second_rival(jnp.asarray(bowl), 0.0, jnp.asarray(mode), jnp.asarray(h), g, none)
    assert np.isinf(res.gap)
    np.testing.assert_allclose(res.point, mode)
    # one near point rises by less than SCREEN_FLAT of its prediction: it is the start
    j = near[0]
    f = bowl.copy()
    f[j] = 0.9 * SCREEN_FLAT * bowl[j]
    res = second_rival(jnp.asarray(f), 0.0, jnp.asarray(mode), jnp.asarray(h), g, none)
    np.testing.assert_allclose(res.point, pts[j], atol=1e-12)
    np.testing.assert_allclose(res.gap, f[j])
    f[j] = 1.1 * SCREEN_FLAT * bowl[j]  # just above the ratio: none
    assert np.isinf(second_rival(jnp.asarray(f), 0.0, jnp.asarray(mode), jnp.asarray(h), g, none).gap)
    # the far side: a first rival in one direction, and far points within SCREEN_NEAR of the mode
    # on both sides of it; the second start is the best one opposite the first
    first = np.argmin(np.linalg.norm(pts - np.array([-0.57, 0.57]), axis=1))
    other = np.argmin(np.linalg.norm(pts - np.array([0.8, 0.0]), axis=1))
    same = np.argmin(np.linalg.norm(pts - np.array([0.0, 0.92]), axis=1))
    f = bowl.copy()
    f[[first, other, same]] = [0.2, 0.4, 0.3]
    rb = rival_basin(jnp.asarray(f), 0.0, jnp.asarray(mode), g)
    np.testing.assert_allclose(rb.point, pts[first])
    res = second_rival(jnp.asarray(f), 0.0, jnp.asarray(mode), jnp.asarray(h), g, rb)
    np.testing.assert_allclose(res.point, pts[other])
    np.testing.assert_allclose(res.gap, 0.4)
    # above SCREEN_NEAR: no far-side start; rule 3 then takes the flattest grid point (rise
    # below SCREEN_FLAT of the bowl's prediction and below SCREEN_FLAT_RISE)
    f[other] = SCREEN_NEAR + 0.1
    res = second_rival(jnp.asarray(f), 0.0, jnp.asarray(mode), jnp.asarray(h), g, rb)
    ratio = np.where(np.linalg.norm(pts - mode, axis=1) > SCREEN_RADIUS / 3, f / np.maximum(bowl, 1e-300), np.inf)
    ratio[(f >= SCREEN_FLAT * bowl) | (f >= SCREEN_FLAT_RISE)] = np.inf
    assert np.isfinite(ratio.min())
    np.testing.assert_allclose(res.point, pts[np.argmin(ratio)])
    f[[first, other, same]] = SCREEN_FLAT_RISE + 0.1  # above both rules' limits: none
    assert np.isinf(second_rival(jnp.asarray(f), 0.0, jnp.asarray(mode), jnp.asarray(h), g, rb).gap)


@pytest.fixture(scope="module")
def reproducer():
    """Stamp 8174 of issue 33: e = (0.3, 0), S/N 10, where the fast fit without the screen stops
    at a secondary maximum (e ≈ (-0.78, -0.19)) that the robust path ranks below
    e ≈ (0.77, 0.11); and a prior-drawn stamp (MLE, S/N 10) whose global mode
    (e ≈ (0.76, -0.13), 0.15 above the fast fit's e ≈ (0.29, -0.64)) lies in a basin between
    the points of the first screen grid (three circles of 8 angles, no grid local minimum there)."""
    key = jax.random.split(jax.random.PRNGKey(202), 3)[1]
    st = sims.noisy_stamps(key, jnp.tile(jnp.array([0.3, 0.0]), (10000, 1)), snr=10)
    st2 = sims.noisy_stamps(jax.random.PRNGKey(7), sims.population(jax.random.PRNGKey(3), 3000, 0.3), snr=10)
    return np.stack([np.asarray(st.image[8174]), np.asarray(st2.image[686])]), float(sims.noise_sigma_for_snr(10))


def test_issue_33_reproducer_returns_the_global_mode(reproducer):
    images, sigma = reproducer
    without = fit_map(galaxy_model, images, noise_sigma=sigma, peak=1.0, method="fast", screen_gap=None)
    fit = fit_map(galaxy_model, images, noise_sigma=sigma, peak=1.0)  # the default: method="auto", the fast path
    # without the screen: secondary maxima, reported CONVERGED (the bug the screen fixes)
    assert without.status_names() == ["CONVERGED"] * 2
    assert float(without.params["e"][0, 0]) < 0
    # with it: the global modes, from the rival start. The oracle is independent of every fitter:
    # NumPyro's log density on a 0.01 grid over the disk, whose best point each mode must beat
    # and lie next to (the mode is a maximum, so no grid point is higher)
    assert fit.status_names() == ["CONVERGED"] * 2
    assert np.all(np.asarray(fit.best_start) == 2)  # fast.RIVAL_START
    from numpyro.infer.util import log_density

    u = np.arange(-0.995, 1.0, 0.01)
    grid = np.stack(np.meshgrid(u, u), -1).reshape(-1, 2)
    grid = jnp.asarray(grid[np.hypot(grid[:, 0], grid[:, 1]) < 0.995])
    on_grid = jax.jit(jax.vmap(lambda e, image: log_density(galaxy_model, (), dict(image=image, noise_sigma=sigma, peak=1.0),
                                                            {"e": e})[0], in_axes=(0, None)),
                      compiler_options={"xla_backend_optimization_level": 3})  # its time is running, not compiling
    for i, image in enumerate(images):
        lp = on_grid(grid, image)
        best = int(jnp.argmax(lp))
        assert float(fit.log_density[i]) >= float(lp[best]) - 1e-9, i
        assert float(jnp.linalg.norm(fit.params["e"][i] - grid[best])) < 0.015, i
        assert float(fit.log_density[i]) > float(without.log_density[i]) + 0.1, i


@pytest.fixture(scope="module")
def stamps_202():
    """``bench_global.py``'s 10^5 stamps (fixed e = (0.3, 0), S/N 10, seed 202) and their noise."""
    _, key_n = jax.random.split(jax.random.PRNGKey(202))
    st = sims.noisy_stamps(key_n, jnp.tile(jnp.array([0.3, 0.0]), (100_000, 1)), snr=10)
    return np.asarray(st.image), float(st.noise_sigma)


def test_the_screens_second_rival_finds_the_last_secondary_modes(stamps_202):
    """Stamps 15728 and 68152 of ``bench_global.py``'s 10^5 (seed 202), the two that the first
    rival and the rotated fit left ``CONVERGED`` at a secondary mode (log density 0.029 and
    0.087 below the independent search's global mode), and stamp 75746 of seed 303's 10^5
    (0.163 below). 15728: the grid point beside the global mode lies within SCREEN_RADIUS of the
    fitted one and rises 0.06 there, a sixth of the fitted mode's quadratic prediction (rule 3).
    68152: the best far grid point (the first rival) is on one side, the global mode on the
    other (rule 4). 75746: the grid point 0.13 from the global mode rises 0.515, just beyond
    rule 2's SCREEN_NEAR, and 0.09 of its prediction (rule 3). The global modes are the
    search's (``benchmarks/results/global_1e5_fixed_mle2_rotated.json``,
    ``global_1e5_fixed_mle2_seed303.json``)."""
    images, sigma = stamps_202
    _, key_n = jax.random.split(jax.random.PRNGKey(303))
    other = np.asarray(sims.noisy_stamps(key_n, jnp.tile(jnp.array([0.3, 0.0]), (100_000, 1)), snr=10).image[75746])
    fit = fit_map(galaxy_model, np.concatenate([images[[15728, 68152]], other[None]]), noise_sigma=sigma, peak=1.0)
    assert fit.status_names() == ["CONVERGED"] * 3
    np.testing.assert_allclose(np.asarray(fit.params["e"]), [[0.63172, 0.18630], [0.74238, 0.20223], [0.28649, 0.66617]], atol=1e-4)
    np.testing.assert_allclose(np.asarray(fit.log_density), [45.011072, 57.386579, 28.005794], atol=1e-5)


def test_valley_points_follow_the_flattest_direction_and_flat_rival_judges_them():
    """The probe's points lie along the eigenvector of H_ee's least eigenvalue (whichever way the
    matrix is written), those beyond the edge are marked outside, and rule 3 over them takes a
    point whose rise is below SCREEN_FLAT of its quadratic prediction, and only such a point."""
    mode = np.array([0.35, -0.35])
    rot = np.array([[np.cos(0.6), -np.sin(0.6)], [np.sin(0.6), np.cos(0.6)]])
    h = rot @ np.diag([51.0, 3.5]) @ rot.T  # flattest along rot[:, 1]
    pts, inside = valley_points(jnp.asarray(mode), jnp.asarray(h))
    steps = np.asarray(SCREEN_VALLEY_STEPS)
    v = rot[:, 1] * np.sign(np.dot(np.asarray(pts[-1]) - mode, rot[:, 1]) * steps[-1])
    np.testing.assert_allclose(pts, mode + steps[:, None] * v, atol=1e-12)
    assert bool(np.all(inside))
    edge_pts, edge_in = valley_points(jnp.asarray([0.8, 0.0]), jnp.asarray(np.diag([2.0, 50.0])))
    edge_pts, edge_in = np.asarray(edge_pts), np.asarray(edge_in)
    assert edge_in.sum() == 2  # 0.8 -/+ 0.2 and 0.4 along e1 inside; 1.0 and 1.2 beyond the edge
    np.testing.assert_allclose(np.sort(edge_pts[edge_in, 0]), [0.4, 0.6], atol=1e-12)
    np.testing.assert_allclose(edge_pts[~edge_in], [[0.8, 0.0]] * 2)  # outside: the mode itself
    q = 0.5 * np.einsum("ji,ik,jk->j", np.asarray(pts) - mode, h, np.asarray(pts) - mode)
    f = q.copy()  # a quadratic basin: nothing flat
    assert np.isinf(flat_rival(jnp.asarray(f), 0.0, jnp.asarray(mode), jnp.asarray(h), pts).gap)
    f[3] = 0.9 * SCREEN_FLAT * q[3]  # the far end flattens: a start there
    res = flat_rival(jnp.asarray(f), 0.0, jnp.asarray(mode), jnp.asarray(h), pts)
    np.testing.assert_allclose(res.point, pts[3], atol=1e-12)
    np.testing.assert_allclose(res.gap, f[3])
    f[3] = np.inf  # a point outside the support counts as +inf
    assert np.isinf(flat_rival(jnp.asarray(f), 0.0, jnp.asarray(mode), jnp.asarray(h), pts).gap)


def _bench_stamps(seed: int, rows, prior_drawn: bool = False):
    """Stamps ``rows`` of ``bench_global.py``'s 10^5-stamp run with ``seed`` (S/N 10; e fixed at
    (0.3, 0) or drawn from the prior): their images and the noise sigma."""
    key_e, key_n = jax.random.split(jax.random.PRNGKey(seed))
    e = sims.population(key_e, 100_000, 0.3) if prior_drawn else jnp.tile(jnp.array([0.3, 0.0]), (100_000, 1))
    st = sims.noisy_stamps(key_n, e, snr=10)
    return np.asarray(st.image)[rows], float(st.noise_sigma)


def _without_rounds(monkeypatch, *rounds):
    """The fast path with the screen's second-fit ``rounds`` (``"valley"``, ``"ring"``, ...) off."""
    from numpyro_shapes.fit import api

    orig = api._resolve_rival

    def fewer(out, *args, which="rival", **kw):
        return (out, np.zeros(0, np.int64)) if which in rounds else orig(out, *args, which=which, **kw)

    monkeypatch.setattr(api, "_resolve_rival", fewer)


def test_the_valley_probe_finds_the_mode_at_the_end_of_a_flat_valley(monkeypatch):
    """Stamp 81937 of ``bench_global.py``'s 10^5 (fixed e, MLE, S/N 10, seed 404), the one stamp
    the grid's rounds left ``CONVERGED`` at a secondary mode (0.0084 below the independent
    search's global mode, ``benchmarks/results/global_1e5_fixed_mle2_seed404.json``): the
    fitted mode's curvature has eigenvalues 3.5 and 51, the global mode lies 0.36 away along
    the flat direction, and no grid point lies in that valley. The probe along the flattest
    direction finds it (and so does the orientation ring); with both rounds switched off the fit
    stops at the secondary mode."""
    image, sigma = _bench_stamps(404, 81937)
    fit = fit_map(galaxy_model, image, noise_sigma=sigma, peak=1.0)
    assert fit.status_names() == ["CONVERGED"]
    np.testing.assert_allclose(np.asarray(fit.params["e"][0]), [0.56451, -0.05610], atol=1e-4)
    np.testing.assert_allclose(np.asarray(fit.log_density), [57.788314], atol=1e-5)
    _without_rounds(monkeypatch, "valley", "ring")  # the orientation ring finds it too
    old = fit_map(galaxy_model, image, noise_sigma=sigma, peak=1.0)
    assert old.status_names() == ["CONVERGED"]
    np.testing.assert_allclose(np.asarray(old.params["e"][0]), [0.35491, -0.34563], atol=1e-4)


def test_valley_rival_sends_a_wide_mode_to_the_far_end_of_its_flatter_side():
    """Where rule 3 finds no valley point, a mode whose least curvature eigenvalue is below
    SCREEN_VALLEY_WIDE still gets a start: the farthest point inside the support on the side of
    least rise over prediction; a narrower mode gets none, rule 3's point wins where there is
    one, and a far point beyond the edge gives way to the nearer one on that side."""
    mode = np.array([0.35, -0.35])
    rot = np.array([[np.cos(0.6), -np.sin(0.6)], [np.sin(0.6), np.cos(0.6)]])
    steps = np.asarray(SCREEN_VALLEY_STEPS)

    def case(lam_min, ratios, mode=mode):
        h = rot @ np.diag([40.0, lam_min]) @ rot.T
        pts, inside = valley_points(jnp.asarray(mode), jnp.asarray(h))
        q = 0.5 * steps**2 * lam_min
        f = np.where(np.asarray(inside), np.asarray(ratios) * q, np.inf)
        return valley_rival(jnp.asarray(f), 0.0, jnp.asarray(mode), jnp.asarray(h), pts, inside), np.asarray(pts), f

    ratios = [0.7, 0.5, 2.0, 2.5]  # steeper than rule 3 everywhere; flatter towards s < 0
    res, pts, f = case(0.8 * SCREEN_VALLEY_WIDE, ratios)
    np.testing.assert_allclose(res.point, pts[0], atol=1e-12)  # s = -0.4, the far end of the flatter side
    np.testing.assert_allclose(res.gap, f[0])
    assert np.isinf(case(1.2 * SCREEN_VALLEY_WIDE, ratios)[0].gap)  # not wide: no start
    flat = case(0.8 * SCREEN_VALLEY_WIDE, [0.7, 0.5, 0.9 * SCREEN_FLAT, 2.5])  # rule 3 qualifies at s = +0.2
    np.testing.assert_allclose(flat[0].point, flat[1][2], atol=1e-12)
    # at the edge: the mode near |e| = 0.99 along v_min's negative side keeps only s = -0.2 there
    v = np.asarray(case(0.8 * SCREEN_VALLEY_WIDE, ratios)[1][1]) - mode
    edge_mode = 0.7 * v / np.linalg.norm(v)
    res, pts, f = case(0.8 * SCREEN_VALLEY_WIDE, ratios, mode=edge_mode)
    assert np.isinf(f[0]) and np.isfinite(f[1])
    np.testing.assert_allclose(res.point, pts[1], atol=1e-12)


def test_a_wide_mode_gets_a_second_fit_from_its_valley_end(monkeypatch):
    """Stamp 94762 of ``bench_global.py``'s 10^5 (fixed e, MLE, S/N 10, seed 606), the one stamp
    left ``CONVERGED`` at a secondary mode with rule 3 alone over the valley points (3e-4 below
    the independent search's global mode, 0.38 away, ``global_1e5_fixed_mle2_seed606.json``):
    the fitted mode's curvature has eigenvalues 3.2 and 36, and its valley bends 10° away from
    the flattest direction, so the straight-line points rise by 0.47 and 0.74 of their quadratic
    prediction, above SCREEN_FLAT. As a wide mode it gets a fit from the valley's far end, which
    finds the global mode; without the valley round the fit stays at the secondary mode, where
    rule 3 alone finds no start and ``valley_rival`` does."""
    from numpyro.infer.util import log_density

    image, sigma = _bench_stamps(606, 94762)
    fit = fit_map(galaxy_model, image, noise_sigma=sigma, peak=1.0)
    assert fit.status_names() == ["CONVERGED"]
    np.testing.assert_allclose(np.asarray(fit.params["e"][0]), [0.66668, -0.19062], atol=1e-4)
    np.testing.assert_allclose(np.asarray(fit.log_density), [58.011950], atol=1e-5)
    _without_rounds(monkeypatch, "valley")
    old = fit_map(galaxy_model, image, noise_sigma=sigma, peak=1.0)
    assert old.status_names() == ["CONVERGED"]
    e_old = np.asarray(old.params["e"][0])
    np.testing.assert_allclose(e_old, [0.37348, -0.43822], atol=1e-4)
    assert float(old.log_density[0]) < float(fit.log_density[0]) - 1e-4

    def f(e):  # the fit's objective, -log p, with every other argument fixed
        return -log_density(galaxy_model, (), dict(image=jnp.asarray(image), noise_sigma=sigma, peak=1.0), {"e": e})[0]

    h = jax.hessian(f)(jnp.asarray(e_old))
    assert float(jnp.min(jnp.linalg.eigvalsh(h))) < SCREEN_VALLEY_WIDE
    pts, inside = valley_points(jnp.asarray(e_old), h)
    f_pts = jnp.where(inside, jax.vmap(f)(pts), jnp.inf)
    assert np.isinf(flat_rival(f_pts, f(jnp.asarray(e_old)), jnp.asarray(e_old), h, pts).gap)
    start = valley_rival(f_pts, f(jnp.asarray(e_old)), jnp.asarray(e_old), h, pts, inside)
    assert np.isfinite(start.gap)
    far = np.abs(np.asarray(SCREEN_VALLEY_STEPS)) == max(np.abs(SCREEN_VALLEY_STEPS))
    assert any(np.allclose(start.point, p, atol=1e-12) for p in np.asarray(pts)[far])  # a far end of the valley,
    assert np.linalg.norm(np.asarray(start.point) - np.asarray(fit.params["e"][0])) < 0.1  # the one beside the global mode


def test_the_rotated_mode_gets_a_fit_of_its_own(monkeypatch, stamps_202, no_continuation):
    """Stamp 70966 of ``bench_global.py``'s 10^5 (fixed e, MLE, S/N 10, seed 202): the global
    mode is the fitted one's 90° rotation, log density 0.092 higher, and the grid's rival start
    (a gap 0.134 against the rotation's 0.136) leads back to the fitted mode. The second fit
    from -e finds it; with that fit switched off (``SCREEN_ROTATED_NEAR`` = -inf) the fast path
    stops at the secondary mode and calls it CONVERGED (the case the 10^5 run counted). The
    screen's second rival (rule 3) finds it too, as do the orientation ring and the continuation
    pass (the full pass leaves this stamp unfinished), so all three are switched off here
    throughout."""
    import numpyro_shapes.fit.api as api

    first_only = api._resolve_rival

    def without_second(out, *args, which="rival", **kwargs):  # and without the orientation ring, which finds it too
        return (out, np.zeros(0, np.int64)) if which in ("second", "ring") else first_only(out, *args, which=which, **kwargs)

    monkeypatch.setattr(api, "_resolve_rival", without_second)
    images, sigma = stamps_202
    image = images[70966]
    fit = fit_map(galaxy_model, image, noise_sigma=sigma, peak=1.0)
    assert fit.status_names() == ["CONVERGED"]
    np.testing.assert_allclose(np.asarray(fit.params["e"][0]), [-0.71377, 0.14168], atol=1e-4)
    monkeypatch.setattr(api, "SCREEN_ROTATED_NEAR", -np.inf)
    old = fit_map(galaxy_model, image, noise_sigma=sigma, peak=1.0)
    assert old.status_names() == ["CONVERGED"] and float(old.params["e"][0, 0]) > 0.6
    assert float(fit.log_density[0]) > float(old.log_density[0]) + 0.09


A = jnp.asarray(np.outer(np.hanning(8), np.hanning(8)))
B = jnp.asarray(np.outer(np.hanning(8), np.linspace(-1, 1, 8)))


def mirror_model(image=None, noise_sigma=1.0):
    """Two exactly equal modes, mirror images in e1 = 0.1: the mean depends on e1 only through
    (e1 - 0.1)² (off e1 = 0, so the starts are not on the mirror line)."""
    e = numpyro.sample("e", UniformDisk())
    mean = 40.0 * ((e[0] - 0.1) ** 2 * A + e[1] * B)
    numpyro.sample("image", dist.Normal(mean, noise_sigma).to_event(2), obs=image)


def test_two_modes_of_equal_density_are_flagged_multimodal():
    # noise of S/N ~ 10 in e1² (the screen resolves basins as broad as its grid, ~0.1-0.3 in e)
    truth = 40.0 * (0.5**2 * A + 0.1 * B)
    image = np.asarray(truth) + 10.0 * np.random.default_rng(3).standard_normal(truth.shape)
    fit = fit_map(mirror_model, image, noise_sigma=10.0, method="fast", iterations=30, quick=None)
    assert int(fit.status[0]) == FitStatus.MULTIMODAL
    assert abs(float(fit.params["e"][0, 0]) - 0.1) > 0.2  # a mode off the mirror line, so there are two
    # no screen, no flag: one of the two modes, reported CONVERGED, at the same density
    plain = fit_map(mirror_model, image, noise_sigma=10.0, method="fast", iterations=30, quick=None, screen_gap=None)
    assert int(plain.status[0]) == FitStatus.CONVERGED
    np.testing.assert_allclose(plain.log_density, fit.log_density, rtol=1e-12)


@pytest.mark.parametrize("bad", [-1.0, float("nan"), "big"])
def test_screen_gap_must_be_a_non_negative_number(bad):
    with pytest.raises(ShapesValueError, match="screen_gap"):
        fit_map(galaxy_model, np.zeros((10, 10)), noise_sigma=1.0, peak=1.0, method="fast", screen_gap=bad)


def test_the_robust_fallback_modes_are_screened_too(no_continuation):
    """A stamp (prior-drawn e, S/N 10, MLE) the fast passes leave unconverged and the robust
    path fits to a secondary maximum: the fallback's mode is screened like the fast path's, and
    the global one (higher by ~0.08 in log density, e ≈ (-0.59, 0.18)) is returned. (Without the
    continuation pass, which would finish this stamp itself.)"""
    key_e, key_n = jax.random.split(jax.random.PRNGKey(202))
    st = sims.noisy_stamps(key_n, sims.population(key_e, 5000, 0.3), snr=10)
    image, sigma = np.asarray(st.image[1825]), float(st.noise_sigma)
    robust = fit_map(galaxy_model, image, noise_sigma=sigma, peak=1.0, method="robust")
    plain = fit_map(galaxy_model, image, noise_sigma=sigma, peak=1.0, method="fast", fallback=False)
    fit = fit_map(galaxy_model, image, noise_sigma=sigma, peak=1.0, method="fast")
    assert int(plain.status[0]) != FitStatus.CONVERGED  # so the fallback runs
    assert int(robust.status[0]) == FitStatus.CONVERGED
    assert int(fit.status[0]) == FitStatus.CONVERGED
    assert float(fit.log_density[0]) > float(robust.log_density[0]) + 0.05
    assert np.linalg.norm(np.asarray(fit.params["e"][0]) - np.asarray(robust.params["e"][0])) > 0.3


def test_fit_and_correct_with_the_screen_is_fit_map_then_correct(no_continuation):
    """Rows the screen refits from a rival start, and fallback rows it screens, come back as the
    fast path's rows: their fused first-order terms are those ``correct`` computes at the mode."""
    from numpyro_shapes import correct, fit_and_correct

    key_e, key_n = jax.random.split(jax.random.PRNGKey(202))
    st = sims.noisy_stamps(key_n, sims.population(key_e, 5000, 0.3), snr=10)
    rows = np.array([1825, 4237, 0, 1, 2])  # a screened fallback row, a rival refit (MLE), and ordinary ones
    kw = dict(noise_sigma=float(st.noise_sigma), peak=1.0, method="fast")
    fit1, cor1 = fit_and_correct(galaxy_model, np.asarray(st.image[rows]), **kw)
    fit0 = fit_map(galaxy_model, np.asarray(st.image[rows]), **kw)
    cor0 = correct(fit0)
    assert int(fit0.best_start[1]) == 2  # the rival refit did happen
    np.testing.assert_allclose(fit1.flat, fit0.flat, rtol=0, atol=1e-13)
    ok = np.asarray(cor0.valid)
    assert ok.sum() >= 4
    np.testing.assert_allclose(np.asarray(cor1.estimate)[ok], np.asarray(cor0.estimate)[ok], rtol=1e-9, atol=1e-12)


def test_global_mode_example_runs_at_tiny_size(capsys):
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "examples" / "global_mode.py"
    spec = importlib.util.spec_from_file_location("global_mode_example", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.main(extra_rows=(8174, 0, 1))
    assert list(out["changed"]) == [8174]
    assert "stamp 8174" in capsys.readouterr().out


def test_the_orientation_ring_takes_a_far_local_minimum_else_the_least_flat_rise():
    """The ring's points go round |e| = |e_hat| from the mode's angle; a local minimum along the
    ring farther than SCREEN_RADIUS and within SCREEN_RING_NEAR is the start (the lowest such);
    where there is none, the ring point of least rise among those passing rule 3's test (not
    rule 3's least ratio, which the far side's huge quadratic prediction would win); else none."""
    mode = jnp.asarray([0.0, 0.7])
    pts = np.asarray(ring_points(mode))
    K = SCREEN_RING_ANGLES
    assert pts.shape == (K - 1, 2)
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), 0.7, atol=1e-12)
    ang = np.unwrap(np.arctan2(pts[:, 1], pts[:, 0]))
    np.testing.assert_allclose(np.diff(ang), 2 * np.pi / K, atol=1e-12)
    np.testing.assert_allclose(ang[0], np.pi / 2 + 2 * np.pi / K, atol=1e-12)
    h = jnp.asarray(np.diag([30.0, 30.0]))
    step = pts - np.asarray(mode)
    q = 0.5 * np.einsum("ji,ik,jk->j", step, np.asarray(h), step)
    f = 2.0 + 0.0 * q  # a flat 2 everywhere but the mode: nothing qualifies
    assert np.isinf(ring_rival(jnp.asarray(f), 0.0, mode, h, jnp.asarray(pts)).gap)
    f[6] = 0.9 * SCREEN_RING_NEAR  # a far local minimum
    f[9] = 0.5 * SCREEN_RING_NEAR  # and a lower one
    res = ring_rival(jnp.asarray(f), 0.0, mode, h, jnp.asarray(pts))
    np.testing.assert_allclose(res.point, pts[9], atol=1e-12)
    np.testing.assert_allclose(res.gap, f[9])
    f[9] = f[6] = 1.1 * max(SCREEN_RING_NEAR, SCREEN_FLAT_RISE)  # local minima too high for either rule
    assert np.isinf(ring_rival(jnp.asarray(f), 0.0, mode, h, jnp.asarray(pts)).gap)
    # on the mode's slope: rises along the ring, two of them flat by rule 3's test
    f = np.minimum(q, 5.0)
    f[1] = 0.15 * q[1]  # flat, the lower rise
    f[7] = 0.03 * q[7]  # flatter in ratio (the far side) but a higher rise
    assert f[1] < SCREEN_FLAT_RISE and f[7] < SCREEN_FLAT_RISE and f[1] < f[7] and f[7] / q[7] < f[1] / q[1]
    res = ring_rival(jnp.asarray(f), 0.0, mode, h, jnp.asarray(pts))
    np.testing.assert_allclose(res.point, pts[1], atol=1e-12)


def test_the_orientation_ring_finds_the_prior_drawn_orientation_confusions(monkeypatch):
    """The six stamps of ``bench_global.py``'s 10^5 prior-drawn run (MLE, S/N 10, seed 808,
    ``global_1e5_prior_mle2_seed808.json``) that the grid, the valley and the rotation left
    ``CONVERGED`` at a secondary mode: highly elliptical (|e| 0.63-0.93), the global mode at the
    same modulus and another orientation, 0.007-0.15 higher. With the orientation ring each fit
    returns the independent search's global mode; without its round none does."""
    images, sigma = _bench_stamps(808, [7160, 18416, 49539, 51326, 74867, 75103], prior_drawn=True)
    e_global = np.array([[0.90339, 0.01144], [-0.70009, 0.17720], [-0.72836, -0.17028], [0.81247, -0.26850],
                         [-0.35121, -0.73719], [0.79655, 0.25996]])
    lp_global = np.array([52.946939, 59.217378, 48.401044, 54.297936, 43.568168, 57.828043])
    fit = fit_map(galaxy_model, images, noise_sigma=sigma, peak=1.0)
    assert fit.status_names() == ["CONVERGED"] * 6
    np.testing.assert_allclose(np.asarray(fit.params["e"]), e_global, atol=1e-4)
    np.testing.assert_allclose(np.asarray(fit.log_density), lp_global, atol=1e-5)
    _without_rounds(monkeypatch, "ring")
    old = fit_map(galaxy_model, images, noise_sigma=sigma, peak=1.0)
    assert old.status_names() == ["CONVERGED"] * 6
    assert np.all(np.asarray(old.log_density) < lp_global - 5e-3)
    assert np.all(np.linalg.norm(np.asarray(old.params["e"]) - e_global, axis=1) > 0.4)


def test_the_robust_fallback_never_replaces_a_higher_mode_the_screen_found(monkeypatch):
    """Stamp 44384 of ``bench_global.py``'s 10^5 prior-drawn run (MLE, S/N 10, seed 1010,
    ``global_1e5_prior_mle2_seed1010.json``): the grid's rival takes the fit to the global mode
    (the independent search's), the second rival's fit then ends unconverged, and the row goes
    to the robust fallback as ``MULTIMODAL``; the fallback, fitting afresh, settles on the lower
    mode, where the fast pass that screens it ends ``MAX_ITERATIONS``. Two rules each return the
    global mode, flagged ``MULTIMODAL``: the held mode stays (``_keep_held_modes``), and the
    fallback's mode is screened with that pass's screen (``_screened_at_held``). Without both,
    the lower mode came back ``CONVERGED``."""
    from numpyro_shapes.fit import api

    images, sigma = _bench_stamps(1010, [44384], prior_drawn=True)
    e_global, lp_global = np.array([-0.80328, 0.13743]), 58.272622

    def check(fit):
        assert fit.status_names() == ["MULTIMODAL"]
        np.testing.assert_allclose(np.asarray(fit.params["e"])[0], e_global, atol=1e-4)
        np.testing.assert_allclose(np.asarray(fit.log_density)[0], lp_global, atol=1e-5)

    check(fit_map(galaxy_model, images, noise_sigma=sigma, peak=1.0))
    keep_held = api._keep_held_modes
    monkeypatch.setattr(api, "_keep_held_modes", lambda held, held_extra, out, extra, fast_rows, redo: (out, extra, fast_rows))
    check(fit_map(galaxy_model, images, noise_sigma=sigma, peak=1.0))
    monkeypatch.setattr(api, "_keep_held_modes", keep_held)
    monkeypatch.setattr(api, "_screened_at_held", lambda got, held, stay: got)
    check(fit_map(galaxy_model, images, noise_sigma=sigma, peak=1.0))
    monkeypatch.setattr(api, "_keep_held_modes", lambda held, held_extra, out, extra, fast_rows, redo: (out, extra, fast_rows))
    old = fit_map(galaxy_model, images, noise_sigma=sigma, peak=1.0)
    assert old.status_names() == ["CONVERGED"]
    assert float(np.asarray(old.log_density)[0]) < lp_global - 0.1
