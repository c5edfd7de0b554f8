"""Tests of :mod:`numpyro_shapes.render` (pixel-integrated elliptical Gaussians).

Oracles used, none of which calls the code under test:

* GalSim ``method='real_space'`` drawing (pixel-integrated by GalSim's own adaptive integrator),
* the separable closed form (products of 1-D erf differences) for ``e2 = 0``,
* closed-form Gaussian overlap integrals and their autodiff derivatives (continuum limit),
* high-order central finite differences (derivatives to 4th order).
"""

import jax

jax.config.update("jax_enable_x64", True)

import functools
import math

import jax.numpy as jnp
import numpy as np
import pytest
from jax.experimental.jet import jet

from numpyro_shapes.errors import ShapesShapeError, ShapesValueError
from numpyro_shapes.render import (
    DEFAULT_QUAD_ORDER,
    MAX_QUAD_ORDER,
    continuum_nodes,
    covariance,
    flux_from_peak,
    gaussian_continuum,
    gaussian_image,
    peak_from_flux,
    quad_order_for,
    stamp_center,
    surface_brightness,
)

galsim = pytest.importorskip("galsim")

# Tightest real-space tolerances GalSim accepts (tighter makes its integrator raise).
GSPARAMS = galsim.GSParams(realspace_relerr=1e-10, realspace_abserr=1e-13)


# --------------------------------------------------------------------------------------
# Helpers (independent of the code under test)
# --------------------------------------------------------------------------------------


def total_cov(e, size, psf_sigma=None):
    """C = (r^2/2)[[1+e1, e2], [e2, 1-e1]] + psf^2 I, written out here (not render.covariance)."""
    e1, e2 = float(e[0]), float(e[1])
    h = 0.5 * size**2
    p2 = 0.0 if psf_sigma is None else psf_sigma**2
    return np.array([[h * (1 + e1) + p2, h * e2], [h * e2, h * (1 - e1) + p2]])


def galsim_image(e, size, flux, shape, *, offset=(0.0, 0.0), pixel_scale=1.0, psf_sigma=None):
    """GalSim real-space pixel integral, array[y, x]."""
    ny, nx = shape
    e = np.asarray(e, float)
    if psf_sigma is None:
        # The prescribed mapping: sigma = (r/sqrt2)(1-|e|^2)^(1/4), shear by the distortion e.
        sigma = (size / math.sqrt(2.0)) * (1.0 - e @ e) ** 0.25
        prof = galsim.Gaussian(sigma=sigma, flux=flux, gsparams=GSPARAMS).shear(e1=e[0], e2=e[1])
    else:
        # GalSim cannot draw Convolve(Gaussian, Gaussian) in real space together with the
        # pixel (it warns and silently switches to a DFT, which is far from 1e-10 accurate), so
        # the PSF-convolved profile is built directly as ONE Gaussian with the summed
        # covariance C = Q + psf^2 I: sigma^2 = sqrt(det C), distortion
        # ((Cxx - Cyy), 2 Cxy) / (Cxx + Cyy).  test_psf_convolution_matches_galsim_convolve
        # checks that this equals GalSim's own Convolve (by DFT, to its accuracy).
        c = total_cov(e, size, psf_sigma)
        tr = c[0, 0] + c[1, 1]
        sigma = np.linalg.det(c) ** 0.25
        prof = galsim.Gaussian(sigma=sigma, flux=flux, gsparams=GSPARAMS).shear(
            e1=(c[0, 0] - c[1, 1]) / tr, e2=2 * c[0, 1] / tr
        )
    im = prof.drawImage(
        nx=nx, ny=ny, scale=pixel_scale, method="real_space", offset=offset, dtype=float
    )
    return im.array


def our_image(e, size, flux, shape, *, offset=(0.0, 0.0), pixel_scale=1.0, psf_sigma=None, **kw):
    """gaussian_image with the centre given as a GalSim-style pixel offset from true_center.

    A zero offset uses gaussian_image's default centre (so that default is GalSim-checked too)."""
    ny, nx = shape
    center = np.array([(0.5 * nx + offset[0]) * pixel_scale, (0.5 * ny + offset[1]) * pixel_scale])
    if tuple(offset) == (0.0, 0.0):
        center = None
    return np.asarray(
        gaussian_image(
            jnp.asarray(e, float), size, flux, shape=shape, center=center,
            psf_sigma=psf_sigma, pixel_scale=pixel_scale, **kw,
        )
    )


def fd_weights(offsets, k):
    """Central finite-difference weights for the k-th derivative on integer ``offsets``."""
    off = np.asarray(offsets, float)
    a = np.vander(off, len(off), increasing=True).T
    b = np.zeros(len(off))
    b[k] = math.factorial(k)
    return np.linalg.solve(a, b)


def rand_e(rng, emax=0.95):
    mod = emax * math.sqrt(rng.uniform())
    ang = rng.uniform(0, 2 * math.pi)
    return np.array([mod * math.cos(ang), mod * math.sin(ang)])


# --------------------------------------------------------------------------------------
# 1. GalSim oracle
# --------------------------------------------------------------------------------------

_E95 = 0.95 / math.sqrt(2.0)


