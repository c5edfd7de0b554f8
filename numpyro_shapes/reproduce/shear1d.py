r"""Stage ``shear1d``: the paper's 1-D shear test (section 5, figs sim1DMLE and sim1DMAP).

Galaxies have $e_2 = 0$ and $e_1$ from the intrinsic distribution
$p(e_1) \propto (1 - e_1^2)\,e^{-e_1^2/2\sigma_e^2}$, $\sigma_e = 0.3$ (the stratified sample
:func:`~numpyro_shapes.shear.quantile_population_1d`), lensed by $g = 0.01$ along $e_1$ with
the exact map $e = \mathrm{lens}(e_s, g)$, drawn as the paper's stamps (peak $I_0 = 1$ at each
galaxy's lensed $e$, so the true flux follows $e$; noise from the S/N) and fitted for $e_1$
with size and the true lensed flux fixed, by the MLE and by the MAP with the prior
$\sigma_e = 0.3$ (the exact tabulated fitter :mod:`.tab1d`).

**Design.** Each base galaxy $e$ with noise field $n$ gives the unit of four stamps
$(e, n), (e, -n), (-e, Rn), (-e, -Rn)$, $R$ the 90° rotation ($e_1 \to -e_1$): the rotated
pair is exactly the $\pm g$ design with common noise, the antithetic pair cancels what is odd
in the noise. Units are the independent groups of the errors (``group_size=4``); a unit with
any failed fit is dropped whole (and counted), for raw and corrected estimates alike.

**Estimators**, on the same stamps (shear estimator $\hat g = \langle\cdot\rangle/R$,
$R = 2(1 - \mathrm{Var}\,e_1)$, :func:`~numpyro_shapes.shear.responsivity_1d`):

* raw $\langle\hat e\rangle$;
* per-galaxy corrected $\langle\hat e - b(\hat e)\rangle$, $b = b^{(1)} + b^{(1)}_p$ at the
  estimate (the MAP's prior term included);
* globally corrected $\langle\hat e\rangle - \langle b(e)\rangle_S$ (paper eq. ggl), one
  number subtracted from every stamp: the first-order bias averaged at the true lensed $e$ of
  the stamps used. Over the paired design $\langle b(e)\rangle_S = R\,g\,m^{(1)}_\text{sample} + O(g^3)$,
  so this moves $m$ by exactly the first-order prediction on the same galaxies, with no
  error of its own (the paper's "100 % correlated" points).

$m$ is :func:`~numpyro_shapes.shear.multiplicative_bias` with the noise-free lensed $e$ as
reference; every $m$ quoted is the noise-induced part $m - m_\text{ref}$ with the error of
that difference. Differences between estimators carry the error of the difference (common
stamps, strongly correlated). The first-order predictions,
$m = R^{-1}\langle \mathrm{d}b[\mathrm{lens}(e_s, g)]/\mathrm{d}g\rangle_S$ (paper eq. 1Dm),
come from the bias table on the same galaxies (the second-order ones too: intrinsic, the
residual of the global correction, and bias-on-bias, whose difference is the per-galaxy
residual) and, for the first-order curve, on a Gauss–Legendre quadrature of the population.
"""

from __future__ import annotations

import functools
import math
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._xla import jit
from .. import shear, sims
from ..distributions import EllipticityPrior1D
from ..errors import require_x64
from ..models import render_mean
from ..render import quad_order_for
from ._common import Claim, Config, format_pm, progress, stage_key, verdict_from_interval

__all__ = ["NAME", "compute", "figures", "claims", "paired_units_1d", "population_base", "estimator_summary", "population_prediction"]

NAME = "shear1d"
#: Shear along e1 (the paper's g = 0.01).
G = 0.01
#: Intrinsic distribution and MAP prior width.
SIGMA_E = 0.3
#: Total multiplicative-bias requirement of a Euclid-like survey (paper section 5).
REQUIREMENT = 2e-3
#: Estimators: label -> prior sigma_e of the fit (None: MLE).
ESTIMATORS: dict[str, float | None] = {"mle": None, "map": SIGMA_E}
#: Catalogues per estimator.
KINDS = ("raw", "pg", "gl")
#: Total flux of the S/N reference galaxy (e = 0.3, peak 1): the common flux of the fixed-flux curve.
#: $S_T = \pi r^2\sqrt{1-|e|^2}\,I_0$ (plain floats: nothing is computed with JAX on import).
REFERENCE_FLUX = math.pi * sims.PAPER.size**2 * math.sqrt(1.0 - sum(v * v for v in sims.PAPER.e_ref)) * sims.PAPER.peak
#: S/N points of the prediction curves.
NU_CURVE = np.geomspace(8.0, 50.0, 41)
#: Gauss–Legendre nodes of the population prediction.
N_QUAD = 256


def _tab1d():
    from . import tab1d  # lazily: the stage module imports even while tab1d is being built

    return tab1d


# --------------------------------------------------------------------------------------
# Design
# --------------------------------------------------------------------------------------


