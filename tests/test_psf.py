"""Tests of :mod:`numpyro_shapes.psf` (PSFs as Gaussian mixtures) and of ``galaxy_model(psf=...)``.

Oracles, none of which calls the code under test:

* GalSim drawing a sum of sheared, shifted Gaussians with the pixel (``method="auto"``, tight
  GSParams: equal to the package's exact pixel integrals to ~1e-14 of the peak), so a fit of that
  many Gaussians must reproduce it to rounding and recover the components;
* GalSim's ``Moffat`` (the star) and ``Exponential ⊗ Moffat`` (the galaxy), drawn with the pixel:
  the accuracy of a fitted or tabulated Moffat mixture, at the tolerances ``docs/api/psf.md``
  reports, with a margin;
* the package's own renderers (``mixture_image``, ``gaussian_image``) for ``galaxy_model(psf=...)``.

Every fit of a PSF image here uses a 25 x 25 stamp, so the few compiled fitting programs (one per
parameter layout and quadrature order) are shared between tests and with the example.
"""

import jax

jax.config.update("jax_enable_x64", True)

import functools
import importlib.util
import math
import pathlib
import warnings

import jax.numpy as jnp
import numpy as np
import pytest
import numpyro.distributions as dist
from numpyro import handlers

import numpyro_shapes as ns
from numpyro_shapes import galaxy_model
from numpyro_shapes.errors import PSFFitWarning, ShapesShapeError, ShapesValueError
from numpyro_shapes.profiles import PSFMixture, gaussian_psf, half_light_radius_of_paper_gaussian, mixture_image, profile_mixture
from numpyro_shapes.psf import (
    DEFAULT_MOFFAT_COMPONENTS,
    PSF_RESIDUAL_LIMIT,
    centred_psf,
    fit_psf_image,
    moffat_mixture,
    moffat_psf,
    psf_image,
)
from numpyro_shapes.render import gaussian_image

galsim = pytest.importorskip("galsim")

STAMP = (25, 25)  # every PSF image
GALAXY = (12, 12)  # every galaxy stamp (renders of one size share their compiled pieces)
FWHMS = (1.0, 2.0, 3.0)
#: Tight GSParams: GalSim's FFT drawing of Gaussians then equals the exact pixel integrals to ~1e-14.
EXACT = galsim.GSParams(folding_threshold=1e-8, maxk_threshold=1e-12, kvalue_accuracy=1e-14, xvalue_accuracy=1e-14,
                        maximum_fft_size=65536)
#: The GSParams of ``benchmarks/profile_accuracy.py`` (truth to ~1e-7 of the peak) for Moffat profiles.
GSP = galsim.GSParams(folding_threshold=1e-4, maxk_threshold=1e-5, kvalue_accuracy=1e-7, xvalue_accuracy=1e-7,
                      maximum_fft_size=16384)

#: max |exp ⊗ mixture - exp ⊗ Moffat| / peak of a galaxy (12 x 12) through the PSF fitted to a
#: 25 x 25 Moffat(3.5) star with 3 Gaussians, measured here at FWHM 2 px 8.3e-4 and 3 px 1.0e-3
#: (docs/api/psf.md: the star's residual, 4.8e-4 and 9.4e-4, plus the exp table's own error;
#: through a 32-px star of FWHM 3 px, 5.9e-4); asserted
#: with a margin of 2x. FWHM 1 px is sampled below Nyquist: the star fixes the pixel-convolved
#: PSF only at the pixel centres, and mixtures matching those to 1e-4 differ between them (by
#: 15 % in the pre-pixel core), which a galaxy convolution shows: 3.2e-4 with this 25-px star,
#: 1.1e-2 with the same star on a 32-px stamp (a different local minimum, as good on the star);
#: its bound is the worst seen, 1.4e-2, with a margin. An oversampled star removes it (docs).
GALAXY_TOLERANCE = {1.0: 2.5e-2, 2.0: 2e-3, 3.0: 2e-3}


def _moffat_star(fwhm, beta=3.5):
    return galsim.Moffat(beta=beta, fwhm=fwhm, gsparams=GSP).drawImage(nx=STAMP[1], ny=STAMP[0], scale=1.0, dtype=float)


