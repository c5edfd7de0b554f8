"""Shear bias on GalSim simulations: exponential galaxies through a Moffat PSF.

Nobody in this project wrote the renderer of these stamps: GalSim draws
``Exponential(half_light_radius) .shear(e_s) .shear(g) ⊗ Moffat(beta, fwhm)`` with the pixel
(``method="auto"``), and the package fits them with its own model, a 6-Gaussian exponential
through a 5-Gaussian mixture fitted to an image of the star (``psf.fit_psf_image``), integrated
over the pixels exactly. Beside it, in the same run and on the same stamps, GalSim's
``hsm.EstimateShear`` with REGAUSS and KSB and the same star image.

The simulation (docs/realistic.md, "Shear bias on GalSim simulations"):

* intrinsic ellipticities (distortions) from the prior ``p(|e|) ∝ (1-|e|²) exp(-|e|²/2σ_e²)``,
  σ_e = 0.3, in 90°-rotated pairs (``sims.rotated_pairs``); half-light radii log-normal
  (median ``--hlr`` px, log-width 0.3, clipped to [0.5, 2] times the median); sub-pixel
  centroid offsets uniform in ±0.5 px; pair partners share size and offset;
* four constant shears (+g, 0), (-g, 0), (0, +g), (0, -g), g = 0.02, applied to the *same*
  galaxies with the *same* noise field (paired noise), so that shape noise and the noise
  common to the shears cancel in m and c; and every noisy stamp twice, with the noise field
  +n and -n (antithetic noise), which cancels the part of the shear response linear in the
  noise (groups of 4: a rotated pair, each with ±n);
* Gaussian pixel noise, per galaxy σ_k = ‖clean_k‖ / ν at zero shear (the paper's S/N ν,
  ``(Σ_p I_p²)^{1/2}/σ``), for each ν in ``--snr``; and a noise-free run (the same stamps,
  fitted with the ν = 20 noise level as weights), which measures the model bias (the mixture
  and PSF approximations) apart from the noise bias.

Estimators, all 6 parameters free (e, half-light radius, flux, centroid), ``fit_map(method="fast")``:

* ``MLE``: flat priors on everything (improper on size > 0, flux and centroid: a proper prior's
  pull on the size moves e by 2 % at S/N 20, docs/realistic.md);
* ``MAP``: the same with the ellipticity prior σ_e = 0.3 on e;
* each raw and corrected (``bias.correct(order=1)``; ``order=2`` on the first ``--order2``
  galaxies, where it is affordable, with raw and order 1 on the same subset beside it).

m and c from ``shear.multiplicative_bias`` (per-galaxy least squares over the four shears;
errors from the scatter of rotated pairs), with responsivity ``R = 2(1 - <|e_s|²>/2)`` of the
sample's own intrinsic shapes for the distortions (ours, REGAUSS) and ``R = 1`` for KSB's shear
estimates. ``m_ref`` is the same fit to the exact lensed intrinsic shapes (non-linear response
of this sample, O(g²)); the estimator's bias is ``m - m_ref``, with the paired error ``dm_err``.
A galaxy whose fit (or hsm) fails at any shear is excluded from that estimator's m, and counted.

Prints a markdown table per S/N and writes a JSON record.

    python benchmarks/bench_realistic.py --snr 10,20,40 --n-groups 128 --order2 64 \\
        --out benchmarks/results/realistic.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import galsim  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import numpyro.distributions as dist  # noqa: E402
from numpyro.distributions import constraints  # noqa: E402

import numpyro_shapes as ns  # noqa: E402
from numpyro_shapes import shear, sims  # noqa: E402
from numpyro_shapes.bias import correct  # noqa: E402
from numpyro_shapes.pixel_psf import pixel_psf  # noqa: E402
from numpyro_shapes.psf import fit_psf_image  # noqa: E402

G = 0.02
SHEARS = np.array([[G, 0.0], [-G, 0.0], [0.0, G], [0.0, -G]])
SIGMA_E = 0.3


def _galaxies(seed: int, n_groups: int, hlr: float) -> dict:
    """Intrinsic shapes in rotated pairs, sizes and offsets (shared by a pair): ``2 n_groups`` galaxies."""
    rng = np.random.default_rng(seed)
    e_s = np.asarray(sims.rotated_pairs(sims.population(jax.random.PRNGKey(seed), n_groups, SIGMA_E)))
    r = np.clip(hlr * np.exp(0.3 * rng.standard_normal(n_groups)), 0.5 * hlr, 2.0 * hlr)
    off = rng.uniform(-0.5, 0.5, (n_groups, 2))
    return {"e_s": e_s, "hlr": np.repeat(r, 2), "offset": np.repeat(off, 2, axis=0)}


def _draw(gal: dict, g: np.ndarray, psf: galsim.GSObject, shape: tuple[int, int]) -> np.ndarray:
    """GalSim stamps ``(n, ny, nx)`` of unit-flux exponentials, sheared by e_s then by g."""
    out = np.empty((len(gal["hlr"]),) + shape)
    for k, ((e1, e2), r, (dx, dy)) in enumerate(zip(gal["e_s"], gal["hlr"], gal["offset"])):
        prof = galsim.Exponential(half_light_radius=r).shear(e1=e1, e2=e2)
        if g[0] or g[1]:
            prof = prof.shear(g1=g[0], g2=g[1])
        out[k] = galsim.Convolve(prof, psf).drawImage(nx=shape[1], ny=shape[0], scale=1.0,
                                                      offset=(dx, dy)).array
    return out


def _hsm(images: np.ndarray, sigma: np.ndarray, star: galsim.Image, method: str) -> tuple[np.ndarray, np.ndarray]:
    """``hsm.EstimateShear`` per stamp: REGAUSS's corrected distortion, KSB's shear estimate."""
    e = np.full((len(images), 2), np.nan)
    for k, (im, s) in enumerate(zip(images, sigma)):
        res = galsim.hsm.EstimateShear(galsim.Image(im, scale=1.0), star, sky_var=float(s) ** 2,
                                       shear_est=method, strict=False)
        if res.error_message == "" and res.correction_status == 0:
            e[k] = (res.corrected_e1, res.corrected_e2) if method == "REGAUSS" else (res.corrected_g1, res.corrected_g2)
    return e, np.all(np.isfinite(e), axis=1)


def _model_kwargs(prior) -> dict:
    """The exponential model, ``prior`` on e, flat (improper) priors on size, flux and centroid."""
    return dict(prior=prior, profile="exp", size=dist.ImproperUniform(constraints.positive, (), ()),
                flux=dist.ImproperUniform(constraints.real, (), ()),
                centroid=dist.ImproperUniform(constraints.real, (), (2,)))


def _take(fit: ns.MapFit, idx: np.ndarray) -> ns.MapFit:
    """The galaxies ``idx`` of a fit (every batched field)."""
    return fit._replace(**{f: jax.tree_util.tree_map(lambda x: x[idx], getattr(fit, f)) for f in fit._fields
                           if f != "spec" and getattr(fit, f) is not None})


def _bias_row(e: np.ndarray, valid: np.ndarray, lensed: np.ndarray, r: float, group: int) -> dict:
    """m, c (diagonal m11, m22) and their errors; ``dm`` = m - m_ref with its paired error."""
    b = shear.multiplicative_bias(SHEARS, e, r, valid=valid, reference=lensed, group_size=group)
    m = np.asarray(b.m)
    dm = m - np.asarray(b.m_ref)
    dc = np.asarray(b.c) - np.asarray(b.c_ref)
    return {
        "m1": float(m[0, 0]), "m2": float(m[1, 1]), "m1_err": float(b.m_err[0, 0]), "m2_err": float(b.m_err[1, 1]),
        "dm1": float(dm[0, 0]), "dm2": float(dm[1, 1]), "dm1_err": float(b.dm_err[0, 0]), "dm2_err": float(b.dm_err[1, 1]),
        "c1": float(dc[0]), "c2": float(dc[1]), "c1_err": float(b.dc_err[0]), "c2_err": float(b.dc_err[1]),
        "n_used": int(b.n_used), "n_failed": int(b.n_failed),
    }


def _fit_all(images, sigma, psf_mix, kw):
    """Fit the four shears' stamps (one call per shear: the first compiles, the rest are timed)."""
    fits, times = [], []
    for s in range(len(images)):
        t = time.perf_counter()
        f = ns.fit_map(ns.galaxy_model, images[s], noise_sigma=sigma, psf=psf_mix, method="fast", **kw)
        jax.block_until_ready(f.flat)
        times.append(time.perf_counter() - t)
        fits.append(f)
    return fits, times