def paired_units_1d(e_base: jax.Array, noise: jax.Array) -> tuple[jax.Array, jax.Array]:
    r"""Four stamps per base galaxy: $(e, n), (e, -n), (-e, Rn), (-e, -Rn)$.

    $R$ is the 90° rotation of the pixel grid (``rot90`` over ``(y, x)``), which maps
    $e_1 \to -e_1$; since $\mathrm{lens}(-e_s, g) = -\mathrm{lens}(e_s, -g)$, the stamp of
    $(-e_s, g)$ with noise $Rn$ is the rotated stamp of $(e_s, -g)$ with noise $n$.

    Args:
        e_base: ``(n,)`` base intrinsic $e_1$.
        noise: ``(n, ny, nx)`` unit-variance noise fields (square stamps).

    Returns:
        tuple: ``(e1, noise)`` of shapes ``(4n,)`` and ``(4n, ny, nx)``; groups of 4
        consecutive rows are the units.
    """
    n = e_base.shape[0]
    rot = jnp.rot90(noise, axes=(-2, -1))
    e = jnp.stack([e_base, e_base, -e_base, -e_base], axis=1).reshape(4 * n)
    nz = jnp.stack([noise, -noise, rot, -rot], axis=1).reshape((4 * n,) + noise.shape[1:])
    return e, nz


def _lens1(x: jax.Array, g: float) -> jax.Array:
    r"""Exact 1-D lensing $e = (x + G)/(1 + xG)$, $G = 2g/(1+g^2)$ (= ``shear.lens`` with $e_2 = g_2 = 0$)."""
    big = 2.0 * g / (1.0 + g * g)
    return (x + big) / (1.0 + x * big)


def population_base(n_base: int, sigma_e: float = SIGMA_E) -> np.ndarray:
    r"""Positive half of the stratified 1-D population, ``quantile_population_1d(σ_e, 2n)[n:, 0]``.

    $x_j = F^{-1}(\tfrac12 + (j + \tfrac12)/2n)$, $j = 0..n-1$, of
    :class:`~numpyro_shapes.distributions.EllipticityPrior1D`: started from the inverse of $F$
    interpolated on a grid, then Newton steps $x \leftarrow x - (F(x) - q)/p(x)$ (quadratic:
    four steps reach rounding), instead of the reference's 80 bisection steps (which take half a
    minute for the ``--full`` sample sizes).

    Args:
        n_base: number of base galaxies (>= 1).
        sigma_e: the prior's $\sigma_e$.

    Returns:
        ``(n_base,)`` increasing $e_1 \in (0, 1)$.
    """
    n_base = int(n_base)
    q = 0.5 + (np.arange(n_base) + 0.5) / (2.0 * n_base)
    grid = np.linspace(0.0, 1.0, 4097)
    cdf = np.asarray(EllipticityPrior1D(sigma_e).cdf(jnp.asarray(grid)))
    x0 = np.interp(q, cdf, grid)
    out = np.empty(n_base)
    for start in range(0, n_base, _BLOCK):  # fixed-size blocks: one compilation for any n
        m = min(_BLOCK, n_base - start)
        qb, xb = np.full(_BLOCK, 0.75), np.full(_BLOCK, 0.5)
        qb[:m], xb[:m] = q[start:start + m], x0[start:start + m]
        out[start:start + m] = np.asarray(_newton_quantiles(jnp.asarray(xb), jnp.asarray(qb), float(sigma_e)))[:m]
    return out


_BLOCK = 65536


@jit
def _newton_quantiles(x: jax.Array, q: jax.Array, sigma_e: jax.Array) -> jax.Array:
    prior = EllipticityPrior1D(sigma_e)
    for _ in range(4):
        x = jnp.clip(x - (prior.cdf(x) - q) / jnp.exp(prior.log_prob(x)), 0.0, 1.0 - 1e-15)
    return x


@functools.lru_cache(maxsize=4)
def _simulator(order: int):
    """``simulate(e_base, start, key, sigma, g) -> (e_true, images, flux)`` for one chunk of base
    galaxies (compiled once): the paired units, lensed by ``g``, drawn as the paper's stamps
    (peak 1 at the lensed ``e``, quadrature ``order``) plus ``sigma`` times the unit noise."""
    setup = sims.PAPER

    @jit
    def simulate(e_base, start, key, sigma, g):
        e_s, nz = paired_units_1d(e_base, _noise(key, start, e_base.shape[0], setup.shape))
        e1 = _lens1(e_s, g)
        e = jnp.stack([e1, jnp.zeros_like(e1)], axis=-1)
        flux = setup.flux(e)
        img = render_mean(e, jnp.full(e1.shape, setup.size), flux, jnp.zeros(e.shape), shape=setup.shape,
                          psf_sigma=setup.psf_sigma, pixel_scale=setup.pixel_scale, quad_order=order)
        return e1, img + sigma * nz, flux

    return simulate


# --------------------------------------------------------------------------------------
# Measurement
# --------------------------------------------------------------------------------------


def _as2(e1: np.ndarray) -> np.ndarray:
    return np.stack([e1, np.zeros_like(e1)], axis=-1)[None]  # (1, n, 2): one shear


