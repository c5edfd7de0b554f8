"""Model arguments with one value per galaxy (``numpyro_shapes.fit.per_galaxy``): a PSF per object.

The reference is exact: a batch fitted with ``psf=per_galaxy(stars)`` is, galaxy by galaxy,
the fit (and the bias correction) of that galaxy alone with its own star, which the package
already proves against GalSim and the exact pixel integrals (``tests/test_pixel_psf.py``).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import numpyro_shapes as ns
from numpyro_shapes.errors import ShapesShapeError, ShapesValueError
from numpyro_shapes.pixel_psf import PixelPSF, pixel_psf, pixel_psf_image
from numpyro_shapes.profiles import PSFMixture, profile_mixture
from numpyro_shapes.psf import psf_image

pytestmark = pytest.mark.xdist_group("pixel_psf")  # the PSF-image programs, compiled once per worker

EXP = profile_mixture("exp")
E = np.array([[0.2, 0.1], [-0.1, 0.3], [0.35, -0.2], [0.0, -0.25], [0.15, 0.05]])
WIDTHS = (0.8, 1.1, 1.3, 0.8, 1.0)  # a star per object; the first and fourth alike
SIGMA = 2e-3
KW = dict(profile="exp", size=1.5, flux=1.0)


def _star(width, e_psf=(0.0, 0.0)):
    """An elliptical Gaussian star of width ``width`` and distortion ``e_psf``, pixel-integrated."""
    (e1, e2), w2 = e_psf, width**2
    cov = w2 * np.array([[1.0 + e1, e2], [e2, 1.0 - e1]])
    return pixel_psf(psf_image(PSFMixture(jnp.ones(1), jnp.asarray(cov)[None]), shape=(24, 24)))


@pytest.fixture(scope="module")
def survey():
    """Five galaxies, each seen through its own star (widths and PSF ellipticities differ), with noise."""
    stars = [_star(w, (0.05 * i, -0.03 * i)) for i, w in enumerate(WIDTHS)]
    clean = np.stack([np.asarray(pixel_psf_image(jnp.asarray(e), 1.5, 1.0, EXP, s, shape=(16, 16))) for e, s in zip(E, stars)])
    noise = SIGMA * np.asarray(jax.random.normal(jax.random.PRNGKey(5), clean.shape))
    return clean + noise, stars


def test_each_galaxy_is_fitted_and_corrected_through_its_own_star(survey):
    """fit_map and correct with psf=per_galaxy(stars) equal, row by row, the fit and correction
    of each galaxy alone with its own star (the same mode, density, Hessian, status and terms)."""
    images, stars = survey
    fit = ns.fit_map(ns.galaxy_model, images, noise_sigma=SIGMA, psf=ns.per_galaxy(stars), **KW)
    cor = ns.correct(fit)
    assert fit.status_counts()["CONVERGED"] == len(E)
    for i, star in enumerate(stars):
        one = ns.fit_map(ns.galaxy_model, images[i], noise_sigma=SIGMA, psf=star, **KW)
        np.testing.assert_allclose(np.asarray(fit.flat[i]), np.asarray(one.flat[0]), rtol=0, atol=1e-9)
        np.testing.assert_allclose(float(fit.log_density[i]), float(one.log_density[0]), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(fit.hessian[i]), np.asarray(one.hessian[0]), rtol=1e-6)
        assert int(fit.status[i]) == int(one.status[0])
        c1 = ns.correct(one)
        np.testing.assert_allclose(np.asarray(cor.noise[i]), np.asarray(c1.noise[0]), rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(np.asarray(cor.estimate[i]), np.asarray(c1.estimate[0]), rtol=0, atol=1e-9)
    # a star that is not the galaxy's own gives another mode: the rows really see their own stars
    wrong = ns.fit_map(ns.galaxy_model, images[1], noise_sigma=SIGMA, psf=stars[0], **KW)
    assert float(np.max(np.abs(np.asarray(wrong.flat[0]) - np.asarray(fit.flat[1])))) > 1e-3
    # the stars as one PixelPSF of (n, py, px) images are the same argument
    stacked = PixelPSF(jnp.stack([s.image for s in stars]), 1)
    again = ns.fit_map(ns.galaxy_model, images, noise_sigma=SIGMA, psf=ns.per_galaxy(stacked), **KW)
    np.testing.assert_array_equal(np.asarray(again.flat), np.asarray(fit.flat))


def test_the_robust_path_and_fit_and_correct_take_per_galaxy_stars(survey):
    """method="robust" finds the fast path's modes galaxy by galaxy, and fit_and_correct's
    one-pass terms are correct's."""
    images, stars = survey
    psf = ns.per_galaxy(stars[:2])
    robust = ns.fit_map(ns.galaxy_model, images[:2], noise_sigma=SIGMA, psf=psf, method="robust", **KW)
    fit, cor = ns.fit_and_correct(ns.galaxy_model, images[:2], noise_sigma=SIGMA, psf=psf, **KW)
    assert bool(np.all(np.asarray(robust.converged))) and bool(np.all(np.asarray(fit.converged)))
    np.testing.assert_allclose(np.asarray(robust.flat), np.asarray(fit.flat), rtol=0, atol=1e-8)
    np.testing.assert_allclose(np.asarray(cor.estimate), np.asarray(ns.correct(fit).estimate), rtol=0, atol=1e-12)
    # the global correction averages each galaxy's terms, with its own star
    glob = ns.correct_global(fit)
    c = ns.correct(fit)
    want = np.mean(np.asarray(c.noise) + np.asarray(c.prior), axis=0)
    np.testing.assert_allclose(np.asarray(glob.bias.mean), want, rtol=1e-10, atol=1e-15)


