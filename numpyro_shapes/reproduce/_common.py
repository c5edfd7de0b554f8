"""Shared pieces of ``numpyro-shapes reproduce``: run configuration, claims, progress, keys.

Every stage of the reproduction is a module with three functions::

    compute(cfg: Config) -> dict[str, np.ndarray]   # numbers only (saved with np.savez)
    figures(data: dict, outdir: Path) -> list[Path]  # PNGs named as the paper's figures
    claims(data: dict) -> list[Claim]                # the paper's statements beside ours

``compute`` is the only expensive call; the runner caches its output per stage and
configuration, so a re-run redraws figures and tables from the cache.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
from dataclasses import asdict, dataclass
from typing import NamedTuple

import jax
import numpy as np

__all__ = ["Config", "MODES", "Claim", "verdict_from_interval", "progress", "stage_key", "format_pm"]


@dataclass(frozen=True)
class Config:
    """Sizes and seeds of one reproduction run.

    Sample sizes follow the paper: ``N(ν) = per_snr2 · ν²`` galaxies per S/N point (the paper
    uses 1000·ν² for its ellipticity simulations). ``full`` uses the paper's 1000; ``quick``
    and ``tiny`` shrink every count by the same rule (same plots, wider error bars).

    Attributes:
        mode: ``"tiny"`` (tests), ``"quick"`` (≤ 3 min) or ``"full"`` (the paper's sizes).
        seed: master seed; every stage derives its own key from it (:func:`stage_key`).
        snr_ellipticity: S/N points of the ellipticity simulations (figs 4, 8, ests).
        ellipticity_per_snr2: stamps per S/N point, divided by ν².
        snr_shear_1d: S/N points of the 1-D shear simulations (sim1DMLE, sim1DMAP).
        shear_1d_per_snr2: base galaxies per S/N point of the 1-D shear test, divided by ν².
        snr_ring: S/N points of the 2-D ring test (m11MLE, m11MAP).
        ring_per_snr2: base galaxies per S/N point of the ring test, divided by ν².
        n_curve: points per analytic curve over the full |e| range (figs 1-3, 5-7).
        n_curve_zoom: points per analytic curve on the zoomed |e| ≤ 0.3 panels.
        snr_curve: S/N values of the analytic shear-bias curves (1Dm).
        batch_size: stamps per compiled chunk.
        show_progress: draw progress bars (stderr).
    """

    mode: str = "quick"
    seed: int = 0
    snr_ellipticity: tuple[float, ...] = (5.0, 10.0, 15.0, 20.0, 30.0, 40.0)
    ellipticity_per_snr2: float = 60.0
    snr_shear_1d: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0)
    shear_1d_per_snr2: float = 15.0
    snr_ring: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0)
    ring_per_snr2: float = 0.75
    n_curve: int = 197
    n_curve_zoom: int = 61
    snr_curve: tuple[float, ...] = tuple(float(v) for v in np.geomspace(5.0, 100.0, 25))
    batch_size: int = 2048
    show_progress: bool = True

    def n_at(self, per_snr2: float, snr: float, *, multiple: int = 1, minimum: int = 4) -> int:
        """``per_snr2 · ν²`` rounded up to a multiple of ``multiple`` (at least ``minimum``)."""
        n = max(int(math.ceil(per_snr2 * snr * snr)), minimum)
        return int(math.ceil(n / multiple) * multiple)

    def cache_token(self, stage: str, fields: tuple[str, ...]) -> str:
        """A short hash of the fields a stage depends on (plus the package version)."""
        from .. import __version__

        d = {k: v for k, v in asdict(self).items() if k in fields}
        d["stage"], d["version"] = stage, __version__
        return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:12]


#: The three run sizes. ``full`` is the paper's 1000·ν² stamps per S/N point.
MODES: dict[str, Config] = {
    "tiny": Config(mode="tiny", snr_ellipticity=(10.0, 40.0), ellipticity_per_snr2=0.5,
                   snr_shear_1d=(20.0, 40.0), shear_1d_per_snr2=0.05, snr_ring=(20.0, 40.0),
                   ring_per_snr2=0.005, n_curve=25, n_curve_zoom=9,
                   snr_curve=(10.0, 20.0, 40.0), batch_size=256, show_progress=False),
    "quick": Config(mode="quick"),
    "full": Config(mode="full", ellipticity_per_snr2=1000.0, shear_1d_per_snr2=250.0,
                   ring_per_snr2=20.0, n_curve=393, n_curve_zoom=121, batch_size=8192),
}


class Claim(NamedTuple):
    """One quantitative statement of the paper beside our number.

    Attributes:
        key: short identifier (stable across runs), e.g. ``"nu_min_mle_e03"``.
        where: the paper's section/figure, e.g. ``"§3.2, fig 3"``.
        paper: the statement, quoted or closely paraphrased.
        paper_value: the paper's number as a string (``"≈ 10"``), or ``""``.
        value: our number (finite).
        error: its standard error (``0.0`` for exact/analytic numbers).
        ours: our number formatted with its error, e.g. ``"9.7"`` or ``"(-2.5 ± 0.1)e-3"``.
        verdict: ``"agrees"``, ``"disagrees"`` or ``"inconclusive"``.
        note: how it was measured, or why the verdict (one sentence).
    """

    key: str
    where: str
    paper: str
    paper_value: str
    value: float
    error: float
    ours: str
    verdict: str
    note: str = ""


VERDICTS = ("agrees", "disagrees", "inconclusive")


def verdict_from_interval(value: float, error: float, lo: float = -math.inf, hi: float = math.inf,
                          *, n_sigma: float = 2.0) -> str:
    """Verdict for a claim "the quantity lies in [lo, hi]" from an estimate with standard error.

    ``agrees`` if the whole ``value ± n_sigma·error`` interval lies inside ``[lo, hi]``,
    ``disagrees`` if it lies wholly outside, ``inconclusive`` otherwise (or if not finite).
    """
    if not (math.isfinite(value) and math.isfinite(error)):
        return "inconclusive"
    a, b = value - n_sigma * error, value + n_sigma * error
    if a >= lo and b <= hi:
        return "agrees"
    if b < lo or a > hi:
        return "disagrees"
    return "inconclusive"


def format_pm(value: float, error: float = 0.0, digits: int = 2) -> str:
    """``(-2.51 ± 0.05)e-3`` style formatting (plain ``%.3g`` when error is 0)."""
    if not math.isfinite(value):
        return "nan"
    if error == 0.0 or not math.isfinite(error):
        return f"{value:.{digits + 1}g}"
    scale = max(abs(value), abs(error))
    exp = 0 if scale == 0 else int(math.floor(math.log10(scale)))
    if -2 <= exp <= 2:
        nd = max(0, digits - int(math.floor(math.log10(abs(error)))) - 1) if error > 0 else digits
        return f"{value:.{nd}f} ± {error:.{nd}f}"
    m, s = value / 10**exp, error / 10**exp
    return f"({m:.{digits}f} ± {s:.{digits}f})e{exp}"


def progress(total: int, desc: str, cfg: Config | None = None, unit: str = "gal"):
    """A tqdm progress bar (galaxies/s) on stderr; silent when ``cfg.show_progress`` is false.

    Use as ``with progress(n, "ellipticity ν=20", cfg) as bar: ... bar.update(k)``.
    """
    from tqdm.auto import tqdm

    disable = (cfg is not None and not cfg.show_progress) or os.environ.get("NUMPYRO_SHAPES_PROGRESS") == "0"
    return tqdm(total=total, desc=desc, unit=unit, unit_scale=True, disable=disable, file=sys.stderr,
                dynamic_ncols=True, leave=True)


def stage_key(cfg: Config, stage: str, *extra: int | float) -> jax.Array:
    """A PRNG key for ``stage`` (and e.g. an S/N), derived from ``cfg.seed`` only.

    Deterministic across runs and independent of which other stages ran.
    """
    h = int(hashlib.sha1(repr((stage,) + tuple(float(x) for x in extra)).encode()).hexdigest()[:8], 16)
    return jax.random.fold_in(jax.random.PRNGKey(cfg.seed), h)
