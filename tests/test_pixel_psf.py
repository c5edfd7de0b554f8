"""A PSF given as a star image, convolved by FFT (``numpyro_shapes.pixel_psf``).

Proved against exact references: a Gaussian star, for which the galaxy ⊗ PSF is the mixture
renderer's exact pixel integral (``profiles.mixture_image``), and GalSim's own drawing of a
galaxy through an Airy PSF, which a Gaussian mixture cannot follow.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import numpyro_shapes as ns
from numpyro_shapes import shear
from numpyro_shapes.errors import ShapesShapeError, ShapesValueError
from numpyro_shapes.pixel_psf import PixelPSF, fft_grid_size, pixel_psf, pixel_psf_image
from numpyro_shapes.profiles import gaussian_psf, mixture_image, profile_mixture
from numpyro_shapes.psf import PSF_RESIDUAL_LIMIT, psf_image

pytestmark = pytest.mark.xdist_group("pixel_psf")

E = jnp.array([0.3, -0.2])
SIZE, FLUX = 1.7, 100.0
CENTER = jnp.array([10.3, 9.6])
EXP = profile_mixture("exp")


def _gaussian_star(q: int, shape=(32, 32), sigma=1.5):
    """A Gaussian star (PSF ⊗ its pixel, exactly integrated) at pixel scale 1/q."""
    return psf_image(gaussian_psf(sigma), shape=(shape[0] * q, shape[1] * q), pixel_scale=1.0 / q)


def _exact(shape=(20, 20), sigma=1.5):
    return mixture_image(E, SIZE, FLUX, EXP, shape=shape, center=CENTER, psf=gaussian_psf(sigma))


@pytest.mark.parametrize("q", [2, 3])
def test_oversampled_gaussian_star_is_the_exact_pixel_integral(q):
    """A Gaussian star sampled at 1/q of the pixel is band-limited there: the FFT render equals
    the quadrature render of galaxy ⊗ Gaussian to rounding (the sinc ratio swaps the boxes)."""
    got = pixel_psf_image(E, SIZE, FLUX, EXP, pixel_psf(_gaussian_star(q), q), shape=(20, 20), center=CENTER)
    want = _exact()
    assert float(jnp.max(jnp.abs(got - want)) / jnp.max(want)) < 1e-12


def test_star_at_the_galaxy_pixel_odd_stamps_and_rectangles():
    """At q = 1 the star ⊗ pixel is sampled at its own pixel (aliasing ~ the PSF's power beyond
    Nyquist: ~3e-7 for sigma = 1.5 px); odd and rectangular stamps put the origin right."""
    got = pixel_psf_image(E, SIZE, FLUX, EXP, pixel_psf(_gaussian_star(1), 1), shape=(20, 20), center=CENTER)
    want = _exact()
    err = float(jnp.max(jnp.abs(got - want)) / jnp.max(want))
    assert 1e-9 < err < 2e-6
    odd = psf_image(gaussian_psf(1.5), shape=(63, 61), pixel_scale=0.5)
    got = pixel_psf_image(E, SIZE, FLUX, EXP, pixel_psf(odd, 2), shape=(20, 23), center=CENTER)
    want = _exact(shape=(20, 23))
    assert float(jnp.max(jnp.abs(got - want)) / jnp.max(want)) < 1e-12


def test_pixel_scale_other_than_one():
    """Sizes, centroids and the star's pixel all scale with ``pixel_scale``."""
    s = 0.2
    star = psf_image(gaussian_psf(1.5 * s), shape=(64, 64), pixel_scale=s / 2)
    got = pixel_psf_image(E, SIZE * s, FLUX, EXP, pixel_psf(star, 2), shape=(20, 20), center=CENTER * s, pixel_scale=s)
    assert float(jnp.max(jnp.abs(got - _exact())) / jnp.max(_exact())) < 1e-12


