"""Exponential galaxies through an Airy PSF (a diffraction-limited telescope), simulated by
GalSim, fitted with the star's own pixels as the PSF (``numpyro_shapes.pixel_psf``, convolved by
FFT) and, beside it, with a Gaussian mixture fitted to the same star (which cannot follow the
Airy's rings: ``docs/api/psf.md``).

The star is GalSim's ``Airy`` drawn with the pixel; ``pixel_psf(star)`` normalises it to unit
sum, so the light of the PSF beyond the star's stamp is not in the model: the flux is left free
(a flat prior). ``size`` is the circularised half-light radius, fixed at the truth. Needs GalSim
(a test dependency).

Run: python examples/pixel_psf.py
"""

import warnings

import jax

jax.config.update("jax_enable_x64", True)  # derivative-based results need float64

import galsim
import numpy as np
import numpyro.distributions as dist
from numpyro.distributions import constraints

import numpyro_shapes as ns
from numpyro_shapes.errors import PSFFitWarning
from numpyro_shapes.pixel_psf import pixel_psf
from numpyro_shapes.psf import fit_psf_image


def main(n: int = 4, snr: float | None = None, hlr: float = 1.5, fwhm: float = 2.0, shape=(20, 20),
         star_shape=(32, 32), n_components: int = 3, seed: int = 0, **fit_options) -> dict:
    """Simulate ``n`` exponential galaxies (half-light radius ``hlr`` px) through an Airy PSF of
    FWHM ``fwhm`` px (noise-free, or at S/N ``snr``), and fit each one's ellipticity and flux
    twice: through ``pixel_psf(star)`` and through an ``n_components``-Gaussian mixture fitted
    to the star. ``fit_options`` go to :func:`~numpyro_shapes.fit_map`.

    Returns a dict with the true ellipticities, both fits (:class:`~numpyro_shapes.MapFit`)
    under ``"pixel"`` and ``"mixture"``, the star (``galsim.Image``) and its mixture fit
    (:class:`~numpyro_shapes.psf.PSFFit`) under ``"star"`` and ``"psf_fit"``.
    """
    airy = galsim.Airy(lam_over_diam=fwhm / galsim.Airy(lam_over_diam=1.0).fwhm)
    star = airy.drawImage(nx=star_shape[1], ny=star_shape[0], scale=1.0)  # a star: PSF x pixel
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PSFFitWarning)  # the mixture misses the rings; it says so
        mixture = fit_psf_image(star, n_components=n_components)
    print(f"mixture: {n_components} Gaussians, max |model - star| = {mixture.residual:.1e} of the peak")

    rng = np.random.default_rng(seed)
    ang = rng.uniform(0.0, np.pi, n)
    mod = rng.uniform(0.1, 0.5, n)
    e_true = np.stack([mod * np.cos(2 * ang), mod * np.sin(2 * ang)], axis=1)
    clean = np.stack([
        galsim.Convolve(galsim.Exponential(half_light_radius=hlr).shear(e1=e1, e2=e2), airy)
        .drawImage(nx=shape[1], ny=shape[0], scale=1.0).array
        for e1, e2 in e_true
    ]).astype(np.float64)
    # the paper's (Miller et al.) S/N: sqrt(sum of squared clean pixels) / sigma_n (noise-free: weights at S/N 20)
    noise_sigma = float(np.sqrt(np.sum(clean[0] ** 2))) / (snr or 20.0)
    images = clean if snr is None else clean + noise_sigma * rng.standard_normal(clean.shape)

    fits = {}
    for name, psf in (("pixel", pixel_psf(star)), ("mixture", mixture.psf)):
        fits[name] = ns.fit_map(ns.galaxy_model, images, noise_sigma=noise_sigma, psf=psf, profile="exp", size=hlr,
                                flux=dist.ImproperUniform(constraints.real, (), ()), **fit_options)
        err = np.asarray(fits[name].params["e"]) - e_true
        print(f"{name:>8} PSF: max |e - e_true| = {np.max(np.abs(err)):.1e}, status {fits[name].status_counts()}")
    return {"truth": e_true, **fits, "star": star, "psf_fit": mixture}


if __name__ == "__main__":
    main()
