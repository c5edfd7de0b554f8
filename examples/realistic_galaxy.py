"""Realistic galaxies: simulate an exponential disc (a Gaussian mixture, rendered pixel-exactly by
the package, no GalSim needed) behind a Gaussian PSF and fit its shape with ``profile="exp"``.

``size`` is the circularised half-light radius for every profile other than the paper's
Gaussian (``docs/realistic.md``).

Run: python examples/realistic_galaxy.py
"""

import jax

jax.config.update("jax_enable_x64", True)  # derivative-based results need float64

import jax.numpy as jnp
import numpy as np

import numpyro_shapes as ns
from numpyro_shapes.profiles import mixture_image, profile_mixture


def main(n: int = 4, snr: float = 40.0, size: float = 1.5, psf_sigma: float = 0.8, shape=(16, 16), seed: int = 0) -> dict:
    """Simulate ``n`` exponential galaxies at S/N ``snr`` and fit their ellipticity (MLE).

    Returns a dict with the true ellipticities, the fit (:class:`~numpyro_shapes.MapFit`),
    the clean stamps and the noise level.
    """
    rng = np.random.default_rng(seed)
    ang = rng.uniform(0.0, np.pi, n)
    mod = rng.uniform(0.1, 0.5, n)
    e_true = jnp.asarray(np.stack([mod * np.cos(2 * ang), mod * np.sin(2 * ang)], axis=1))
    flux = 1.0
    exp = profile_mixture("exp")
    clean = jax.vmap(lambda e: mixture_image(e, size, flux, exp, shape=shape, psf=psf_sigma))(e_true)
    # the paper's (Miller et al.) S/N: sqrt(sum of squared clean pixels) / sigma_n
    noise_sigma = float(jnp.sqrt(jnp.sum(clean[0] ** 2))) / snr
    key = jax.random.PRNGKey(seed)
    images = clean + noise_sigma * jax.random.normal(key, clean.shape)
    fit = ns.fit_map(ns.galaxy_model, images, noise_sigma=noise_sigma, profile="exp", size=size, flux=flux,
                     psf_sigma=psf_sigma, method="robust")
    e_fit = np.asarray(fit.params["e"])
    for et, ef in zip(np.asarray(e_true), e_fit):
        print(f"e true ({et[0]:+.3f}, {et[1]:+.3f})   fit ({ef[0]:+.3f}, {ef[1]:+.3f})")
    print(f"converged: {np.asarray(fit.converged).tolist()}")
    return {"truth": e_true, "fit": fit, "clean": clean, "noise_sigma": noise_sigma}


if __name__ == "__main__":
    main()
