r"""Accuracy of the Gaussian-mixture PSFs of ``numpyro_shapes/psf.py`` against GalSim (the tables of
``docs/api/psf.md``).

1. ``moffat_psf(beta, fwhm, n_components=K)`` against ``galsim.Moffat(beta, fwhm=fwhm)`` for
   beta in {2.5, 3.5, 4.765} and K in {3, ..., 6}, FWHM {1, 2, 3} px: the star (drawn with the
   pixel on 25 x 25 and 32 x 32 stamps, so both sampling phases), a galaxy through it (the
   10-component ``profile_mixture("sersic", n=1)``, an exponential whose own table error is
   below 1e-5, so what is left is the PSF's; half-light radius {0.5, 1, 2} px, three
   ellipticities, 24 x 24), the largest enclosed-flux error $\max_R |F_M(R) - F(R)|$ and the
   flux beyond 5 FWHM of the Moffat and of the mixture;
2. ``fit_psf_image`` of GalSim Moffat(3.5) stars (25 x 25 and 32 x 32, FWHM 1, 2, 3 px,
   1 to 4 Gaussians): its residual, iterations and flux, and an exponential galaxy through the
   fitted mixture against GalSim's ``Exponential ⊗ Moffat`` (with the ``"exp"`` table, what a
   user fits, and with the Sérsic-1 table); then a FWHM 1 px star drawn at pixel scale 0.5 and
   0.25 (oversampled).

Every GalSim drawing includes the pixel (``method="auto"``) with GSParams tight to ~1e-7 of the
peak. Prints markdown; about three minutes on the 2-core machine.

    python tools/psf_accuracy.py
"""

from __future__ import annotations

import time
import warnings

import jax

jax.config.update("jax_enable_x64", True)

import galsim
import jax.numpy as jnp
import numpy as np

from numpyro_shapes.profiles import mixture_image, profile_mixture
from numpyro_shapes.psf import fit_psf_image, moffat_fwhm_to_alpha, moffat_mixture, moffat_psf, psf_image

GSP = galsim.GSParams(folding_threshold=1e-4, maxk_threshold=1e-5, kvalue_accuracy=1e-7, xvalue_accuracy=1e-7,
                      maximum_fft_size=16384)
FWHMS = (1.0, 2.0, 3.0)
GALAXIES = ((0.5, (0.3, -0.2)), (1.0, (0.0, 0.0)), (2.0, (-0.4, 0.5)))
GAL_STAMP = (24, 24)


def galaxy_error(psf_profile, psf_mixture, table) -> float:
    worst = 0.0
    for hlr, e in GALAXIES:
        gal = galsim.Exponential(half_light_radius=hlr, gsparams=GSP).shear(e1=e[0], e2=e[1])
        truth = galsim.Convolve(gal, psf_profile, gsparams=GSP).drawImage(nx=GAL_STAMP[1], ny=GAL_STAMP[0], scale=1.0,
                                                                          dtype=float).array
        mine = np.asarray(mixture_image(jnp.asarray(e), hlr, 1.0, table, shape=GAL_STAMP, psf=psf_mixture))
        worst = max(worst, float(np.max(np.abs(mine - truth)) / truth.max()))
    return worst


def moffat_table() -> None:
    print("| beta | K | star, FWHM 1 / 2 / 3 px | galaxy, FWHM 1 / 2 / 3 px | max \\|F_M - F\\| | flux beyond 5 FWHM: Moffat / mixture |")
    print("| --- | --- | --- | --- | --- | --- |")
    sersic1 = profile_mixture("sersic", 1.0)
    for beta in (2.5, 3.5, 4.765):
        for k in (3, 4, 5, 6):
            star, gal = [], []
            for fwhm in FWHMS:
                moffat = galsim.Moffat(beta=beta, fwhm=fwhm, gsparams=GSP)
                mix = moffat_psf(beta, fwhm, n_components=k)
                w = 0.0
                for n in (25, 32):
                    ref = moffat.drawImage(nx=n, ny=n, scale=1.0, dtype=float).array
                    w = max(w, float(np.max(np.abs(np.asarray(psf_image(mix, shape=(n, n))) - ref)) / ref.max()))
                star.append(w)
                gal.append(galaxy_error(moffat, mix, sersic1))
            m = moffat_mixture(beta, k)
            a, v = np.asarray(m.amplitudes), np.asarray(m.variances)
            r = np.geomspace(1e-3, 200.0, 4000)
            a2 = moffat_fwhm_to_alpha(beta, 1.0) ** 2
            f_true = -np.expm1((1.0 - beta) * np.log1p(r * r / a2))
            f_mix = np.sum(a * -np.expm1(-0.5 * r[:, None] ** 2 / v), axis=1)
            out_true = (1.0 + 25.0 / a2) ** (1.0 - beta)
            out_mix = float(np.sum(a * np.exp(-12.5 / v)))
            print(f"| {beta:g} | {k} | {' / '.join(f'{x:.1e}' for x in star)} | {' / '.join(f'{x:.1e}' for x in gal)} | "
                  f"{np.max(np.abs(f_mix - f_true)):.1e} | {out_true:.1e} / {out_mix:.1e} |")


def image_fits() -> None:
    print("\n| stamp | K | residual, FWHM 1 / 2 / 3 px | iterations | flux | exp galaxy (\"exp\" table), FWHM 1 / 2 / 3 | same, Sérsic-1 table |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    exp, sersic1 = profile_mixture("exp"), profile_mixture("sersic", 1.0)
    for n in (25, 32):
        for k in (1, 2, 3, 4):
            res, its, flux, g_exp, g_ser = [], [], [], [], []
            for fwhm in FWHMS:
                moffat = galsim.Moffat(beta=3.5, fwhm=fwhm, gsparams=GSP)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    fit = fit_psf_image(moffat.drawImage(nx=n, ny=n, scale=1.0, dtype=float), n_components=k)
                res.append(fit.residual)
                its.append(fit.iterations)
                flux.append(fit.flux)
                g_exp.append(galaxy_error(moffat, fit.psf, exp))
                g_ser.append(galaxy_error(moffat, fit.psf, sersic1))
            print(f"| {n} | {k} | {' / '.join(f'{x:.1e}' for x in res)} | {' / '.join(map(str, its))} | "
                  f"{' / '.join(f'{x:.5f}' for x in flux)} | {' / '.join(f'{x:.1e}' for x in g_exp)} | "
                  f"{' / '.join(f'{x:.1e}' for x in g_ser)} |")
    print("\n| FWHM 1 px star drawn at pixel scale | stamp | residual | exp galaxy (\"exp\" table) | Sérsic-1 table |")
    print("| --- | --- | --- | --- | --- |")
    moffat = galsim.Moffat(beta=3.5, fwhm=1.0, gsparams=GSP)
    for scale, n in ((1.0, 25), (0.5, 50), (0.25, 100)):
        fit = fit_psf_image(moffat.drawImage(nx=n, ny=n, scale=scale, dtype=float))
        print(f"| {scale:g} | {n} x {n} | {fit.residual:.1e} | {galaxy_error(moffat, fit.psf, exp):.1e} | "
              f"{galaxy_error(moffat, fit.psf, sersic1):.1e} |")


def main() -> None:
    t0 = time.time()
    moffat_table()
    image_fits()
    print(f"\n{time.time() - t0:.0f} s, GalSim {galsim.__version__}")


if __name__ == "__main__":
    main()
