"""Tests of :mod:`numpyro_shapes.profiles` (galaxy profiles as Gaussian mixtures) and of
``galaxy_model(profile=...)``.

Oracles, none of which calls the code under test:

* GalSim ``method='real_space'`` drawing of the same sum of Gaussians, sheared by GalSim's own
  ``.shear`` (the mixture is rendered exactly: the size convention and the pixel integrals);
* GalSim's true ``Exponential`` / ``DeVaucouleurs`` / ``Sersic`` (the tables' approximation
  error, at the tolerance ``docs/realistic.md`` reports, with a margin);
* the Sérsic profile and its enclosed flux written out here from the incomplete gamma function;
* ngmix's published Hogg & Lang tables (an independent fit of the same profiles);
* the package's own Gaussian renderer for ``profile="gauss"`` (bit for bit).
"""

import jax

jax.config.update("jax_enable_x64", True)

import importlib.util
import math
import pathlib

import jax.numpy as jnp
import numpy as np
import pytest
from numpyro import handlers
from numpyro.infer.util import log_density

from numpyro_shapes import galaxy_model
from numpyro_shapes.errors import ShapesValueError
from numpyro_shapes.models import render_mean
from numpyro_shapes.profiles import (
    SERSIC_N_RANGE,
    Mixture,
    PSFMixture,
    bulge_disc_mixture,
    half_light_radius,
    half_light_radius_of_paper_gaussian,
    mixture_flux_from_peak,
    mixture_image,
    profile_mixture,
    sersic_mixture,
)
from numpyro_shapes.render import gaussian_image

scipy_special = pytest.importorskip("scipy.special")

#: max |mixture - truth| / peak of the PSF-convolved, pixelised image the tables reach
#: (benchmarks/profile_accuracy.py, docs/realistic.md), with a margin of about 1.5x.
TOLERANCE = {"exp": 4e-4, "dev": 3e-3, 2.5: 8e-4, 0.7: 1e-5}


def _galsim():
    return pytest.importorskip("galsim")


def sersic_b(n):
    return scipy_special.gammaincinv(2 * n, 0.5)


def sersic_intensity(r, n):
    """Unit flux, unit half-light radius Sérsic profile (written out here)."""
    b = sersic_b(n)
    return b ** (2 * n) / (2 * np.pi * n * math.gamma(2 * n) * np.exp(b)) * np.exp(-b * (r ** (1 / n) - 1))


def mixture_intensity(r, mix):
    a, v = np.asarray(mix.amplitudes), np.asarray(mix.variances)
    return np.sum(a / (2 * np.pi * v) * np.exp(-0.5 * np.asarray(r)[:, None] ** 2 / v), axis=1)


# --------------------------------------------------------------------------------------
# (a) the mixture is rendered exactly: GalSim real-space drawing of the same Gaussians
# --------------------------------------------------------------------------------------


def _galsim_gaussian_image(galsim, cov, flux, shape, center_offset):
    """One Gaussian of covariance ``cov`` ((x, y)), GalSim real-space pixel integral, array[y, x]."""
    tr = cov[0, 0] + cov[1, 1]
    prof = galsim.Gaussian(sigma=np.linalg.det(cov) ** 0.25, flux=flux,
                           gsparams=galsim.GSParams(realspace_relerr=1e-10, realspace_abserr=1e-13))
    prof = prof.shear(e1=(cov[0, 0] - cov[1, 1]) / tr, e2=2 * cov[0, 1] / tr)
    ny, nx = shape
    return prof.drawImage(nx=nx, ny=ny, scale=1.0, method="real_space", offset=center_offset, dtype=float).array


