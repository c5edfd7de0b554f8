"""Shear bias m, c of the MLE/MAP, measured with noise-cancelling designs and predicted.

Each base galaxy e gives four stamps, all lensed by the same shear g:

    (e, n), (e, -n), (-e, R n), (-e, -R n)

with n a noise field, -n its antithetic twin and R n the noise rotated by 90 degrees (which
maps e to -e). Rotating a galaxy and its noise by 90 degrees is the same as lensing the
unrotated one by -g, so the rotated pair is the "+g/-g with common noise" design; the
antithetic twin cancels the part of the estimate that is odd in the noise. What is left is
the even-in-noise part: the bias itself. m is then measured per galaxy relative to the
noise-free lensed ellipticities (shapes and lensing non-linearity cancel exactly).

    python examples/shear_bias.py                       # tiny ring test, S/N 40, MLE
    python examples/shear_bias.py --table ring --snr 10 20 40 --n-base 128
    python examples/shear_bias.py --table 1d --snr 10 20 40 --n-base 128
"""

from __future__ import annotations

import argparse
import time
from typing import NamedTuple

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np

import numpyro_shapes as ns
from numpyro_shapes import shear, sims

#: The fitted flux: every stamp is rescaled to it (with its noise), which leaves the likelihood,
#: the MLE/MAP and the bias unchanged (they depend on flux/noise only) and lets one compiled fit
#: serve galaxies whose true flux follows their lensed ellipticity.
FLUX0 = float(sims.PAPER.flux(jnp.asarray(sims.PAPER.e_ref)))


def paired_units(e_base: jax.Array, noise: jax.Array, *, rotate_noise: bool = True) -> tuple[jax.Array, jax.Array]:
    """Four stamps per base galaxy: ``(e, n), (e, -n), (-e, R n), (-e, -R n)``.

    Args:
        e_base: ``(n, 2)`` base ellipticities.
        noise: ``(2n, ny, nx)`` unit-variance noise fields (the second half is used for the
            rotated partner when ``rotate_noise=False``).
        rotate_noise: give the 90-degree partner the rotated noise (the ±g design) or an
            independent field (then c is measured, not cancelled by construction).

    Returns:
        tuple: ``(e, noise)`` of shapes ``(4n, 2)`` and ``(4n, ny, nx)``; groups of 4 are the
        independent units.
    """
    n = e_base.shape[0]
    first = noise[:n]
    partner = jnp.rot90(first, axes=(-2, -1)) if rotate_noise else noise[n:]
    e = jnp.stack([e_base, e_base, -e_base, -e_base], axis=1).reshape(4 * n, 2)
    nz = jnp.stack([first, -first, partner, -partner], axis=1).reshape((4 * n,) + noise.shape[1:])
    return e, nz


def fit_catalogue(e_true, noise, sigma, *, prior=None, free="e", batch_size=256, corrections=True, **fit_kwargs):
    """Simulate the paper's stamps at true (lensed) ``e_true`` with the given noise, fit, correct.

    Returns:
        tuple: ``(raw, corrected, valid)`` -- ``(n, 2)`` MLE/MAP, ``(n, 2)`` first-order
        per-galaxy corrected (NaN without ``corrections``), ``(n,)`` valid (converged, and a
        finite correction).
    """
    clean = sims.noiseless_stamps(e_true)
    scale = FLUX0 / clean.flux
    images = (clean.image + sigma * noise) * scale[:, None, None]
    fit = ns.fit_map(ns.galaxy_model, images, noise_sigma=sigma * scale, flux=FLUX0, prior=prior, free=free,
                     batch_size=min(batch_size, images.shape[0]), **fit_kwargs)
    if not corrections:
        return fit.ellipticity(), jnp.full((images.shape[0], 2), jnp.nan), fit.converged
    cor = ns.correct(fit)
    return fit.ellipticity(), shear.corrected_ellipticity(cor), cor.valid


class ShearTest(NamedTuple):
    """Catalogues of one paired shear test (leading axes: shear, galaxy)."""

    shears: np.ndarray  # (S, 2)
    e_true: jax.Array  # (S, n, 2) noise-free lensed ellipticities
    raw: jax.Array  # (S, n, 2) MLE/MAP
    per_galaxy: jax.Array  # (S, n, 2) e_hat - b(e_hat)
    global_: jax.Array  # (S, n, 2) e_hat - R (m_pred g + c_pred): the predicted <b>_S, same for every galaxy
    valid: jax.Array  # (S, n)
    responsivity: jax.Array
    predicted: shear.PredictedBias | None  # first-order prediction on this sample
    seconds: float


