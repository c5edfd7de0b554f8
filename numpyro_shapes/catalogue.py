r"""Survey-scale catalogue runner: postage stamps in, one table row per object out.

:func:`run_catalogue` reads a stack of postage stamps (:func:`read_stamps`: a FITS cube with a
noise or weight extension, an ``.npz`` archive or a zarr group), fits every stamp with
:func:`~numpyro_shapes.fit.fit_map` for each estimator (MAP with
:class:`~numpyro_shapes.distributions.EllipticityPrior` and/or the MLE), applies the first-order
noise-bias correction :func:`~numpyro_shapes.bias.correct` (``order=1``),

$$
\hat\theta^{(1)} = \hat\theta - b^{(1)}(\hat\theta) - F^{-1}\nabla\log p_\text{prior}(\hat\theta),
$$

and writes one row per input object (Parquet or FITS, by the output's suffix). Nothing is
dropped: a stamp that cannot be fitted keeps its row, with its :class:`~numpyro_shapes.fit.FitStatus`
code and name, NaN corrected columns and ``valid = False``.

**Chunks.** Rows ``[c·chunk_size, (c+1)·chunk_size)`` form chunk ``c``: the boundaries depend
only on the number of objects and ``chunk_size``. A chunk is read from the input by itself
(FITS ``section``, memory-mapped ``.npz`` members, zarr slices), fitted, and written as one
Parquet part file ``<output>.parts/part-<c>.parquet`` (written to a temporary name, then
``os.replace``: a part file exists only when complete). Memory is bounded by the chunks in
flight, whatever the catalogue size; the final assembly streams the parts into the output.

**Resume.** ``<output>.parts/manifest.json`` records the input's fingerprint (size and SHA-256,
sampled for files over 64 MiB), the configuration and the package/JAX versions. A restarted
run with the same manifest computes only the chunks whose part file is missing; a different
input or configuration is refused (:class:`~numpyro_shapes.errors.ShapesValueError`) unless
``overwrite=True``.

**Determinism.** A chunk's rows are a pure function of the input rows and the configuration:
the same compiled fits (one fixed PRNG key, fixed chunk length), the same order of operations,
whichever thread, process or Dask worker runs it. So an in-process run and a Dask run give the
same table bit for bit (tested with a two-worker ``LocalCluster``).

**Distributed.** ``scheduler=`` (an address or a ``dask.distributed.Client``) or
``dask_workers=N`` (a local cluster) runs the chunks as Dask tasks; the workers read the input
and write the part files themselves, so input and output must be on a file system they share.
Only chunk indices and per-chunk summaries travel through the scheduler.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import threading
import time
import uuid
import zipfile
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Iterator, NamedTuple, Sequence

import numpy as np

from ._xla import jit
from .errors import ShapesShapeError, ShapesValueError, check_integer, require_x64
from .fit import FitStatus

__all__ = [
    "ESTIMATORS",
    "FREE_PARAMETERS",
    "CatalogueConfig",
    "make_config",
    "StampSource",
    "StampChunk",
    "read_stamps",
    "fit_chunk",
    "column_descriptions",
    "CatalogueSummary",
    "run_catalogue",
    "read_table",
]

#: Estimators a catalogue can carry: the MAP under ``EllipticityPrior(sigma_e)`` and the MLE.
ESTIMATORS = ("map", "mle")
#: Parameters that can be free (``e`` always is); the others are fixed to the configuration.
FREE_PARAMETERS = ("e", "size", "flux", "centroid")
#: Column stems of the flattened fit parameters (``MapFit.spec.flat_names``), in table order.
_STEMS = {"e[0]": "e1", "e[1]": "e2", "size": "size", "flux": "flux", "centroid[0]": "dx", "centroid[1]": "dy"}
_STEM_ORDER = ("e1", "e2", "size", "flux", "dx", "dy")
#: Hidden test hook: seconds to sleep in every chunk before its part file is written.
CHUNK_DELAY_ENV = "NUMPYRO_SHAPES_CHUNK_DELAY"
#: Version of the part-file layout and manifest.
FORMAT_VERSION = 1
_STATUS_WIDTH = 16  # bytes of the FITS status_name column (longest name: MAX_ITERATIONS)
_FULL_HASH_BYTES = 64 << 20


# --------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------


class CatalogueConfig(NamedTuple):
    """What is fitted to every stamp (JSON-serialisable; recorded in the manifest).

    Attributes:
        estimators: subset of :data:`ESTIMATORS`, in column order.
        free: free parameters, a subset of :data:`FREE_PARAMETERS` containing ``"e"``.
        sigma_e: width of the MAP's :class:`~numpyro_shapes.distributions.EllipticityPrior`.
        size: scale length $r$ (pixels) when ``size`` is not free; also the S/N reference.
        peak: fixed peak surface brightness $I_0$ (flux follows $e$ and $r$:
            $S_T = \\pi r^2\\sqrt{1-|e|^2}\\,I_0$), or ``None`` when ``flux`` is given.
        flux: fixed total flux $S_T$ instead of ``peak``, or ``None``.
        method: :func:`~numpyro_shapes.fit.fit_map` method, ``"fast"`` (with the robust
            fallback for every fit that did not converge) or ``"robust"``.
        chunk_size: rows per chunk. The compiled batch length is ``fit_map``'s
            ``batch_size="auto"`` (:func:`~numpyro_shapes.fit.auto_batch_size` of the free
            parameters and the stamp shape), so it too is fixed by the configuration.
        seed: seed of the one PRNG key used for every chunk (median initialisation).
    """

    estimators: tuple = ("map", "mle")
    free: tuple = ("e",)
    sigma_e: float = 0.3
    size: float = 1.2
    peak: float | None = 1.0
    flux: float | None = None
    method: str = "fast"
    chunk_size: int = 1024
    seed: int = 0


def _as_names(name: str, value: Any) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [v.strip() for v in value.split(",") if v.strip()]
    try:
        out = tuple(str(v) for v in value)
    except TypeError:
        raise ShapesValueError(f"{name} must be a comma-separated string or a sequence of names, got {value!r}") from None
    return tuple(dict.fromkeys(out))  # dedupe, keep order


def _positive_float(name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ShapesValueError(f"{name} must be a number > 0, got {value!r}") from None
    if not np.isfinite(v) or v <= 0:
        raise ShapesValueError(f"{name} must be finite and > 0, got {value!r}")
    return v


def make_config(
    *,
    estimators: str | Sequence[str] = ("map", "mle"),
    free: str | Sequence[str] = ("e",),
    sigma_e: float = 0.3,
    size: float = 1.2,
    peak: float | None = None,
    flux: float | None = None,
    method: str = "fast",
    chunk_size: int = 1024,
    seed: int = 0,
) -> CatalogueConfig:
    """A validated :class:`CatalogueConfig` (``peak`` defaults to 1 when ``flux`` is not given).

    Raises:
        ShapesValueError: an unknown estimator or free parameter, ``free`` without ``"e"``,
            both ``peak`` and ``flux``, a non-positive width/size/chunk size, or an unknown method.
    """
    est = _as_names("estimators", estimators)
    bad = [e for e in est if e not in ESTIMATORS]
    if not est or bad:
        raise ShapesValueError(f"estimators must be a non-empty subset of {ESTIMATORS}, got {list(est)!r}")
    fr = _as_names("free", free)
    bad = [f for f in fr if f not in FREE_PARAMETERS]
    if bad or "e" not in fr:
        raise ShapesValueError(f"free must contain 'e' and only names from {FREE_PARAMETERS}, got {list(fr)!r}")
    fr = tuple(f for f in FREE_PARAMETERS if f in fr)
    if peak is not None and flux is not None:
        raise ShapesValueError(f"give at most one of peak (peak surface brightness) and flux (total flux), got peak={peak!r}, flux={flux!r}")
    if flux is None:
        peak = 1.0 if peak is None else _positive_float("peak", peak)
    else:
        flux = _positive_float("flux", flux)
    if method not in ("fast", "robust"):
        raise ShapesValueError(f"method must be 'fast' or 'robust', got {method!r}")
    check_integer("chunk_size", chunk_size, minimum=1)
    return CatalogueConfig(
        estimators=est, free=fr, sigma_e=_positive_float("sigma_e", sigma_e), size=_positive_float("size", size),
        peak=peak, flux=flux, method=method, chunk_size=int(chunk_size), seed=int(seed),
    )


def _config_json(config: CatalogueConfig) -> dict:
    d = config._asdict()
    d["estimators"], d["free"] = list(config.estimators), list(config.free)
    return d


# --------------------------------------------------------------------------------------
# input
# --------------------------------------------------------------------------------------


class StampChunk(NamedTuple):
    """Rows ``[start, stop)`` of a :class:`StampSource`, read into memory.

    Attributes:
        start: first row.
        images: ``(m, ny, nx)`` float64 pixels ``image[y, x]``.
        noise_sigma: ``(m,)`` per-object pixel noise, or ``(m, ny, nx)`` per-pixel maps.
        ids: ``(m,)`` object ids (the ``id`` column, or the row numbers).
        meta: other per-object metadata columns, ``{name: (m,)}``.
    """

    start: int
    images: np.ndarray
    noise_sigma: np.ndarray
    ids: np.ndarray
    meta: dict


_IMAGE_KEYS = ("images", "image")
_SIGMA_KEYS = ("noise_sigma", "noise", "sigma")
_WEIGHT_KEYS = ("weight",)
_META_EXTNAMES = ("META", "OBJECTS")


@dataclass(frozen=True, eq=False)
class StampSource:
    """A stamp file opened lazily: shapes and layout only; rows are read per chunk.

    Picklable (plain fields), so Dask workers re-open it by path. Build it with
    :func:`read_stamps`.

    Attributes:
        path: absolute path of the stamp file (or zarr directory).
        format: ``"fits"``, ``"npz"`` or ``"zarr"``.
        n: number of objects.
        stamp_shape: ``(ny, nx)``.
        noise: ``"sigma"`` (standard deviation $\\sigma$) or ``"weight"`` ($w = 1/\\sigma^2$).
        noise_layout: ``"scalar"`` (one value), ``"object"`` (``(n,)``), ``"shared"``
            (one ``(ny, nx)`` map) or ``"pixel"`` (``(n, ny, nx)``).
        meta_path: the metadata file, or ``None`` (metadata in the stamp file, or none).
        meta_columns: per-object metadata columns copied to the output (``id`` excluded).
        has_id: an ``id`` column exists (else ids are the row numbers ``0..n-1``).
    """

    path: str
    format: str
    n: int
    stamp_shape: tuple
    noise: str
    noise_layout: str
    meta_path: str | None = None
    meta_columns: tuple = ()
    has_id: bool = False
    locator: dict = field(default_factory=dict)

    @property
    def per_pixel_noise(self) -> bool:
        """True for noise maps (``shared``/``pixel``), False for one value per object."""
        return self.noise_layout in ("shared", "pixel")

    def read(self, start: int, stop: int) -> StampChunk:
        """Rows ``[start, stop)``: stamps, noise as $\\sigma$, ids and metadata (only these rows are read)."""
        start, stop = int(start), int(stop)
        if not 0 <= start < stop <= self.n:
            raise ShapesValueError(f"rows [{start}, {stop}) outside the {self.n} objects of {self.path}")
        with _opened(self) as arrays:
            images = np.asarray(arrays["images"][start:stop], dtype=np.float64)
            noise = arrays["noise"]
            if self.noise_layout == "scalar":
                nz = np.full(stop - start, float(np.asarray(noise[()])))
            elif self.noise_layout == "shared":
                nz = np.broadcast_to(np.asarray(noise[:, :], dtype=np.float64), images.shape).copy()
            else:
                nz = np.asarray(noise[start:stop], dtype=np.float64)
            ids = np.arange(start, stop, dtype=np.int64)
            meta: dict = {}
            if self.meta_path is None:
                if self.format == "fits":  # slice the memory-mapped table first, then take columns
                    rows = arrays["meta"][start:stop] if arrays["meta"] is not None else None
                    get = lambda c: _column(rows[c], 0, stop - start)  # noqa: E731
                    id_col = get if self.has_id else None
                else:
                    get = lambda c: _column(arrays["meta"][c], start, stop)  # noqa: E731
                    id_col = (lambda _: _column(arrays["id"], start, stop)) if self.has_id else None
                meta = {c: get(c) for c in self.meta_columns}
                if id_col is not None:
                    ids = id_col("id")
        if self.meta_path is not None:
            ext = _read_meta_rows(self.meta_path, start, stop, self.meta_columns + (("id",) if self.has_id else ()))
            meta = {c: ext[c] for c in self.meta_columns}
            if self.has_id:
                ids = ext["id"]
        sigma = 1.0 / np.sqrt(nz) if self.noise == "weight" else nz
        return StampChunk(start, images, sigma, ids, meta)

    def fingerprint(self) -> dict:
        """Size and SHA-256 of the input (and metadata) files, for the resume check."""
        out = {"data": _fingerprint(self.path)}
        if self.meta_path is not None:
            out["meta"] = _fingerprint(self.meta_path)
        return out


def _column(col, start, stop) -> np.ndarray:
    a = np.asarray(col[start:stop])
    if a.dtype.kind == "S":
        a = np.char.decode(a, "utf-8")
    if a.dtype.kind == "U":
        a = np.char.rstrip(a)
    if a.dtype.byteorder not in ("=", "|"):
        a = a.astype(a.dtype.newbyteorder("="))
    return a


class _opened:
    """Context manager: ``{"images", "noise", "id", "meta"}`` sliceable arrays of a source."""

    def __init__(self, source: StampSource):
        self.s = source
        self._close = None

    def __enter__(self) -> dict:
        s, loc = self.s, self.s.locator
        if s.format == "fits":
            from astropy.io import fits

            hdul = fits.open(s.path, memmap=True, lazy_load_hdus=True)
            self._close = hdul.close
            meta_hdu = hdul[loc["meta"]] if loc.get("meta") is not None else None
            table = meta_hdu.data if meta_hdu is not None else None
            return {"images": hdul[loc["images"]].section, "noise": hdul[loc["noise"]].section, "id": None, "meta": table}
        if s.format == "npz":
            arrs = {k: _npz_member(s.path, m) for k, m in loc["members"].items() if m is not None}
            meta = {c: _npz_member(s.path, loc["meta"][c]) for c in loc.get("meta", {})}
            return {"images": arrs["images"], "noise": arrs["noise"], "id": arrs.get("id"), "meta": meta}
        group = _zarr_group(s.path)
        meta = {c: group[k] for c, k in loc.get("meta", {}).items()}
        return {k: (group[m] if m is not None else None) for k, m in loc["members"].items()} | {"meta": meta}

    def __exit__(self, *exc) -> None:
        if self._close is not None:
            self._close()


def _zarr_group(path: str):
    try:
        import zarr
    except ImportError:
        raise ShapesValueError(f"input {path!r} is a zarr store, but the 'zarr' package is not installed (pip install zarr)") from None
    return zarr.open_group(path, mode="r")


def _npz_member(path: str, member: str) -> np.ndarray:
    """A member of an ``.npz``: memory-mapped when stored uncompressed (``np.savez``), else
    loaded whole (``np.savez_compressed``: memory is then the member's size)."""
    st = os.stat(path)
    return _npz_member_cached(path, member, st.st_size, st.st_mtime_ns)


@lru_cache(maxsize=64)
def _npz_member_cached(path: str, member: str, _size: int, _mtime: int) -> np.ndarray:
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo(member)
        if info.compress_type == zipfile.ZIP_STORED:
            with open(path, "rb") as f:
                f.seek(info.header_offset)
                local = f.read(30)
                name_len, extra_len = int.from_bytes(local[26:28], "little"), int.from_bytes(local[28:30], "little")
                f.seek(info.header_offset + 30 + name_len + extra_len)
                version = np.lib.format.read_magic(f)
                if version == (1, 0):
                    shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
                else:
                    shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
                offset = f.tell()
            if dtype.hasobject:
                raise ShapesValueError(f"input {path!r}: member {member!r} holds Python objects; store plain arrays")
            if int(np.prod(shape)) == 0:
                return np.zeros(shape, dtype)
            return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape, order="F" if fortran else "C")
        with zf.open(member) as f:
            return np.lib.format.read_array(f, allow_pickle=False)