def _galsim_cases(n_random, seed):
    fixed_e = [(0.95, 0.0), (0.0, 0.95), (_E95, -_E95), (-0.95, 0.0), (0.0, -0.95), (-_E95, _E95),
               (0.0, 0.0), (0.3, 0.4)]
    rng = np.random.default_rng(seed)
    es = [np.array(e) for e in fixed_e] + [rand_e(rng) for _ in range(n_random)]
    sizes = [0.5, 0.8, 1.2, 2.0]
    shapes = [(10, 10), (9, 12), (16, 16), (12, 9)]
    cases = []
    for i, e in enumerate(es):
        size = sizes[i % 4]
        shape = shapes[(i // 4 + i) % 4]
        psf = [None, 0.7][(i // 2) % 2]
        scale = [1.0, 0.5][(i // 3) % 2]
        off = (0.0, 0.0) if i % 3 == 0 else tuple(rng.uniform(-1.5, 1.5, 2))
        flux = float(rng.uniform(0.5, 5.0))
        cases.append((tuple(e), size, flux, shape, off, psf, scale))
    return cases


GALSIM_CASES = _galsim_cases(24, seed=11)  # 32 cases


@pytest.mark.parametrize("case", GALSIM_CASES, ids=[f"c{i}" for i in range(len(GALSIM_CASES))])
def test_matches_galsim_real_space(case):
    e, size, flux, shape, off, psf, scale = case
    ref = galsim_image(e, size, flux, shape, offset=off, pixel_scale=scale, psf_sigma=psf)
    ours = our_image(e, size, flux, shape, offset=off, pixel_scale=scale, psf_sigma=psf)
    assert ref.shape == shape and ours.shape == shape
    assert np.max(np.abs(ours - ref)) <= 1e-10 * np.max(ref)


def test_galsim_case_table_covers_the_brief():
    es = np.array([c[0] for c in GALSIM_CASES])
    mods = np.hypot(es[:, 0], es[:, 1])
    assert np.isclose(mods.max(), 0.95)
    assert {c[1] for c in GALSIM_CASES} == {0.5, 0.8, 1.2, 2.0}
    assert {(10, 10), (9, 12), (16, 16)} <= {c[3] for c in GALSIM_CASES}
    assert {c[5] for c in GALSIM_CASES} == {None, 0.7}
    assert {c[6] for c in GALSIM_CASES} == {1.0, 0.5}
    assert any(c[4] == (0.0, 0.0) for c in GALSIM_CASES) and any(c[4] != (0.0, 0.0) for c in GALSIM_CASES)


@pytest.mark.slow
def test_matches_galsim_real_space_sweep():
    for e, size, flux, shape, off, psf, scale in _galsim_cases(600, seed=12345):
        ref = galsim_image(e, size, flux, shape, offset=off, pixel_scale=scale, psf_sigma=psf)
        ours = our_image(e, size, flux, shape, offset=off, pixel_scale=scale, psf_sigma=psf)
        assert np.max(np.abs(ours - ref)) <= 1e-10 * np.max(ref), (e, size, shape, off, psf, scale)


def test_orientation_non_square_array_is_y_x():
    """image[y, x]: x runs along axis 1 for both GalSim and us, on a non-square stamp."""
    shape = (9, 14)  # ny = 9 rows, nx = 14 columns
    off = (2.3, -1.1)  # +x shift of 2.3 px, -y shift of 1.1 px
    e = (0.6, 0.0)  # elongated along x
    ref = galsim_image(e, 1.5, 1.0, shape, offset=off)
    ours = our_image(e, 1.5, 1.0, shape, offset=off)
    assert ours.shape == (9, 14) and ref.shape == (9, 14)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-10 * ref.max())
    # Centroid from moments in pixel-edge coordinates (pixel centres at index + 0.5).
    yy, xx = np.mgrid[0:9, 0:14] + 0.5
    s = ours.sum()
    cx, cy = (ours * xx).sum() / s, (ours * yy).sum() / s
    assert abs(cx - (7.0 + 2.3)) < 0.05 and abs(cy - (4.5 - 1.1)) < 0.05
    vx = (ours * (xx - cx) ** 2).sum() / s
    vy = (ours * (yy - cy) ** 2).sum() / s
    assert vx > 2.0 * vy  # e1 > 0 stretches along x = axis 1
    # e2 > 0 puts the major axis along x = y: positive xy moment.
    im2 = our_image((0.0, 0.6), 1.5, 1.0, (12, 12))
    yy, xx = np.mgrid[0:12, 0:12] + 0.5
    assert (im2 * (xx - 6) * (yy - 6)).sum() > 0.1 * im2.sum()


@pytest.mark.parametrize("shape", [(10, 10), (9, 12), (12, 9), (7, 7)])
@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_stamp_center_is_galsim_true_center(shape, scale):
    ny, nx = shape
    im = galsim.ImageD(nx, ny, scale=scale)
    tc = im.true_center  # GalSim pixel-centre coordinates, first pixel centred at xmin
    want = np.array([tc.x - im.bounds.xmin + 0.5, tc.y - im.bounds.ymin + 0.5]) * scale
    np.testing.assert_allclose(np.asarray(stamp_center(shape, scale)), want, rtol=0, atol=1e-15)
    # gaussian_image's default centre is stamp_center.
    e = jnp.array([0.2, -0.3])
    a = gaussian_image(e, 1.1, 1.0, shape=shape, pixel_scale=scale)
    b = gaussian_image(e, 1.1, 1.0, shape=shape, pixel_scale=scale, center=stamp_center(shape, scale))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_psf_convolution_matches_galsim_convolve():
    """The summed-covariance PSF model equals GalSim's own Convolve (drawn by DFT)."""
    gsp = galsim.GSParams(kvalue_accuracy=1e-12, folding_threshold=1e-6, maxk_threshold=1e-12)
    for e, size, psf, scale in [((0.5, 0.3), 1.2, 0.7, 1.0), ((0.0, -0.9), 0.8, 0.7, 0.5)]:
        e = np.asarray(e)
        sigma = (size / math.sqrt(2.0)) * (1.0 - e @ e) ** 0.25
        gal = galsim.Gaussian(sigma=sigma, flux=2.0, gsparams=gsp).shear(e1=e[0], e2=e[1])
        conv = galsim.Convolve(gal, galsim.Gaussian(sigma=psf, gsparams=gsp), gsparams=gsp)
        ref = conv.drawImage(nx=16, ny=14, scale=scale, offset=(0.4, -0.3), dtype=float).array
        ours = our_image(e, size, 2.0, (14, 16), offset=(0.4, -0.3), pixel_scale=scale, psf_sigma=psf)
        assert np.max(np.abs(ours - ref)) <= 1e-7 * ref.max()


# --------------------------------------------------------------------------------------
# 2. Separable closed form (e2 = 0)
# --------------------------------------------------------------------------------------


def _erf_strip(edges, c, sigma):
    cdf = np.array([0.5 * math.erf((t - c) / (sigma * math.sqrt(2.0))) for t in edges])
    return np.diff(cdf)


@pytest.mark.parametrize(
    "e1,size,psf,scale,shape,center",
    [
        (0.0, 1.2, None, 1.0, (10, 10), None),
        (0.95, 0.5, None, 1.0, (9, 12), (5.3, 4.1)),
        (-0.95, 0.8, 0.7, 1.0, (12, 9), (4.2, 6.7)),
        (0.6, 2.0, 0.7, 0.5, (16, 16), (4.4, 3.6)),
        (-0.3, 0.5, None, 0.5, (11, 7), (1.9, 3.1)),
    ],
)
def test_separable_closed_form(e1, size, psf, scale, shape, center):
    ny, nx = shape
    flux = 1.7
    c = total_cov((e1, 0.0), size, psf)
    cx, cy = (0.5 * nx * scale, 0.5 * ny * scale) if center is None else center
    px = _erf_strip(np.arange(nx + 1) * scale, cx, math.sqrt(c[0, 0]))
    py = _erf_strip(np.arange(ny + 1) * scale, cy, math.sqrt(c[1, 1]))
    want = flux * np.outer(py, px)  # [y, x]
    got = np.asarray(
        gaussian_image(jnp.array([e1, 0.0]), size, flux, shape=shape,
                       center=None if center is None else jnp.array(center),
                       psf_sigma=psf, pixel_scale=scale)
    )
    assert np.max(np.abs(got - want)) <= 1e-13 * want.max()


# --------------------------------------------------------------------------------------
# 3. Quadrature convergence
# --------------------------------------------------------------------------------------


def _quad_cases(n, seed, size_range=(0.5, 3.0)):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        e = rand_e(rng)
        if i % 4 == 0:  # a quarter at the edge |e| = 0.95
            e = 0.95 * e / np.linalg.norm(e)
        size = rng.uniform(*size_range)
        psf = None if i % 2 else 0.7
        center = np.array([6.0, 6.0]) + rng.uniform(-1, 1, 2)
        out.append((e, size, psf, center))
    # Hardest deterministic cases: e along +-e2 (sharpest diagonal erf step) at the smallest size.
    for e in [(0.0, 0.95), (0.0, -0.95), (_E95, _E95), (0.95, 0.0)]:
        for c in [(6.0, 6.0), (6.31, 5.77)]:
            out.append((np.array(e), 0.5, None, np.array(c)))
    return out


@functools.lru_cache(maxsize=None)
def _batched_12(q, psf):
    return jax.jit(jax.vmap(
        lambda e, s, c: gaussian_image(e, s, 1.0, shape=(12, 12), center=c, psf_sigma=psf, quad_order=q)
    ))


def test_quad_order_for_converged_against_4x_nodes():
    """quad_order_for's promise: <= 1e-10 of the peak pixel on |e| <= 0.95, size >= 0.5 px."""
    cases = _quad_cases(300, seed=7)
    qs = np.array([quad_order_for(e, s, psf_sigma=p) for e, s, p, _ in cases])
    assert np.all((qs >= 1) & (qs <= MAX_QUAD_ORDER))
    q_ref = 4 * int(qs.max())  # >= 4x every case's own node count
    worst = 0.0
    for psf in (None, 0.7):
        idx = np.array([k for k, c in enumerate(cases) if c[2] == psf])
        es = jnp.asarray(np.array([cases[k][0] for k in idx]))
        ss = jnp.asarray(np.array([cases[k][1] for k in idx]))
        cs = jnp.asarray(np.array([cases[k][3] for k in idx]))
        ref = np.asarray(_batched_12(q_ref, psf)(es, ss, cs))
        for q in np.unique(qs[idx]):  # one compiled vmap per node count
            sel = qs[idx] == q
            a = np.asarray(_batched_12(int(q), psf)(es[sel], ss[sel], cs[sel]))
            b = ref[sel]
            worst = max(worst, float(np.max(np.max(np.abs(a - b), axis=(1, 2)) / np.max(b, axis=(1, 2)))))
    assert worst <= 1e-10
    # Eagerly, gaussian_image's default really is quad_order_for's choice.
    for e, size, psf, center in cases[-2:] + cases[:1]:
        q = quad_order_for(e, size, psf_sigma=psf)
        kw = dict(shape=(12, 12), center=center, psf_sigma=psf)
        np.testing.assert_array_equal(np.asarray(gaussian_image(e, size, 1.0, **kw)),
                                      np.asarray(gaussian_image(e, size, 1.0, quad_order=q, **kw)))


def test_quad_order_for_is_needed():
    """The test above can fail: too few nodes on the hardest case are visibly wrong."""
    e, c = np.array([0.0, 0.95]), np.array([6.31, 5.77])
    a = np.asarray(gaussian_image(e, 0.5, 1.0, shape=(12, 12), center=c, quad_order=4))
    b = np.asarray(gaussian_image(e, 0.5, 1.0, shape=(12, 12), center=c, quad_order=64))
    assert np.max(np.abs(a - b)) > 1e-6 * b.max()
    assert quad_order_for(e, 0.5) > quad_order_for(e, 2.0)
    # Batches: the worst galaxy decides.
    es = np.array([[0.0, 0.0], [0.0, 0.95]])
    assert quad_order_for(es, np.array([2.0, 0.5])) == quad_order_for(es[1], 0.5)


def test_quad_order_for_cov_refuses_a_degenerate_covariance():
    """A covariance with no width (zero, singular, NaN, wrong shape) is a typed error naming
    ``cov``, not a ZeroDivisionError; a batch is judged by its worst member."""
    from numpyro_shapes.errors import ShapesShapeError, ShapesValueError
    from numpyro_shapes.render import quad_order_for_cov

    assert quad_order_for_cov(np.eye(2)) == quad_order_for_cov(np.stack([np.eye(2), 4 * np.eye(2)]))
    # symmetric to rounding is symmetric (covariances from matrix products)
    assert quad_order_for_cov(np.array([[0.71, -0.03], [-0.03 * (1 + 2e-16), 0.58]])) == quad_order_for_cov(np.array([[0.71, -0.03], [-0.03, 0.58]]))
    for bad in (np.zeros((2, 2)), np.ones((2, 2)), np.array([[1.0, 0.2], [0.0, 1.0]]), np.stack([np.eye(2), -np.eye(2)])):
        with pytest.raises(ShapesValueError, match="cov must be symmetric positive definite"):
            quad_order_for_cov(bad)
    with pytest.raises(ShapesValueError, match="cov must be finite"):
        quad_order_for_cov(np.array([[1.0, 0.0], [0.0, np.nan]]))
    with pytest.raises(ShapesShapeError, match=r"cov must have shape \(\.\.\., 2, 2\)"):
        quad_order_for_cov(np.eye(3))
    with pytest.raises(ShapesValueError, match="pixel_scale"):
        quad_order_for_cov(np.eye(2), pixel_scale=0.0)


def test_default_quad_order_claim():
    """DEFAULT_QUAD_ORDER's comment: 16 nodes suffice for r = 1.2 px at any |e| <= 0.95 (1e-10
    of the peak).  Checked also on the wider range r in [1, 3] px, with and without PSF; the
    default is what gaussian_image uses under vmap/jit (the arguments are tracers)."""
    assert DEFAULT_QUAD_ORDER == 16
    cases = _quad_cases(200, seed=8, size_range=(1.0, 3.0))[:200]
    rng = np.random.default_rng(9)
    for e0 in [(0.0, 0.95), (0.0, -0.95), (_E95, _E95), (0.95, 0.0)]:
        for _ in range(5):
            cases.append((np.array(e0), 1.2, None, np.array([6.0, 6.0]) + rng.uniform(-1, 1, 2)))
    for psf in (None, 0.7):
        sub = [c for c in cases if c[2] == psf]
        es = jnp.asarray(np.array([c[0] for c in sub]))
        sizes = jnp.asarray(np.array([c[1] for c in sub]))
        cs = jnp.asarray(np.array([c[3] for c in sub]))

        def draw(q, psf=psf):
            return jax.jit(jax.vmap(
                lambda e, s, c: gaussian_image(e, s, 1.0, shape=(12, 12), center=c, psf_sigma=psf, quad_order=q)
            ))

        default = jax.jit(jax.vmap(
            lambda e, s, c: gaussian_image(e, s, 1.0, shape=(12, 12), center=c, psf_sigma=psf)
        ))
        a = np.asarray(default(es, sizes, cs))
        np.testing.assert_array_equal(a, np.asarray(draw(DEFAULT_QUAD_ORDER)(es, sizes, cs)))
        b = np.asarray(draw(64)(es, sizes, cs))
        err = np.max(np.abs(a - b), axis=(1, 2)) / np.max(b, axis=(1, 2))
        assert err.max() <= 1e-10


# --------------------------------------------------------------------------------------
# 4. Flux conservation, peak <-> flux
# --------------------------------------------------------------------------------------


def test_flux_conservation_big_stamp():
    rng = np.random.default_rng(21)
    for i in range(12):
        e = rand_e(rng) if i else np.array([0.0, 0.95])
        size = rng.uniform(0.5, 2.5)
        psf = None if i % 2 else 0.7
        scale = 1.0 if i % 3 else 0.5
        flux = rng.uniform(0.1, 10.0)
        n = 48 if scale == 1.0 else 96
        center = np.array([0.5 * n * scale, 0.5 * n * scale]) + rng.uniform(-1, 1, 2)
        img = gaussian_image(e, size, flux, shape=(n, n), center=center, psf_sigma=psf, pixel_scale=scale)
        assert abs(float(jnp.sum(img)) - flux) <= 1e-12 * abs(flux)


def test_flux_peak_round_trip():
    rng = np.random.default_rng(22)
    es = np.array([rand_e(rng) for _ in range(50)])
    sizes = rng.uniform(0.3, 4.0, 50)
    peaks = rng.uniform(0.1, 10.0, 50)
    s_t = np.asarray(flux_from_peak(es, sizes, peaks))
    det_q = np.array([np.linalg.det(total_cov(e, s)) for e, s in zip(es, sizes)])
    np.testing.assert_allclose(s_t, 2 * np.pi * np.sqrt(det_q) * peaks, rtol=1e-14)
    np.testing.assert_allclose(np.asarray(peak_from_flux(es, sizes, s_t)), peaks, rtol=1e-14)
    assert float(flux_from_peak(jnp.array([0.0, 0.0]), 1.2)) == pytest.approx(np.pi * 1.44, rel=1e-15)
    # I0 really is the peak surface brightness (no PSF), and sqrt(det) matches covariance().
    for e, s, p in zip(es[:5], sizes[:5], peaks[:5]):
        sb = surface_brightness(jnp.array(0.3), jnp.array(-0.2), e, s, float(flux_from_peak(e, s, p)),
                                center=(0.3, -0.2))
        assert float(sb) == pytest.approx(p, rel=1e-13)
        np.testing.assert_allclose(np.asarray(covariance(e, s)), total_cov(e, s), rtol=1e-15)


# --------------------------------------------------------------------------------------
# 5. Continuum limit
# --------------------------------------------------------------------------------------

PARAMS = ("e1", "e2", "size", "flux", "cx", "cy")


def _split(th):
    return th[:2], th[2], th[3], th[4:6]


def _jcov(e, size, psf):
    h = 0.5 * size**2
    p2 = 0.0 if psf is None else psf**2
    return jnp.array([[h * (1 + e[0]) + p2, h * e[1]], [h * e[1], h * (1 - e[0]) + p2]])


def overlap(th1, th2, psf=None):
    """Closed form F = ∫ I(x; θ') I(x; θ'') d²x = S'S'' N(c'; c'', C'+C'')."""
    e1, s1, f1, c1 = _split(th1)
    e2, s2, f2, c2 = _split(th2)
    c = _jcov(e1, s1, psf) + _jcov(e2, s2, psf)
    det = c[0, 0] * c[1, 1] - c[0, 1] ** 2
    d = c1 - c2
    chi2 = (c[1, 1] * d[0] ** 2 - 2 * c[0, 1] * d[0] * d[1] + c[0, 0] * d[1] ** 2) / det
    return f1 * f2 * jnp.exp(-0.5 * chi2) / (2 * jnp.pi * jnp.sqrt(det))


def _mu(th, psf=None, scale=1.0, order=16):
    e, s, f, c = _split(th)
    return gaussian_continuum(e, s, f, center=c, psf_sigma=psf, pixel_scale=scale, order=order)


CONT_CASES = [
    (np.array([0.3, -0.2, 1.2, 2.0, 0.1, -0.3]), None, 1.0),
    (np.array([0.0, 0.9, 0.8, 1.0, 0.0, 0.0]), 0.7, 1.0),
    (np.array([-0.6, 0.5, 2.0, 3.5, 1.5, 2.5]), 0.7, 0.5),
]


@pytest.mark.parametrize("th,psf,scale", CONT_CASES)
def test_continuum_norm(th, psf, scale):
    e, s, f, c = _split(th)
    mu = np.asarray(_mu(jnp.asarray(th), psf, scale))
    det_c = np.linalg.det(total_cov(e, s, psf))
    assert np.sum(mu**2) == pytest.approx(scale**2 * f**2 / (4 * np.pi * np.sqrt(det_c)), rel=1e-13)
    # The nodes integrate the profile's square exactly, whatever the (concrete) centre.
    nodes = continuum_nodes(e, s, center=c, psf_sigma=psf)
    assert nodes.x.shape == nodes.y.shape == nodes.log_weight.shape == (16 * 16,)


@pytest.mark.parametrize("case", range(len(CONT_CASES)))
def test_continuum_fisher_and_higher_orders(case):
    """sum_k ∂mu ∂mu (and higher) = a^2 × mixed derivatives of the closed-form overlap F."""
    th, psf, scale = CONT_CASES[case]
    th = jnp.asarray(th)
    mu = lambda t: _mu(t, psf, scale)  # noqa: E731
    f = lambda t1, t2: overlap(t1, t2, psf)  # noqa: E731
    a2 = scale**2

    def check(got, want):
        got, want = np.asarray(got), np.asarray(want)
        assert np.max(np.abs(got - want)) <= 1e-10 * np.max(np.abs(want))

    # Fisher-like matrix over (e1, e2, size, flux, cx, cy): ∫ ∂_i I ∂_j I.
    j = jax.jit(jax.jacfwd(mu))(th)  # (k, p)
    d11 = jax.jit(jax.jacfwd(jax.jacrev(f, 0), 1))(th, th)
    check(j.T @ j, a2 * d11)
    assert np.all(np.linalg.eigvalsh(np.asarray(d11)) > 0)  # oracle sanity: SPD
    # Third and fourth order along random directions v, w (full tensors compile slowly):
    # ∫ ∂²_v I ∂_w I and ∫ ∂²_v I ∂²_w I from d/ds, d/dt of F(θ + s v, θ + t w).
    def dn(g, n):
        for _ in range(n):
            g = jax.jacfwd(g)
        return g

    @jax.jit
    def pair(v, w):
        mu2v = dn(lambda s: mu(th + s * v), 2)(0.0)
        mu1w = dn(lambda t: mu(th + t * w), 1)(0.0)
        mu2w = dn(lambda t: mu(th + t * w), 2)(0.0)
        f21 = dn(lambda s: dn(lambda t: f(th + s * v, th + t * w), 1)(0.0), 2)(0.0)
        f22 = dn(lambda s: dn(lambda t: f(th + s * v, th + t * w), 2)(0.0), 2)(0.0)
        return jnp.array([mu2v @ mu1w, mu2v @ mu2w]), a2 * jnp.array([f21, f22])

    rng = np.random.default_rng(50 + case)
    for _ in range(4):
        v, w = (jnp.asarray(x / np.linalg.norm(x)) for x in rng.normal(size=(2, 6)))
        got, want = pair(v, w)
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-10)


def _own_sb(x, y, th, psf=None):
    """I(x, y; θ) = S N((x, y); c, C), written out here."""
    e, s, f, c = _split(th)
    cov = _jcov(e, s, psf)
    det = cov[0, 0] * cov[1, 1] - cov[0, 1] ** 2
    dx, dy = x - c[0], y - c[1]
    chi2 = (cov[1, 1] * dx**2 - 2 * cov[0, 1] * dx * dy + cov[0, 0] * dy**2) / det
    return f * jnp.exp(-0.5 * chi2) / (2 * jnp.pi * jnp.sqrt(det))


def test_continuum_order_claim_fourth_derivatives():
    """continuum_nodes: order >= 9 integrates products of two 4th derivatives exactly.

    Oracle: the trapezoid rule on a fine uniform grid (exponentially convergent for a smooth,
    rapidly decaying integrand: its error ~exp(-2π² σ²/dx²) with σ ~ 0.4 the integrand's
    narrowest width, so dx = 0.1 over ±10 px is converged far below 1e-10)."""
    th = jnp.array([0.4, -0.3, 1.1, 1.5, 0.2, -0.1])
    v = jnp.array([0.5, -0.4, 0.3, 0.2, 0.6, -0.3])
    dx = 0.1
    g = jnp.arange(-10.0, 10.0 + dx / 2, dx)
    xx, yy = jnp.meshgrid(g, g, indexing="ij")
    # d^4/dt^4 by Taylor mode (jet: much cheaper to compile than 4 nested jacfwd).
    def d4_sq_sum(g):
        return jax.jit(lambda: jnp.sum(jet(g, (0.0,), ((1.0, 0.0, 0.0, 0.0),))[1][3] ** 2))()

    want = float(d4_sq_sum(lambda t: _own_sb(xx, yy, th + t * v))) * dx**2

    def got(order):
        return float(d4_sq_sum(lambda t: _mu(th + t * v, None, 1.0, order)))

    assert got(9) == pytest.approx(want, rel=1e-10)
    assert abs(got(5) - want) > 1e-6 * abs(want)  # too few nodes is visibly wrong


def test_pixel_image_approaches_continuum():
    """sum_i ∂P_i ∂P_i * a^2/h^2 -> sum_k ∂mu_k ∂mu_k as the pixel size h -> 0.

    P_i = h^2 [I + (h^2/24) ∇²I + O(h^4)], so the error is O(h^2) and one Richardson step
    (4 F(h/2) - F(h))/3 leaves O(h^4).  Entries are compared normalised by sqrt(M_ii M_jj)."""
    th = jnp.array([0.3, 0.2, 1.2, 1.5, 8.1, 7.9])  # centre in physical units, 16x16 field
    psf, a = 0.7, 1.0
    jm = jax.jacfwd(lambda t: _mu(t, psf, a))(th)
    mu_fish = np.asarray(jm.T @ jm)
    norm = np.sqrt(np.outer(np.diag(mu_fish), np.diag(mu_fish)))
    fish = []
    for h in (0.2, 0.1, 0.05):
        n = int(round(16.0 / h))

        def img(t, h=h, n=n):
            e, s, f, c = _split(t)
            return gaussian_image(e, s, f, shape=(n, n), center=c, psf_sigma=psf, pixel_scale=h,
                                  quad_order=8).ravel()

        jp = jax.jit(jax.jacfwd(img))(th)
        fish.append(np.asarray(jp.T @ jp) * a**2 / h**2)
    errs = [np.max(np.abs(m - mu_fish) / norm) for m in fish]
    assert errs[-1] < 1e-3  # measured 5.7e-4 at h = 0.05
    for r in (errs[0] / errs[1], errs[1] / errs[2]):
        assert 3.8 < r < 4.2  # second-order convergence
    rich = [np.max(np.abs((4 * fish[i + 1] - fish[i]) / 3 - mu_fish) / norm) for i in range(2)]
    assert rich[-1] < 2e-6  # measured 7.4e-7
    assert 12.0 < rich[0] / rich[1] < 20.0  # fourth order after one Richardson step


# 6. Derivatives to 4th order vs finite differences
# --------------------------------------------------------------------------------------

_W = jnp.asarray(np.random.default_rng(31).normal(size=(10, 10)))
_TH0 = jnp.array([0.3, -0.2, 1.2])


def _functional(th, psf=0.7):
    # quad_order fixed: quad_order_for's choice would change (discontinuously, ~1e-13) with θ
    # and spoil 4th finite differences.
    img = gaussian_image(th[:2], th[2], 1.7, shape=(10, 10), center=jnp.array([5.2, 4.9]),
                         psf_sigma=psf, quad_order=24)
    return jnp.sum(_W * img)


def _directions(n, seed):
    rng = np.random.default_rng(seed)
    vs = [np.eye(3)[i] for i in range(3)]
    vs += [v / np.linalg.norm(v) for v in rng.normal(size=(n, 3))]
    return vs


@pytest.mark.parametrize("psf", [None, 0.7])
def test_fourth_derivatives_vs_finite_differences(psf):
    f = jax.jit(lambda t: _functional(t, psf))
    if psf is not None:
        # The full (3,3,3,3) tensor by jacfwd nested 4 times (compile-heavy: one PSF case).
        d4 = np.asarray(jax.jit(jax.jacfwd(jax.jacfwd(jax.jacfwd(jax.jacfwd(f)))))(_TH0))
        for perm in [(1, 0, 2, 3), (0, 2, 1, 3), (3, 1, 2, 0)]:
            np.testing.assert_allclose(d4, np.transpose(d4, perm), rtol=0, atol=1e-12 * np.abs(d4).max())
        d4v = lambda v: np.einsum("ijkl,i,j,k,l", d4, v, v, v, v)  # noqa: E731
        scale = np.abs(d4).max()
    else:
        # Directional 4th derivatives d^4/dt^4 f(θ + t v) (nested jacfwd of a scalar function:
        # one tangent per level, cheaper to compile than the full tensor above).
        def d4_one(v):
            g = lambda t: f(_TH0 + t * v)  # noqa: E731
            return jax.jacfwd(jax.jacfwd(jax.jacfwd(jax.jacfwd(g))))(0.0)

        d4_dir = jax.jit(d4_one)
        d4v = lambda v: float(d4_dir(jnp.asarray(v)))  # noqa: E731
        scale = max(abs(d4v(v)) for v in np.eye(3))
    # 9-point central stencil, O(h^6) truncation. With h = 0.02 the measured error is ~2e-8 of
    # max|d4| (it drops by ~2^6 from h = 0.04: truncation-dominated) and roundoff is
    # ~35 * 1e-16 * |f| / h^4 ~ 2e-8 |f|; the tolerance 2e-7 * max|d4| covers both with margin.
    offs = np.arange(-4, 5)
    w4 = fd_weights(offs, 4)
    hstep = 0.02
    for v in _directions(8, seed=32):
        ad = d4v(v)
        fd = sum(wk * float(f(_TH0 + ok * hstep * v)) for wk, ok in zip(w4, offs)) / hstep**4
        assert abs(fd - ad) <= 2e-7 * scale, (v, fd, ad)
    if psf is not None:
        # A mixed component ∂e1² ∂size² by a 2-D product stencil (7-point 2nd derivatives,
        # O(h^6) per axis; h = 0.01: roundoff ~(w^2 sum/h^4) 1e-16 |f| ~ 1e-7 of max|d4|).
        w2 = fd_weights(np.arange(-3, 4), 2)
        h2 = 0.01
        e1, sz = np.eye(3)[0], np.eye(3)[2]
        fd = sum(wi * wj * float(f(_TH0 + (i * e1 + j * sz) * h2))
                 for wi, i in zip(w2, range(-3, 4)) for wj, j in zip(w2, range(-3, 4))) / h2**4
        assert abs(fd - d4[0, 0, 2, 2]) <= 1e-6 * scale


@pytest.mark.parametrize("psf", [None, 0.7])
def test_first_second_derivatives_vs_finite_differences(psf):
    f = jax.jit(lambda t: _functional(t, psf))
    g = np.asarray(jax.jit(jax.grad(lambda t: _functional(t, psf)))(_TH0))
    hess = np.asarray(jax.jit(jax.hessian(lambda t: _functional(t, psf)))(_TH0))
    offs = np.arange(-4, 5)
    w1, w2 = fd_weights(offs, 1), fd_weights(offs, 2)
    hstep = 0.01  # 8th-order stencils: truncation ~h^8, roundoff ~1e-14 (1st), ~1e-12 (2nd)
    for v in _directions(6, seed=33):
        vals = np.array([float(f(_TH0 + ok * hstep * v)) for ok in offs])
        fd1 = (w1 @ vals) / hstep
        fd2 = (w2 @ vals) / hstep**2
        assert abs(fd1 - g @ v) <= 1e-8 * np.abs(g).max()
        assert abs(fd2 - v @ hess @ v) <= 1e-8 * np.abs(hess).max()


def _reference_square(cov, center, n, order):
    """The renderer's formula written plainly (``erf`` differences, no custom derivative rule):
    its derivatives are JAX's own autodiff of the same expression."""
    cxx, cyy, cxy = cov[0, 0], cov[1, 1], cov[0, 1]
    swap = cxx > cyy
    cqq = jnp.where(swap, cxx, cyy)
    cq, ca = jnp.where(swap, center[0], center[1]), jnp.where(swap, center[1], center[0])
    s = jnp.sqrt((cxx * cyy - cxy**2) / cqq)
    t, w = np.polynomial.legendre.leggauss(order)
    t, w = 0.5 * (t + 1.0), 0.5 * w
    q = jnp.arange(n)[:, None] + t[None, :]
    dens = jnp.exp(-0.5 * (q - cq) ** 2 / cqq) / jnp.sqrt(2.0 * jnp.pi * cqq)
    m = ca + cxy / cqq * (q - cq)
    cdf = 0.5 * jax.scipy.special.erf((jnp.arange(n + 1) - m[..., None]) / (s * math.sqrt(2.0)))
    p = jnp.einsum("jk,k,jki->ji", dens, w, cdf[..., 1:] - cdf[..., :-1])
    return jnp.where(swap, p.T, p)


def _rule_image(which: str, th):
    from numpyro_shapes import render

    fn = render._render_square if which == "rule" else _reference_square
    return 1.7 * fn(covariance(th[:2], th[2], 0.6), th[3:5], 10, 12)


_DERIVATIVES = {"value": lambda f: f, "jacfwd": jax.jacfwd, "jacfwd^2": lambda f: jax.jacfwd(jax.jacfwd(f)),
                "jacrev": jax.jacrev, "hessian": jax.hessian, "vmap": lambda f: jax.vmap(jax.jacfwd(jax.jacfwd(f)))}


@functools.cache
def _rule_program(which: str, name: str):
    """One jitted program per (renderer, derivative), shared by both parameter sets (same worker)."""
    return jax.jit(_DERIVATIVES[name](functools.partial(_rule_image, which)))


@functools.cache
def _directional_program(which: str, k: int):
    """The k-th derivative along a unit direction ``v`` at ``th`` (both arguments: one program)."""

    def nth(th, v):
        g = lambda t: _rule_image(which, th + t * v)  # noqa: E731
        for _ in range(k):
            g = jax.jacfwd(g)
        return g(0.0)

    return jax.jit(nth)


@pytest.mark.xdist_group("render_rule")  # one worker: the second parameter set reuses the programs
@pytest.mark.parametrize("e", [(0.3, -0.2), (-0.55, 0.7)])  # quadrature along x / along y
def test_derivative_rule_equals_autodiff_of_the_formula(e):
    """The renderer's own JVP rule (``_cdf_sums``) gives JAX's autodiff of the plain formula:
    values, full first and second derivatives in (e, size, centroid) forward and reverse,
    directional third and fourth derivatives, and under vmap."""
    th = jnp.array([*e, 1.3, 5.2, 4.7])

    def close(a, b, what):
        a, b = np.asarray(a), np.asarray(b)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-13 * np.abs(b).max(), err_msg=what)

    for name in ("value", "jacfwd", "jacfwd^2", "jacrev", "hessian"):
        close(_rule_program("rule", name)(th), _rule_program("plain", name)(th), name)
    for v in np.random.default_rng(4).normal(size=(2, 5)):
        v = jnp.asarray(v / np.linalg.norm(v))
        for k in (3, 4):
            close(_directional_program("rule", k)(th, v), _directional_program("plain", k)(th, v), f"order {k}")
    batch = th + jnp.asarray(np.random.default_rng(5).uniform(-0.05, 0.05, (6, 5)))
    close(_rule_program("rule", "vmap")(batch), _rule_program("plain", "vmap")(batch), "vmap")



@pytest.mark.parametrize("e", [(0.3, -0.2), (-0.55, 0.7)])  # quadrature along x / along y
def test_heat_equation_holds_for_the_quadrature_and_both_routes_agree(e):
    """The heat equation dP/dC_ij = 1/2 d2P/dc_i dc_j holds for the rendered (quadrature)
    pixels to rounding, not only for the exact integral (the nodes are fixed); the renderer's
    two routes for second and higher derivatives (node sums with a fixed centroid, heat
    equation with a free one) both equal autodiff of the plain formula, to third order."""
    from numpyro_shapes import render

    cov0 = covariance(jnp.asarray(e), 1.3, 0.6)
    c0 = jnp.array([5.2, 4.7])

    def plain(x):
        cov = jnp.stack([jnp.stack([x[0], x[2]]), jnp.stack([x[2], x[1]])])
        return _reference_square(cov, x[3:], 10, 12)

    x0 = jnp.array([cov0[0, 0], cov0[1, 1], cov0[0, 1], *c0])
    jac = jax.jit(jax.jacfwd(plain))(x0)  # (10, 10, 5)
    hc = jax.jit(jax.jacfwd(jax.jacfwd(lambda c: plain(jnp.concatenate([x0[:3], c])))))(c0)  # (10, 10, 2, 2)
    scale = np.abs(np.asarray(jac)).max()
    for i, d2 in ((0, 0.5 * hc[..., 0, 0]), (1, 0.5 * hc[..., 1, 1]), (2, hc[..., 0, 1])):
        np.testing.assert_allclose(jac[..., i], d2, rtol=0, atol=1e-13 * scale)

    def image(fn, th, free_centre):
        cov = covariance(th[:2], th[2], 0.6)
        return fn(cov, th[3:5] if free_centre else c0, 10, 12)

    th = jnp.array([*e, 1.3, *c0])
    for free_centre in (True, False):
        new = functools.partial(image, render._render_square, free_centre=free_centre)
        ref = functools.partial(image, _reference_square, free_centre=free_centre)
        v = jnp.asarray([0.6, -0.3, 0.2, 0.5, 0.4])

        def third(f):  # directional third derivative along v
            g = lambda t: f(th + t * v)  # noqa: E731
            return lambda _: jax.jacfwd(jax.jacfwd(jax.jacfwd(g)))(0.0)

        for name, d in (("jacfwd", jax.jacfwd), ("jacfwd^2", lambda f: jax.jacfwd(jax.jacfwd(f))), ("third", third)):
            a, b = np.asarray(jax.jit(d(new))(th)), np.asarray(jax.jit(d(ref))(th))
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-13 * np.abs(b).max(), err_msg=f"{name}, free centre {free_centre}")

def test_normal_cdf_from_one_exp_is_exact_to_rounding():
    """The renderer's Phi (a rational function times the exp it shares with phi) against
    scipy's ndtr on a dense grid over the whole line: absolute error <= 6e-16 (ours is 4e-16
    against mpmath, ndtr's 2e-16; a few ulp of 1: the pixel integrals are differences of such
    values, so this is their accuracy in units of the flux); phi is the plain formula; the
    tails go to 0 and 1 exactly."""
    from scipy.special import ndtr

    from numpyro_shapes import render

    u = np.concatenate([np.linspace(-40.0, 40.0, 800_001), [-np.inf, np.inf, 0.0, -1e-300, 1e-300]])
    phi, cdf = jax.jit(render._pdf_and_cdf)(jnp.asarray(u))
    phi, cdf = np.asarray(phi), np.asarray(cdf)
    assert np.max(np.abs(cdf - ndtr(u))) <= 6e-16
    np.testing.assert_array_equal(cdf[-5:-3], [0.0, 1.0])
    np.testing.assert_allclose(phi[:-5], np.exp(-0.5 * u[:-5] ** 2) / np.sqrt(2 * np.pi), rtol=1e-15, atol=1e-300)
    # monotone to rounding (a rational fit could wiggle): no decrease beyond 2 ulp of 1
    assert np.min(np.diff(cdf[:-5])) >= -4.5e-16
    # NaN in, NaN out (an invalid galaxy must not render finite)
    assert np.all(np.isnan(np.asarray(render._pdf_and_cdf(jnp.array([np.nan]))[1])))


def test_compute_dtype_float32_is_a_cheap_approximation():
    """compute_dtype="float32": within 1e-6 of the float64 image (relative to its peak), and
    the result keeps the arguments' type; a non-floating type is a typed error."""
    e, size, flux = jnp.array([0.3, -0.2]), 1.2, 10.0
    ref = gaussian_image(e, size, flux, quad_order=12)
    low = gaussian_image(e, size, flux, quad_order=12, compute_dtype="float32")
    assert low.dtype == ref.dtype == jnp.float64
    err = float(jnp.max(jnp.abs(low - ref)) / jnp.max(ref))
    assert 0 < err < 1e-6
    with pytest.raises(ShapesValueError, match="compute_dtype"):
        gaussian_image(e, size, flux, compute_dtype="int32")


# --------------------------------------------------------------------------------------
# 7. jit and vmap
# --------------------------------------------------------------------------------------

JIT_STATIC = ("shape", "quad_order", "pixel_scale")


def _batch(n=8, seed=41):
    rng = np.random.default_rng(seed)
    es = np.array([rand_e(rng) for _ in range(n)])
    sizes = rng.uniform(0.8, 2.0, n)
    fluxes = rng.uniform(0.5, 4.0, n)
    centers = np.array([4.5, 5.5]) + rng.uniform(-1, 1, (n, 2))
    return es, sizes, fluxes, centers


@pytest.mark.parametrize("psf", [None, 0.7])
def test_jit_equals_eager(psf):
    jf = jax.jit(gaussian_image, static_argnames=JIT_STATIC)
    for e, s, fl, c in zip(*_batch()):
        a = jf(jnp.asarray(e), s, fl, shape=(9, 11), center=jnp.asarray(c), psf_sigma=psf, quad_order=20)
        b = gaussian_image(e, s, fl, shape=(9, 11), center=c, psf_sigma=psf, quad_order=20)
        assert a.shape == (9, 11)
        assert np.max(np.abs(np.asarray(a) - np.asarray(b))) <= 1e-14 * float(np.max(b))
        # Traced psf_sigma works too.
        if psf is not None:
            jp = jax.jit(lambda e, p: gaussian_image(e, s, fl, shape=(9, 11), center=c, psf_sigma=p, quad_order=20))
            np.testing.assert_allclose(np.asarray(jp(jnp.asarray(e), psf)), np.asarray(b), rtol=0,
                                       atol=1e-14 * float(np.max(b)))


@pytest.mark.parametrize("psf", [None, 0.7])
def test_vmap_equals_loop(psf):
    es, sizes, fluxes, centers = _batch()

    def one(e, s, fl, c, q=None):
        return gaussian_image(e, s, fl, shape=(9, 11), center=c, psf_sigma=psf, pixel_scale=1.0, quad_order=q)

    batched = jax.jit(jax.vmap(lambda e, s, fl, c: one(e, s, fl, c, 20)))(es, sizes, fluxes, centers)
    loop = np.stack([np.asarray(one(*args, 20)) for args in zip(es, sizes, fluxes, centers)])
    assert batched.shape == (8, 9, 11)
    assert np.max(np.abs(np.asarray(batched) - loop)) <= 1e-14 * loop.max()
    # With no quad_order, vmap uses DEFAULT_QUAD_ORDER and the loop quad_order_for: both converged.
    batched_d = np.asarray(jax.vmap(one)(es, sizes, fluxes, centers))
    loop_d = np.stack([np.asarray(one(*args)) for args in zip(es, sizes, fluxes, centers)])
    assert np.max(np.abs(batched_d - loop_d)) <= 1e-10 * loop_d.max()


INVALID_UNDER_JIT = {
    "|e|>1": dict(e=[1.2, 0.0]),
    "|e|=1": dict(e=[1.0, 0.0]),
    "|e|=1 off-grid centre": dict(e=[0.0, 1.0], center=[5.3, 5.2]),
    "size=0": dict(size=0.0),
    "size<0": dict(size=-1.2),
    "size=inf": dict(size=np.inf),
    "psf<0": dict(psf_sigma=-0.7),
    "nan e": dict(e=[np.nan, 0.0]),
    "nan flux": dict(flux=np.nan),
    "nan size": dict(size=np.nan),
    "nan centre": dict(center=[np.nan, 5.0]),
}


@pytest.mark.parametrize("name", list(INVALID_UNDER_JIT))
def test_jit_invalid_input_gives_nan_not_exception(name):
    """gaussian_image's docstring: under jit an invalid galaxy gives NaN pixels (no raise)."""
    kw = dict(e=[0.2, 0.1], size=1.2, flux=1.0, center=None, psf_sigma=None)
    kw.update(INVALID_UNDER_JIT[name])
    jf = jax.jit(gaussian_image, static_argnames=JIT_STATIC)
    img = jf(jnp.asarray(kw["e"], float), jnp.asarray(kw["size"], float), jnp.asarray(kw["flux"], float),
             shape=(10, 10), center=None if kw["center"] is None else jnp.asarray(kw["center"], float),
             psf_sigma=None if kw["psf_sigma"] is None else jnp.asarray(kw["psf_sigma"]))
    assert img.shape == (10, 10)
    assert np.all(np.isnan(np.asarray(img)))
    # ... and the same galaxy raises eagerly.
    with pytest.raises(ShapesValueError):
        gaussian_image(np.asarray(kw["e"], float), kw["size"], kw["flux"], shape=(10, 10),
                       center=None if kw["center"] is None else np.asarray(kw["center"], float),
                       psf_sigma=kw["psf_sigma"])


def test_valid_galaxy_under_jit_is_finite_with_finite_derivatives():
    f = jax.jit(lambda t: _functional(t))
    g = jax.jit(jax.grad(lambda t: _functional(t)))
    assert np.isfinite(float(f(_TH0)))
    assert np.all(np.isfinite(np.asarray(g(_TH0))))
    # also close to the unit-disk edge, at the smallest size
    assert np.all(np.isfinite(np.asarray(g(jnp.array([0.0, 0.95, 0.5])))))


# --------------------------------------------------------------------------------------
# 8. Typed errors
# --------------------------------------------------------------------------------------

GOOD = dict(e=np.array([0.2, 0.1]), size=1.2, flux=1.0)


def _call(**over):
    kw = dict(GOOD, shape=(10, 10))
    kw.update(over)
    e, size, flux = kw.pop("e"), kw.pop("size"), kw.pop("flux")
    return gaussian_image(e, size, flux, **kw)


def test_good_call_does_not_raise():
    assert _call().shape == (10, 10)


@pytest.mark.parametrize("e", [(1.0, 0.0), (0.0, -1.0), (0.8, 0.8), (3.0, 0.0)])
def test_ellipticity_outside_unit_disk(e):
    with pytest.raises(ShapesValueError, match=r"\|e\| < 1") as info:
        _call(e=np.array(e))
    assert not isinstance(info.value, ShapesShapeError)
    assert str(info.value).startswith("e ")


@pytest.mark.parametrize(
    "over,exc,names",
    [
        (dict(size=0.0), ShapesValueError, ["size", "> 0"]),
        (dict(size=-1.0), ShapesValueError, ["size", "> 0"]),
        (dict(size=np.nan), ShapesValueError, ["size"]),
        (dict(psf_sigma=0.0), ShapesValueError, ["psf_sigma", "> 0"]),
        (dict(psf_sigma=-0.7), ShapesValueError, ["psf_sigma", "> 0"]),
        (dict(e=np.array([np.nan, 0.0])), ShapesValueError, ["e", "finite"]),
        (dict(flux=np.nan), ShapesValueError, ["flux", "finite"]),
        (dict(flux=np.inf), ShapesValueError, ["flux", "finite"]),
        (dict(shape=(10,)), ShapesShapeError, ["shape"]),
        (dict(shape=(0, 5)), ShapesShapeError, ["shape"]),
        (dict(shape=(5, -1)), ShapesShapeError, ["shape"]),
        (dict(shape=(2, 3, 4)), ShapesShapeError, ["shape"]),
        (dict(e=np.array([0.1, 0.2, 0.3])), ShapesShapeError, ["e", "2"]),
        (dict(e=np.array([[0.1, 0.2], [0.0, 0.1]])), ShapesShapeError, ["e", "(2,)"]),
        (dict(e=np.float64(0.1)), ShapesShapeError, ["e"]),
        (dict(pixel_scale=0.0), ShapesValueError, ["pixel_scale", "> 0"]),
        (dict(pixel_scale=-0.5), ShapesValueError, ["pixel_scale", "> 0"]),
        (dict(pixel_scale=np.nan), ShapesValueError, ["pixel_scale"]),
        (dict(center=np.array([np.nan, 5.0])), ShapesValueError, ["center", "finite"]),
        (dict(center=np.array([5.0, 5.0, 1.0])), ShapesShapeError, ["center"]),
        (dict(quad_order=0), ShapesValueError, ["quad_order"]),
        (dict(flux=np.nan), ShapesValueError, ["flux", "finite"]),
    ],
)
def test_typed_errors_name_the_argument(over, exc, names):
    with pytest.raises(exc) as info:
        _call(**over)
    msg = str(info.value)
    for n in names:
        assert n in msg, msg
    # Every error is also a ValueError (ShapesValueError subclasses it).
    assert isinstance(info.value, ValueError)


def test_an_eager_render_is_one_compiled_program_and_the_traced_route_agrees(caplog):
    """Called on concrete arrays, the renderers (and ``shear.lens``) run as one compiled program
    per static setting, not as a program per operation, and give what the same call traced
    inside a user's ``jit`` gives. The settings (shapes, orders) are this test's own, so the
    programs are compiled here whatever ran before in the process."""
    import logging

    from numpyro_shapes import profiles, shear

    mix = profiles.profile_mixture("exp")
    e, qo = np.array([0.3, -0.2]), 9
    calls = {
        "_gaussian_image": lambda e, s: gaussian_image(e, s, 2.0, shape=(7, 9), psf_sigma=0.9, quad_order=qo),
        "_mixture_image": lambda e, s: profiles.mixture_image(e, s, 2.0, mix, shape=(7, 9), psf=0.9, quad_order=qo),
        "_lens": lambda e, s: shear.lens(jnp.broadcast_to(e * s, (3, 7, 2)), jnp.array([0.02, -0.01])),
    }

    def compiled_by(f, *args):
        caplog.clear()
        with jax.log_compiles(), caplog.at_level(logging.WARNING, logger="jax"):
            out = f(*args)
        return out, [r.getMessage() for r in caplog.records if r.getMessage().startswith("Compiling")]

    for name, f in calls.items():
        eager, first = compiled_by(f, e, 0.5)
        assert any(m.startswith(f"Compiling jit({name})") for m in first), (name, [m[:40] for m in first])
        np.testing.assert_allclose(eager, jax.jit(f)(e, 0.5), rtol=1e-13, atol=1e-15, err_msg=name)
        again, second = compiled_by(f, np.array([0.1, 0.25]), 0.6)
        assert not second and not np.allclose(again, eager), (name, second)