def estimator_summary(e_true: np.ndarray, cats: dict[str, np.ndarray], valid: np.ndarray, responsivity: float,
                      pairs: tuple[tuple[str, str], ...] = (), *, only_pairs: bool = False) -> dict[str, float]:
    r"""Noise-induced $m$ of each catalogue, and the differences and midpoints of ``pairs``.

    For a catalogue $c$: $m_c - m_\text{ref}$ (reference: noise-free lensed $e$) and its
    error. For a pair $(a, b)$: the difference $m_a - m_b$ with the error of the difference,
    and the midpoint $(m_a + m_b)/2$ with its error; $|m_a| < |m_b|$ exactly when
    $-\mathrm{sign}(m_a - m_b)\,(m_a + m_b)/2 > 0$.

    Args:
        e_true: ``(n,)`` noise-free lensed $e_1$.
        cats: ``{name: (n,)}`` estimated $e_1$ (NaN allowed where not valid).
        valid: ``(n,)`` rows used.
        responsivity: $R$.
        pairs: ``((a, b), ...)`` names in ``cats``.
        only_pairs: skip the per-catalogue $m$ and the midpoints (differences only).

    Returns:
        ``{"m_<c>", "err_<c>", "d_<a>_<b>", "derr_<a>_<b>", "mid_<a>_<b>", "miderr_<a>_<b>", "m_ref", "n_used"}``.
    """
    ref = jnp.asarray(_as2(np.asarray(e_true, float)))
    used = jnp.asarray(valid)
    out: dict[str, float] = {}

    def fit(cat, reference):
        return _mb(jnp.asarray(_as2(np.where(valid, cat, 0.0))), reference, used, float(responsivity))

    def noise_part(cat):
        b = fit(cat, ref)
        return float(b.m[0, 0] - b.m_ref[0, 0]), float(b.dm_err[0, 0]), b

    for name, cat in ({} if only_pairs else cats).items():
        out[f"m_{name}"], out[f"err_{name}"], b = noise_part(cat)
        out["m_ref"], out["n_used"] = float(b.m_ref[0, 0]), float(b.n_used)
    for a, b_ in pairs:
        ca, cb = np.where(valid, cats[a], 0.0), np.where(valid, cats[b_], 0.0)
        d = fit(ca, jnp.asarray(_as2(cb)))
        out[f"d_{a}_{b_}"], out[f"derr_{a}_{b_}"] = float(d.m[0, 0] - d.m_ref[0, 0]), float(d.dm_err[0, 0])
        if not only_pairs:
            out[f"mid_{a}_{b_}"], out[f"miderr_{a}_{b_}"], _ = noise_part(0.5 * (ca + cb))
    return out


_PAIRS = (("pg", "raw"), ("gl", "raw"), ("pg", "gl"))


@functools.partial(jit, static_argnums=3)
def _mb(e: jax.Array, reference: jax.Array, valid: jax.Array, responsivity: float) -> shear.ShearBias:
    """``shear.multiplicative_bias`` at the single shear ``(G, 0)``, units of 4, compiled once per shape."""
    return shear.multiplicative_bias(np.array([[G, 0.0]]), e, responsivity, valid=valid, reference=reference, group_size=4)


def _bias_total(b) -> np.ndarray:
    return np.asarray(b.first + b.prior)


def population_prediction(btab: Any, noise_sigma: np.ndarray, *, e_max: float, n: int = N_QUAD,
                          fixed_flux: float | None = None) -> tuple[np.ndarray, float]:
    r"""First-order $m$ of the whole 1-D population (paper eq. 1Dm) at each noise level.

    $m = \langle b[\mathrm{lens}(x, g)]\rangle_x / (R g)$, $b = b^{(1)} + b^{(1)}_p$, on a
    Gauss–Legendre rule over $|x| \le x_\text{max}$ with weights $\omega_k\,p(x_k)$: the nodes
    are symmetric and $b$ is odd, so this is the central difference
    $\langle b(x, g) - b(x, -g)\rangle/2Rg = R^{-1}\langle \mathrm{d}b/\mathrm{d}g\rangle + O(g^2)$.
    $x_\text{max}$ keeps the lensed nodes inside the table ($e_\text{max}$); the prior mass
    left out is returned. (The second-order terms are not averaged here: the MAP's grow like
    $(1-|e|)^{-3}$ and their population average is dominated by the truncation.)

    Args:
        btab: a :mod:`.tab1d` bias table.
        noise_sigma: ``(k,)`` pixel noise levels.
        e_max: the table's largest $|e|$.
        n: nodes.
        fixed_flux: ``None`` (default): the true flux follows the lensed $e$ at peak
            $I_0 = 1$, as in the simulations; a number: every galaxy has this total flux
            (the flux term of $\partial\Theta/\partial g$ is then absent).

    Returns:
        tuple: ``(m, tail_mass)`` with ``m`` of shape ``(k,)``.
    """
    tab = _tab1d()
    prior = EllipticityPrior1D(SIGMA_E)
    x_max = min(0.995, float(_lens1(jnp.asarray(e_max), -G)) - 1e-6)
    t, w = np.polynomial.legendre.leggauss(int(n))
    x = x_max * t
    wt = w * np.exp(np.asarray(prior.log_prob(jnp.asarray(x))))
    tail = 1.0 - float(np.sum(wt) * x_max)
    wt = wt / np.sum(wt)
    e = np.asarray(_lens1(jnp.asarray(x), G))
    flux = np.asarray(sims.PAPER.flux(jnp.asarray(_as2(e)[0]))) if fixed_flux is None else np.full(e.shape, float(fixed_flux))
    sig = np.atleast_1d(np.asarray(noise_sigma, float))
    ee, ss = np.tile(e, sig.size), np.repeat(sig, e.size)
    b = tab.bias_1d(btab, ee, ss, flux=np.tile(flux, sig.size))
    r = float(shear.responsivity_1d(SIGMA_E))
    return _bias_total(b).reshape(sig.size, e.size) @ wt / (r * G), tail


