"""Exponential galaxies through a Moffat PSF, simulated by GalSim: fit the PSF image with a
Gaussian mixture (``numpyro_shapes.psf.fit_psf_image``), then fit the galaxies' shapes with that
mixture as the model's PSF (``galaxy_model(psf=...)``).

The PSF image is GalSim's ``Moffat(beta=3.5, fwhm=...)`` drawn with the pixel (a star), with pixel
noise and a cosmic ray, fitted with its inverse-variance map (``weight=``, zero on the cosmic
ray: a bad pixel does not count); the fitted mixture is the PSF before the pixel, which the model convolves with the galaxy before integrating
each pixel exactly. ``size`` is the circularised half-light radius (``docs/realistic.md``).
Needs GalSim (a test dependency).

Run: python examples/moffat_psf.py
"""

import jax

jax.config.update("jax_enable_x64", True)  # derivative-based results need float64

import galsim
import numpy as np

import numpyro_shapes as ns
from numpyro_shapes.psf import PSF_RESIDUAL_LIMIT, fit_psf_image


def main(n: int = 4, snr: float = 20.0, hlr: float = 1.5, fwhm: float = 2.0, beta: float = 3.5, shape=(24, 24),
         psf_shape=(32, 32), n_components: int = 3, method: str = "fast", seed: int = 0, star_snr: float = 3000.0,
         **fit_options) -> dict:
    """Simulate ``n`` exponential galaxies (half-light radius ``hlr`` px) convolved with a Moffat
    PSF (``beta``, ``fwhm`` px) at S/N ``snr``, fit the PSF image (a star at S/N ``star_snr``
    with a cosmic ray, masked by its weight map), then each galaxy's ellipticity (MLE, size and
    flux fixed at the truth). ``fit_options`` go to :func:`~numpyro_shapes.fit_map`.

    Returns a dict with the true ellipticities, the PSF fit (:class:`~numpyro_shapes.psf.PSFFit`),
    the galaxy fit (:class:`~numpyro_shapes.MapFit`), the clean stamps and the noise level.
    """
    moffat = galsim.Moffat(beta=beta, fwhm=fwhm)
    rng = np.random.default_rng(seed)
    star = moffat.drawImage(nx=psf_shape[1], ny=psf_shape[0], scale=1.0).array  # a star: PSF x pixel
    star_sigma = float(np.sqrt(np.sum(star**2))) / star_snr
    star = star + star_sigma * rng.standard_normal(star.shape)
    weight = np.full(star.shape, 1.0 / star_sigma**2)
    star[2, psf_shape[1] - 4] += 5.0 * star.max()  # a cosmic ray in the wing ...
    weight[2, psf_shape[1] - 4] = 0.0  # ... which the star's mask leaves out
    psf_fit = fit_psf_image(star, n_components=n_components, weight=weight)
    print(f"PSF: {n_components} Gaussians, max |model - star| = {psf_fit.residual:.1e} of the peak "
          f"(limit {PSF_RESIDUAL_LIMIT:g}), converged: {psf_fit.converged}")

    ang = rng.uniform(0.0, np.pi, n)
    mod = rng.uniform(0.1, 0.5, n)
    e_true = np.stack([mod * np.cos(2 * ang), mod * np.sin(2 * ang)], axis=1)
    flux = 1.0
    clean = np.stack([
        galsim.Convolve(galsim.Exponential(half_light_radius=hlr, flux=flux).shear(e1=e1, e2=e2), moffat)
        .drawImage(nx=shape[1], ny=shape[0], scale=1.0).array
        for e1, e2 in e_true
    ]).astype(np.float64)
    # the paper's (Miller et al.) S/N: sqrt(sum of squared clean pixels) / sigma_n, of the first galaxy
    noise_sigma = float(np.sqrt(np.sum(clean[0] ** 2))) / snr
    images = clean + noise_sigma * rng.standard_normal(clean.shape)

    fit = ns.fit_map(ns.galaxy_model, images, noise_sigma=noise_sigma, psf=psf_fit.psf, profile="exp", size=hlr,
                     flux=flux, method=method, **fit_options)
    e_fit = np.asarray(fit.params["e"])
    e_err = np.sqrt(np.stack([np.diagonal(c) for c in np.asarray(fit.e_cov())]))
    for et, ef, se in zip(e_true, e_fit, e_err):
        print(f"e true ({et[0]:+.3f}, {et[1]:+.3f})   fit ({ef[0]:+.3f}, {ef[1]:+.3f}) ± ({se[0]:.3f}, {se[1]:.3f})")
    print(f"status: {fit.status_counts()}")
    return {"truth": e_true, "psf_fit": psf_fit, "fit": fit, "clean": clean, "noise_sigma": noise_sigma}


if __name__ == "__main__":
    main()
