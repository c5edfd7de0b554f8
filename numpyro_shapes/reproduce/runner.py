"""Run the reproduction stages, cache their numbers, draw figures, write the claims table.

The expensive part of each stage (``compute``) is cached in ``<out>/cache`` under a token of
the configuration fields it depends on; figures and tables are always redrawn from the
cached numbers, so re-running after an interrupted or finished run only computes what is
missing.
"""

from __future__ import annotations

import csv
import datetime as _dt
import importlib
import json
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np

from ..errors import ShapesValueError
from ._common import MODES, VERDICTS, Claim, Config

__all__ = ["STAGES", "StageResult", "Report", "run", "write_claims"]

#: Stage modules in run order, with the :class:`Config` fields each one's numbers depend on.
STAGES: dict[str, tuple[str, ...]] = {
    "analytic": ("n_curve", "n_curve_zoom", "snr_curve"),
    "ellipticity": ("seed", "snr_ellipticity", "ellipticity_per_snr2"),
    "shear1d": ("seed", "snr_shear_1d", "shear_1d_per_snr2"),
    "ring": ("seed", "snr_ring", "ring_per_snr2"),
}


class StageResult(NamedTuple):
    """What one stage produced."""

    name: str
    cached: bool
    seconds: float  # compute time (from the cache's record when cached)
    figures: list[Path]
    claims: list[Claim]


class Report(NamedTuple):
    """The outcome of :func:`run`: per-stage results and the files written."""

    out: Path
    config: Config
    stages: list[StageResult]
    claims_md: Path
    claims_csv: Path
    summary: Path

    @property
    def claims(self) -> list[Claim]:
        return [c for s in self.stages for c in s.claims]

    @property
    def figures(self) -> list[Path]:
        return [f for s in self.stages for f in s.figures]


def _module(name: str):
    return importlib.import_module(f"{__package__}.{name}")


def _save(path: Path, data: dict) -> None:
    arrays = {k: np.asarray(v) for k, v in data.items()}
    for k, v in arrays.items():
        if v.dtype == object:
            raise TypeError(f"stage output {k!r} is an object array; stages must return numbers or strings")
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)  # atomic: an interrupted run never leaves a half-written cache entry