@functools.lru_cache(maxsize=1)
def _fit_setup():
    """The fit table and the MLE/MAP bias tables (built once per process)."""
    tab = _tab1d()
    table = tab.build_table(1)
    mle = tab.build_bias_table(1)
    # the MAP's table holds the same pixel sums; only the prior width differs
    btabs = {k: mle if ps is None else mle._replace(prior_sigma_e=float(ps)) for k, ps in ESTIMATORS.items()}
    return tab, table, btabs, float(table.e_max)


def _warm_up(tab, table, btabs, simulate, chunk_bases: int) -> None:
    """Compile the simulation, both fits and the bias evaluation at the run's chunk shape."""
    key = jax.random.fold_in(jax.random.PRNGKey(0), 1)  # the argument types of the loop's calls
    et, images, flux = simulate(jnp.asarray(np.full(chunk_bases, 0.3)), 0, key, 0.1, G)
    for est, ps in ESTIMATORS.items():
        tab.fit_1d(table, images, 0.1, flux=flux, prior_sigma_e=ps, batch_size=2 * chunk_bases)
        tab.bias_1d(btabs[est], et, 0.1, flux=flux)


def _noise(key: jax.Array, start: int, n: int, shape: tuple[int, int]) -> jax.Array:
    """Unit noise of base galaxies ``start .. start+n-1``: one key per galaxy, so the draws do
    not depend on how the run is chunked."""
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(start + jnp.arange(n))
    return jax.vmap(lambda k: jax.random.normal(k, shape))(keys)