def _fingerprint(path: str) -> dict:
    p = Path(path)
    h = hashlib.sha256()
    if p.is_dir():  # zarr: layout, sizes and the small metadata files
        size = 0
        for f in sorted(q for q in p.rglob("*") if q.is_file()):
            rel, n = str(f.relative_to(p)), f.stat().st_size
            size += n
            h.update(f"{rel}\0{n}\0".encode())
            if f.name in (".zarray", ".zattrs", ".zgroup", "zarr.json"):
                h.update(f.read_bytes())
        return {"size": size, "sha256": h.hexdigest(), "sampled": True}
    size = p.stat().st_size
    with open(p, "rb") as f:
        if size <= _FULL_HASH_BYTES:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
            return {"size": size, "sha256": h.hexdigest(), "sampled": False}
        offsets = [0, size - (1 << 20)] + [int(size * k / 65) for k in range(1, 65)]
        for off in offsets:
            f.seek(off)
            h.update(f.read(1 << 20 if off in (0, size - (1 << 20)) else 1 << 16))
    return {"size": size, "sha256": h.hexdigest(), "sampled": True}


def _check_noise_values(name: str, noise, layout: str, n: int, block: int = 65536) -> None:
    """Stream over the noise (bounded memory): every value finite and > 0."""
    if layout == "scalar":
        blocks: Iterator = iter([(0, np.asarray(noise[()], dtype=float).reshape(1))])
    elif layout == "shared":
        blocks = iter([(0, np.asarray(noise[:, :], dtype=float))])
    else:
        step = block if layout == "object" else max(1, block // 64)
        blocks = ((i, np.asarray(noise[i : min(i + step, n)], dtype=float)) for i in range(0, n, step))
    for i0, a in blocks:
        good = np.isfinite(a) & (a > 0)
        if not good.all():
            flat = np.flatnonzero(~good.reshape(a.shape[0], -1).all(axis=1)) if a.ndim > 1 and layout != "shared" else np.flatnonzero(~good.ravel())
            where = f"object {i0 + int(flat[0])}" if layout in ("object", "pixel") else "the map"
            bad = a[~good].ravel()[:3].tolist()
            raise ShapesValueError(f"{name} must be finite and > 0 everywhere; {where} has {bad}")


def _noise_layout(name: str, shape: tuple, n: int, stamp: tuple) -> str:
    if shape == ():
        return "scalar"
    if shape == (n,):
        return "object"
    if shape == stamp:
        return "shared"
    if shape == (n,) + stamp:
        return "pixel"
    raise ShapesShapeError(
        f"{name} has shape {shape}; with images of shape {(n,) + stamp} it must be () (one value), "
        f"({n},) (one per object), {stamp} (one map) or {(n,) + stamp} (one map per object)"
    )


def _check_images_shape(name: str, shape: tuple) -> None:
    if len(shape) != 3:
        raise ShapesShapeError(f"{name} must be a 3-D cube (n, ny, nx) of postage stamps image[y, x], got shape {shape}")
    if min(shape) < 1:
        raise ShapesShapeError(f"{name} must not be empty, got shape {shape}")


def read_stamps(path: str | os.PathLike, *, meta: str | os.PathLike | None = None, validate: bool = True) -> StampSource:
    """Open a stamp file lazily and check its layout.

    Layouts:

    * **FITS** (``.fits``, ``.fit``, ``.fts``): the stamps are the ``IMAGES`` extension, else
      the primary HDU, else the first 3-D image HDU: a cube ``(n, ny, nx)`` (FITS axes
      ``NAXIS1 = nx``, ``NAXIS2 = ny``, ``NAXIS3 = n``). Noise: an image extension ``NOISE``
      (standard deviation $\\sigma$) **or** ``WEIGHT`` ($w = 1/\\sigma^2$), of shape ``(n,)``
      (one value per object), ``(ny, nx)`` (one map for all) or ``(n, ny, nx)`` (a map per
      object). Metadata: an optional binary table ``META`` (or ``OBJECTS``) with ``n`` rows;
      its ``id`` column (if any) becomes the output's ``id``, every other column is copied.
    * **npz** (``.npz``): arrays ``images`` ``(n, ny, nx)``; ``noise_sigma`` (or ``noise``,
      ``sigma``) or ``weight``, shaped as above or ``()``; optional ``id`` and any other
      ``(n,)`` arrays as metadata. Uncompressed archives (``np.savez``) are memory-mapped;
      compressed ones are loaded member by member.
    * **zarr** (a ``.zarr`` directory): a group with the same array names as the npz (needs
      the ``zarr`` package).

    Args:
        path: the stamp file.
        meta: optional metadata table (Parquet or FITS binary table, ``n`` rows), replacing
            any metadata inside the stamp file.
        validate: stream once over the noise to check it is finite and > 0 everywhere.

    Returns:
        :class:`StampSource`.

    Raises:
        ShapesValueError: missing file, unknown format, no noise, noise not finite and > 0.
        ShapesShapeError: stamps not ``(n, ny, nx)``, noise or metadata of the wrong shape.
    """
    p = Path(path)
    if not p.exists():
        raise ShapesValueError(f"input: no such file {str(path)!r}")
    suffix = p.suffix.lower()
    if suffix in (".fits", ".fit", ".fts"):
        src = _read_fits(p)
    elif suffix == ".npz":
        src = _read_npz(p)
    elif suffix == ".zarr" or (p.is_dir() and ((p / ".zgroup").exists() or (p / "zarr.json").exists())):
        src = _read_zarr(p)
    else:
        raise ShapesValueError(f"input {str(path)!r}: unknown format {suffix!r}; use .fits, .npz or a .zarr directory")
    if meta is not None:
        src = _attach_meta(src, Path(meta))
    if validate:
        with _opened(src) as arrays:
            _check_noise_values(src.locator["noise_name"], arrays["noise"], src.noise_layout, src.n)
    return src


def _read_fits(p: Path) -> StampSource:
    from astropy.io import fits

    try:
        hdul = fits.open(p, memmap=True)
    except OSError as err:
        raise ShapesValueError(f"input {str(p)!r} is not a readable FITS file: {err}") from None
    with hdul:
        names = [h.name.upper() for h in hdul]
        if "IMAGES" in names:
            i_img = names.index("IMAGES")
        elif hdul[0].header.get("NAXIS", 0) > 0:
            i_img = 0
        else:
            cands = [i for i, h in enumerate(hdul) if h.is_image and h.header.get("NAXIS", 0) == 3]
            if not cands:
                raise ShapesShapeError(f"input {str(p)!r}: no image HDU holds a (n, ny, nx) cube of stamps (name one IMAGES)")
            i_img = cands[0]
        shape = tuple(int(v) for v in hdul[i_img].shape)
        _check_images_shape(f"images (HDU {i_img} of {str(p)!r})", shape)
        n, stamp = shape[0], shape[1:]
        has = [k for k in ("NOISE", "WEIGHT") if k in names]
        if len(has) != 1:
            raise ShapesValueError(
                f"input {str(p)!r} needs exactly one noise extension, NOISE (sigma per object or pixel) or WEIGHT (1/sigma^2); found {has or 'none'}"
            )
        i_noise = names.index(has[0])
        if not hdul[i_noise].is_image:
            raise ShapesShapeError(f"noise: the {has[0]} extension of {str(p)!r} must be an image HDU")
        nshape = tuple(int(v) for v in hdul[i_noise].shape)
        noise_name = f"noise ({has[0]} extension of {str(p)!r})"
        if nshape == ():
            raise ShapesShapeError(f"{noise_name} holds no data; it must be ({n},), {stamp} or {(n,) + stamp}")
        layout = _noise_layout(noise_name, nshape, n, stamp)
        i_meta, cols, has_id = None, (), False
        for ext in _META_EXTNAMES:
            if ext in names:
                i_meta = names.index(ext)
                h = hdul[i_meta]
                if not isinstance(h, fits.BinTableHDU):
                    raise ShapesValueError(f"meta: the {ext} extension of {str(p)!r} must be a binary table")
                if int(h.header["NAXIS2"]) != n:
                    raise ShapesShapeError(f"meta: the {ext} table of {str(p)!r} has {h.header['NAXIS2']} rows, the stamps {n}")
                allc = [c.name for c in h.columns]
                has_id = "id" in allc
                cols = tuple(c for c in allc if c != "id")
                break
    return StampSource(str(p.resolve()), "fits", n, stamp, "weight" if has[0] == "WEIGHT" else "sigma", layout,
                       None, cols, has_id, {"images": i_img, "noise": i_noise, "meta": i_meta, "noise_name": noise_name})


def _split_members(p: Path, keys: Sequence[str], shape_of: Callable[[str], tuple], kind: str):
    img = [k for k in _IMAGE_KEYS if k in keys]
    if not img:
        raise ShapesValueError(f"input {str(p)!r}: no 'images' array (n, ny, nx) among {sorted(keys)}")
    shape = shape_of(img[0])
    _check_images_shape(f"images ({kind} key {img[0]!r} of {str(p)!r})", shape)
    n, stamp = shape[0], shape[1:]
    sig = [k for k in _SIGMA_KEYS if k in keys]
    wt = [k for k in _WEIGHT_KEYS if k in keys]
    if len(sig) + len(wt) != 1:
        raise ShapesValueError(
            f"input {str(p)!r} needs exactly one noise array, 'noise_sigma' (sigma) or 'weight' (1/sigma^2); found {sig + wt or 'none'}"
        )
    nkey = (sig + wt)[0]
    noise_name = f"noise ({kind} key {nkey!r} of {str(p)!r})"
    layout = _noise_layout(noise_name, shape_of(nkey), n, stamp)
    has_id = "id" in keys
    if has_id and shape_of("id") != (n,):
        raise ShapesShapeError(f"id ({kind} key 'id' of {str(p)!r}) must have shape ({n},), got {shape_of('id')}")
    meta = {}
    for k in keys:
        if k in (img[0], nkey, "id"):
            continue
        s = shape_of(k)
        if s != (n,):
            raise ShapesShapeError(f"metadata ({kind} key {k!r} of {str(p)!r}) must have shape ({n},) (one value per object), got {s}")
        meta[k] = k
    members = {"images": img[0], "noise": nkey, "id": "id" if has_id else None}
    return n, stamp, ("weight" if wt else "sigma"), layout, has_id, members, meta, noise_name


def _read_npz(p: Path) -> StampSource:
    try:
        zf = zipfile.ZipFile(p)
    except (zipfile.BadZipFile, OSError) as err:
        raise ShapesValueError(f"input {str(p)!r} is not a readable .npz archive: {err}") from None
    with zf:
        names = [n for n in zf.namelist() if n.endswith(".npy")]
    keys = [n[:-4] for n in names]

    def shape_of(k):
        return tuple(_npz_member(str(p), k + ".npy").shape)

    n, stamp, noise, layout, has_id, members, meta, noise_name = _split_members(p, keys, shape_of, "npz")
    members = {k: (v + ".npy" if v is not None else None) for k, v in members.items()}
    meta = {k: v + ".npy" for k, v in meta.items()}
    for k in (members["images"], members["noise"]):
        dt = _npz_member(str(p), k).dtype
        if dt.kind not in "fiu":
            raise ShapesValueError(f"input {str(p)!r}: {k[:-4]!r} must be a real numeric array, got dtype {dt}")
    return StampSource(str(p.resolve()), "npz", n, stamp, noise, layout, None, tuple(meta), has_id,
                       {"members": members, "meta": meta, "noise_name": noise_name})


def _read_zarr(p: Path) -> StampSource:
    group = _zarr_group(str(p))
    keys = list(group.array_keys())
    n, stamp, noise, layout, has_id, members, meta, noise_name = _split_members(p, keys, lambda k: tuple(group[k].shape), "zarr")
    return StampSource(str(p.resolve()), "zarr", n, stamp, noise, layout, None, tuple(meta), has_id,
                       {"members": members, "meta": meta, "noise_name": noise_name})


def _meta_table_info(p: Path) -> tuple[int, list[str]]:
    if not p.exists():
        raise ShapesValueError(f"meta: no such file {str(p)!r}")
    suffix = p.suffix.lower()
    if suffix in (".parquet", ".pq"):
        import pyarrow.parquet as pq

        pf = pq.ParquetFile(p)
        return pf.metadata.num_rows, list(pf.schema_arrow.names)
    if suffix in (".fits", ".fit", ".fts"):
        from astropy.io import fits

        with fits.open(p, memmap=True) as hdul:
            h = _meta_hdu(hdul, p)
            return int(h.header["NAXIS2"]), [c.name for c in h.columns]
    raise ShapesValueError(f"meta {str(p)!r}: unknown format {suffix!r}; use .parquet or a FITS binary table")


def _meta_hdu(hdul, p):
    from astropy.io import fits

    for h in hdul:
        if isinstance(h, fits.BinTableHDU) and (h.name.upper() in _META_EXTNAMES):
            return h
    for h in hdul:
        if isinstance(h, fits.BinTableHDU):
            return h
    raise ShapesValueError(f"meta {str(p)!r} has no binary table")


def _attach_meta(src: StampSource, p: Path) -> StampSource:
    n, cols = _meta_table_info(p)
    if n != src.n:
        raise ShapesShapeError(f"meta {str(p)!r} has {n} rows, the stamps {src.n} (one row per object)")
    has_id = "id" in cols
    return StampSource(src.path, src.format, src.n, src.stamp_shape, src.noise, src.noise_layout, str(p.resolve()),
                       tuple(c for c in cols if c != "id"), has_id, src.locator)


def _read_meta_rows(path: str, start: int, stop: int, columns: Sequence[str]) -> dict:
    p = Path(path)
    if p.suffix.lower() in (".parquet", ".pq"):
        import pyarrow as pa
        import pyarrow.parquet as pq

        pf = pq.ParquetFile(p)
        md, groups, first, row0 = pf.metadata, [], None, 0
        for g in range(md.num_row_groups):
            n = md.row_group(g).num_rows
            if row0 < stop and row0 + n > start:
                groups.append(g)
                first = row0 if first is None else first
            row0 += n
        t = pf.read_row_groups(groups, columns=list(columns)) if groups else pa.table({})
        t = t.slice(start - first, stop - start)
        return {c: _column(t.column(c).to_numpy(zero_copy_only=False), 0, stop - start) for c in columns}
    from astropy.io import fits

    with fits.open(p, memmap=True) as hdul:
        data = _meta_hdu(hdul, p).data
        return {c: _column(data[c], start, stop) for c in columns}


# --------------------------------------------------------------------------------------
# one chunk
# --------------------------------------------------------------------------------------

_KWARGS: dict = {}


def _model_kwargs(config: CatalogueConfig, estimator: str) -> dict:
    """Fixed ``galaxy_model`` arguments of an estimator, built once per process and reused
    (the fit and bias runners are cached on them: one compilation per configuration)."""
    key = (json.dumps(_config_json(config), sort_keys=True), estimator)
    if key not in _KWARGS:
        import numpyro.distributions as dist
        from numpyro.distributions import constraints

        from .distributions import EllipticityPrior

        free = set(config.free)
        kw: dict = {"prior": EllipticityPrior(config.sigma_e) if estimator == "map" else None}
        kw["size"] = dist.ImproperUniform(constraints.positive, (), ()) if "size" in free else float(config.size)
        if "flux" in free:
            kw["flux"] = dist.ImproperUniform(constraints.positive, (), ())
        elif config.flux is not None:
            kw["flux"] = float(config.flux)
        else:
            kw["peak"] = float(config.peak)
        if "centroid" in free:
            kw["centroid"] = dist.ImproperUniform(constraints.real, (), (2,))
        _KWARGS[key] = kw
    return _KWARGS[key]


def _reference_setup(config: CatalogueConfig, stamp_shape):
    """The S/N reference galaxy: the configured size and brightness at ``e = (0.3, 0)``."""
    from .sims import Setup

    e_ref = (0.3, 0.0)
    peak = config.peak if config.flux is None else config.flux / (np.pi * config.size**2 * np.sqrt(1.0 - 0.09))
    return Setup(shape=tuple(int(v) for v in stamp_shape), size=config.size, peak=1.0 if peak is None else float(peak), e_ref=e_ref)


_SNR_RUNNERS: dict = {}


def _model_snr(fit) -> np.ndarray:
    r"""Miller S/N of each fitted model over its own noise, $\sqrt{\sum_i \mu_i(\hat\theta)^2/\sigma_i^2}$."""
    import jax
    import jax.numpy as jnp
    from jax.flatten_util import ravel_pytree

    from .fit import _freeze, gaussian_observation, map_chunks

    spec = fit.spec
    key = (id(spec.model), _freeze(spec.model_kwargs), spec.names, spec.shapes)
    if key not in _SNR_RUNNERS:
        _, unravel = ravel_pytree({n: jnp.zeros(s) for n, s in zip(spec.names, spec.shapes)})
        kwargs = dict(spec.model_kwargs)

        def one(flat, sig):
            loc, scale, w, _ = gaussian_observation(spec.model, unravel(flat), "image", noise_sigma=sig, **kwargs)
            return jnp.sqrt(jnp.sum(w * (loc / scale) ** 2))

        _SNR_RUNNERS[key] = (spec.model, jit(jax.vmap(one)))
    run = _SNR_RUNNERS[key][1]
    return np.asarray(map_chunks(run, (jnp.asarray(fit.flat), jnp.asarray(fit.noise_sigma)), int(fit.flat.shape[0])))


def _laplace_sd(hessian: np.ndarray) -> np.ndarray:
    """``sqrt(diag(H^{-1}))`` per row where ``H`` is finite and positive definite, else NaN."""
    n, k = hessian.shape[0], hessian.shape[-1]
    out = np.full((n, k), np.nan)
    ok = np.all(np.isfinite(hessian.reshape(n, -1)), axis=1)
    if ok.any():
        w, v = np.linalg.eigh(0.5 * (hessian[ok] + np.swapaxes(hessian[ok], -1, -2)))
        pd = np.all(w > 0, axis=-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            var = np.einsum("nij,nj->ni", v**2, 1.0 / w)
        sd = np.where(pd[:, None], np.sqrt(np.where(pd[:, None], var, 1.0)), np.nan)
        out[ok] = sd
    return out


def fit_chunk(source: StampSource, config: CatalogueConfig, start: int, stop: int) -> dict[str, np.ndarray]:
    """Fit rows ``[start, stop)`` of ``source``: the output columns, ``{name: (m,) array}``.

    A pure function of those rows and ``config`` (one fixed PRNG key, the compiled batch
    length :func:`~numpyro_shapes.fit.auto_batch_size` of the free parameters and the stamp
    shape): the same rows give the same bits in any process. A stamp
    with any non-finite pixel is not fitted: its row gets status ``NON_FINITE``, NaN estimates
    and ``valid = False`` (it is replaced by another stamp of the chunk inside the compiled
    batch, so the batch shape, and hence every other row, is unchanged).
    See :func:`column_descriptions` for the columns.

    Raises:
        ShapesPrecisionError: x64 is off.
    """
    import jax

    from .bias import correct
    from .fit import fit_map
    from .models import galaxy_model
    from .sims import snr_for_noise_sigma

    require_x64("fit_chunk")
    chunk = source.read(start, stop)
    m = chunk.images.shape[0]
    finite = np.all(np.isfinite(chunk.images.reshape(m, -1)), axis=1)
    images, sigma = chunk.images, chunk.noise_sigma
    if not finite.all() and finite.any():
        j = int(np.flatnonzero(finite)[0])
        images = np.where(finite[:, None, None], images, images[j])
        sigma = np.where(finite.reshape((m,) + (1,) * (sigma.ndim - 1)), sigma, sigma[j])

    cols: dict[str, np.ndarray] = {"row": np.arange(start, stop, dtype=np.int64), "id": chunk.ids}
    per_pixel = source.per_pixel_noise
    if per_pixel:
        cols["noise_sigma"] = 1.0 / np.sqrt(np.mean(1.0 / sigma.reshape(m, -1) ** 2, axis=1))
    else:
        cols["noise_sigma"] = np.asarray(sigma, dtype=np.float64)
        cols["snr"] = np.asarray(snr_for_noise_sigma(sigma, _reference_setup(config, source.stamp_shape)))
    key = jax.random.PRNGKey(config.seed)
    for est in config.estimators:
        p = est
        if finite.any():
            fit = fit_map(galaxy_model, images, noise_sigma=sigma, method=config.method, batch_size="auto",
                          key=key, nan_policy="flag", **_model_kwargs(config, est))
            cor = correct(fit, order=1)
            names = fit.spec.flat_names
            flat, hess = np.asarray(fit.flat), np.asarray(fit.hessian)
            est_c, noise_b, prior_b = np.asarray(cor.estimate), np.asarray(cor.noise), np.asarray(cor.prior)
            valid = np.asarray(cor.valid) & finite
            status = np.where(finite, np.asarray(fit.status), FitStatus.NON_FINITE).astype(np.int16)
            lp, gn, dec = (np.where(finite, np.asarray(a, dtype=np.float64), np.nan) for a in (fit.log_density, fit.grad_norm, fit.decrement))
            nit = np.where(finite, np.asarray(fit.n_iter), 0).astype(np.int32)
            snr_m = np.where(finite, _model_snr(fit), np.nan)
            sd = _laplace_sd(hess)
            flat = np.where(finite[:, None], flat, np.nan)
            sd = np.where(finite[:, None], sd, np.nan)
        else:  # nothing to fit in this chunk
            names = _flat_names(config)
            k = len(names)
            flat = sd = est_c = noise_b = prior_b = np.full((m, k), np.nan)
            valid = np.zeros(m, bool)
            status = np.full(m, FitStatus.NON_FINITE, np.int16)
            lp = gn = dec = snr_m = np.full(m, np.nan)
            nit = np.zeros(m, np.int32)
        # corrections exist only for valid fits (a replaced non-finite stamp is not valid)
        est_c = np.where(valid[:, None], est_c, np.nan)
        noise_b = np.where(valid[:, None], noise_b, np.nan)
        prior_b = np.where(valid[:, None], prior_b, np.nan)
        idx = {_STEMS[nm]: i for i, nm in enumerate(names)}
        stems = [s for s in _STEM_ORDER if s in idx]
        for s in stems:
            cols[f"{p}_{s}"] = flat[:, idx[s]]
        for s in stems:
            cols[f"{p}_{s}_err"] = sd[:, idx[s]]
        for s in stems:
            cols[f"{p}_{s}_corr"] = est_c[:, idx[s]]
        for s in stems:
            cols[f"{p}_{s}_bias"] = noise_b[:, idx[s]]
        if est == "map":
            for s in stems:
                cols[f"{p}_{s}_bias_prior"] = prior_b[:, idx[s]]
        cols[f"{p}_log_density"] = lp
        cols[f"{p}_grad_norm"] = gn
        cols[f"{p}_decrement"] = dec
        cols[f"{p}_n_iter"] = nit
        cols[f"{p}_status"] = status
        cols[f"{p}_status_name"] = np.array([FitStatus(int(s)).name for s in status], dtype=f"U{_STATUS_WIDTH}")
        cols[f"{p}_valid"] = valid
        cols[f"{p}_snr_model"] = snr_m
    if per_pixel:  # S/N of the first estimator's fitted model over the noise maps
        cols["snr"] = cols[f"{config.estimators[0]}_snr_model"]
    order = ["row", "id", "snr", "noise_sigma"]
    out = {k: cols[k] for k in order}
    out.update({k: v for k, v in cols.items() if k not in order})
    for c in source.meta_columns:
        out[_meta_name(c, out)] = chunk.meta[c]
    return out


def _flat_names(config: CatalogueConfig) -> tuple[str, ...]:
    names = {"centroid": ("centroid[0]", "centroid[1]"), "e": ("e[0]", "e[1]"), "flux": ("flux",), "size": ("size",)}
    return tuple(n for site in sorted(config.free) for n in names[site])


def _meta_name(c: str, existing) -> str:
    return f"meta_{c}" if c in existing or c in ("row", "id") else c


_UNITS = {"e1": "", "e2": "", "size": "pix", "flux": "image units", "dx": "pix", "dy": "pix"}
_PARAM_TEXT = {"e1": "ellipticity e1 (distortion; e1 > 0 along x)", "e2": "ellipticity e2 (distortion)",
               "size": "scale length r", "flux": "total flux S_T", "dx": "centroid offset x from the stamp centre",
               "dy": "centroid offset y from the stamp centre"}


def column_descriptions(config: CatalogueConfig, *, per_pixel_noise: bool = False) -> dict[str, tuple[str, str]]:
    """``{column: (unit, meaning)}`` of the output table for ``config`` (metadata columns not included).

    Args:
        config: the run's configuration.
        per_pixel_noise: noise maps (``snr`` is then the fitted model's S/N).
    """
    d = {
        "row": ("", "row of the object in the input (0-based)"),
        "id": ("", "object id: the metadata's id column, else the row"),
        "snr": ("", "fitted-model S/N sqrt(sum mu_i^2/sigma_i^2) of the first estimator" if per_pixel_noise
                else "S/N nu = sqrt(sum I_i(e=(0.3,0))^2)/sigma_n of the reference galaxy (Miller et al.)"),
        "noise_sigma": ("image units", "effective pixel noise (mean 1/sigma_i^2)^(-1/2)" if per_pixel_noise else "pixel noise sigma_n"),
    }
    stems = [s for s in _STEM_ORDER if any(_STEMS[n] == s for n in _flat_names(config))]
    for p in config.estimators:
        what = "MAP" if p == "map" else "MLE"
        for s in stems:
            d[f"{p}_{s}"] = (_UNITS[s], f"{what} {_PARAM_TEXT[s]}")
        for s in stems:
            d[f"{p}_{s}_err"] = (_UNITS[s], f"{what} Laplace sd sqrt(diag H^-1) of {s}")
        for s in stems:
            d[f"{p}_{s}_corr"] = (_UNITS[s], f"{what} {s} minus first-order bias (NaN unless valid)")
        for s in stems:
            d[f"{p}_{s}_bias"] = (_UNITS[s], f"{what} first-order noise bias b1 of {s} at the estimate")
        if p == "map":
            for s in stems:
                d[f"{p}_{s}_bias_prior"] = (_UNITS[s], f"MAP prior term F^-1 grad log p of {s}")
        d[f"{p}_log_density"] = ("", f"{what} log density at the mode (log likelihood + log prior)")
        d[f"{p}_grad_norm"] = ("", f"{what} |grad log p| at the mode")
        d[f"{p}_decrement"] = ("", f"{what} Newton decrement g^T H^-1 g at the mode")
        d[f"{p}_n_iter"] = ("", f"{what} optimiser iterations")
        d[f"{p}_status"] = ("", f"{what} FitStatus code (0 = CONVERGED)")
        d[f"{p}_status_name"] = ("", f"{what} FitStatus name")
        d[f"{p}_valid"] = ("", f"{what} converged with a finite correction")
        d[f"{p}_snr_model"] = ("", f"{what} fitted-model S/N sqrt(sum mu_i^2/sigma_i^2)")
    return d


# --------------------------------------------------------------------------------------
# parts, manifest, assembly
# --------------------------------------------------------------------------------------


def _part_name(c: int) -> str:
    return f"part-{c:08d}.parquet"


def _arrow_table(cols: dict):
    import pyarrow as pa

    arrays = {}
    for k, v in cols.items():
        v = np.asarray(v)
        if v.dtype.byteorder not in ("=", "|"):
            v = v.astype(v.dtype.newbyteorder("="))
        arrays[k] = pa.array(v.tolist()) if v.dtype.kind == "U" else pa.array(v)
    return pa.table(arrays)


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
        jax.config.update("jax_compilation_cache_dir", task["compile_cache"])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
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


def _versions() -> dict:
    import jax
    import jaxlib
    import numpyro

    from . import __version__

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


def _output_format(output: Path) -> str:
    s = output.name.lower()
    if s.endswith((".parquet", ".pq")):
        return "parquet"
    if s.endswith((".fits", ".fit", ".fts")):
        return "fits"
    raise ShapesValueError(f"output {str(output)!r}: unknown table format; end the name in .parquet or .fits")


def _fits_format(arr_type) -> tuple[str, str]:
    """(TFORM, numpy big-endian dtype) of an Arrow type (strings: width filled in later)."""
    import pyarrow as pa

    t = arr_type
    table = [(pa.types.is_boolean, ("L", "S1")), (lambda x: x == pa.float64(), ("D", ">f8")), (lambda x: x == pa.float32(), ("E", ">f4")),
             (lambda x: x == pa.int64(), ("K", ">i8")), (lambda x: x == pa.int32(), ("J", ">i4")), (lambda x: x == pa.int16(), ("I", ">i2")),
             (lambda x: x == pa.int8(), ("I", ">i2")), (lambda x: x == pa.uint8(), ("B", "u1")), (lambda x: x == pa.uint16(), ("J", ">i4")),
             (lambda x: x == pa.uint32(), ("K", ">i8")), (lambda x: x == pa.uint64(), ("K", ">i8")), (pa.types.is_string, ("A", "S")),
             (pa.types.is_large_string, ("A", "S"))]
    for test, out in table:
        if test(t):
            return out
    raise ShapesValueError(f"column type {t} cannot be written to FITS; write Parquet instead")


def _assemble(parts: Path, output: Path, n_chunks: int, chunk_size: int, n: int, meta_json: dict, descriptions: dict) -> dict:
    """Stream the part files, in chunk order, into one table (tmp + os.replace). Returns status counts."""
    import pyarrow.parquet as pq

    fmt = _output_format(output)
    tmp = output.with_name(f".tmp-{output.name}-{os.getpid()}-{uuid.uuid4().hex}")
    counts: dict = {}
    estimators = meta_json["config"]["estimators"]

    def parts_in_order():
        for c in range(n_chunks):
            try:
                t = pq.read_table(parts / _part_name(c))
            except Exception as err:  # noqa: BLE001 (a damaged file, whatever pyarrow raises)
                raise ShapesValueError(f"part file {parts / _part_name(c)} is unreadable ({err}); delete it and run the same command again to recompute that chunk") from None
            start = c * chunk_size
            rows = t.column("row").to_numpy()
            if rows.shape[0] != min(chunk_size, n - start) or (rows.shape[0] and (rows[0] != start or rows[-1] != start + rows.shape[0] - 1)):
                raise ShapesValueError(f"part file {parts / _part_name(c)} does not hold rows [{start}, {min(n, start + chunk_size)}); delete it and run the same command again")
            for est in estimators:
                st = t.column(f"{est}_status").to_numpy()
                for s in FitStatus:
                    counts.setdefault(est, {}).setdefault(s.name, 0)
                    counts[est][s.name] += int(np.sum(st == s.value))
            yield t

    try:
        if fmt == "parquet":
            first = pq.read_schema(parts / _part_name(0))
            schema = first.with_metadata({b"numpyro_shapes": json.dumps(meta_json, sort_keys=True).encode(),
                                          b"columns": json.dumps(descriptions).encode()})
            with pq.ParquetWriter(tmp, schema) as writer:
                for t in parts_in_order():
                    writer.write_table(t.replace_schema_metadata(schema.metadata))
        else:
            _write_fits(tmp, parts, n_chunks, n, parts_in_order, meta_json, descriptions)
        os.replace(tmp, output)
    finally:
        if tmp.exists():
            tmp.unlink()
    return counts


def _write_fits(tmp: Path, parts: Path, n_chunks: int, n: int, tables, meta_json: dict, descriptions: dict) -> None:
    """A FITS binary table (extension ``CATALOGUE``) written row block by row block."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq
    from astropy.io import fits

    schema = pq.read_schema(parts / _part_name(0))
    width = {}
    for f in schema:  # string widths: the longest value over all parts (bytes of UTF-8)
        if _fits_format(f.type)[0] == "A":
            w = 1
            for c in range(n_chunks):
                col = pq.read_table(parts / _part_name(c), columns=[f.name]).column(0)
                if len(col):
                    w = max(w, int(pc.max(pc.binary_length(pc.cast(col, "binary"))).as_py() or 1))
            width[f.name] = w
    cols, dtypes = [], []
    for f in schema:
        form, dt = _fits_format(f.type)
        if form == "A":
            form, dt = f"{width[f.name]}A", f"S{width[f.name]}"
        unit = descriptions.get(f.name, ("", ""))[0]
        cols.append(fits.Column(name=f.name, format=form, unit=unit if unit and unit != "image units" else None))
        dtypes.append((f.name, dt))
    hdu = fits.BinTableHDU.from_columns(cols, nrows=0)
    hdr = hdu.header
    hdr["NAXIS2"] = n
    hdr["EXTNAME"] = "CATALOGUE"
    for i, f in enumerate(schema, start=1):
        desc = descriptions.get(f.name, ("", "metadata copied from the input"))[1]
        room = 80 - 10 - max(20, len(f.name) + 2) - 3
        hdr.comments[f"TTYPE{i}"] = desc[:room]
    prim = fits.PrimaryHDU().header
    prim["ORIGIN"] = "numpyro_shapes"
    prim["NSCONFIG"] = json.dumps(meta_json["config"], sort_keys=True)
    prim["NSINPUT"] = str(meta_json["input"]["path"])
    dtype = np.dtype(dtypes)
    if dtype.itemsize != int(hdr["NAXIS1"]):
        raise ShapesValueError(f"internal: FITS row layout {dtype.itemsize} != NAXIS1 {hdr['NAXIS1']}")
    written = 0
    with open(tmp, "wb") as out:
        out.write(prim.tostring().encode("ascii"))
        out.write(hdr.tostring().encode("ascii"))
        for t in tables():
            rec = np.zeros(t.num_rows, dtype=dtype)
            for name, dt in dtypes:
                v = t.column(name).to_numpy(zero_copy_only=False)
                if dt == "S1" and v.dtype == bool:
                    rec[name] = np.where(v, b"T", b"F")
                elif dt.startswith("S"):
                    rec[name] = np.char.encode(np.asarray(v, dtype=str), "utf-8")
                else:
                    rec[name] = v
            out.write(rec.tobytes())
            written += rec.nbytes
        out.write(b"\0" * ((-written) % 2880))


def read_table(path: str | os.PathLike):
    """Read a catalogue written by :func:`run_catalogue` as a ``pyarrow.Table`` (Parquet or FITS)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    p = Path(path)
    if _output_format(p) == "parquet":
        return pq.read_table(p)
    from astropy.io import fits

    with fits.open(p) as hdul:
        data = hdul["CATALOGUE"].data
        out = {}
        for c in data.columns:
            v = np.asarray(data[c.name])
            if v.dtype.kind == "S":
                v = np.char.decode(v, "utf-8")
            if v.dtype.kind in "U":
                out[c.name] = pa.array(v.tolist(), pa.string())
            else:
                out[c.name] = pa.array(v.astype(v.dtype.newbyteorder("=")))
        return pa.table(out)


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


def _looks_like_parts(d: Path) -> bool:
    return all(f.name == "manifest.json" or f.name == "log.jsonl" or f.name.startswith(("part-", ".tmp-")) for f in d.iterdir())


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
            an existing output without ``overwrite``, or part files of a different input or
            configuration.
        ShapesPrecisionError: an in-process run with x64 off.
    """
    t_start = time.perf_counter()
    config = make_config(estimators=estimators, free=free, sigma_e=sigma_e, size=size, peak=peak, flux=flux,
                         method=method, chunk_size=chunk_size, seed=seed)
    output = Path(output)
    _output_format(output)
    source = read_stamps(input, meta=meta)
    distributed = scheduler is not None or dask_workers is not None
    if scheduler is not None and dask_workers is not None:
        raise ShapesValueError("give at most one of scheduler (an existing cluster) and dask_workers (a local cluster)")
    if dask_workers is not None:
        check_integer("dask_workers", dask_workers, minimum=1)
    if not distributed:
        require_x64("run_catalogue")
    parts = Path(parts_dir) if parts_dir is not None else output.with_name(output.name + ".parts")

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
        parts.mkdir(parents=True, exist_ok=True)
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
        import jax

        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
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
                            todo_rows / fit_s if todo_rows and fit_s > 0 else float("nan"), kept)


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