@pytest.mark.parametrize(
    "profile, n, e, size, psf",
    [
        ("exp", None, (0.3, -0.2), 1.7, None),
        ("dev", None, (-0.45, 0.25), 2.0, "gauss"),
        ("sersic", 2.3, (0.1, 0.6), 1.3, "mixture"),
    ],
)
def test_mixture_render_matches_galsim_sum_of_sheared_gaussians(profile, n, e, size, psf):
    galsim = _galsim()
    mix = profile_mixture(profile, n)
    shape, offset = (14, 12), (0.3, -0.2)  # GalSim's offset from true_center, pixels
    center = jnp.array([6.0 + offset[0], 7.0 + offset[1]])
    if psf is None:
        psf_arg, psf_comps = None, [(1.0, np.zeros((2, 2)))]
    elif psf == "gauss":
        psf_arg, psf_comps = 0.9, [(1.0, 0.81 * np.eye(2))]
    else:
        p1 = np.array([[0.7, 0.1], [0.1, 0.5]])
        p2 = np.array([[2.0, -0.3], [-0.3, 2.5]])
        psf_arg = PSFMixture(jnp.array([0.7, 0.3]), jnp.array([p1, p2]))
        psf_comps = [(0.7, p1), (0.3, p2)]
    got = np.asarray(mixture_image(jnp.array(e), size, 2.5, mix, shape=shape, center=center, psf=psf_arg))
    ref = np.zeros(shape)
    shear = galsim.Shear(e1=e[0], e2=e[1]).getMatrix()  # GalSim's (area-preserving) shear by the distortion
    for a, v in zip(np.asarray(mix.amplitudes), np.asarray(mix.variances)):
        gal_cov = v * size**2 * shear @ shear.T
        for b, p in psf_comps:
            if psf is None:  # no covariance arithmetic at all: GalSim's own sheared Gaussian
                prof = galsim.Gaussian(sigma=math.sqrt(v) * size, flux=2.5 * a,
                                       gsparams=galsim.GSParams(realspace_relerr=1e-10, realspace_abserr=1e-13))
                ref += prof.shear(e1=e[0], e2=e[1]).drawImage(nx=shape[1], ny=shape[0], scale=1.0, method="real_space",
                                                              offset=offset, dtype=float).array
            else:
                ref += _galsim_gaussian_image(galsim, gal_cov + p, 2.5 * a * b, shape, offset)
    assert np.max(np.abs(got - ref)) <= 1e-10 * np.max(ref)


def test_gauss_mixture_is_the_papers_gaussian_at_its_half_light_radius():
    e, r = jnp.array([0.4, -0.3]), 1.3
    s = half_light_radius_of_paper_gaussian(e, r)
    for psf in (None, 0.7):
        a = gaussian_image(e, r, 3.0, shape=(11, 13), psf_sigma=psf)
        b = mixture_image(e, s, 3.0, profile_mixture("gauss"), shape=(11, 13), psf=psf)
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-14 * float(a.max()))


# --------------------------------------------------------------------------------------
# (b) the tables against GalSim's true profiles
# --------------------------------------------------------------------------------------


def _true_profile(galsim, profile, n, hlr, gsp):
    if profile == "exp":
        return galsim.Exponential(half_light_radius=hlr, gsparams=gsp)
    if profile == "dev":
        return galsim.DeVaucouleurs(half_light_radius=hlr, gsparams=gsp)
    return galsim.Sersic(n, half_light_radius=hlr, gsparams=gsp)


def _gsparams(galsim):
    return galsim.GSParams(folding_threshold=1e-4, maxk_threshold=1e-5, kvalue_accuracy=1e-7,
                           xvalue_accuracy=1e-7, maximum_fft_size=16384)


@pytest.mark.parametrize("profile, n", [("exp", None), ("dev", None), ("sersic", 2.5), ("sersic", 0.7)])
def test_mixture_approximates_the_true_profile(profile, n):
    """Package render (Gaussian PSF) vs GalSim's true profile convolved with the same PSF and
    the pixel; the wrong table fails the same tolerance."""
    galsim = _galsim()
    gsp = _gsparams(galsim)
    tol = TOLERANCE[profile if n is None else n]
    e, hlr, psf_sigma, shape = (0.3, 0.15), 1.5, 0.8, (32, 32)
    truth = galsim.Convolve(_true_profile(galsim, profile, n, hlr, gsp).shear(e1=e[0], e2=e[1]),
                            galsim.Gaussian(sigma=psf_sigma, gsparams=gsp), gsparams=gsp)
    ref = truth.drawImage(nx=shape[1], ny=shape[0], scale=1.0, dtype=float).array
    got = np.asarray(mixture_image(jnp.array(e), hlr, 1.0, profile_mixture(profile, n), shape=shape, psf=psf_sigma))
    err = np.max(np.abs(got - ref)) / np.max(ref)
    assert err <= tol
    wrong = {"exp": ("dev", None), "dev": ("exp", None), 2.5: ("sersic", 3.0), 0.7: ("sersic", 0.8)}[profile if n is None else n]
    bad = np.asarray(mixture_image(jnp.array(e), hlr, 1.0, profile_mixture(*wrong), shape=shape, psf=psf_sigma))
    assert np.max(np.abs(bad - ref)) / np.max(ref) > 3 * tol