def _run_snr(cfg: Config, nu: float, tab, table, btabs, simulate, chunk_bases: int, r: float, n_pad: int) -> dict[str, Any]:
    """All fits, corrections and summaries at one S/N (``chunk_bases`` base galaxies per step).

    Catalogues are padded with invalid rows to ``n_pad`` stamps, so that the summaries of every
    S/N share one set of compiled shapes.
    """
    fit_batch = 2 * chunk_bases  # two compiled fit chunks per step: fit_1d runs them on two threads
    n_base = cfg.n_at(cfg.shear_1d_per_snr2, nu)
    sigma = float(sims.noise_sigma_for_snr(nu))
    base = population_base(n_base)
    key = stage_key(cfg, NAME, nu)
    n4 = 4 * n_base
    e_true = np.zeros(n_pad)
    cat = {est: {k: np.zeros(n_pad) for k in KINDS} for est in ESTIMATORS}
    ok = {est: np.zeros(n_pad, bool) for est in ESTIMATORS}
    second = {est: {k: np.zeros(n_pad) for k in ("intrinsic", "bias_on_bias", "first")} for est in ESTIMATORS}
    t_fit = {est: 0.0 for est in ESTIMATORS}
    t0 = time.perf_counter()
    with progress(n4, f"shear1d ν={nu:g}", cfg) as bar:
        for start in range(0, n_base, chunk_bases):
            stop = min(start + chunk_bases, n_base)
            eb = np.zeros(chunk_bases)
            eb[: stop - start] = base[start:stop]  # padded: one compiled shape
            et, images, flux = simulate(jnp.asarray(eb), start, key, sigma, G)
            sl = slice(4 * start, 4 * stop)
            keep = slice(0, 4 * (stop - start))
            e_true[sl] = np.asarray(et)[keep]
            for est, ps in ESTIMATORS.items():
                t1 = time.perf_counter()
                fit = tab.fit_1d(table, images, sigma, flux=flux, prior_sigma_e=ps, batch_size=fit_batch)
                e_hat = np.asarray(fit.e)
                t_fit[est] += time.perf_counter() - t1
                conv = np.asarray(fit.converged)
                b_hat = tab.bias_1d(btabs[est], jnp.asarray(np.where(conv, e_hat, 0.0)), sigma, flux=flux)
                b_true = tab.bias_1d(btabs[est], et, sigma, flux=flux)
                pg = e_hat - _bias_total(b_hat)
                good = conv & np.isfinite(e_hat) & np.isfinite(pg) & np.isfinite(_bias_total(b_true))
                cat[est]["raw"][sl], cat[est]["pg"][sl] = e_hat[keep], pg[keep]
                ok[est][sl] = good[keep]
                second[est]["first"][sl] = _bias_total(b_true)[keep]
                second[est]["intrinsic"][sl] = np.asarray(b_true.intrinsic + b_true.intrinsic_prior)[keep]
                second[est]["bias_on_bias"][sl] = np.asarray(b_true.bias_on_bias + b_true.bias_on_bias_prior)[keep]
            bar.update(4 * (stop - start))
    seconds = time.perf_counter() - t0

    out: dict[str, Any] = {"n_stamps": n4, "seconds": seconds, "sigma": sigma}
    unit_ok_all = {}
    real = np.arange(n_pad // 4) < n_base
    for est in ESTIMATORS:
        unit_ok = ok[est].reshape(-1, 4).all(axis=1) & real
        unit_ok_all[est] = unit_ok
        valid = np.repeat(unit_ok, 4)
        # global correction: one number for the sample, <b(e)>_S at the true lensed e of the
        # stamps used (eq. ggl); so m_gl - m_raw is deterministic (100 % correlated)
        mean_b = float(np.mean(second[est]["first"][valid])) if valid.any() else np.nan
        cat[est]["gl"] = cat[est]["raw"] - mean_b
        s = estimator_summary(e_true, cat[est], valid, r, _PAIRS)
        for k, v in s.items():
            out[f"{est}_{k}"] = v
        out[f"{est}_n_failed"] = int(np.sum(~ok[est][:n4]))
        out[f"{est}_units_dropped"] = int(np.sum(~unit_ok[:n_base]))
        out[f"{est}_seconds_fit"] = t_fit[est]
        # first/second-order predictions on the same galaxies (c cancels: b is odd, e and -e paired)
        w = valid.astype(float) / max(valid.sum(), 1)
        for k in ("first", "intrinsic", "bias_on_bias"):
            out[f"{est}_pred_{k}"] = float(np.sum(w * np.where(valid, second[est][k], 0.0)) / (r * G))
    both = np.repeat(unit_ok_all["mle"] & unit_ok_all["map"], 4)
    for a in ("pg", "raw"):
        x = estimator_summary(e_true, {"map": cat["map"][a], "mle": cat["mle"][a]}, both, r, (("map", "mle"),), only_pairs=True)
        out[f"d_map_{a}_mle_{a}"], out[f"derr_map_{a}_mle_{a}"] = x["d_map_mle"], x["derr_map_mle"]
    return out


def compute(cfg: Config) -> dict[str, np.ndarray]:
    r"""Run the 1-D shear test at every S/N of ``cfg.snr_shear_1d``.

    ``cfg.n_at(cfg.shear_1d_per_snr2, ν)`` base galaxies per S/N (4 stamps each), each
    stamp fitted by the MLE and the MAP.

    Returns:
        Arrays over ``snr`` (``(k,)``) named ``<est>_<quantity>`` with ``est`` in
        ``mle``/``map``: ``m_raw``, ``m_pg``, ``m_gl`` (noise-induced $m$) and ``err_*``;
        ``d_pg_raw``, ``d_gl_raw``, ``d_pg_gl`` (differences) with ``derr_*``; ``mid_*`` with
        ``miderr_*`` (midpoints); ``pred_first``, ``pred_intrinsic``, ``pred_bias_on_bias``
        (predictions on the same galaxies); ``n_failed``, ``units_dropped``, ``seconds_fit``;
        ``n_stamps``, ``seconds`` (simulate + fit + correct, after compilation), ``gal_per_s``
        (stamps per second, each fitted by both estimators), ``seconds_setup`` (tables and
        compilation), ``seconds_total``; cross-estimator differences
        ``d_map_pg_mle_pg``; and the population's first-order curve ``nu_curve``,
        ``<est>_curve_first`` (prior mass beyond the table: ``curve_tail_mass``), and
        ``<est>_curve_first_fixed_flux`` (every galaxy at the reference galaxy's total flux).
    """
    require_x64("shear1d.compute")
    t_start = time.perf_counter()
    snrs = tuple(float(v) for v in cfg.snr_shear_1d)
    tab, table, btabs, e_max = _fit_setup()
    r = float(shear.responsivity_1d(SIGMA_E))
    # one quadrature order for every stamp of the run: the most elliptical galaxy decides
    n_max = cfg.n_at(cfg.shear_1d_per_snr2, max(snrs))
    x_max = float(population_base(n_max)[-1])
    order = quad_order_for(np.array([[float(_lens1(jnp.asarray(x_max), G)), 0.0]]), np.array(sims.PAPER.size))
    simulate = _simulator(order)
    chunk_bases = max(1, int(cfg.batch_size) // 2)
    _warm_up(tab, table, btabs, simulate, chunk_bases)  # compile outside the timed S/N loop
    data_setup = time.perf_counter() - t_start
    n_pad = 4 * n_max
    rows = [_run_snr(cfg, nu, tab, table, btabs, simulate, chunk_bases, r, n_pad) for nu in snrs]
    data: dict[str, np.ndarray] = {"snr": np.asarray(snrs), "g": np.asarray(G), "responsivity": np.asarray(r),
                                   "requirement": np.asarray(REQUIREMENT)}
    for k in rows[0]:
        data[k] = np.asarray([row[k] for row in rows])
    data["gal_per_s"] = data["n_stamps"] / data["seconds"]
    data["seconds_setup"] = np.asarray(data_setup)
    data["quad_order"], data["chunk_bases"] = np.asarray(order), np.asarray(chunk_bases)
    sig_curve = np.asarray(sims.noise_sigma_for_snr(jnp.asarray(NU_CURVE)))
    data["nu_curve"] = NU_CURVE.copy()
    for est in ESTIMATORS:
        data[f"{est}_curve_first"], tail = population_prediction(btabs[est], sig_curve, e_max=e_max)
        # the same at one common total flux (that of the S/N reference galaxy): the flux term's share
        data[f"{est}_curve_first_fixed_flux"], _ = population_prediction(btabs[est], sig_curve, e_max=e_max,
                                                                        fixed_flux=REFERENCE_FLUX)
        data["curve_tail_mass"] = np.asarray(tail)
    data["seconds_total"] = np.asarray(time.perf_counter() - t_start)
    return data


# --------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------


_STYLE = {  # the paper's: black circles raw, red squares per-galaxy, green crosses global
    "raw": dict(marker="o", color="k", label="uncorrected", mfc="k"),
    "pg": dict(marker="s", color="tab:red", label="per-galaxy corrected", mfc="none"),
    "gl": dict(marker="x", color="tab:green", label="globally corrected", mfc="none"),
}


def _panel(ax, data: dict, est: str, kinds=KINDS, *, prediction: bool = True) -> None:
    nu = np.asarray(data["snr"], float)
    step = 0.015 * (nu.max() - nu.min() if nu.size > 1 else nu.max()) + 0.15
    offsets = {"raw": -step, "pg": 0.0, "gl": step}
    for k in kinds:
        st = _STYLE[k]
        ax.errorbar(nu + offsets[k], data[f"{est}_m_{k}"], yerr=data[f"{est}_err_{k}"], ls="none", capsize=3,
                    marker=st["marker"], color=st["color"], mfc=st["mfc"], label=st["label"])
    nc = data["nu_curve"]
    if prediction:
        ax.plot(nc, data[f"{est}_curve_first"], "--", color="tab:blue", label="first-order prediction (population)")
        ax.plot(nu, data[f"{est}_pred_first"], "D", color="tab:blue", mfc="none", ms=5,
                label="first-order prediction (these galaxies)")
    req = float(data["requirement"])
    for s in (1, -1):
        ax.axhline(s * req, ls="-.", color="k", lw=1, label="requirement |m| = 2e-3" if s == 1 else None)
    ax.axhline(0.0, color="0.7", lw=0.5)
    ax.set_xlabel("S/N ν")
    ax.set_ylabel("m")
    ax.set_xlim(nc.min(), nc.max())


def _symlog(ax, data, est, kinds, linthresh: float) -> None:
    vals = np.concatenate([np.abs(data[f"{est}_m_{k}"]) + data[f"{est}_err_{k}"] for k in kinds])
    ax.set_yscale("symlog", linthresh=linthresh, linscale=0.5)
    top = max(float(np.nanmax(vals)), float(np.nanmax(np.abs(data[f"{est}_curve_first"]))), 3 * REQUIREMENT)
    ax.set_ylim(-1.5 * top, 1.5 * top)


def figures(data: dict, outdir: Path) -> list[Path]:
    """``fig_sim1DMLE.png`` and ``fig_sim1DMAP.png`` (upper: all; lower: corrected residuals)."""
    from matplotlib.figure import Figure

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    paths = []

    out = dict(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig = Figure(figsize=(8.4, 4.8))
    ax = fig.add_subplot(1, 1, 1)
    _panel(ax, data, "mle")
    _symlog(ax, data, "mle", KINDS, 1e-4)
    ax.set_title("1-D shear bias, MLE (symlog y, linear within ±1e-4)", fontsize=9)
    ax.legend(**out)
    p = outdir / "fig_sim1DMLE.png"
    fig.savefig(p, dpi=120, bbox_inches="tight")
    paths.append(p)

    fig = Figure(figsize=(8.4, 8.4))
    fig.subplots_adjust(hspace=0.3)
    ax1, ax2 = fig.add_subplot(2, 1, 1), fig.add_subplot(2, 1, 2)
    _panel(ax1, data, "map")
    _symlog(ax1, data, "map", KINDS, 1e-3)
    ax1.set_title("1-D shear bias, MAP (σ_e = 0.3; symlog y, linear within ±1e-3)", fontsize=9)
    ax1.legend(**out)
    _panel(ax2, data, "map", ("pg", "gl"), prediction=False)
    span = max(3 * REQUIREMENT, float(np.nanmax(np.abs(data["map_m_pg"]) + 1.5 * data["map_err_pg"])))
    ax2.set_ylim(-1.2 * span, 1.2 * span)
    off = [(float(n), float(m)) for n, m in zip(data["snr"], data["map_m_gl"]) if abs(m) > 1.2 * span]
    if off:
        ax2.text(0.02, 0.03, "off scale (global): " + ", ".join(f"ν={n:g}: {m:+.3g}" for n, m in off),
                 transform=ax2.transAxes, fontsize=7, color="tab:green")
    ax2.set_title("zoom: corrected residuals", fontsize=9)
    ax2.legend(**out)
    p = outdir / "fig_sim1DMAP.png"
    fig.savefig(p, dpi=120, bbox_inches="tight")
    paths.append(p)
    return paths


# --------------------------------------------------------------------------------------
# Claims
# --------------------------------------------------------------------------------------


def _reduction(data: dict, est: str, a: str, b: str, i: int) -> tuple[float, float, str]:
    r"""$u = -\mathrm{sign}(m_a - m_b)(m_a + m_b)/2$ (> 0 iff $|m_a| < |m_b|$), its error, and a verdict.

    ``agrees`` if $u - 2\sigma_u > 0$ and the shift $m_a - m_b$ is itself beyond 2 of its
    (difference) errors; ``disagrees`` if $u + 2\sigma_u < 0$ (and the shift is significant);
    else ``inconclusive``.
    """
    d, derr = float(data[f"{est}_d_{a}_{b}"][i]), float(data[f"{est}_derr_{a}_{b}"][i])
    mid, miderr = float(data[f"{est}_mid_{a}_{b}"][i]), float(data[f"{est}_miderr_{a}_{b}"][i])
    u = -math.copysign(1.0, d) * mid
    v = verdict_from_interval(u, miderr, lo=0.0)
    if abs(d) <= 2.0 * derr:  # the correction's shift is not established
        v = "inconclusive"
    return u, miderr, v


def _combine(cases: list[tuple[float, float, str, str]]) -> tuple[float, float, str, str]:
    """All-of: ``disagrees`` if any case does, ``agrees`` if all do, else ``inconclusive``;
    returns the deciding case (value, error, verdict, label): a disagreeing one, else the one
    with the smallest lower bound ``value - 2 error``."""
    bad = [c for c in cases if c[2] == "disagrees"]
    if bad:
        return min(bad, key=lambda c: c[0] + 2 * c[1])
    worst = min(cases, key=lambda c: c[0] - 2 * c[1])
    verdict = "agrees" if all(c[2] == "agrees" for c in cases) else "inconclusive"
    return worst[0], worst[1], verdict, worst[3]


def _select(snr: np.ndarray, cond) -> list[int]:
    idx = [i for i, v in enumerate(snr) if cond(v)]
    return idx or [int(np.argmax(snr))]


def _outside_requirement(m: float, err: float) -> str:
    """The claim "|m| exceeds the requirement": agrees if m ± 2σ lies wholly outside ±2e-3."""
    v = verdict_from_interval(m, err, -REQUIREMENT, REQUIREMENT)
    return {"agrees": "disagrees", "disagrees": "agrees"}.get(v, "inconclusive")


def _nus(data, idx) -> str:
    return ", ".join(f"{float(data['snr'][i]):g}" for i in idx)


def claims(data: dict) -> list[Claim]:
    """The paper's section-5 statements beside our numbers (keys ``shear1d_*``)."""
    snr = np.asarray(data["snr"], float)
    out: list[Claim] = []
    rule_u = ("u = -sign(Δ)(m_corr + m_raw)/2 is > 0 exactly when |m_corr| < |m_raw| (Δ = m_corr - m_raw, "
              "known to its difference error); agrees if u - 2σ_u > 0 and |Δ| > 2σ_Δ at every S/N listed")

    # MLE: both corrections reduce the bias at S/N >~ 25
    idx = _select(snr, lambda v: v >= 25)
    cases = []
    for i in idx:
        for a in ("pg", "gl"):
            u, e, v = _reduction(data, "mle", a, "raw", i)
            cases.append((u, e, v, f"{a} at ν={snr[i]:g}"))
    u, e, v, lab = _combine(cases)
    shifts = "; ".join(f"ν={snr[i]:g}: raw {format_pm(data['mle_m_raw'][i], data['mle_err_raw'][i])}, "
                       f"Δpg {format_pm(data['mle_d_pg_raw'][i], data['mle_derr_pg_raw'][i])}, "
                       f"Δgl {format_pm(data['mle_d_gl_raw'][i], data['mle_derr_gl_raw'][i])}" for i in idx)
    out.append(Claim("shear1d_mle_corrections_reduce", "§5, fig sim1DMLE",
                     "MLE: both first-order corrections (per-galaxy and global) reduce the shear bias at S/N ≳ 25",
                     "", u, e, format_pm(u, e), v, f"{rule_u} (ν = {_nus(data, idx)}); deciding case {lab}; {shifts}"))

    # global correction reduces the MLE bias at S/N >~ 10
    idx = _select(snr, lambda v: v >= 10)
    cases = [(*_reduction(data, "mle", "gl", "raw", i), f"ν={snr[i]:g}") for i in idx]
    u, e, v, lab = _combine(cases)
    out.append(Claim("shear1d_mle_global_reduces", "§5, fig sim1DMLE",
                     "the global correction reduces the MLE shear bias at S/N ≳ 10", "", u, e, format_pm(u, e), v,
                     f"{rule_u} (ν = {_nus(data, idx)}); deciding case {lab}"))

    # per-galaxy corrected MLE at S/N = 10 several sigma from the requirement
    i = int(np.argmin(np.abs(snr - 10.0)))
    m, e = float(data["mle_m_pg"][i]), float(data["mle_err_pg"][i])
    note = (f"per-galaxy corrected MLE m at ν={snr[i]:g} ({(abs(m) - REQUIREMENT) / e:+.1f}σ beyond |m| = 2e-3); "
            "agrees if m ± 2σ lies wholly outside ±2e-3, disagrees if wholly inside")
    if snr[i] != 10.0:
        note += " (ν = 10 not run in this mode: nearest S/N used)"
    out.append(Claim("shear1d_mle_pg_fails_nu10", "§5, fig sim1DMLE",
                     "at S/N = 10 the per-galaxy corrected MLE is several σ from the requirement (the method fails)",
                     "several σ", m, e, format_pm(m, e), _outside_requirement(m, e), note))

    # uncorrected MAP above the requirement at all S/N
    cases = []
    for i in range(snr.size):
        m, e = float(data["map_m_raw"][i]), float(data["map_err_raw"][i])
        cases.append((abs(m) - REQUIREMENT, e, _outside_requirement(m, e), f"ν={snr[i]:g}: m = {format_pm(m, e)}"))
    u, e, v, lab = _combine(cases)
    out.append(Claim("shear1d_map_raw_above_requirement", "§5, fig sim1DMAP",
                     "the uncorrected MAP shear bias is above the requirement |m| = 2e-3 at all S/N", "", u, e,
                     format_pm(u, e), v, "value = |m_raw| - 2e-3 at the least significant S/N "
                     f"({lab}); agrees if m ± 2σ lies wholly outside ±2e-3 at every S/N"))

    # MAP: per-galaxy correction outperforms global below S/N ~ 30
    idx = _select(snr, lambda v: v < 30)
    cases = [(*_reduction(data, "map", "pg", "gl", i), f"ν={snr[i]:g}") for i in idx]
    u, e, v, lab = _combine(cases)
    det = "; ".join(f"ν={snr[i]:g}: pg {format_pm(data['map_m_pg'][i], data['map_err_pg'][i])}, "
                    f"gl {format_pm(data['map_m_gl'][i], data['map_err_gl'][i])}" for i in idx)
    out.append(Claim("shear1d_map_pg_beats_global", "§5, fig sim1DMAP",
                     "MAP: below S/N ≈ 30 the per-galaxy correction outperforms the global one", "", u, e,
                     format_pm(u, e), v, f"u = -sign(m_pg - m_gl)(m_pg + m_gl)/2 > 0 iff |m_pg| < |m_gl|; agrees if "
                     f"u - 2σ_u > 0 at every ν < 30 ({_nus(data, idx)}); deciding case {lab}; {det}"))

    # tentative evidence the corrected MAP meets the requirement at S/N = 40
    i = int(np.argmin(np.abs(snr - 40.0)))
    m, e = float(data["map_m_pg"][i]), float(data["map_err_pg"][i])
    inside1 = verdict_from_interval(m, e, -REQUIREMENT, REQUIREMENT, n_sigma=1.0) == "agrees"
    outside2 = verdict_from_interval(m, e, -REQUIREMENT, REQUIREMENT) == "disagrees"
    v = "agrees" if inside1 else ("disagrees" if outside2 else "inconclusive")
    mg, eg = float(data["map_m_gl"][i]), float(data["map_err_gl"][i])
    out.append(Claim("shear1d_map_meets_requirement_nu40", "§5, fig sim1DMAP",
                     "tentative (~1σ) evidence that the corrected MAP meets |m| < 2e-3 at S/N = 40", "~1σ", m, e,
                     format_pm(m, e), v, f"per-galaxy corrected MAP at ν={snr[i]:g}, {(REQUIREMENT - abs(m)) / e:.1f}σ "
                     f"inside ±2e-3 (global: {format_pm(mg, eg)}); "
                     "agrees if m ± 1σ (the paper's level) lies inside ±2e-3, disagrees if m ± 2σ lies wholly outside"))

    # MAP: most of the prior-induced bias removed by the per-galaxy correction
    cases = []
    for i in range(snr.size):
        raw, d, derr = float(data["map_m_raw"][i]), float(data["map_d_pg_raw"][i]), float(data["map_derr_pg_raw"][i])
        eraw = float(data["map_err_raw"][i])
        f = -d / raw
        ef = abs(f) * math.hypot(derr / d if d else math.inf, eraw / raw)
        cases.append((f, ef, verdict_from_interval(f, ef, lo=0.5), f"ν={snr[i]:g}"))
    u, e, v, lab = _combine(cases)
    out.append(Claim("shear1d_map_pg_removes_most", "§5, fig sim1DMAP",
                     "most of the MAP's extra (prior-induced) bias is removed by the correction", "> 50 %", u, e,
                     format_pm(u, e), v, "value = fraction removed, -(m_pg - m_raw)/m_raw, at the least favourable "
                     f"S/N ({lab}); agrees if it exceeds 0.5 by 2σ at every S/N"))
    return out