def shear_test(key, e_base, shears, snr, *, prior=None, free="e", responsivity=None,
               rotate_noise=True, corrections=True, predict=True, batch_size=256, **fit_kwargs) -> ShearTest:
    """Run the paired design at each shear with the same galaxies and noise, fit and correct.

    Args:
        key: PRNG key for the noise.
        e_base: ``(n, 2)`` base intrinsic ellipticities (their 90-degree partners are added).
        shears: ``(S, 2)`` shears.
        snr: S/N (sets the pixel noise of :data:`~numpyro_shapes.sims.PAPER`).
        prior: fit prior (``None``: MLE).
        free: ``"e"`` or ``"e1"`` (1-D).
        responsivity: R of the estimator (default: ring R from ``|e_base[0]|``).
        rotate_noise: see :func:`paired_units`.
        corrections: also compute the per-galaxy corrected catalogue (else NaN).
        predict: also compute the first-order predicted m on these galaxies, and with it the
            globally corrected catalogue (else ``None`` and NaN).
        batch_size: fit batch size.
        **fit_kwargs: passed to :func:`~numpyro_shapes.fit.fit_map`.
    """
    t0 = time.perf_counter()
    shears = np.atleast_2d(np.asarray(shears, float))
    sigma = float(sims.noise_sigma_for_snr(snr))
    noise = jax.random.normal(key, (2 * e_base.shape[0],) + sims.PAPER.shape)
    e_s, nz = paired_units(jnp.asarray(e_base, float), noise, rotate_noise=rotate_noise)
    if responsivity is None:
        responsivity = shear.responsivity_ring(float(jnp.linalg.norm(e_base[0])))
    bias_fn = shear.galaxy_bias_fn(sigma, free=free, prior=prior)
    predicted = shear.predicted_bias(bias_fn, e_s, responsivity) if predict else None
    out = {k: [] for k in ("e_true", "raw", "pg", "gl", "valid")}
    for g in shears:
        e_true = shear.lens(e_s, jnp.asarray(g))
        raw, pg, valid = fit_catalogue(e_true, nz, sigma, prior=prior, free=free, batch_size=batch_size,
                                       corrections=corrections, **fit_kwargs)
        # global correction: subtract the predicted source-averaged bias <b>_S = R (m g + c)
        # (the paper's "known deterministic function"; O(g^2) from <b(lens(e_s, g))> itself)
        gl = raw - responsivity * (predicted.m @ jnp.asarray(g) + predicted.c) if predict else jnp.full_like(raw, jnp.nan)
        for k, v in zip(out, (e_true, raw, pg, gl, valid)):
            out[k].append(v)
    st = {k: jnp.stack(v) for k, v in out.items()}
    return ShearTest(shears, st["e_true"], st["raw"], st["pg"], st["gl"], st["valid"], responsivity, predicted,
                     time.perf_counter() - t0)


def summarise(test: ShearTest) -> dict:
    """m, c of each estimator against the noise-free truth, and of its difference from the raw one."""
    kw = dict(valid=test.valid, group_size=4)
    out = {}
    for name in ("raw", "per_galaxy", "global_"):
        cat = getattr(test, name)
        out[name] = shear.multiplicative_bias(test.shears, cat, test.responsivity, reference=test.e_true, **kw)
        if name != "raw":
            out[name + "_vs_raw"] = shear.multiplicative_bias(test.shears, cat, test.responsivity, reference=test.raw, **kw)
    return out


def ring_base(n_base: int, e_mod: float = 0.3) -> jax.Array:
    """Half a ring (position angles in [0, 90 deg)); the paired design adds the other half."""
    return sims.ring(2 * n_base, e_mod)[:n_base]


def population_base_1d(n_base: int, sigma_e: float = 0.3) -> jax.Array:
    """Positive half of the stratified 1-D population; the paired design adds -x."""
    return shear.quantile_population_1d(sigma_e, 2 * n_base)[n_base:]