def test_the_star_stamp_centre_is_the_psf_origin():
    """A star drawn off its stamp's centre by (0.3, -0.2) shifts every galaxy by as much
    (the origin is the stamp centre, as for ``galsim.InterpolatedImage``)."""
    shift = jnp.array([0.3, -0.2])
    star = psf_image(gaussian_psf(1.5), shape=(64, 64), pixel_scale=0.5, center=jnp.array([16.0, 16.0]) + shift)
    got = pixel_psf_image(E, SIZE, FLUX, EXP, pixel_psf(star, 2), shape=(20, 20), center=CENTER)
    want = mixture_image(E, SIZE, FLUX, EXP, shape=(20, 20), center=CENTER + shift, psf=gaussian_psf(1.5))
    assert float(jnp.max(jnp.abs(got - want)) / jnp.max(want)) < 1e-12


def test_derivatives_match_finite_differences():
    psf = pixel_psf(_gaussian_star(2), 2)

    def img(theta):
        return pixel_psf_image(theta[:2], theta[2], theta[3], EXP, psf, shape=(20, 20), center=theta[4:])

    theta = jnp.concatenate([E, jnp.array([SIZE, FLUX]), CENTER])
    jac = jax.jit(jax.jacfwd(img))(theta)
    h = 1e-5
    for i in range(theta.shape[0]):
        step = jnp.zeros_like(theta).at[i].set(h)
        fd = (img(theta + step) - img(theta - step)) / (2 * h)
        assert float(jnp.max(jnp.abs(jac[..., i] - fd)) / jnp.max(jnp.abs(fd))) < 1e-7, i


