"""Approximation error of the Gaussian-mixture profile tables against GalSim's true profiles.

For each profile (exp, dev, Sérsic at several n, most of them off the fitting grid) the
mixture ``numpyro_shapes.profiles.profile_mixture(...)`` and the true
``galsim.Exponential`` / ``DeVaucouleurs`` / ``Sersic`` (same half-light radius, same
``.shear(e1=, e2=)``) are both convolved with a Moffat PSF (beta 3.5) and drawn by GalSim with
the pixel (``method="auto"``, tight GSParams: folding 1e-4, maxk 1e-5, k/x-value 1e-7). The
mixture is drawn by GalSim too (a ``galsim.Sum`` of sheared Gaussians), because the package has
no Moffat PSF yet; that the package renders the same mixture to 1e-10 of the peak is
``tests/test_profiles.py::test_mixture_render_matches_galsim_sum_of_sheared_gaussians``.

Grid: |e| in {0, 0.35, 0.7} (position angle 20 deg), half-light radius {0.5, 1, 2, 3} px, PSF
FWHM {1, 2, 3} px. Reported: max |mixture - truth| / max(truth) per profile, worst over the
grid and per PSF FWHM. Writes ``benchmarks/results/profile_accuracy.json`` and prints markdown.

    python benchmarks/profile_accuracy.py
"""

from __future__ import annotations

import json
import math
import pathlib
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import galsim
import numpy as np

from numpyro_shapes.profiles import profile_mixture

E_MODULI = (0.0, 0.35, 0.7)
HLRS = (0.5, 1.0, 2.0, 3.0)
FWHMS = (1.0, 2.0, 3.0)
PROFILES = [("exp", None), ("dev", None)] + [("sersic", n) for n in (0.5, 0.505, 0.55, 0.7, 1.0, 1.5, 2.5, 3.5, 5.0, 6.0)]
GSP = galsim.GSParams(folding_threshold=1e-4, maxk_threshold=1e-5, kvalue_accuracy=1e-7, xvalue_accuracy=1e-7,
                      maximum_fft_size=16384)
OUT = pathlib.Path(__file__).resolve().parent / "results" / "profile_accuracy.json"


def truth(profile, n, hlr):
    if profile == "exp":
        return galsim.Exponential(half_light_radius=hlr, gsparams=GSP)
    if profile == "dev":
        return galsim.DeVaucouleurs(half_light_radius=hlr, gsparams=GSP)
    return galsim.Sersic(n, half_light_radius=hlr, gsparams=GSP)


def mixture(mix, hlr):
    return galsim.Sum([galsim.Gaussian(sigma=math.sqrt(float(v)) * hlr, flux=float(a), gsparams=GSP)
                       for a, v in zip(np.asarray(mix.amplitudes), np.asarray(mix.variances))], gsparams=GSP)


def main() -> dict:
    rows, t0 = [], time.time()
    for profile, n in PROFILES:
        mix = profile_mixture(profile, n)
        for mod in E_MODULI:
            e1, e2 = mod * math.cos(2 * math.radians(20)), mod * math.sin(2 * math.radians(20))
            for hlr in HLRS:
                for fwhm in FWHMS:
                    psf = galsim.Moffat(beta=3.5, fwhm=fwhm, gsparams=GSP)
                    size = int(2 * math.ceil(4 * hlr * (1 + mod) / math.sqrt(1 - mod**2) + 2 * fwhm)) + 8
                    kw = dict(nx=size, ny=size, scale=1.0, dtype=float)
                    a = galsim.Convolve(mixture(mix, hlr).shear(e1=e1, e2=e2), psf, gsparams=GSP).drawImage(**kw).array
                    b = galsim.Convolve(truth(profile, n, hlr).shear(e1=e1, e2=e2), psf, gsparams=GSP).drawImage(**kw).array
                    rows.append(dict(profile=profile, n=n, e=mod, hlr=hlr, fwhm=fwhm, stamp=size,
                                     max_abs_diff_over_peak=float(np.max(np.abs(a - b)) / np.max(b))))
    summary = []
    for profile, n in PROFILES:
        mine = [r for r in rows if r["profile"] == profile and r["n"] == n]
        worst = max(mine, key=lambda r: r["max_abs_diff_over_peak"])
        by_fwhm = {f: max(r["max_abs_diff_over_peak"] for r in mine if r["fwhm"] == f) for f in FWHMS}
        summary.append(dict(profile=profile, n=n, K=int(profile_mixture(profile, n).amplitudes.shape[0]),
                            worst=worst["max_abs_diff_over_peak"], worst_at=dict(e=worst["e"], hlr=worst["hlr"], fwhm=worst["fwhm"]),
                            worst_by_fwhm={str(k): v for k, v in by_fwhm.items()}))
    record = dict(
        benchmark="profile_accuracy", date=time.strftime("%Y-%m-%d"), seconds=round(time.time() - t0, 1),
        galsim=galsim.__version__, python=platform.python_version(),
        grid=dict(e=E_MODULI, hlr=HLRS, fwhm=FWHMS, psf="Moffat beta=3.5", position_angle_deg=20),
        summary=summary, rows=rows,
    )
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(record, indent=1))
    print("| profile | K | worst max\\|Δ\\|/peak | at (\\|e\\|, r½, FWHM) | FWHM 1 | FWHM 2 | FWHM 3 |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for s in summary:
        name = s["profile"] if s["n"] is None else f"sersic n={s['n']:g}"
        w = s["worst_at"]
        f = s["worst_by_fwhm"]
        print(f"| {name} | {s['K']} | {s['worst']:.1e} | ({w['e']:g}, {w['hlr']:g}, {w['fwhm']:g}) | "
              f"{f['1.0']:.1e} | {f['2.0']:.1e} | {f['3.0']:.1e} |")
    print(f"\n{len(rows)} cases in {record['seconds']} s; wrote {OUT}")
    return record


if __name__ == "__main__":
    main()