def _exp_through(psf_profile, hlr, e, shape):
    gal = galsim.Exponential(half_light_radius=hlr, gsparams=GSP).shear(e1=e[0], e2=e[1])
    return galsim.Convolve(gal, psf_profile, gsparams=GSP).drawImage(nx=shape[1], ny=shape[0], scale=1.0, dtype=float).array


@jax.jit
def _exp_image(e, hlr, psf):
    """exp ⊗ ``psf`` on the galaxy stamp, 16 nodes per pixel for every component (every
    convolved component here is wider than 0.3 px: 1e-10 of the peak), one compilation per PSF
    length for every galaxy and PSF."""
    return mixture_image(e, hlr, 1.0, profile_mixture("exp"), shape=GALAXY, psf=psf, quad_order=16)


@functools.partial(jax.jit, static_argnames=("shape",))
def _point(psf, flux, shape):
    """A point-like galaxy (a Gaussian of size 1e-6 px) through ``psf``, by the galaxy renderer
    (24 nodes per pixel: every component here is wider than 0.3 px)."""
    return mixture_image(jnp.zeros(2), 1e-6, flux, profile_mixture("gauss"), shape=shape, psf=psf, quad_order=24)


#: :func:`psf_image`, compiled (the tests' renders are of a few shapes), 24 nodes per pixel.
_psf_image = jax.jit(functools.partial(psf_image, quad_order=24), static_argnames=("shape", "pixel_scale"))


@pytest.fixture(scope="module")
def moffat_fits():
    """fit_psf_image (defaults) of GalSim Moffat stars, beta 3.5, FWHM 1, 2, 3 px."""
    return {f: fit_psf_image(_moffat_star(f)) for f in FWHMS}


# --------------------------------------------------------------------------------------
# (a) a sum of Gaussians is recovered exactly
# --------------------------------------------------------------------------------------

#: (flux, sigma, (e1, e2), shift (dx, dy)) of the three Gaussians of the exact test.
_COMPONENTS = ((0.6, 1.1, (0.15, -0.1), (0.3, -0.2)), (0.3, 2.0, (-0.1, 0.2), (0.1, 0.25)),
               (0.1, 3.5, (0.05, 0.05), (-0.4, 0.0)))


def _gaussian_sum(scale=1.0):
    prof = galsim.Sum([galsim.Gaussian(sigma=s * scale, flux=f, gsparams=EXACT).shear(e1=e[0], e2=e[1])
                       .shift(d[0] * scale, d[1] * scale) for f, s, e, d in _COMPONENTS])
    return prof.drawImage(nx=STAMP[1], ny=STAMP[0], scale=scale, method="auto", dtype=float)


def _true_covariances():
    out = []
    for _, s, e, _ in _COMPONENTS:
        m = galsim.Shear(e1=e[0], e2=e[1]).getMatrix()
        out.append(s * s * m @ m.T)
    return np.stack(out)