def run(snr: float | None, clean: np.ndarray, noise: np.ndarray, norm: np.ndarray, psf_mix, star,
        lensed: np.ndarray, r_sample: float, n_order2: int, timings: dict) -> dict:
    """Every estimator at one S/N (``None``: the noise-free stamps, weighted as at S/N 20).

    With noise, each galaxy is fitted twice, with the noise field ``+n`` and ``-n``
    (antithetic noise): the response of the estimate to the shear has a term linear in the
    noise, which is most of its scatter and cancels in the pair, leaving the even terms (the
    noise bias being measured). Groups of 4 (a rotated pair, each with ±n) are the independent
    units behind the errors; noise-free, groups of 2 (the rotated pair).
    """
    sigma = norm / (snr if snr else 20.0)
    if snr:
        anti = np.stack([noise, -noise], axis=1).reshape((-1,) + noise.shape[1:])
        sigma, lensed = np.repeat(sigma, 2), np.repeat(lensed, 2, axis=1)
        images = np.repeat(clean, 2, axis=1) + sigma[None, :, None, None] * anti[None]
    else:
        images = clean
    group = 4 if snr else 2
    n = images.shape[1]
    rows = {}
    # REGAUSS: distortions, responsivity R; KSB: per-galaxy shear estimates, R = 1, so its
    # reference is the lensed distortions in shear units, lensed / R.
    for method, r, ref in (("REGAUSS", r_sample, lensed), ("KSB", 1.0, lensed / r_sample)):
        t = time.perf_counter()
        out = [_hsm(images[s], sigma, star, method) for s in range(len(SHEARS))]
        timings.setdefault(f"hsm {method}", []).append((len(SHEARS) * n, time.perf_counter() - t))
        rows[f"hsm {method}"] = _bias_row(np.stack([o[0] for o in out]), np.stack([o[1] for o in out]), ref, r, group)
    sub = np.arange(min(n_order2 // group * group, n))
    for name, prior in (("MLE", None), ("MAP", ns.EllipticityPrior(SIGMA_E))):
        fits, times = _fit_all(images, sigma, psf_mix, _model_kwargs(prior))
        timings.setdefault(f"fit {name} compile+first", []).append((n, times[0]))
        timings.setdefault(f"fit {name}", []).append(((len(SHEARS) - 1) * n, sum(times[1:])))
        e_raw = np.stack([np.asarray(f.params["e"]) for f in fits])
        ok = np.stack([np.asarray(f.converged) for f in fits])
        rows[f"{name} raw"] = _bias_row(e_raw, ok, lensed, r_sample, group)
        rows[f"{name} raw"]["status"] = {k: sum(f.status_counts()[k] for f in fits) for k in fits[0].status_counts()}
        if not snr:
            continue
        t = time.perf_counter()
        cor = [correct(f, order=1) for f in fits]
        timings.setdefault("correct order 1", []).append((len(SHEARS) * n, time.perf_counter() - t))
        e1 = np.stack([np.asarray(shear.corrected_ellipticity(c)) for c in cor])
        v1 = np.stack([np.asarray(c.valid) for c in cor])
        rows[f"{name} order 1"] = _bias_row(e1, v1, lensed, r_sample, group)
        if len(sub) >= 2 * group:
            t = time.perf_counter()
            cor2 = [correct(_take(f, sub), order=2) for f in fits]
            timings.setdefault("correct order 2", []).append((len(SHEARS) * len(sub), time.perf_counter() - t))
            e2 = np.stack([np.asarray(shear.corrected_ellipticity(c)) for c in cor2])
            v2 = np.stack([np.asarray(c.valid) for c in cor2])
            tag = f" (first {len(sub)})"
            rows[f"{name} raw{tag}"] = _bias_row(e_raw[:, sub], ok[:, sub], lensed[:, sub], r_sample, group)
            rows[f"{name} order 1{tag}"] = _bias_row(e1[:, sub], v1[:, sub], lensed[:, sub], r_sample, group)
            rows[f"{name} order 2{tag}"] = _bias_row(e2, v2, lensed[:, sub], r_sample, group)
    return rows


def psf_profile(kind: str, fwhm: float, beta: float) -> galsim.GSObject:
    """The simulation's PSF: ``galsim.Moffat(beta, fwhm=fwhm)``, or (``"airy"``) a diffraction
    pattern of the same FWHM, ``galsim.Airy(lam_over_diam=fwhm / 1.029)`` (its rings are what a
    mixture of positive Gaussians cannot follow)."""
    if kind == "moffat":
        return galsim.Moffat(beta=beta, fwhm=fwhm)
    if kind == "airy":
        return galsim.Airy(lam_over_diam=fwhm / galsim.Airy(lam_over_diam=1.0).fwhm)
    raise ValueError(f"psf must be 'moffat' or 'airy', got {kind!r}")


def simulate(seed: int, n_groups: int, hlr: float, fwhm: float, beta: float, shape: tuple[int, int], n_psf: int,
             kind: str = "moffat", oversample: int = 1):
    """The ``2 n_groups`` galaxies (rotated pairs), their clean stamps at every shear, a unit
    noise field per galaxy, the star and its mixture, the lensed intrinsic shapes.

    The mixture is fitted to the star drawn at pixel scale ``1 / oversample`` on a stamp
    ``32 oversample`` pixels wide (the same area; ``fit_psf_image`` reads the scale from the
    ``galsim.Image``), and ``hsm`` gets the star at the galaxies' pixel scale."""
    psf = psf_profile(kind, fwhm, beta)
    star = psf.drawImage(nx=32, ny=32, scale=1.0)
    fine = star if oversample == 1 else psf.drawImage(nx=32 * oversample, ny=32 * oversample, scale=1.0 / oversample)
    psf_fit = fit_psf_image(fine, n_components=n_psf, maxiter=3000)
    gal = _galaxies(seed, n_groups, hlr)
    norm = np.sqrt(np.sum(_draw(gal, np.zeros(2), psf, shape) ** 2, axis=(1, 2)))
    clean = np.stack([_draw(gal, g, psf, shape) for g in SHEARS])
    noise = np.random.default_rng(seed + 1).standard_normal(clean.shape[1:])
    lensed = np.stack([np.asarray(sims.apply_shear(gal["e_s"], g)) for g in SHEARS])
    return gal, clean, noise, norm, star, psf_fit, lensed, fine


def _fmt(x, err):
    return f"{x:+.2e} ± {err:.1e}" if np.isfinite(err) else f"{x:+.2e}"


def table(rows: dict) -> str:
    head = "| estimator | m1 - m1_ref | m2 - m2_ref | c1 | c2 | used / failed |\n| --- | --- | --- | --- | --- | --- |"
    lines = [head]
    for name, r in rows.items():
        lines.append(f"| {name} | {_fmt(r['dm1'], r['dm1_err'])} | {_fmt(r['dm2'], r['dm2_err'])} | "
                     f"{_fmt(r['c1'], r['c1_err'])} | {_fmt(r['c2'], r['c2_err'])} | {r['n_used']} / {r['n_failed']} |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--snr", default="10,20,40", help="comma-separated S/N values")
    p.add_argument("--n-groups", type=int, default=32,
                   help="groups of 4: a rotated pair, each with antithetic noise (stamps per shear: 4x this)")
    p.add_argument("--order2", type=int, default=32, help="stamps per shear given the second-order correction")
    p.add_argument("--hlr", type=float, default=1.2, help="median half-light radius (px)")
    p.add_argument("--fwhm", type=float, default=2.0, help="Moffat FWHM (px)")
    p.add_argument("--beta", type=float, default=3.5)
    p.add_argument("--psf", default="moffat", choices=("moffat", "airy"),
                   help="the PSF GalSim draws: Moffat(beta, fwhm) or an Airy pattern of that FWHM")
    p.add_argument("--star-oversample", type=int, default=1,
                   help="draw the star that the mixture is fitted to at pixel scale 1/k (hsm gets it at scale 1)")
    p.add_argument("--stamp", type=int, default=20)
    p.add_argument("--psf-components", type=int, default=5, help="Gaussians fitted to the star")
    p.add_argument("--psf-model", default="mixture", choices=("mixture", "pixel"),
                   help="the fit's PSF: the Gaussian mixture fitted to the star, or the star's pixels "
                        "(pixel_psf.PixelPSF at --star-oversample, convolved by FFT)")
    p.add_argument("--no-noise-free", action="store_true")
    p.add_argument("--seed", type=int, default=31)
    p.add_argument("--out", default=None, help="JSON record")
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    shape = (a.stamp, a.stamp)
    gal, clean, noise, norm, star, psf_fit, lensed, fine = simulate(a.seed, a.n_groups, a.hlr, a.fwhm, a.beta, shape, a.psf_components, a.psf,
                                                              a.star_oversample)
    cov = np.einsum("j,jab->ab", np.asarray(psf_fit.psf.amplitudes), np.asarray(psf_fit.psf.covariances))
    psf_e = [float((cov[0, 0] - cov[1, 1]) / np.trace(cov)), float(2 * cov[0, 1] / np.trace(cov))]
    r_sample = float(shear.responsivity(np.mean(np.sum(gal["e_s"] ** 2, axis=1))))
    print(f"{2 * a.n_groups} galaxies ({a.n_groups} rotated pairs), each with ±noise, x {len(SHEARS)} shears, "
          f"{a.stamp}x{a.stamp} px; "
          f"{'Moffat beta=' + str(a.beta) if a.psf == 'moffat' else 'Airy'} FWHM={a.fwhm} px fitted by {a.psf_components} Gaussians to {psf_fit.residual:.1e} of the peak; "
          f"mixture's second-moment e = ({psf_e[0]:+.1e}, {psf_e[1]:+.1e}); R = {r_sample:.4f}")
    model_psf = psf_fit.psf if a.psf_model == "mixture" else pixel_psf(fine, a.star_oversample)
    if a.psf_model == "pixel":
        print(f"the fit's PSF: the star's {fine.array.shape[1]}x{fine.array.shape[0]} pixels at scale 1/{a.star_oversample}, by FFT")
    timings: dict = {}
    results = {}
    levels = ([None] if not a.no_noise_free else []) + [float(s) for s in a.snr.split(",") if s]
    for snr in levels:
        label = "noise-free" if snr is None else f"S/N {snr:g}"
        results[label] = run(snr, clean, noise, norm, model_psf, star, lensed, r_sample, a.order2, timings)
        print(f"\n### {label}\n\n{table(results[label])}", flush=True)
    rates = {k: sum(n for n, _ in v) / sum(t for _, t in v) for k, v in timings.items() if "compile" not in k}
    print("\nthroughput (stamps/s, after compilation):")
    for k, v in rates.items():
        print(f"  {k:>22}: {v:9.1f}")
    ratio = {name: rates[f"fit {name}"] / rates["hsm REGAUSS"] for name in ("MLE", "MAP") if f"fit {name}" in rates}
    print("  6-free exp x " + a.psf.capitalize() + f" ({a.psf_model}) fit / REGAUSS: " + ", ".join(f"{k} {v:.3f}" for k, v in ratio.items()))
    record = {
        "args": vars(a), "results": results, "throughput": rates, "ratio_to_regauss": ratio,
        "compile_and_first_s": {k: [t for _, t in v] for k, v in timings.items() if "compile" in k},
        "psf_residual": float(psf_fit.residual), "psf_mixture_e": psf_e, "responsivity": r_sample,
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "jax": jax.__version__,
                    "galsim": galsim.__version__, "numpyro_shapes": getattr(ns, "__version__", "?")},
        "wall_s": time.perf_counter() - t0,
    }
    if a.out:
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        with open(a.out, "w") as fh:
            json.dump(record, fh, indent=1)
    print(f"\nwall {record['wall_s']:.0f} s")
    return record


if __name__ == "__main__":
    main()