def test_bad_per_galaxy_arguments_are_typed_errors(survey):
    images, stars = survey
    with pytest.raises(ShapesShapeError, match="psf is per_galaxy with 2 values .* 5 images"):
        ns.fit_map(ns.galaxy_model, images, noise_sigma=SIGMA, psf=ns.per_galaxy(stars[:2]), **KW)
    with pytest.raises(ShapesShapeError, match="share their leading"):
        ns.per_galaxy({"a": np.ones((3, 2)), "b": np.ones((4, 2))})
    with pytest.raises(ShapesShapeError, match="array with a leading galaxy axis"):
        ns.per_galaxy(np.float64(1.0))
    with pytest.raises(ShapesValueError, match="finite"):
        ns.per_galaxy(np.array([1.0, np.nan]))
    with pytest.raises(ShapesShapeError, match="same shapes"):
        ns.per_galaxy([_star(1.0), pixel_psf(np.ones((9, 9)))])
    with pytest.raises(ShapesValueError, match="empty list"):
        ns.per_galaxy([])


def test_example_runs(tmp_path):
    """examples/psf_per_object.py at tiny size: a PSF that varies across the field, fitted through
    each galaxy's own star by fit_map and by the catalogue runner, with the same modes; and by
    the catalogue runner through a mixture fitted to each star, within a fifth of each mode's
    standard error of the pixel route (the stars are 3-Gaussian mixtures drawn with the pixel,
    which the fits follow to their residual limit)."""
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "examples" / "psf_per_object.py"
    spec = importlib.util.spec_from_file_location("psf_per_object", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.main(n=4, workdir=str(tmp_path))
    assert out["stars"].shape == (4, 21, 21) and len({float(s.max()) for s in out["stars"]}) == 4  # four different stars
    assert bool(np.all(np.asarray(out["fit"].converged)))
    np.testing.assert_allclose(out["e_catalogue"], np.asarray(out["fit"].params["e"]), rtol=0, atol=1e-9)
    # at S/N 40 every corrected estimate is within 5 of its own Laplace standard deviations of the truth
    sd = np.sqrt(np.diagonal(np.asarray(out["fit"].e_cov()), axis1=1, axis2=2))
    assert np.all(np.abs(np.asarray(out["corrected"].estimate) - out["e_true"]) < 5 * sd)
    assert np.all(np.abs(out["e_mixture"] - out["e_catalogue"]) < 0.2 * sd)
    assert np.all(out["mixture_table"].column("psf_residual").to_numpy() < 1e-3)


def _sample_each_alone(images, stars, method, **kw):
    return [ns.posterior.sample(ns.galaxy_model, images[i], noise_sigma=SIGMA, psf=s, method=method, **KW, **kw)
            for i, s in enumerate(stars)]


def test_posteriors_through_each_galaxys_own_star(survey):
    """posterior.sample(method="laplace-is") with psf=per_galaxy(stars): galaxy 0's draws,
    weights and log densities are those of galaxy 0 sampled alone through its star (the same
    key), and check_consistency's mode check passes for every galaxy (the MAP is each
    posterior's mode, through its own star)."""
    images, stars = survey
    images, stars = images[:2], stars[:2]
    fit = ns.fit_map(ns.galaxy_model, images, noise_sigma=SIGMA, psf=ns.per_galaxy(stars), **KW)
    idata = ns.posterior.sample(ns.galaxy_model, images, noise_sigma=SIGMA, psf=ns.per_galaxy(stars), fit=fit,
                                method="laplace-is", num_draws=200, **KW)
    alone = _sample_each_alone(images[:1], stars[:1], "laplace-is", num_draws=200)[0]
    t, lw, _ = ns.posterior.draws(idata)
    t0, lw0, _ = ns.posterior.draws(alone)
    np.testing.assert_allclose(t[0], t0[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(lw[0], lw0[0], rtol=1e-9, atol=1e-9)
    check = ns.posterior.check_consistency(idata, ns.galaxy_model, images, fit=fit, psf=ns.per_galaxy(stars), **KW)
    table = check.table.set_index("check")
    assert bool(table.loc["mode", "passed"]), table.loc["mode"]


@pytest.mark.slow
def test_nuts_through_each_galaxys_own_star(survey):
    """NUTS with psf=per_galaxy(stars): galaxy 0's chains are those of galaxy 0 sampled alone."""
    images, stars = survey
    kw = dict(method="nuts", num_warmup=100, num_samples=100, num_chains=2)
    idata = ns.posterior.sample(ns.galaxy_model, images[:2], noise_sigma=SIGMA, psf=ns.per_galaxy(stars[:2]), **KW, **kw)
    alone = _sample_each_alone(images[:1], stars[:1], **kw)[0]
    np.testing.assert_allclose(ns.posterior.draws(idata)[0][0], ns.posterior.draws(alone)[0][0], rtol=0, atol=1e-9)
