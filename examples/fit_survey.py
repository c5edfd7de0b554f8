"""A survey catalogue in miniature: write a FITS stamp file, fit it, read the table back.

The same run from the shell is ``numpyro-shapes fit stamps.fits shapes.parquet``; add
``--dask 2`` (or ``--scheduler ADDRESS``) to spread the chunks over Dask workers.

Run: python examples/fit_survey.py [n_galaxies]
"""

import sys
import tempfile
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np
from astropy.io import fits

from numpyro_shapes import catalogue, sims


def write_stamps(path: Path, n: int, snr: float = 40.0, seed: int = 0) -> np.ndarray:
    """The paper's stamps (10x10, r = 1.2, I0 = 1) for a ring of |e| = 0.3, as a FITS file:
    an ``IMAGES`` cube, a ``NOISE`` extension (sigma per object) and a ``META`` table."""
    e = np.asarray(sims.ring(max(n, 2), 0.3))[:n]
    stamps = sims.noisy_stamps(jax.random.PRNGKey(seed), e, snr=snr)
    sigma = np.full(n, float(stamps.noise_sigma))
    meta = fits.BinTableHDU.from_columns([
        fits.Column(name="id", format="K", array=np.arange(n) + 10_000),
        fits.Column(name="e1_true", format="D", array=e[:, 0]),
        fits.Column(name="e2_true", format="D", array=e[:, 1]),
    ], name="META")
    fits.HDUList([fits.PrimaryHDU(), fits.ImageHDU(np.asarray(stamps.image), name="IMAGES"),
                  fits.ImageHDU(sigma, name="NOISE"), meta]).writeto(path, overwrite=True)
    return e


def main(n: int = 64, workdir: str | None = None, chunk_size: int = 16, progress: bool = False) -> dict:
    """Write ``n`` stamps, run the catalogue runner in-process, summarise the table."""
    work = Path(workdir or tempfile.mkdtemp(prefix="fit_survey_"))
    stamps, table_path = work / "stamps.fits", work / "shapes.parquet"
    e_true = write_stamps(stamps, n)
    summary = catalogue.run_catalogue(stamps, table_path, chunk_size=chunk_size, overwrite=True, progress=progress)
    table = catalogue.read_table(table_path)
    out = {"summary": summary, "table": table, "e_true": e_true}
    print(f"{summary.n_objects} objects, {summary.n_chunks} chunks, {summary.fit_rate:.0f} objects/s")
    for est in ("map", "mle"):
        valid = table.column(f"{est}_valid").to_numpy()
        raw = table.column(f"{est}_e1").to_numpy()[valid]
        cor = table.column(f"{est}_e1_corr").to_numpy()[valid]
        print(f"{est}: {summary.status_counts[est]}  <e1> raw {raw.mean():+.4f}  corrected {cor.mean():+.4f}  (truth 0)")
        out[est] = {"mean_e1": float(raw.mean()), "mean_e1_corr": float(cor.mean()), "n_valid": int(valid.sum())}
    return out


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 64, progress=True)