def test_dev_with_a_moffat_psf():
    """With a Moffat PSF (beta 3.5) GalSim convolves both the mixture and the true profile."""
    galsim = _galsim()
    gsp = _gsparams(galsim)
    mix = profile_mixture("dev")
    psf = galsim.Moffat(beta=3.5, fwhm=2.0, gsparams=gsp)
    gal = galsim.Sum([galsim.Gaussian(sigma=math.sqrt(v), flux=a, gsparams=gsp)
                      for a, v in zip(np.asarray(mix.amplitudes), np.asarray(mix.variances))], gsparams=gsp)
    kw = dict(nx=32, ny=32, scale=1.0, dtype=float)
    a = galsim.Convolve(gal.dilate(2.0).shear(e1=0.2, e2=-0.3), psf, gsparams=gsp).drawImage(**kw).array
    b = galsim.Convolve(galsim.DeVaucouleurs(half_light_radius=2.0, gsparams=gsp).shear(e1=0.2, e2=-0.3), psf,
                        gsparams=gsp).drawImage(**kw).array
    assert np.max(np.abs(a - b)) / b.max() <= TOLERANCE["dev"]


def test_tables_agree_with_hogg_and_lang():
    """ngmix's Hogg & Lang (2013) exp (6) and dev (10) tables, rescaled to unit half-light radius,
    have nearly the same enclosed-flux curve as ours; ours is the closer to the untruncated
    profile (theirs was fitted inside 8 half-light radii: for dev, whose wings hold 6% of the
    flux beyond 8, the curves part there)."""
    hl = {
        "exp": ([0.00061601229677880041, 0.0079461395724623237, 0.053280454055540001, 0.21797364640726541,
                 0.45496740582554868, 0.26521634184240478],
                [0.002467115141477932, 0.018147435573256168, 0.07944063151366336, 0.27137669897479122,
                 0.79782256866993773, 2.1623306025075739]),
        "dev": ([6.5288960012625658e-05, 0.00044199216814302695, 0.0020859587871659754, 0.0075913681418996841,
                 0.02260266219257237, 0.056532254390212859, 0.11939049233042602, 0.20969545753234975,
                 0.29254151133139222, 0.28905301416582552],
                [3.068330909892871e-07, 3.551788624668698e-06, 2.542810833482682e-05, 0.0001466508940804874,
                 0.0007457199853069548, 0.003544702600428794, 0.01648881157673708, 0.07893194619504579,
                 0.4203787615506401, 3.055782252301236]),
    }
    agree = {"exp": (5.0, 3e-3), "dev": (2.0, 1.5e-2)}  # radius out to which, and how well, the two tables agree
    for name, (p, f) in hl.items():
        theirs = Mixture(jnp.asarray(p) / np.sum(p), 0.5 * jnp.asarray(f))  # ngmix: T_k = f_k T, sigma^2 = T/2
        theirs = Mixture(theirs.amplitudes, theirs.variances / half_light_radius(theirs) ** 2)
        ours = profile_mixture(name)
        n = 1.0 if name == "exp" else 4.0
        r_max, tol = agree[name]
        r = np.linspace(0.05, 20.0, 800)

        def enclosed(m):
            return np.sum(np.asarray(m.amplitudes) * -np.expm1(-0.5 * r[:, None] ** 2 / np.asarray(m.variances)), axis=1)

        inner = r <= r_max
        assert np.max(np.abs(enclosed(ours) - enclosed(theirs))[inner]) < tol
        truth = scipy_special.gammainc(2 * n, sersic_b(n) * r ** (1 / n))
        ours_err, theirs_err = np.abs(enclosed(ours) - truth).max(), np.abs(enclosed(theirs) - truth).max()
        assert ours_err < {"exp": 1e-3, "dev": 6e-3}[name] and ours_err < 0.5 * theirs_err


# --------------------------------------------------------------------------------------
# (c) normalisation, half-light radius, interpolation in n
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("profile, n", [("gauss", None), ("exp", None), ("dev", None), ("sersic", 0.5), ("sersic", 0.83),
                                        ("sersic", 1.0), ("sersic", 3.3), ("sersic", 6.0)])
def test_unit_flux_and_unit_half_light_radius(profile, n):
    mix = profile_mixture(profile, n)
    assert np.all(np.asarray(mix.amplitudes) >= 0)
    assert abs(float(jnp.sum(mix.amplitudes)) - 1.0) < 1e-14
    assert abs(float(half_light_radius(mix)) - 1.0) < 1e-12
    # rendered: all the flux lands on a large stamp (the mixture has no wings beyond its widest component)
    img = mixture_image(jnp.array([0.35, 0.2]), 0.3, 1.0, mix, shape=(64, 64), psf=0.5)
    assert abs(float(img.sum()) - 1.0) < 1e-8