def _row(nu, label, test: ShearTest) -> dict:
    s = summarise(test)
    raw, pg, gl = s["raw"], s["per_galaxy"], s["global_"]

    def noise_part(b):
        return float(b.m[0, 0] - b.m_ref[0, 0]), float(b.dm_err[0, 0])

    return {
        "snr": nu, "estimator": label,
        "m_pred": float(test.predicted.m[0, 0]),
        "m_raw": noise_part(raw), "m_pg": noise_part(pg), "m_gl": noise_part(gl),
        "d_pg": float(s["per_galaxy_vs_raw"].dm_err[0, 0]), "d_gl": float(s["global__vs_raw"].dm_err[0, 0]),
        "m21": (float(raw.m[1, 0]), float(raw.m_err[1, 0])),
        "n_used": int(raw.n_used), "n_failed": int(raw.n_failed), "seconds": test.seconds,
    }


def bias_table(kind: str, snrs, *, n_base: int = 64, g: float = 0.01, seed: int = 0, priors=None) -> list[dict]:
    """m11 of raw, per-galaxy and globally corrected MLE/MAP, for a ring or the 1-D population.

    Args:
        kind: ``"ring"`` (|e_s| = 0.3, 2-D fits) or ``"1d"`` (1-D prior population, e1 fits).
        snrs: S/N values.
        n_base: base galaxies (4 stamps each).
        g: shear along e1.
        seed: noise seed (the same noise for every estimator and prior at a given S/N).
        priors: ``{label: prior or None}`` (default MLE and the paper's priors).
    """
    if kind == "ring":
        base, free, resp = ring_base(n_base), "e", shear.responsivity_ring(0.3)
        priors = priors or {"MLE": None, "MAP A (0.3)": ns.EllipticityPrior(0.3), "MAP B (0.2)": ns.EllipticityPrior(0.2)}
    elif kind == "1d":
        base, free, resp = population_base_1d(n_base), "e1", shear.responsivity_1d(0.3)
        priors = priors or {"MLE": None, "MAP (0.3)": ns.EllipticityPrior1D(0.3)}
    else:
        raise ValueError(f"kind must be 'ring' or '1d', got {kind!r}")
    rows = []
    for nu in snrs:
        key = jax.random.PRNGKey(seed + int(nu))
        for label, prior in priors.items():
            t = shear_test(key, base, [(g, 0.0)], nu, prior=prior, free=free, responsivity=resp)
            rows.append(_row(nu, label, t))
            print(format_row(rows[-1]), flush=True)
    return rows


def format_row(r: dict) -> str:
    def pm(v):
        return f"{v[0]:+.5f} ± {v[1]:.5f}"

    return (f"| {r['snr']:g} | {r['estimator']} | {r['m_pred']:+.5f} | {pm(r['m_raw'])} | {pm(r['m_pg'])} "
            f"(±{r['d_pg']:.5f}) | {pm(r['m_gl'])} (±{r['d_gl']:.5f}) | {pm(r['m21'])} | {r['n_failed']}/{r['n_used'] + r['n_failed']} | {r['seconds']:.0f} |")


TABLE_HEADER = ("| ν | estimator | m₁₁ predicted | m₁₁ raw | m₁₁ per-galaxy (± vs raw) | m₁₁ global (± vs raw) | m₂₁ raw | failed | s |\n"
                "|---|---|---|---|---|---|---|---|---|")


def main(n_base: int = 2, snr: float = 40.0, g: float = 0.01, **fit_kwargs) -> dict:
    """A tiny ring test of the MLE: measured vs predicted m11, and the corrected estimators."""
    test = shear_test(jax.random.PRNGKey(5), ring_base(n_base), [(g, 0.0)], snr, **fit_kwargs)
    s = summarise(test)
    print(TABLE_HEADER)
    print(format_row(_row(snr, "MLE", test)))
    return {"test": test, "summary": s}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--table", choices=("ring", "1d"), default=None)
    ap.add_argument("--snr", type=float, nargs="+", default=[40.0])
    ap.add_argument("--n-base", type=int, default=2)
    ap.add_argument("--g", type=float, default=0.01)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    if a.table is None:
        main(a.n_base, a.snr[0], a.g)
    else:
        print(TABLE_HEADER)
        bias_table(a.table, a.snr, n_base=a.n_base, g=a.g, seed=a.seed)
