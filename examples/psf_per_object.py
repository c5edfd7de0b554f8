"""A PSF that varies from object to object: each galaxy is seen through its own star.

Exponential galaxies (half-light radius 1.5 px) through Moffat PSFs (beta = 3.5) whose FWHM and
ellipticity change across a mock focal plane. Each galaxy's star is its PSF drawn with the pixel
(``psf_image``), as a survey's PSF model gives it at the galaxy's position. Two routes, the same
fits:

* in Python, ``fit_map(..., psf=per_galaxy([pixel_psf(star) for star in stars]))`` then
  ``correct`` (``docs/api/fit.md``, "A PSF per object");
* the catalogue runner on an ``.npz`` with ``psf`` of shape ``(n, py, px)`` and
  ``psf_model="pixel"`` (``docs/survey.md``, "Input"); from the shell,
  ``numpyro-shapes fit stamps.npz shapes.parquet --profile exp --size 1.5 --flux 2 --psf-model pixel``.

And a third, analytic one: the catalogue runner with ``psf_model="mixture"`` (the default)
fits a 3-Gaussian mixture to each object's star and renders each galaxy through its own
mixture (``docs/survey.md``, "One PSF per object"); its modes agree with the pixel route's to a
small fraction of their errors, and its ``psf_residual`` column says how well each star was
followed.

Run: python examples/psf_per_object.py [n_galaxies]
"""

import sys
import tempfile
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np

from numpyro_shapes import catalogue, correct, fit_map, galaxy_model, per_galaxy
from numpyro_shapes.pixel_psf import pixel_psf, pixel_psf_image
from numpyro_shapes.profiles import PSFMixture, profile_mixture
from numpyro_shapes.psf import moffat_psf, psf_image

HLR, FLUX, SHAPE, STAR = 1.5, 2.0, (16, 16), (21, 21)


def field_psf(x: float, y: float) -> PSFMixture:
    """The PSF at focal-plane position ``(x, y)`` in ``[0, 1]^2``: a Moffat (beta = 3.5, as its
    3-Gaussian mixture) whose FWHM grows from 1.8 to 2.6 px towards a corner and whose
    ellipticity points radially, up to |e| = 0.08."""
    m = moffat_psf(3.5, 1.8 + 0.8 * np.hypot(x, y) / np.sqrt(2.0), n_components=3)
    r2 = (x - 0.5) ** 2 + (y - 0.5) ** 2
    phi = np.arctan2(y - 0.5, x - 0.5)
    e = 0.16 * r2 * np.array([np.cos(2 * phi), np.sin(2 * phi)])
    shear = np.array([[1.0 + e[0], e[1]], [e[1], 1.0 - e[0]]])  # the distortion of every component
    return PSFMixture(m.amplitudes, jnp.einsum("ab,lbc,dc->lad", jnp.asarray(np.linalg.cholesky(shear)), m.covariances,
                                               jnp.asarray(np.linalg.cholesky(shear))))


def main(n: int = 8, snr: float = 40.0, workdir: str | None = None, seed: int = 0) -> dict:
    """Simulate ``n`` galaxies each with its own star, fit them both ways, return the results."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0.0, 1.0, (n, 2))
    mod, ang = rng.uniform(0.0, 0.5, n), rng.uniform(0.0, np.pi, n)
    e = np.stack([mod * np.cos(2 * ang), mod * np.sin(2 * ang)], axis=1)
    stars = np.stack([np.asarray(psf_image(field_psf(*p), shape=STAR)) for p in pos])
    psfs = [pixel_psf(s) for s in stars]
    clean = np.stack([np.asarray(pixel_psf_image(jnp.asarray(ei), HLR, FLUX, profile_mixture("exp"), s, shape=SHAPE))
                      for ei, s in zip(e, psfs)])
    sigma = np.sqrt(np.sum(clean**2, axis=(1, 2))) / snr
    images = clean + sigma[:, None, None] * rng.standard_normal(clean.shape)

    kw = dict(profile="exp", size=HLR, flux=FLUX)
    fit = fit_map(galaxy_model, images, noise_sigma=sigma, psf=per_galaxy(psfs), **kw)
    cor = correct(fit)
    print(f"fit_map through each galaxy's own star: {fit.status_counts()['CONVERGED']} of {n} converged")
    err = np.asarray(cor.estimate) - e
    print(f"rms(corrected e - true e): {np.sqrt(np.nanmean(err**2)):.3e} (S/N {snr:g})")

    work = Path(workdir or tempfile.mkdtemp(prefix="psf_per_object_"))
    np.savez(work / "stamps.npz", images=images, noise_sigma=sigma, psf=stars)
    catalogue.run_catalogue(work / "stamps.npz", work / "shapes.parquet", estimators="mle", psf_model="pixel", overwrite=True,
                            progress=False, **kw)
    table = catalogue.read_table(work / "shapes.parquet")
    e_cat = np.stack([table.column("mle_e1").to_numpy(), table.column("mle_e2").to_numpy()], axis=1)
    print(f"catalogue runner, one star per object: max |e_catalogue - e_fit_map| = {np.max(np.abs(e_cat - np.asarray(fit.params['e']))):.1e}")
    catalogue.run_catalogue(work / "stamps.npz", work / "shapes_mixture.parquet", estimators="mle", psf_model="mixture",
                            psf_components=3, overwrite=True, progress=False, **kw)
    mixture = catalogue.read_table(work / "shapes_mixture.parquet")
    e_mix = np.stack([mixture.column("mle_e1").to_numpy(), mixture.column("mle_e2").to_numpy()], axis=1)
    print(f"catalogue runner, a mixture fitted to each star: max |e_mixture - e_pixels| = {np.max(np.abs(e_mix - e_cat)):.1e}, "
          f"largest star residual {np.nanmax(mixture.column('psf_residual').to_numpy()):.1e}")
    return {"e_true": e, "fit": fit, "corrected": cor, "table": table, "e_catalogue": e_cat, "stars": stars,
            "mixture_table": mixture, "e_mixture": e_mix}


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 8)
