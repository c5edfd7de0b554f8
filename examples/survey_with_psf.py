"""A survey file with its PSF: exponential galaxies and one star image in an ``.npz``, fitted
by the catalogue runner, which fits the star with a Gaussian mixture and convolves every galaxy
model with it (``docs/survey.md``, "A PSF for the file").

The same run from the shell is
``numpyro-shapes fit stamps.npz shapes.parquet --profile exp --size 1.5 --flux 2 --estimators mle``.
The stamps are rendered by the package (no GalSim needed): exponentials of half-light radius
1.5 px through a Moffat PSF (beta = 3.5, FWHM 2 px, as its 3-Gaussian mixture), and the star
is that PSF drawn with the pixel.

Run: python examples/survey_with_psf.py [n_galaxies]
"""

import sys
import tempfile
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np

from numpyro_shapes import catalogue
from numpyro_shapes.profiles import mixture_image, profile_mixture
from numpyro_shapes.psf import moffat_psf, psf_image

HLR, FLUX, SHAPE = 1.5, 2.0, (16, 16)


def write_stamps(path: Path, e: np.ndarray, snr: float | None, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Exponential galaxies of ellipticities ``e`` through the Moffat mixture, noise at S/N
    ``snr`` (``None``: noise-free, weighted as at S/N 40), and the star, as one ``.npz``."""
    psf = moffat_psf(3.5, 2.0, n_components=3)
    clean = np.stack([np.asarray(mixture_image(jnp.asarray(ei), HLR, FLUX, profile_mixture("exp"), shape=SHAPE, psf=psf))
                      for ei in e])
    sigma = np.sqrt(np.sum(clean**2, axis=(1, 2))) / (snr or 40.0)
    noise = np.random.default_rng(seed).standard_normal(clean.shape) * sigma[:, None, None] if snr else 0.0
    star = np.asarray(psf_image(psf, shape=(21, 21)))
    np.savez(path, images=clean + noise, noise_sigma=sigma, psf=star, e1_true=e[:, 0], e2_true=e[:, 1])
    return clean, sigma


def main(n: int = 16, snr: float | None = 40.0, workdir: str | None = None, chunk_size: int = 16, progress: bool = False) -> dict:
    """Write ``n`` stamps with their PSF image, fit them (MLE, ``profile="exp"``), summarise."""
    work = Path(workdir or tempfile.mkdtemp(prefix="survey_with_psf_"))
    stamps, table_path = work / "stamps.npz", work / "shapes.parquet"
    rng = np.random.default_rng(1)
    mod, ang = rng.uniform(0.0, 0.5, n), rng.uniform(0.0, np.pi, n)
    e = np.stack([mod * np.cos(2 * ang), mod * np.sin(2 * ang)], axis=1)
    _, sigma = write_stamps(stamps, e, snr)
    summary = catalogue.run_catalogue(stamps, table_path, estimators="mle", profile="exp", size=HLR, flux=FLUX,
                                      chunk_size=chunk_size, overwrite=True, keep_parts=True, progress=progress)
    table = catalogue.read_table(table_path)
    e_fit = np.stack([table.column("mle_e1").to_numpy(), table.column("mle_e2").to_numpy()], axis=1)
    valid = table.column("mle_valid").to_numpy()
    print(f"PSF image fitted to {summary.psf_residual:.1e} of its peak; {summary.status_counts['mle']}")
    print(f"rms(e_fit - e_true) over {int(valid.sum())} valid fits: {np.sqrt(np.mean((e_fit[valid] - e[valid]) ** 2)):.2e}")
    return {"summary": summary, "table": table, "e_true": e, "e_fit": e_fit, "valid": valid, "sigma": sigma,
            "parts": work / "shapes.parquet.parts"}


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 16, progress=True)