def test_fit_recovers_a_sum_of_elliptical_gaussians():
    """Three sheared Gaussians, each shifted on its own (GalSim, with the pixel): a 3-component
    fit with one centre per component reproduces the image to rounding and returns the
    components, their offsets from the stamp centre in GalSim's ``.shift`` convention."""
    img = _gaussian_sum()
    fit = fit_psf_image(img, n_components=3, common_center=False)
    peak = img.array.max()
    assert fit.converged and fit.residual <= 1e-8 and fit.rms_residual <= 1e-9
    order = np.argsort(np.trace(np.asarray(fit.psf.covariances), axis1=1, axis2=2))
    np.testing.assert_allclose(np.asarray(fit.psf.amplitudes)[order], [c[0] for c in _COMPONENTS], rtol=1e-7)
    np.testing.assert_allclose(np.asarray(fit.psf.covariances)[order], _true_covariances(), rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(np.asarray(fit.psf.offsets)[order], [c[3] for c in _COMPONENTS], atol=1e-7)
    assert abs(fit.flux - 1.0) < 1e-8
    np.testing.assert_allclose(fit.centroid, np.sum([np.multiply(c[0], c[3]) for c in _COMPONENTS], axis=0), atol=1e-7)
    # the package's renders of the fitted mixture are the star, at the same place
    assert np.max(np.abs(np.asarray(_psf_image(fit.psf, fit.flux, shape=STAMP)) - img.array)) <= 1e-8 * peak
    assert np.max(np.abs(np.asarray(_point(fit.psf, fit.flux, STAMP)) - img.array)) <= 1e-8 * peak
    # centred_psf moves the flux-weighted centroid to the stamp centre
    cen = centred_psf(fit.psf)
    np.testing.assert_allclose(np.sum(np.asarray(cen.amplitudes)[:, None] * np.asarray(cen.offsets), axis=0), 0.0, atol=1e-14)


def test_weight_map_leaves_out_bad_pixels_and_uniform_weights_change_nothing():
    """A star with a cosmic ray and a NaN pixel: with weight 0 there (and unequal inverse
    variances elsewhere) the fit returns the components of the clean star, as the unweighted fit
    of the clean star does; without the weight map the cosmic ray spoils the fit (a component
    goes to it and the flux is off by a quarter, with a residual below the warning limit).
    Uniform weights, at any scale, are the unweighted fit."""
    clean = _gaussian_sum().array
    peak = clean.max()
    hit = clean.copy()
    hit[5, 17] += 3.0 * peak  # a cosmic ray in the wing
    hit[20, 4] = np.nan
    w = np.random.default_rng(3).uniform(0.5, 2.0, STAMP)
    w[5, 17] = w[20, 4] = 0.0
    fit = fit_psf_image(hit, n_components=3, common_center=False, weight=w)
    ref = fit_psf_image(clean, n_components=3, common_center=False)
    assert fit.converged and fit.residual <= 1e-8
    order, oref = (np.argsort(np.trace(np.asarray(f.psf.covariances), axis1=1, axis2=2)) for f in (fit, ref))
    np.testing.assert_allclose(np.asarray(fit.psf.covariances)[order], _true_covariances(), rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(np.asarray(fit.psf.amplitudes)[order], np.asarray(ref.psf.amplitudes)[oref], rtol=1e-7)
    np.testing.assert_allclose(fit.flux, ref.flux, rtol=1e-8)
    spoiled = fit_psf_image(np.nan_to_num(hit), n_components=3, common_center=False)
    assert abs(spoiled.flux - ref.flux) > 0.1 * ref.flux  # a component spent on the cosmic ray
    uniform = fit_psf_image(clean, n_components=3, common_center=False, weight=np.full(STAMP, 7.0))
    for a, b in zip(jax.tree_util.tree_leaves(uniform.psf), jax.tree_util.tree_leaves(ref.psf)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-14)
    # bad weight maps name the argument
    with pytest.raises(ShapesShapeError, match="weight must have the image's shape"):
        fit_psf_image(clean, weight=np.ones((3, 3)))
    for bad in (-w, np.zeros(STAMP), np.where(w > 1, np.nan, w)):
        with pytest.raises(ShapesValueError, match="weight must"):
            fit_psf_image(clean, weight=bad)
    with pytest.raises(ShapesValueError, match="image must be finite"):  # NaN where the weight counts it
        fit_psf_image(hit, weight=np.ones(STAMP))


def test_pixel_scale_of_a_galsim_image_and_array_inputs():
    """The same pixels at pixel scale 0.5 (a galsim.Image carries it): the covariances and
    offsets come back in its units; a NumPy or JAX array of the same pixels fits the same."""
    img = _gaussian_sum(scale=0.5)
    one_start = dict(common_center=False, width_factors=np.geomspace(0.4, 5.0, 3))
    fit = fit_psf_image(img, **one_start)
    order = np.argsort(np.trace(np.asarray(fit.psf.covariances), axis1=1, axis2=2))
    np.testing.assert_allclose(np.asarray(fit.psf.covariances)[order], 0.25 * _true_covariances(), rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(np.asarray(fit.psf.offsets)[order], 0.5 * np.array([c[3] for c in _COMPONENTS]), atol=1e-7)
    again = fit_psf_image(jnp.asarray(img.array), pixel_scale=0.5, **one_start)
    np.testing.assert_array_equal(np.asarray(again.psf.covariances), np.asarray(fit.psf.covariances))
    assert np.max(np.abs(np.asarray(_psf_image(fit.psf, fit.flux, shape=STAMP, pixel_scale=0.5)) - img.array)) <= 1e-8 * img.array.max()
    with pytest.raises(ShapesValueError, match=r"pixel_scale=1.0 differs from the galsim.Image's pixel scale 0.5"):
        fit_psf_image(img, pixel_scale=1.0)


# --------------------------------------------------------------------------------------
# (b) Moffat stars, and galaxies through the fitted PSF
# --------------------------------------------------------------------------------------


def test_moffat_star_fits_below_the_limit(moffat_fits):
    """Default 3 Gaussians on GalSim Moffat(3.5) stars (25 x 25): measured residuals 1.0e-4
    (FWHM 1 px), 4.8e-4 (2 px), 9.4e-4 (3 px) of the peak (docs/api/psf.md); asserted below a
    quarter of the limit."""
    for fwhm, fit in moffat_fits.items():
        print(f"FWHM {fwhm}: residual {fit.residual:.2e}, rms {fit.rms_residual:.2e}, flux {fit.flux:.6f}, "
              f"{fit.iterations} iterations")
        assert fit.converged and fit.residual < 0.25 * PSF_RESIDUAL_LIMIT
        np.testing.assert_allclose(fit.centroid, 0.0, atol=1e-10)  # the star is at the stamp centre
        assert abs(fit.flux - 1.0) < 2e-3  # GalSim's Moffat has unit flux


@pytest.mark.parametrize("fwhm", FWHMS)
def test_exponential_through_the_fitted_moffat_matches_galsim(moffat_fits, fwhm):
    """exp ⊗ (fitted mixture), rendered by ``mixture_image``, against GalSim's
    ``Exponential(hlr).shear(e) ⊗ Moffat`` with the pixel: within ``GALAXY_TOLERANCE`` (the
    measured error, about 2x; for FWHM 1 px the star is undersampled, see its comment). The
    exp table's own error (2.3e-4 at most, docs/realistic.md) is part of what is measured."""
    psf = moffat_fits[fwhm].psf
    moffat = galsim.Moffat(beta=3.5, fwhm=fwhm, gsparams=GSP)
    worst = 0.0
    for hlr, e in ((0.5, (0.3, -0.2)), (2.0, (-0.4, 0.5))):
        truth = _exp_through(moffat, hlr, e, GALAXY)
        mine = np.asarray(_exp_image(jnp.asarray(e), hlr, psf))
        worst = max(worst, float(np.max(np.abs(mine - truth)) / truth.max()))
    print(f"FWHM {fwhm}: exp ⊗ fitted Moffat vs GalSim, max |diff| / peak = {worst:.2e}")
    assert worst < GALAXY_TOLERANCE[fwhm]


def test_moffat_psf_table_matches_galsim():
    """``moffat_psf`` (the radial fit, 4 Gaussians by default) against GalSim's Moffat(3.5),
    FWHM 1-3 px: the star to at most 3.3e-4 of its peak on these 25 x 25 stamps (at the central
    pixel, FWHM 3 px; 1.1e-4 on an even stamp, where the star sits on a pixel corner), an
    exponential galaxy through it to the exp table's own error (2.3e-4 at most,
    docs/realistic.md; the PSF's part is <= 9.4e-5, docs/api/psf.md). Asserted under 5e-4 and
    4e-4 (``tests/test_profiles.py``'s exp tolerance). Unit flux; ``e`` shears it as GalSim's
    ``.shear`` does."""
    assert DEFAULT_MOFFAT_COMPONENTS == 4
    mix = moffat_mixture(3.5)
    assert abs(float(np.sum(np.asarray(mix.amplitudes))) - 1.0) < 1e-14
    assert np.all(np.diff(np.asarray(mix.variances)) > 0)
    worst_star = worst_gal = 0.0
    for fwhm in FWHMS:
        star = _moffat_star(fwhm).array
        mine = np.asarray(_psf_image(moffat_psf(3.5, fwhm), shape=STAMP))
        worst_star = max(worst_star, np.max(np.abs(mine - star)) / star.max())
        e_psf, e = (0.1, -0.05), (0.3, 0.2)
        sheared = galsim.Moffat(beta=3.5, fwhm=fwhm, gsparams=GSP).shear(e1=e_psf[0], e2=e_psf[1])
        truth = _exp_through(sheared, 1.0, e, GALAXY)
        gal = np.asarray(_exp_image(jnp.asarray(e), 1.0, moffat_psf(3.5, fwhm, e=e_psf)))
        worst_gal = max(worst_gal, np.max(np.abs(gal - truth)) / truth.max())
    print(f"moffat_psf vs GalSim: star {worst_star:.2e}, exp ⊗ sheared Moffat {worst_gal:.2e}")
    assert worst_star < 5e-4 and worst_gal < 4e-4


# --------------------------------------------------------------------------------------
# (c) a poor fit warns
# --------------------------------------------------------------------------------------


def test_poor_fit_warns_and_reports_its_residual(moffat_fits):
    """One Gaussian for a Moffat(3.5) star of FWHM 3 px: the fit converges, misses the star by
    more than the limit, warns, and returns the result with its residual; a looser limit
    accepts it silently. An optimiser cut short warns too."""
    star = _moffat_star(3.0)
    with pytest.warns(PSFFitWarning, match="misses the image by"):
        fit = fit_psf_image(star, n_components=1)
    print(f"one Gaussian for a Moffat star: residual {fit.residual:.2e}")
    assert fit.converged and fit.residual > PSF_RESIDUAL_LIMIT
    assert isinstance(fit.psf, PSFMixture) and fit.psf.amplitudes.shape == (1,)
    with warnings.catch_warnings():
        warnings.simplefilter("error", PSFFitWarning)
        fit_psf_image(star, n_components=1, residual_limit=2.0 * fit.residual)
    with pytest.warns(PSFFitWarning, match="did not converge in 2 steps"):
        short = fit_psf_image(star, maxiter=2)
    assert not short.converged and short.residual > moffat_fits[3.0].residual


def _airy_fits(size: int, ns_components: tuple) -> tuple[dict, float]:
    star = galsim.Airy(lam_over_diam=2.0 / 1.028).drawImage(nx=size, ny=size, scale=1.0)
    fits = {}
    for n in ns_components:
        with pytest.warns(PSFFitWarning, match="misses the image by"):
            fits[n] = fit_psf_image(star, n_components=n)
        print(f"Airy on {size}x{size}, {n} Gaussians: residual {fits[n].residual:.4f}, "
              f"rms {fits[n].rms_residual:.2e}, flux {fits[n].flux:.4f}, converged {fits[n].converged}")
    return fits, float(star.array.sum())


def test_airy_star_is_flagged_and_its_mixture_is_the_psf_the_stamp_shows():
    """An Airy star (GalSim, FWHM 2.0 px, on a 25-pixel stamp: its wings, falling as r^-3, run
    off the stamp): no mixture of positive Gaussians follows the rings, so each fit warns with
    its residual above the limit. The mixture is still the PSF the stamp shows: normalised to
    unit sum, it puts on the stamp what the star does, to its residual, and no component is
    wider than the stamp (with 4 Gaussians, one used to run to trace 6e20 px^2, buying a level
    on the stamp with an amplitude it never paid for: the fit's flux was 193)."""
    fits, on_stamp = _airy_fits(25, (3, 4))
    for n, fit in fits.items():
        assert PSF_RESIDUAL_LIMIT < fit.residual < 0.1
        amps, covs = np.asarray(fit.psf.amplitudes), np.asarray(fit.psf.covariances)
        assert np.all(np.isfinite(covs)) and np.all(amps >= 0) and abs(amps.sum() - 1.0) < 1e-12
        assert np.max(np.trace(covs, axis1=1, axis2=2)) <= 3 * (0.5 * 25) ** 2  # l11, l21, l22 <= W
        model = np.asarray(ns.psf.psf_image(fit.psf, fit.flux, shape=(25, 25)))
        assert abs(model.sum() - on_stamp) < 1e-3 * on_stamp  # the fit's flux term
        assert abs(fit.flux - 1.0) < 0.05  # the light it puts beyond the stamp: the star's, to 5 %
    # never worse in the fitted cost (pixels + flux term); in the pixels' rms alone, to 1e-3 of it
    assert fits[4].rms_residual <= fits[3].rms_residual * (1 + 1e-3)


@pytest.mark.slow
def test_more_components_never_fit_an_airy_star_worse():
    """Each fit also starts from the fit with one fewer component plus one (the nested start):
    on a 33-pixel Airy star, 5 Gaussians from the fixed starts alone ended at 0.37 of the peak,
    3 at 0.026. (Slow: 40 s, the fits for 5, 4, 3, 2 and 1 Gaussians.)"""
    fits, _ = _airy_fits(33, (3, 5))
    assert fits[5].residual < 0.1
    assert fits[5].rms_residual <= fits[3].rms_residual * (1 + 1e-3)


# --------------------------------------------------------------------------------------
# (d) bad input
# --------------------------------------------------------------------------------------


def test_bad_inputs_raise_typed_errors():
    good = np.ones(STAMP)
    nan = good.copy()
    nan[3, 4] = np.nan
    inf = good.copy()
    inf[0, 0] = np.inf
    with pytest.raises(ShapesValueError, match="image must be finite, but 1 of its 625 values"):
        fit_psf_image(nan)
    with pytest.raises(ShapesValueError, match="image must be finite"):
        fit_psf_image(inf)
    for total in (0.0, -1.0):
        bad = np.zeros(STAMP)
        bad[12, 12] = total
        with pytest.raises(ShapesValueError, match="image must have a total flux > 0"):
            fit_psf_image(bad)
    for shape in ((0, 5), (5, 0)):
        with pytest.raises(ShapesShapeError, match="image must not be empty"):
            fit_psf_image(np.ones(shape))
    for arr in (np.ones(25), np.ones((2, 5, 5)), np.float64(1.0)):
        with pytest.raises(ShapesShapeError, match="image must be 2-D"):
            fit_psf_image(arr)
    with pytest.raises(ShapesValueError, match="image must be a 2-D array"):
        fit_psf_image("star.fits")
    for n in (0, -1, 1.5, True):
        with pytest.raises(ShapesValueError, match="n_components must be an integer >= 1"):
            fit_psf_image(good, n_components=n)
        with pytest.raises(ShapesValueError, match="n_components must be an integer >= 1"):
            moffat_psf(3.5, 2.0, n_components=n)
    with pytest.raises(ShapesValueError, match="maxiter must be an integer >= 1"):
        fit_psf_image(good, maxiter=0)
    with pytest.raises(ShapesShapeError, match="center must be"):
        fit_psf_image(good, center=(1.0, 2.0, 3.0))
    with pytest.raises(ShapesShapeError, match="width_factors must hold n_components = 3"):
        fit_psf_image(good, width_factors=(1.0, 2.0))
    with pytest.raises(ShapesValueError, match="pixel_scale must be finite and > 0"):
        fit_psf_image(good, pixel_scale=-1.0)
    for beta in (1.0, 0.5, -2.0, float("nan"), float("inf")):
        with pytest.raises(ShapesValueError, match="beta must be finite and > 1"):
            moffat_psf(beta, 2.0)
    with pytest.raises(ShapesValueError, match="beta must be a number > 1"):
        moffat_psf("steep", 2.0)
    for fwhm in (0.0, -1.0, float("nan")):
        with pytest.raises(ShapesValueError, match="fwhm must be finite and > 0"):
            moffat_psf(3.5, fwhm)
    with pytest.raises(ShapesValueError, match="unit disk"):
        moffat_psf(3.5, 2.0, e=(0.8, 0.7))
    with pytest.raises(ShapesValueError, match="psf must be a PSFMixture"):
        psf_image(profile_mixture("exp"))


# --------------------------------------------------------------------------------------
# (e) galaxy_model(psf=...)
# --------------------------------------------------------------------------------------


def _model_mean(e, **kw):
    """The model's mean image at ``e`` (compiled: the model traced once, its fixed arguments,
    ``psf`` included, as constants)."""

    def mean(e):
        tr = handlers.trace(handlers.substitute(handlers.seed(galaxy_model, 0), data={"e": e})).get_trace(
            noise_sigma=0.05, shape=GALAXY, **kw)
        return tr["image"]["fn"].base_dist.loc

    return np.asarray(jax.jit(mean)(e))


def test_galaxy_model_with_a_psf_mixture_is_mixture_image():
    """``galaxy_model(psf=PSFMixture)`` renders by ``mixture_image`` with that PSF (its default
    quadrature orders: every |e| <= 0.95 at the fixed size), the paper's Gaussian too; a
    one-Gaussian mixture is ``psf_sigma``; offsets shift the galaxy."""
    psf = moffat_psf(3.5, 2.0, n_components=3, e=(0.05, 0.02))
    e = jnp.array([0.3, -0.1])
    order = _default_order(1.4, psf, "exp")
    assert len(order) == 18  # per galaxy x PSF component
    mean = _model_mean(e, psf=psf, profile="exp", size=1.4, flux=2.0)
    ref = jax.jit(lambda e: mixture_image(e, 1.4, 2.0, profile_mixture("exp"), shape=GALAXY, psf=psf, quad_order=order))(e)
    np.testing.assert_allclose(mean, np.asarray(ref), rtol=0, atol=1e-14 * mean.max())
    np.testing.assert_allclose(mean, 2.0 * np.asarray(_exp_image(e, 1.4, psf)), rtol=0, atol=1e-12 * mean.max())
    # the paper's Gaussian (size = its r) through the PSF, at its half-light radius; peak as before
    mean = _model_mean(e, psf=psf, size=1.2, peak=1.0, quad_order=16)
    flux = ns.render.flux_from_peak(e, 1.2, 1.0)
    ref = jax.jit(lambda e: mixture_image(e, half_light_radius_of_paper_gaussian(e, 1.2), flux, profile_mixture("gauss"),
                                          shape=GALAXY, psf=psf, quad_order=16))(e)
    np.testing.assert_allclose(mean, np.asarray(ref), rtol=0, atol=1e-14 * mean.max())
    # a one-Gaussian PSFMixture is psf_sigma, through the other renderer
    mean = _model_mean(e, psf=gaussian_psf(0.8), size=1.2, flux=2.0, quad_order=16)
    ref = gaussian_image(e, 1.2, 2.0, shape=GALAXY, psf_sigma=0.8, quad_order=16)
    np.testing.assert_allclose(mean, np.asarray(ref), rtol=0, atol=1e-13 * mean.max())
    # an offset PSF shifts the galaxy; centred_psf undoes it
    shifted = PSFMixture(psf.amplitudes, psf.covariances, jnp.full((3, 2), 0.5))
    mean_s = _model_mean(e, psf=shifted, profile="exp", size=1.4, flux=2.0, quad_order=16)
    mean_c = _model_mean(e, psf=centred_psf(shifted), profile="exp", size=1.4, flux=2.0, quad_order=16)
    mean_0 = 2.0 * np.asarray(_exp_image(e, 1.4, psf))
    np.testing.assert_allclose(mean_c, mean_0, rtol=0, atol=1e-14 * mean_0.max())
    assert np.max(np.abs(mean_s - mean_0)) > 1e-2 * mean_0.max()


def _default_order(size, psf, profile):
    from numpyro_shapes.models import _default_quad_order

    return _default_quad_order(size, None, 1.0, profile_mixture(profile), psf)


def test_latent_size_through_a_psf_mixture_takes_orders_from_the_psf():
    """With a latent ``size`` the default orders come from the PSF components alone (the galaxy
    only widens them): fewer nodes than ``DEFAULT_QUAD_ORDER``, and the image equal to 64 nodes
    per pixel to 1e-13 of the peak from a point-like to a large galaxy, |e| up to 0.95, with an
    elliptical PSF whose narrowest component is 0.42 px; the wrong bound (2 nodes) is not."""
    psf = moffat_psf(3.5, 1.0, n_components=3, e=(0.1, 0.05))
    order = _default_order(dist.LogNormal(0.0, 1.0), psf, "exp")
    assert len(order) == 18 and max(order) < ns.render.DEFAULT_QUAD_ORDER
    images = jax.jit(lambda e, s, q: mixture_image(e, s, 1.0, profile_mixture("exp"), shape=GALAXY, psf=psf, quad_order=q),
                     static_argnums=2)
    for size in (0.02, 0.5, 3.0):
        for e in ([0.95, 0.0], [0.0, -0.95], [0.67, 0.67], [0.0, 0.0]):
            ref = np.asarray(images(jnp.array(e), size, 64))
            got = np.asarray(images(jnp.array(e), size, order))
            np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13 * ref.max())
    e, size = jnp.array([0.95, 0.0]), 0.02
    ref = np.asarray(images(e, size, 64))
    assert np.max(np.abs(np.asarray(images(e, size, 2)) - ref)) > 1e-9 * ref.max()


def test_galaxy_model_psf_errors():
    kw = dict(noise_sigma=0.1, flux=1.0, shape=(8, 8))
    with pytest.raises(ShapesValueError, match="give psf .* or psf_sigma .*, not both"):
        handlers.trace(handlers.seed(galaxy_model, 0)).get_trace(psf=moffat_psf(3.5, 2.0), psf_sigma=0.8, **kw)
    with pytest.raises(ShapesValueError, match="psf must be a PSFMixture"):
        handlers.trace(handlers.seed(galaxy_model, 0)).get_trace(psf=0.8, **kw)
    with pytest.raises(ShapesShapeError, match="covariances"):
        handlers.trace(handlers.seed(galaxy_model, 0)).get_trace(psf=PSFMixture(jnp.ones(2), jnp.ones((3, 2, 2))), **kw)


# --------------------------------------------------------------------------------------
# (f) a fit through the mixture PSF returns the truth (the example's compiled fit)
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def example():
    """``examples/moffat_psf.py`` at a tiny size, with the robust path (its default is ``"fast"``)."""
    path = pathlib.Path(__file__).resolve().parents[1] / "examples" / "moffat_psf.py"
    spec = importlib.util.spec_from_file_location("moffat_psf_example", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main(n=1, snr=60.0, hlr=_EXAMPLE_HLR, shape=GALAXY, psf_shape=STAMP, method="robust", **_EXAMPLE_FIT)


#: The example's fit options here; the noiseless fit below repeats them (and the model's
#: arguments), so it runs the compiled robust program the example made.
_EXAMPLE_FIT = dict(batch_size=1)
_EXAMPLE_HLR = 1.2


def test_robust_fit_of_an_exponential_through_a_moffat_mixture_returns_the_truth(example):
    """Noiseless exp ⊗ (the example's mixture fitted to a GalSim Moffat star), rendered by the
    model's own renderer: the robust MLE is the truth to 1e-6."""
    psf, e_true = example["psf_fit"].psf, example["truth"]
    clean = np.stack([np.asarray(_exp_image(jnp.asarray(e), _EXAMPLE_HLR, psf)) for e in e_true])
    fit = ns.fit_map(galaxy_model, clean, noise_sigma=example["noise_sigma"], psf=psf, profile="exp", size=_EXAMPLE_HLR, flux=1.0,
                     method="robust", **_EXAMPLE_FIT)
    assert np.all(np.asarray(fit.converged))
    np.testing.assert_allclose(np.asarray(fit.params["e"]), e_true, rtol=0, atol=1e-6)


# --------------------------------------------------------------------------------------
# (g) the example
# --------------------------------------------------------------------------------------


def test_moffat_psf_example_runs(example):
    assert example["psf_fit"].converged and example["psf_fit"].residual < PSF_RESIDUAL_LIMIT
    fit = example["fit"]
    assert np.all(np.asarray(fit.converged))
    # at S/N 60 the MLE is within 0.2 of the truth (posterior sd ~ 0.05)
    assert np.all(np.abs(np.asarray(fit.params["e"]) - example["truth"]) < 0.2)
    assert math.isfinite(example["noise_sigma"]) and example["clean"].shape == (1,) + GALAXY


@pytest.mark.slow
def test_fast_path_fits_through_a_psf_mixture():
    """``method="fast"`` takes a ``PSFMixture`` like any fixed model argument (the example's
    default): noiseless exp ⊗ Moffat mixture, the truth to 1e-6."""
    psf = moffat_psf(3.5, 2.0, n_components=3)
    e_true = np.array([[0.3, -0.2], [-0.1, 0.25]])
    clean = np.stack([np.asarray(mixture_image(jnp.asarray(e), 1.5, 1.0, profile_mixture("exp"), shape=GALAXY, psf=psf))
                      for e in e_true])
    fit = ns.fit_map(galaxy_model, clean, noise_sigma=1e-3, psf=psf, profile="exp", size=1.5, flux=1.0, method="fast",
                     batch_size=2)
    assert np.all(np.asarray(fit.converged))
    np.testing.assert_allclose(np.asarray(fit.params["e"]), e_true, rtol=0, atol=1e-6)