def test_interpolated_sersic_tables_stay_close_to_the_true_profile():
    r = np.concatenate([np.linspace(0.1, 8.0, 400)])
    lo, hi = SERSIC_N_RANGE
    for n in np.exp(np.linspace(np.log(lo), np.log(hi), 37))[1:-1] * 1.0031:  # off the fitting grid
        mix = sersic_mixture(float(n))
        diff = np.abs(mixture_intensity(r, mix) - sersic_intensity(r, n))
        assert diff.max() / sersic_intensity(np.array([0.0]), n)[0] < 3e-3, n
        assert abs(float(half_light_radius(mix)) - 1.0) < 1e-12


def test_sersic_table_is_smooth_and_differentiable_in_n():
    f = jax.jit(lambda n: mixture_image(jnp.array([0.2, 0.1]), 1.5, 1.0, sersic_mixture(n), shape=(12, 12), psf=0.8,
                                        quad_order=12))
    g = jax.grad(lambda n: jnp.sum(f(n) ** 2))
    for n in (0.8, 2.0, 4.4):
        h = 1e-5
        fd = (jnp.sum(f(n + h) ** 2) - jnp.sum(f(n - h) ** 2)) / (2 * h)
        assert np.isfinite(float(g(n)))
        np.testing.assert_allclose(float(g(n)), float(fd), rtol=1e-5)


def test_bulge_disc_and_peak():
    bd = bulge_disc_mixture(0.3, 0.5)
    assert bd.amplitudes.shape == (16,) and abs(float(bd.amplitudes.sum()) - 1) < 1e-14
    np.testing.assert_allclose(bulge_disc_mixture(0.0).amplitudes[10:], profile_mixture("exp").amplitudes)
    # peak surface brightness of the mixture: I0 = S sum_k a_k / (2 pi v_k s^2)
    mix = profile_mixture("exp")
    s = 1.7
    flux = mixture_flux_from_peak(s, mix, 2.0)
    np.testing.assert_allclose(float(flux) * mixture_intensity(np.array([0.0]), mix)[0] / s**2, 2.0, rtol=1e-14)


# --------------------------------------------------------------------------------------
# (d) jit / vmap / grad through galaxy_model with profile="exp"
# --------------------------------------------------------------------------------------


def test_galaxy_model_exp_jit_vmap_grad():
    e_true = jnp.array([0.25, -0.1])
    kw = dict(noise_sigma=0.01, flux=1.0, size=1.4, psf_sigma=0.8, shape=(12, 12), profile="exp")
    image = mixture_image(e_true, 1.4, 1.0, profile_mixture("exp"), shape=(12, 12), psf=0.8)
    tr = handlers.trace(handlers.substitute(handlers.seed(galaxy_model, 0), data={"e": e_true})).get_trace(image=image, **kw)
    np.testing.assert_allclose(tr["image"]["fn"].base_dist.loc, image, rtol=0, atol=1e-12)

    def logp(e, img):
        return log_density(galaxy_model, (), dict(image=img, **kw), {"e": e})[0]

    es = jnp.array([[0.2, 0.0], [0.25, -0.1], [-0.3, 0.2]])
    imgs = jnp.stack([image] * 3)
    vals = jax.jit(jax.vmap(logp))(es, imgs)
    grads = jax.jit(jax.vmap(jax.grad(logp)))(es, imgs)
    assert np.all(np.isfinite(np.asarray(vals))) and int(jnp.argmax(vals)) == 1
    np.testing.assert_allclose(grads[1], 0.0, atol=1e-6)  # the truth is the noiseless mode
    h = 1e-6
    fd = (logp(es[0] + jnp.array([h, 0.0]), image) - logp(es[0] - jnp.array([h, 0.0]), image)) / (2 * h)
    np.testing.assert_allclose(float(grads[0, 0]), float(fd), rtol=1e-6)
    # a latent size: the default quadrature order, still differentiable
    import numpyro.distributions as dist

    kw2 = dict(kw, size=dist.LogNormal(0.0, 1.0))
    v, g = jax.value_and_grad(lambda s: log_density(galaxy_model, (), dict(image=image, **kw2), {"e": e_true, "size": s})[0])(1.4)
    assert np.isfinite(float(v)) and abs(float(g)) < 1e-2 * abs(float(v)) + 1.0