@pytest.fixture(scope="module")
def airy_example():
    """``examples/pixel_psf.py`` at a tiny size (2 noise-free galaxies), run once for the tests
    that use its fits, its Airy star and the 3-Gaussian mixture fitted to it."""
    pytest.importorskip("galsim")
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "examples" / "pixel_psf.py"
    spec = importlib.util.spec_from_file_location("pixel_psf_example", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main(n=2)


def test_airy_through_the_star_pixels_beats_any_mixture(airy_example):
    """GalSim's Gaussian galaxy ⊗ Airy(FWHM 2 px), drawn with the pixel: the FFT render with
    the star drawn at half the pixel matches it to ~5e-7 of the peak (the galaxy is exact; the
    Airy flux beyond the star's 32 px stamp, ~2 %, is taken out by a fitted flux), while the
    3-Gaussian mixture fitted to the star (the example's, at the galaxy's pixel: no worse than
    at half of it, ``docs/api/psf.md``) misses the rings by ~1e-2."""
    galsim = pytest.importorskip("galsim")
    airy = galsim.Airy(lam_over_diam=2.0 / 1.029)
    e = (0.3, 0.1)
    truth = galsim.Convolve(galsim.Gaussian(half_light_radius=1.5).shear(e1=e[0], e2=e[1]), airy)
    truth = truth.drawImage(nx=24, ny=24, scale=1.0).array
    star = airy.drawImage(nx=64, ny=64, scale=0.5)
    gauss = profile_mixture("gauss")

    def err(model):
        model = np.asarray(model)
        amp = np.sum(model * truth) / np.sum(model * model)
        return np.max(np.abs(amp * model - truth)) / truth.max()

    fft = err(pixel_psf_image(jnp.array(e), 1.5, 1.0, gauss, pixel_psf(star, 2), shape=(24, 24)))
    assert airy_example["psf_fit"].residual > PSF_RESIDUAL_LIMIT  # the rings: it warned
    mix = airy_example["psf_fit"].psf
    gmm = err(mixture_image(jnp.array(e), 1.5, 1.0, gauss, shape=(24, 24), psf=mix))
    assert fft < 5e-6, fft
    assert gmm > 100 * fft, (gmm, fft)


def test_example_fits_airy_galaxies_through_the_star_pixels(airy_example):
    """``examples/pixel_psf.py`` at a tiny size: GalSim exponentials ⊗ Airy, noise-free, fitted
    (e and flux free) through the star's pixels come back to the exponential mixture's own
    accuracy (~1e-4), through the 3-Gaussian mixture 1e-2 off (the rings). Then the same model
    (the same compiled fit) on stamps it rendered itself returns the truth to 1e-7."""
    import numpyro.distributions as dist
    from numpyro.distributions import constraints

    out = airy_example
    truth = out["truth"]
    errs = {}
    for name in ("pixel", "mixture"):
        assert bool(np.all(np.asarray(out[name].converged))), name
        errs[name] = float(np.max(np.abs(np.asarray(out[name].params["e"]) - truth)))
    assert errs["pixel"] < 2e-4 and errs["mixture"] > 10 * errs["pixel"], errs

    psf = pixel_psf(out["star"])
    own = np.stack([np.asarray(pixel_psf_image(jnp.asarray(t), 1.5, 1.0, EXP, psf, shape=(20, 20))) for t in truth])
    fit = ns.fit_map(ns.galaxy_model, own, noise_sigma=1e-3, psf=psf, profile="exp", size=1.5,
                     flux=dist.ImproperUniform(constraints.real, (), ()))
    assert bool(np.all(np.asarray(fit.converged)))
    np.testing.assert_allclose(np.asarray(fit.params["e"]), truth, atol=1e-7)
    np.testing.assert_allclose(np.asarray(fit.params["flux"]), 1.0, rtol=1e-7)
    # the bias engine differentiates the FFT render: noise-free, the first-order correction is
    # finite and of the noise bias's order, 1/nu^2 (nu ~ 150 here)
    cor = ns.correct(fit, order=1)
    assert bool(np.all(np.asarray(cor.valid)))
    shift = np.max(np.abs(np.asarray(shear.corrected_ellipticity(cor)) - truth), axis=1)
    assert np.all(shift < 10.0 / np.asarray(fit.s2n) ** 2), (shift, fit.s2n)


@pytest.mark.slow
def test_second_order_correction_and_nuts_through_a_pixel_psf():
    """S/N 20 exponentials through an Airy star: ``correct(order=2)`` and NUTS
    (``posterior.sample``) run on the FFT model, and the posterior mean lies within 4 Laplace
    standard deviations of the MAP."""
    galsim = pytest.importorskip("galsim")
    from numpyro_shapes import posterior

    airy = galsim.Airy(lam_over_diam=2.0 / galsim.Airy(lam_over_diam=1.0).fwhm)
    psf = pixel_psf(airy.drawImage(nx=32, ny=32, scale=1.0))
    truth = np.array([[0.2, 0.1], [-0.1, 0.3]])
    clean = np.stack([np.asarray(pixel_psf_image(jnp.asarray(t), 1.5, 1.0, EXP, psf, shape=(20, 20))) for t in truth])
    sigma = float(np.sqrt(np.sum(clean[0] ** 2))) / 20.0
    images = clean + sigma * np.random.default_rng(1).standard_normal(clean.shape)
    kw = dict(psf=psf, profile="exp", size=1.5, flux=1.0)
    fit = ns.fit_map(ns.galaxy_model, images, noise_sigma=sigma, **kw)
    assert bool(np.all(np.asarray(fit.converged)))
    cor = ns.correct(fit, order=2)
    assert bool(np.all(np.asarray(cor.valid))) and np.all(np.isfinite(np.asarray(shear.corrected_ellipticity(cor))))
    idata = posterior.sample(ns.galaxy_model, images, noise_sigma=sigma, fit=fit, num_warmup=200, num_samples=200,
                             num_chains=2, **kw)
    mean = np.asarray(posterior.posterior_mean(idata))
    sd = np.sqrt(np.stack([np.diagonal(c) for c in np.asarray(fit.e_cov())]))
    assert np.all(np.abs(mean - np.asarray(fit.params["e"])) < 4 * sd), (mean, fit.params["e"], sd)


def test_a_galsim_image_is_accepted_and_normalised():
    galsim = pytest.importorskip("galsim")
    star = galsim.Gaussian(sigma=1.5).drawImage(nx=32, ny=32, scale=1.0) * 7.0
    psf = pixel_psf(star)
    assert isinstance(psf, PixelPSF) and psf.oversample == 1
    assert abs(float(jnp.sum(psf.image)) - 1.0) < 1e-14
    leaves, tree = jax.tree_util.tree_flatten(psf)
    assert len(leaves) == 1 and jax.tree_util.tree_unflatten(tree, leaves).oversample == 1


def test_fft_grid_holds_the_stamp_and_the_star():
    for n, p, q in [(20, 32, 1), (20, 64, 2), (23, 61, 2), (7, 5, 3)]:
        m = fft_grid_size(n, p, q)
        assert m >= q * n + p and m % 2 == 0
        r = m
        for f in (2, 3, 5):
            while r % f == 0:
                r //= f
        assert r == 1


@pytest.mark.parametrize(
    "image, oversample, error, match",
    [
        (np.full((8, 8), np.nan), 1, ShapesValueError, "image"),
        (np.zeros((8, 8)), 1, ShapesValueError, "total flux"),
        (-np.ones((8, 8)), 1, ShapesValueError, "total flux"),
        (np.ones(8), 1, ShapesShapeError, "2-D"),
        (np.ones((0, 8)), 1, ShapesShapeError, "2-D"),
        (np.ones((8, 8)), 0, ShapesValueError, "oversample"),
        (np.ones((8, 8)), 1.5, ShapesValueError, "oversample"),
        (np.ones((8, 8)), True, ShapesValueError, "oversample"),
    ],
)
def test_bad_star_images_are_named(image, oversample, error, match):
    with pytest.raises(error, match=match):
        pixel_psf(image, oversample)


def test_bad_galaxies_and_models_are_named():
    psf = pixel_psf(_gaussian_star(1), 1)
    with pytest.raises(ShapesValueError, match="e"):
        pixel_psf_image(jnp.array([0.9, 0.5]), SIZE, FLUX, EXP, psf, shape=(20, 20))
    with pytest.raises(ShapesValueError, match="size"):
        pixel_psf_image(E, -1.0, FLUX, EXP, psf, shape=(20, 20))
    with pytest.raises(ShapesShapeError, match=r"\(2,\)"):
        pixel_psf_image(jnp.zeros((2, 2)), SIZE, FLUX, EXP, psf, shape=(20, 20))
    with pytest.raises(ShapesValueError, match="PixelPSF"):
        pixel_psf_image(E, SIZE, FLUX, EXP, gaussian_psf(1.5), shape=(20, 20))
    # traced: an invalid galaxy is NaN, not an error
    out = jax.jit(lambda e: pixel_psf_image(e, SIZE, FLUX, EXP, psf, shape=(20, 20)))(jnp.array([0.9, 0.5]))
    assert bool(jnp.all(jnp.isnan(out)))
    with pytest.raises(ShapesValueError, match="not both"):
        ns.fit_map(ns.galaxy_model, np.zeros((20, 20)), noise_sigma=1.0, psf=psf, psf_sigma=1.0, flux=1.0)
    with pytest.raises(ShapesValueError, match="oversample"):
        ns.fit_map(ns.galaxy_model, np.zeros((20, 20)), noise_sigma=1.0, psf=PixelPSF(psf.image, 0), flux=1.0)


def test_a_new_star_of_the_same_shape_compiles_nothing(caplog):
    """The star is a traced argument of the compiled fit and bias terms (as a prior's parameters
    are): a survey's next file, with its own star of the same stamp shape, reuses the programs."""
    import logging

    e = np.array([[0.2, 0.1], [-0.1, 0.3]])
    for i, width in enumerate((0.8, 1.1)):
        psf = pixel_psf(psf_image(gaussian_psf(width), shape=(24, 24)))
        imgs = np.stack([np.asarray(pixel_psf_image(jnp.asarray(t), 1.5, 1.0, EXP, psf, shape=(16, 16))) for t in e])
        caplog.clear()
        with jax.log_compiles(), caplog.at_level(logging.WARNING, logger="jax"):
            fit = ns.fit_map(ns.galaxy_model, imgs, noise_sigma=1e-3, psf=psf, profile="exp", size=1.5, flux=1.0)
            cor = ns.correct(fit)
        compiled = [r.getMessage()[:120] for r in caplog.records if "Compiling" in r.getMessage()]
        np.testing.assert_allclose(np.asarray(fit.params["e"]), e, atol=1e-10)  # each star's own model
        assert bool(np.all(np.asarray(cor.valid)))
    assert not compiled, compiled[:3]