def _load(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _machine() -> dict:
    import jax
    import numpyro

    from .. import __version__

    return {
        "machine": platform.machine(), "system": platform.system(), "python": platform.python_version(),
        "cpu_count": os.cpu_count(), "processor": platform.processor() or "unknown",
        "jax": jax.__version__, "numpyro": numpyro.__version__, "numpyro_shapes": __version__,
        "devices": [str(d) for d in jax.devices()],
    }


def _check_claims(stage: str, claims: Sequence[Claim]) -> list[Claim]:
    out = []
    for c in claims:
        if not isinstance(c, Claim):
            raise TypeError(f"stage {stage!r} returned {type(c).__name__}, not Claim")
        if c.verdict not in VERDICTS:
            raise ValueError(f"claim {c.key!r}: verdict must be one of {VERDICTS}, got {c.verdict!r}")
        if not np.isfinite(c.value):
            raise ValueError(f"claim {c.key!r}: value must be finite, got {c.value!r}")
        out.append(c)
    return out


def write_claims(claims: Sequence[Claim], md: Path, csv_path: Path, *, header: str = "") -> None:
    """The claims table as Markdown (for people) and CSV (for programs)."""
    esc = lambda s: str(s).replace("|", "\\|").replace("\n", " ")  # noqa: E731
    lines = [header] if header else []
    counts = {v: sum(c.verdict == v for c in claims) for v in VERDICTS}
    lines += [f"{len(claims)} claims: " + ", ".join(f"{n} {v}" for v, n in counts.items()), "",
              "| # | where | the paper says | paper | ours | verdict | how / why |",
              "|---|---|---|---|---|---|---|"]
    for i, c in enumerate(claims, 1):
        lines.append(f"| {i} | {esc(c.where)} | {esc(c.paper)} | {esc(c.paper_value)} | {esc(c.ours)} | "
                     f"**{c.verdict}** | {esc(c.note)} |")
    md.write_text("\n".join(lines) + "\n")
    with open(csv_path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(Claim._fields)
        for c in claims:
            w.writerow(list(c))


def _writable_folders(out: Path, *folders: Path) -> None:
    """Create ``folders`` (under the output folder ``out``) and check that files can be written
    in ``out`` and in each, before any stage computes: a stage's numbers are only saved once
    computed, so an unusable folder would otherwise fail minutes into the run.

    Raises:
        ShapesValueError: naming ``out`` (``--out``): a regular file in the path, no
            permission, a read-only disk.
    """
    hint = "; choose another output folder (--out)"
    try:
        for d in folders:
            d.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ShapesValueError(f"out: cannot create the output folder {str(out)!r} ({err.strerror or err}){hint}") from None
    for d in (out, *folders):
        try:
            with tempfile.TemporaryFile(dir=d, prefix=".write-check-"):
                pass
        except OSError as err:
            raise ShapesValueError(f"out: cannot write in the output folder {str(d)!r} ({err.strerror or err}){hint}") from None


def run(out: str | os.PathLike = "reproduce_out", mode: str | Config = "quick", *, seed: int | None = None,
        stages: Sequence[str] | None = None, force: bool = False, show_progress: bool | None = None,
        log: Callable[..., None] | None = print) -> Report:
    """Run (or reuse) every stage, then write figures, ``claims.md``, ``claims.csv`` and ``summary.json``.

    Args:
        out: output folder (created); figures go to ``<out>/figures``, numbers to ``<out>/cache``.
            It is checked (created, written to) before any stage runs.
        mode: ``"tiny"``, ``"quick"``, ``"full"`` or a :class:`Config`.
        seed: overrides the configuration's seed.
        stages: subset of :data:`STAGES` to run (default all, in order).
        force: recompute even when a cached result exists.
        show_progress: overrides ``cfg.show_progress``.
        log: where one-line stage summaries go (``None`` for silence).

    Returns:
        Report: stage results and the paths written.

    Raises:
        ValueError: an unknown mode or stage.
        ShapesValueError: ``out`` cannot be created or written to (a regular file in its
            path, no permission, a read-only disk), before anything is computed.
    """
    import dataclasses

    if isinstance(mode, Config):
        cfg = mode
    elif mode in MODES:
        cfg = MODES[mode]
    else:
        raise ValueError(f"mode must be one of {tuple(MODES)} or a Config, got {mode!r}")
    if seed is not None:
        cfg = dataclasses.replace(cfg, seed=int(seed))
    if show_progress is not None:
        cfg = dataclasses.replace(cfg, show_progress=bool(show_progress))
    names = list(STAGES) if stages is None else list(stages)
    for n in names:
        if n not in STAGES:
            raise ValueError(f"stages: unknown stage {n!r}; choose from {tuple(STAGES)}")
    log = log or (lambda *a, **k: None)

    out = Path(out)
    cache, figdir = out / "cache", out / "figures"
    _writable_folders(out, cache, figdir)

    results = []
    for name in names:
        mod = _module(name)
        token = cfg.cache_token(name, STAGES[name])
        path, meta_path = cache / f"{name}-{token}.npz", cache / f"{name}-{token}.json"
        cached = path.exists() and meta_path.exists() and not force
        if cached:
            data, meta = _load(path), json.loads(meta_path.read_text())
            seconds = float(meta["seconds"])
            log(f"[{name}] cached ({seconds:.0f} s when computed on {meta.get('date', '?')})")
        else:
            log(f"[{name}] computing ({cfg.mode})")
            t0 = time.perf_counter()
            raw = mod.compute(cfg)
            seconds = time.perf_counter() - t0
            _save(path, raw)
            data = _load(path)  # what figures/claims see is exactly what a re-run sees
            meta = {"stage": name, "mode": cfg.mode, "token": token, "seconds": seconds,
                    "date": _dt.datetime.now().isoformat(timespec="seconds"), "config": dataclasses.asdict(cfg),
                    "machine": _machine()}
            meta_path.write_text(json.dumps(meta, indent=1, default=str))
            log(f"[{name}] done in {seconds:.1f} s")
        figs = [Path(p) for p in mod.figures(data, figdir)]
        claims = _check_claims(name, mod.claims(data))
        results.append(StageResult(name, cached, seconds, figs, claims))

    all_claims = [c for r in results for c in r.claims]
    header = (f"# Hall & Taylor: the paper's claims beside ours\n\nmode `{cfg.mode}`, seed {cfg.seed}; "
              f"verdicts from our value ± 2 standard errors (exact numbers: the tolerance in the note).\n")
    md, csv_path = out / "claims.md", out / "claims.csv"
    write_claims(all_claims, md, csv_path, header=header)
    summary = out / "summary.json"
    summary.write_text(json.dumps({
        "mode": cfg.mode, "seed": cfg.seed, "config": dataclasses.asdict(cfg), "machine": _machine(),
        "stages": [{"name": r.name, "cached": r.cached, "seconds": r.seconds,
                    "figures": [str(f) for f in r.figures], "claims": len(r.claims)} for r in results],
        "total_compute_seconds": sum(r.seconds for r in results),
        "verdicts": {v: sum(c.verdict == v for c in all_claims) for v in VERDICTS},
    }, indent=1, default=str))
    log(f"wrote {md}, {csv_path}, {len(all_claims)} claims, {sum(len(r.figures) for r in results)} figures "
        f"in {figdir}; compute {sum(r.seconds for r in results):.0f} s")
    return Report(out, cfg, results, md, csv_path, summary)