# --------------------------------------------------------------------------------------
# (e) bad input
# --------------------------------------------------------------------------------------


def test_bad_profile_inputs_raise_typed_errors():
    with pytest.raises(ShapesValueError, match="profile must be one of"):
        profile_mixture("sersik")
    for bad_n in (0.3, 6.5, float("nan")):
        with pytest.raises(ShapesValueError, match=r"n \(the Sérsic index\) must lie in \[0.5, 6.0\]"):
            profile_mixture("sersic", bad_n)
    with pytest.raises(ShapesValueError, match="must be given"):
        profile_mixture("sersic")
    with pytest.raises(ShapesValueError, match="applies to profile='sersic' only"):
        profile_mixture("exp", 2.0)
    kw = dict(noise_sigma=0.1, flux=1.0, shape=(8, 8))
    with pytest.raises(ShapesValueError, match="profile must be one of"):
        handlers.trace(handlers.seed(galaxy_model, 0)).get_trace(profile="disk", **kw)
    with pytest.raises(ShapesValueError, match=r"sersic_n \(the Sérsic index\) must lie in"):
        handlers.trace(handlers.seed(galaxy_model, 0)).get_trace(profile="sersic", sersic_n=7.0, **kw)
    with pytest.raises(ShapesValueError, match="sersic_n applies to profile='sersic' only"):
        handlers.trace(handlers.seed(galaxy_model, 0)).get_trace(profile="exp", sersic_n=2.0, **kw)
    with pytest.raises(ShapesValueError, match="bulge_fraction"):
        bulge_disc_mixture(1.5)
    mix = profile_mixture("exp")
    with pytest.raises(ShapesValueError, match="size must be finite and > 0"):
        mixture_image(jnp.zeros(2), -1.0, 1.0, mix)
    with pytest.raises(ShapesValueError, match="unit disk"):
        mixture_image(jnp.array([0.8, 0.7]), 1.0, 1.0, mix)
    with pytest.raises(ShapesValueError, match="mixture must be a Mixture"):
        mixture_image(jnp.zeros(2), 1.0, 1.0, "exp")
    with pytest.raises(ShapesValueError, match="quad_order must be one int or 6"):
        mixture_image(jnp.zeros(2), 1.0, 1.0, mix, quad_order=(8, 8))
    # under jit an invalid galaxy gives NaN pixels, not an exception
    out = jax.jit(lambda s: mixture_image(jnp.zeros(2), s, 1.0, mix, quad_order=8))(-1.0)
    assert np.all(np.isnan(np.asarray(out)))


# --------------------------------------------------------------------------------------
# (f) the default profile is the previous model, bit for bit
# --------------------------------------------------------------------------------------


def test_default_profile_is_bit_identical():
    kw = dict(noise_sigma=0.05, flux=2.0, size=1.2, psf_sigma=0.6, shape=(10, 10))
    e = jnp.array([0.3, -0.1])

    def mean(**extra):
        tr = handlers.trace(handlers.substitute(handlers.seed(galaxy_model, 0), data={"e": e})).get_trace(**kw, **extra)
        return np.asarray(tr["image"]["fn"].base_dist.loc)

    default, gauss = mean(), mean(profile="gauss")
    direct = np.asarray(render_mean(e, jnp.asarray(1.2), jnp.asarray(2.0), jnp.zeros(2), shape=(10, 10), psf_sigma=0.6,
                                    quad_order=_default_order()))
    assert np.array_equal(default, gauss) and np.array_equal(default, direct)
    assert np.array_equal(default, np.asarray(gaussian_image(e, 1.2, 2.0, shape=(10, 10), psf_sigma=0.6,
                                                             quad_order=_default_order())))


def _default_order():
    from numpyro_shapes.models import _default_quad_order

    return _default_quad_order(1.2, 0.6, 1.0)


# --------------------------------------------------------------------------------------
# the example
# --------------------------------------------------------------------------------------


def test_realistic_galaxy_example_runs():
    path = pathlib.Path(__file__).resolve().parents[1] / "examples" / "realistic_galaxy.py"
    spec = importlib.util.spec_from_file_location("realistic_galaxy", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.main(n=2, snr=60.0, shape=(12, 12))
    fit = out["fit"]
    assert np.all(np.asarray(fit.converged))
    # at S/N 60 the MLE is within 0.15 of the truth (posterior sd ~ 0.03)
    assert np.all(np.abs(np.asarray(fit.params["e"]) - np.asarray(out["truth"])) < 0.15)
