r"""Running a catalogue: the manifest, resuming, and the serial and Dask runners.

:func:`run_catalogue` cuts the input into chunks of ``chunk_size`` rows, writes a manifest (input
fingerprint, configuration, versions) into the part folder, computes every chunk whose part file
is missing (in this process or as Dask tasks: :func:`_run_part`, addressed by its module path
``numpyro_shapes.catalogue.run._run_part``) and assembles the table. The whole run holds an
exclusive lock on the output (:func:`_output_lock`, ``<output>.lock``), so that a second run on
the same output is refused instead of racing the first over its part files.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import sys
import threading
import time
import uuid
import warnings
from pathlib import Path
from typing import Any, Iterator, NamedTuple, Sequence

import numpy as np

from ..errors import ShapesValueError, check_integer, require_x64
from ..fit import FitStatus
from .chunk import fit_chunk
from .config import CatalogueConfig, _config_json, make_config
from .sources import StampSource, read_stamps
from .tables import _arrow_table, _assemble, _output_format, _part_name, column_descriptions

#: Hidden test hook: seconds to sleep in every chunk before its part file is written.
CHUNK_DELAY_ENV = "NUMPYRO_SHAPES_CHUNK_DELAY"
#: Version of the part-file layout and manifest.
FORMAT_VERSION = 1
#: Suffix of the lock file held next to the output by a running catalogue: ``<output>.lock``.
LOCK_SUFFIX = ".lock"

try:  # POSIX
    import fcntl
except ImportError:  # pragma: no cover (Windows)
    fcntl = None
    import msvcrt


# --------------------------------------------------------------------------------------
# manifest
# --------------------------------------------------------------------------------------


def _versions() -> dict:
    import jax
    import jaxlib
    import numpyro

    from .. import __version__

    return {"numpyro_shapes": __version__, "jax": jax.__version__, "jaxlib": jaxlib.__version__, "numpyro": numpyro.__version__}


def _manifest(source: StampSource, config: CatalogueConfig) -> dict:
    n_chunks = -(-source.n // config.chunk_size)
    return {
        "format": FORMAT_VERSION,
        "input": {"path": source.path, "meta_path": source.meta_path, **source.fingerprint()},
        "layout": {"n": source.n, "stamp_shape": list(source.stamp_shape), "noise": source.noise,
                   "noise_layout": source.noise_layout, "meta_columns": list(source.meta_columns), "has_id": source.has_id},
        "config": _config_json(config),
        "n_chunks": n_chunks,
        "versions": _versions(),
    }


def _manifest_diff(old: dict, new: dict) -> list[str]:
    out = []
    if old.get("format") != new["format"]:
        out.append(f"part format {old.get('format')} -> {new['format']}")
    oi, ni = old.get("input", {}), new["input"]
    for k in ("data", "meta"):
        if (oi.get(k) or {}).get("sha256") != (ni.get(k) or {}).get("sha256") or (oi.get(k) or {}).get("size") != (ni.get(k) or {}).get("size"):
            out.append(f"{'input' if k == 'data' else 'metadata'} file content differs ({oi.get('path') if k == 'data' else oi.get('meta_path')} -> {ni['path'] if k == 'data' else ni.get('meta_path')})")
    for section in ("layout", "config", "versions"):
        o, n = old.get(section, {}), new[section]
        for k in n:
            if o.get(k) != n[k]:
                out.append(f"{section}.{k}: {o.get(k)!r} -> {n[k]!r}")
    return out


def _write_json(path: Path, obj: dict) -> None:
    tmp = path.with_name(f".tmp-{path.name}-{os.getpid()}-{uuid.uuid4().hex}")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True))
    os.replace(tmp, path)


# --------------------------------------------------------------------------------------
# one run per output
# --------------------------------------------------------------------------------------


def _lock_path(output: Path) -> Path:
    """The lock file of ``output``: ``<output>.lock`` beside it."""
    return output.with_name(output.name + LOCK_SUFFIX)


def _try_lock(fd: int) -> bool:
    """Take an exclusive lock on the open file ``fd`` without waiting; ``False`` if another holds it."""
    try:
        if fcntl is not None:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        else:  # pragma: no cover (Windows): one byte past the holder's note, so that others can read the note
            os.lseek(fd, 1 << 20, os.SEEK_SET)
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
    except (BlockingIOError, PermissionError):
        return False
    return True


def _lock_holder(path: Path) -> str:
    """``"pid N on HOST"`` from the note in the lock file ``path``, or ``"pid unknown"``."""
    try:
        note = json.loads(path.read_text())
        return f"pid {int(note['pid'])} on {note['host']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "pid unknown"


@contextlib.contextmanager
def _output_lock(output: Path) -> Iterator[Path]:
    """Hold the exclusive lock of ``output`` (:func:`_lock_path`) for the body of a ``with``.

    Two runs on one output would compute and replace each other's part files, and one would
    assemble (or remove) parts the other is writing. The lock is an advisory lock on the open
    lock file (``fcntl.flock``; ``msvcrt.locking`` on Windows), not the file's existence: the
    system releases it when its process ends, however it ends, so a lock file left behind by a
    killed run blocks no later run. The file holds a note of the holder (pid and host) for the
    refusal message, and is removed on release, while still locked. A run that locked a file just
    removed by the previous holder sees that the path no longer names it and locks the new one.
    Where the file system refuses locks (some network file systems), the run goes on unlocked
    with a warning.

    Args:
        output: the catalogue's output table; its folder is created.

    Yields:
        The lock file.

    Raises:
        ShapesValueError: another run holds the lock (the message names the output and the
            holder's pid), or the output's folder or lock file cannot be created.
    """
    path = _lock_path(output)
    fd = _acquire_lock(output, path)
    try:
        if fd is not None:
            os.ftruncate(fd, 0)
            os.lseek(fd, 0, os.SEEK_SET)
            os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname()}).encode())
        yield path
    finally:
        if fd is not None:
            with contextlib.suppress(OSError):  # Windows keeps an open file: it stays, unlocked
                path.unlink()
            os.close(fd)


def _acquire_lock(output: Path, path: Path) -> int | None:
    """The open, locked lock file ``path`` of ``output`` (see :func:`_output_lock`); ``None``
    where the file system has no locks."""
    try:
        output.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:  # a file in the path, no permission, a read-only disk
        why = f"{str(output.parent)!r} is a file" if isinstance(err, FileExistsError) else (err.strerror or err)
        raise ShapesValueError(f"output {str(output)!r}: cannot create its folder ({why})") from None
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise ShapesValueError(f"output {str(output)!r}: cannot create its lock file {str(path)!r} ({err.strerror or err})") from None
        try:
            locked = _try_lock(fd)
        except OSError as err:  # no locks on this file system
            os.close(fd)
            warnings.warn(f"output {str(output)!r}: cannot lock {str(path)!r} ({err.strerror or err}); "
                          "running without a lock: start one run per output at a time", stacklevel=4)
            return None
        if not locked:
            os.close(fd)
            raise ShapesValueError(
                f"output {str(output)!r} is in use: another catalogue run ({_lock_holder(path)}) holds its lock "
                f"{str(path)!r}. Wait for that run to finish (the lock is released when its process ends), "
                "or give this run another output"
            )
        try:
            if os.path.samestat(os.fstat(fd), os.stat(path)):
                return fd
        except OSError:
            pass
        os.close(fd)  # removed by the holder that released it in between: lock the file now at the path


# --------------------------------------------------------------------------------------
# one chunk to one part file
# --------------------------------------------------------------------------------------


#: One fit at a time per process: NumPyro's effect-handler stack is a process-wide global, so
#: two threads tracing the model at once corrupt each other's traces (multi-threaded Dask
#: workers therefore run their chunks one after another; use one thread per worker process).
_FIT_LOCK = threading.Lock()


def _run_part(task: dict) -> dict:
    """Compute one chunk and write its part file atomically (runs in-process or on a Dask worker)."""
    import jax

    if task.get("enable_x64"):
        jax.config.update("jax_enable_x64", True)
    if task.get("compile_cache"):
        from .._xla import enable_compilation_cache

        enable_compilation_cache(task["compile_cache"])
    import pyarrow.parquet as pq

    c, start, stop = task["chunk"], task["start"], task["stop"]
    config = CatalogueConfig(**{**task["config"], "estimators": tuple(task["config"]["estimators"]), "free": tuple(task["config"]["free"])})
    with _FIT_LOCK:
        t0 = time.perf_counter()
        cols = fit_chunk(task["source"], config, start, stop)
        table = _arrow_table(cols)
        seconds = time.perf_counter() - t0
    delay = float(os.environ.get(CHUNK_DELAY_ENV, "0") or 0)
    if delay > 0:
        time.sleep(delay)
    parts = Path(task["parts"])
    tmp = parts / f".tmp-{_part_name(c)}-{os.getpid()}-{uuid.uuid4().hex}"
    pq.write_table(table, tmp)
    os.replace(tmp, parts / _part_name(c))
    counts = {est: {s.name: int(np.sum(cols[f"{est}_status"] == s.value)) for s in FitStatus} for est in config.estimators}
    return {"chunk": c, "rows": stop - start, "seconds": seconds, "pid": os.getpid(), "status": counts}


# --------------------------------------------------------------------------------------
# the runner
# --------------------------------------------------------------------------------------


class CatalogueSummary(NamedTuple):
    """What :func:`run_catalogue` did.

    Attributes:
        output: the table written.
        n_objects: rows in the table (= objects in the input).
        n_chunks: chunks of the run.
        chunks_computed: chunks computed by this call.
        chunks_reused: chunks found complete from an earlier (interrupted) call.
        status_counts: ``{estimator: {FitStatus name: count}}`` over the whole table.
        wall_s: wall time of this call.
        fit_rate: objects per second of wall time over the chunks computed by this call.
        parts: the part-file folder (``None`` once removed).
        psf_residual: when the PSF was fitted to the input's PSF image, the fit's max
            $|\text{model} - \text{star}|$ / peak (above
            :data:`~numpyro_shapes.psf.PSF_RESIDUAL_LIMIT` it warned); else ``None``.
    """

    output: Path
    n_objects: int
    n_chunks: int
    chunks_computed: int
    chunks_reused: int
    status_counts: dict
    wall_s: float
    fit_rate: float
    parts: Path | None
    psf_residual: float | None = None


def _looks_like_parts(d: Path) -> bool:
    return all(f.name == "manifest.json" or f.name == "log.jsonl" or f.name.startswith(("part-", ".tmp-")) for f in d.iterdir())


#: How the input's PSF image becomes the model's PSF (``run_catalogue(psf_model=...)``).
PSF_MODELS = ("mixture", "pixel")


def _fit_file_psf(source, n_components: int | None, psf_model: str = "mixture", oversample: int = 1):
    """The model's PSF from the input's PSF image (a star sampled at ``1 / oversample`` of the
    stamps' pixel) and the mixture fit's residual (``None`` for the star's own pixels); errors
    name the file."""
    from ..errors import ShapesShapeError
    from ..pixel_psf import pixel_psf
    from ..psf import DEFAULT_PSF_COMPONENTS, fit_psf_image

    try:
        if psf_model == "pixel":
            return pixel_psf(source.read_psf(), oversample), None
        fit = fit_psf_image(source.read_psf(), n_components=DEFAULT_PSF_COMPONENTS if n_components is None else n_components,
                            pixel_scale=1.0 / oversample)
    except (ShapesValueError, ShapesShapeError) as err:
        raise type(err)(f"the PSF image of {source.path!r}: {err}") from None
    return fit.psf, float(fit.residual)


def run_catalogue(
    input: str | os.PathLike,
    output: str | os.PathLike,
    *,
    meta: str | os.PathLike | None = None,
    estimators: str | Sequence[str] = ("map", "mle"),
    free: str | Sequence[str] = ("e",),
    sigma_e: float = 0.3,
    size: float = 1.2,
    peak: float | None = None,
    flux: float | None = None,
    method: str = "fast",
    chunk_size: int = 1024,
    seed: int = 0,
    profile: str = "gauss",
    sersic_n: float | None = None,
    psf_sigma: float | None = None,
    psf: Any = None,
    psf_components: int | None = None,
    psf_model: str = "mixture",
    psf_oversample: int = 1,
    scheduler: Any = None,
    dask_workers: int | None = None,
    resume: bool = True,
    overwrite: bool = False,
    keep_parts: bool = False,
    parts_dir: str | os.PathLike | None = None,
    compile_cache: str | os.PathLike | None = None,
    progress: bool | None = True,
) -> CatalogueSummary:
    """Fit every stamp of ``input`` and write one row per object to ``output``.

    Args:
        input: stamp file (see :func:`read_stamps`).
        output: table to write: ``.parquet`` (pyarrow) or ``.fits`` (binary table ``CATALOGUE``).
        meta: optional per-object metadata table (see :func:`read_stamps`).
        estimators: ``"map"``, ``"mle"`` or both (comma-separated or a sequence).
        free: free parameters, ``"e"`` plus any of ``size``, ``flux``, ``centroid`` (flat priors).
        sigma_e: the MAP prior's width.
        size: fixed scale length (and the S/N reference's).
        peak: fixed peak surface brightness $I_0$ (default 1 unless ``flux`` is given).
        flux: fixed total flux instead of ``peak``.
        method: ``"fast"`` (default; robust fallback for every non-converged fit) or ``"robust"``.
        chunk_size: rows per chunk: the unit of work, of resumption and of memory.
        seed: seed of the fixed PRNG key.
        profile: galaxy profile, ``"gauss"`` (the paper's), ``"exp"``, ``"dev"`` or ``"sersic"``
            (``size`` is then the half-light radius; ``docs/realistic.md``).
        sersic_n: the index of ``profile="sersic"``.
        psf_sigma: a Gaussian PSF's width in pixels.
        psf: a :class:`~numpyro_shapes.profiles.PSFMixture` or a
            :class:`~numpyro_shapes.pixel_psf.PixelPSF` for every stamp. Without ``psf``
            and ``psf_sigma``, a PSF image in the input (npz/zarr array ``psf``, FITS
            extension ``PSF``: one star for the file, or ``(n, py, px)``, one per object) is the
            PSF, as ``psf_model`` says.
        psf_components: Gaussians of the mixture fitted to the input's PSF image, or to each
            object's star (default :data:`~numpyro_shapes.psf.DEFAULT_PSF_COMPONENTS`).
        psf_model: what the input's PSF image becomes: ``"mixture"`` (default), fitted by
            :func:`~numpyro_shapes.psf.fit_psf_image` (its residual is in the manifest and the
            summary, and a poor fit warns, ``PSFFitWarning``; with one star per object, a fit
            per star, its residual in the column ``psf_residual``); or ``"pixel"``, the star's own
            pixels convolved by FFT (:func:`~numpyro_shapes.pixel_psf.pixel_psf`: for PSFs with
            rings, which no mixture follows, ``docs/api/psf.md``).
        psf_oversample: the stamps' pixel over the PSF image's (an integer >= 1: a star drawn
            at half the pixel is 2).
        scheduler: a ``dask.distributed`` scheduler address or ``Client``: run the chunks there.
        dask_workers: start a local Dask cluster of this many single-threaded worker processes.
        resume: reuse the part files of an interrupted run with the same manifest.
        overwrite: remove an existing output and part folder first.
        keep_parts: keep the part folder after the table is assembled.
        parts_dir: part folder (default ``<output>.parts``).
        compile_cache: a JAX persistent compilation cache folder (set in each Dask worker; in
            this process only if nothing has been compiled yet).
        progress: show a progress bar (``None``: only on a terminal).

    Returns:
        :class:`CatalogueSummary`.

    Raises:
        ShapesValueError / ShapesShapeError: bad input (see :func:`read_stamps`), bad options,
            an existing output without ``overwrite``, part files of a different input or
            configuration, an output (or part folder) that cannot be created, or another run
            on the same output: each run holds ``<output>.lock`` (:func:`_output_lock`) from
            before its first write to its end, and a second run is refused at once, before
            it writes or removes anything (``overwrite`` included).
        ShapesPrecisionError: an in-process run with x64 off.
    """
    t_start = time.perf_counter()
    kw = dict(estimators=estimators, free=free, sigma_e=sigma_e, size=size, peak=peak, flux=flux, method=method,
              chunk_size=chunk_size, seed=seed, profile=profile, sersic_n=sersic_n, psf_sigma=psf_sigma, psf=psf)
    make_config(**kw)  # the options checked before any file is read
    output = Path(output)
    _output_format(output)
    if psf_model not in PSF_MODELS:
        raise ShapesValueError(f"psf_model must be one of {PSF_MODELS}, got {psf_model!r}")
    check_integer("psf_oversample", psf_oversample, minimum=1)
    if psf_model == "pixel" and psf_components is not None:
        raise ShapesValueError(f"psf_components applies to psf_model='mixture' only, got psf_components={psf_components!r}")
    source = read_stamps(input, meta=meta)
    psf_residual = None
    if psf is None and psf_sigma is None and source.per_object_psf:
        kw["psf"] = {"per_object": True, "oversample": int(psf_oversample)}  # each chunk reads its objects' stars
        if psf_model == "mixture":  # each star fitted by a Gaussian mixture (chunk._objects_mixtures)
            kw["psf"].update(model="mixture", components=psf_components)
    elif psf is None and psf_sigma is None and source.psf_shape is not None:
        kw["psf"], psf_residual = _fit_file_psf(source, psf_components, psf_model, int(psf_oversample))
    elif psf_model == "pixel" and psf is None:
        raise ShapesValueError(f"psf_model='pixel' uses the input's PSF image, and {str(input)!r} has none"
                               + (" (psf_sigma is given)" if psf_sigma is not None else ""))
    config = make_config(**kw, psf_residual=psf_residual)
    distributed = scheduler is not None or dask_workers is not None
    if scheduler is not None and dask_workers is not None:
        raise ShapesValueError("give at most one of scheduler (an existing cluster) and dask_workers (a local cluster)")
    if dask_workers is not None:
        check_integer("dask_workers", dask_workers, minimum=1)
    if not distributed:
        require_x64("run_catalogue")
    parts = Path(parts_dir) if parts_dir is not None else output.with_name(output.name + ".parts")

    with _output_lock(output):  # one run per output: refused here, before anything is written
        if overwrite:
            if output.exists():
                output.unlink()
            if parts.exists():
                if not _looks_like_parts(parts):
                    raise ShapesValueError(f"parts_dir {str(parts)!r} holds files that are not catalogue parts; not removing it")
                shutil.rmtree(parts)
        manifest = _manifest(source, config)
        mpath = parts / "manifest.json"
        if parts.exists() and mpath.exists():
            if not resume:
                raise ShapesValueError(f"{str(parts)!r} holds parts of an earlier run; pass resume=True (default) to finish it or overwrite=True (--overwrite) to start again")
            old = json.loads(mpath.read_text())
            diff = _manifest_diff(old, manifest)
            if diff:
                raise ShapesValueError(
                    f"refusing to resume into {str(parts)!r}: its parts were made from a different input or configuration ("
                    + "; ".join(diff) + "). Use the same input and options, or overwrite=True (--overwrite) to start again"
                )
        else:
            if output.exists():
                raise ShapesValueError(f"output {str(output)!r} exists; pass overwrite=True (--overwrite) to replace it")
            try:
                parts.mkdir(parents=True, exist_ok=True)
            except OSError as err:  # a file in the path, no permission, a read-only disk
                raise ShapesValueError(f"parts_dir {str(parts)!r}: cannot create the part folder ({err.strerror or err})") from None
            if not _looks_like_parts(parts):
                raise ShapesValueError(f"parts_dir {str(parts)!r} is not empty and holds no manifest; choose another folder")
            _write_json(mpath, manifest)
        for f in parts.glob(".tmp-*"):  # leftovers of a killed run
            f.unlink(missing_ok=True)

        n, cs, n_chunks = source.n, config.chunk_size, manifest["n_chunks"]
        # a part file exists only once complete (os.replace); its rows are checked at assembly
        present = {e.name for e in os.scandir(parts) if e.name.startswith("part-")}
        todo = [c for c in range(n_chunks) if _part_name(c) not in present]
        del present
        reused = n_chunks - len(todo)
        todo_rows = sum(min(n, (c + 1) * cs) - c * cs for c in todo)
        cache = str(Path(compile_cache).resolve()) if compile_cache is not None else None
        if cache is not None and not distributed:
            from .._xla import enable_compilation_cache

            enable_compilation_cache(cache)
        base = {"source": source, "config": _config_json(config), "parts": str(parts.resolve()),
                "enable_x64": distributed, "compile_cache": cache if distributed else None}
        tasks = ({**base, "chunk": c, "start": c * cs, "stop": min(n, (c + 1) * cs)} for c in todo)  # lazy: 10^6 chunks are fine

        t_fit = time.perf_counter()
        show = (sys.stderr.isatty() if progress is None else bool(progress))
        from tqdm.auto import tqdm

        bar = tqdm(total=n, initial=n - todo_rows, unit="gal", disable=not show, desc="fit", smoothing=0.1)
        try:
            with open(parts / "log.jsonl", "a") as log:
                runner = _run_dask(tasks, scheduler, dask_workers) if distributed else _run_serial(tasks)
                for res in runner:
                    log.write(json.dumps({k: res[k] for k in ("chunk", "rows", "seconds", "pid")}) + "\n")
                    log.flush()
                    bar.update(res["rows"])
        finally:
            bar.close()
        fit_s = time.perf_counter() - t_fit

        meta_json = {k: manifest[k] for k in ("config", "versions", "input")}
        descriptions = column_descriptions(config, per_pixel_noise=source.per_pixel_noise)
        counts = _assemble(parts, output, n_chunks, cs, n, meta_json, descriptions)
        kept = parts
        if not keep_parts:
            shutil.rmtree(parts)
            kept = None
        return CatalogueSummary(output, n, n_chunks, len(todo), reused, counts, time.perf_counter() - t_start,
                                todo_rows / fit_s if todo_rows and fit_s > 0 else float("nan"), kept, config.psf_residual)


def _run_serial(tasks: Iterator[dict]) -> Iterator[dict]:
    """In-process: one chunk after another (see :data:`_FIT_LOCK`; ``dask_workers`` uses several cores)."""
    for t in tasks:
        yield _run_part(t)


def _take(it, k: int) -> list:
    out = []
    for _ in range(k):
        try:
            out.append(next(it))
        except StopIteration:
            break
    return out


def _run_dask(tasks: Iterator[dict], scheduler: Any, dask_workers: int | None) -> Iterator[dict]:
    """On a Dask cluster: a sliding window of twice the cluster's threads in flight."""
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise ShapesValueError("scheduler/dask_workers need dask.distributed (pip install 'dask[distributed]')") from None
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=int(dask_workers), threads_per_worker=1, processes=True, dashboard_address=None)
        client, own = Client(cluster), True
    elif isinstance(scheduler, str):
        client, own = Client(scheduler), True
    else:
        client, own = scheduler, False
    try:
        window = max(2, 2 * sum(client.nthreads().values()))
        it = iter(tasks)
        ac = as_completed([client.submit(_run_part, t, pure=False, key=f"numpyro-shapes-part-{t['chunk']}-{uuid.uuid4().hex[:8]}") for t in _take(it, window)])
        for fut in ac:
            res = fut.result()
            fut.release()
            yield res
            for t in _take(it, 1):
                ac.add(client.submit(_run_part, t, pure=False, key=f"numpyro-shapes-part-{t['chunk']}-{uuid.uuid4().hex[:8]}"))
    finally:
        if own:
            client.close()
        if cluster is not None:
            cluster.close()
