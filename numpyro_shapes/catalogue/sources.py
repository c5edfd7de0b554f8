r"""Stamp files opened lazily: layouts, validation, per-chunk reads and fingerprints.

:func:`read_stamps` opens a FITS cube (with a ``NOISE`` or ``WEIGHT`` extension), an ``.npz``
archive or a zarr group, checks shapes and noise once, and returns a picklable
:class:`StampSource`; :meth:`StampSource.read` reads only the rows of one chunk (FITS
``section``, memory-mapped ``.npz`` members, zarr slices) and returns the noise as $\sigma$
($\sigma = w^{-1/2}$ for weights). :meth:`StampSource.fingerprint` gives the size and SHA-256 of
the files for the resume check.
"""

from __future__ import annotations

import hashlib
import os
import zipfile
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Callable, Iterator, NamedTuple, Sequence

import numpy as np

from ..errors import ShapesShapeError, ShapesValueError

#: Files up to this size are hashed whole; larger ones are sampled (66 blocks).
_FULL_HASH_BYTES = 64 << 20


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
        psf_shape: ``(py, px)`` of the file's PSF image (a star for every stamp: npz/zarr
            array ``psf``, FITS image extension ``PSF``), or ``None`` (:meth:`read_psf`).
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
    psf_shape: tuple | None = None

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
        if self.noise == "weight":
            with np.errstate(divide="ignore"):
                sigma = 1.0 / np.sqrt(nz)  # a zero weight: sigma = inf, a pixel that does not count
        else:
            sigma = nz
        return StampChunk(start, images, sigma, ids, meta)

    @property
    def per_object_psf(self) -> bool:
        """True when the input holds one PSF image per object, ``(n, py, px)``."""
        return self.psf_shape is not None and len(self.psf_shape) == 3

    def read_psf(self, start: int | None = None, stop: int | None = None) -> np.ndarray | None:
        """The file's PSF image ``(py, px)``, or with one per object its rows ``[start, stop)``
        (``(stop - start, py, px)``; all of them without ``start``/``stop``), float64; ``None``
        when it has none."""
        if self.psf_shape is None:
            return None
        rows = slice(start, stop) if self.per_object_psf else slice(None)
        loc = self.locator
        if self.format == "fits":
            from astropy.io import fits

            with fits.open(self.path, memmap=True) as hdul:
                return np.array(hdul[loc["psf"]].section[rows], dtype=np.float64)
        if self.format == "npz":
            return np.asarray(_npz_member(self.path, loc["members"]["psf"])[rows], dtype=np.float64)
        return np.asarray(_zarr_group(self.path)[loc["members"]["psf"]][rows], dtype=np.float64)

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


def _check_noise_values(name: str, noise, layout: str, n: int, block: int = 65536, zero_ok: bool = False) -> None:
    """Stream over the noise (bounded memory): every value finite and > 0 (``zero_ok``: >= 0,
    a weight map whose zeros mark pixels that do not count)."""
    if layout == "scalar":
        blocks: Iterator = iter([(0, np.asarray(noise[()], dtype=float).reshape(1))])
    elif layout == "shared":
        blocks = iter([(0, np.asarray(noise[:, :], dtype=float))])
    else:
        step = block if layout == "object" else max(1, block // 64)
        blocks = ((i, np.asarray(noise[i : min(i + step, n)], dtype=float)) for i in range(0, n, step))
    for i0, a in blocks:
        good = np.isfinite(a) & ((a >= 0) if zero_ok else (a > 0))
        if not good.all():
            flat = np.flatnonzero(~good.reshape(a.shape[0], -1).all(axis=1)) if a.ndim > 1 and layout != "shared" else np.flatnonzero(~good.ravel())
            where = f"object {i0 + int(flat[0])}" if layout in ("object", "pixel") else "the map"
            bad = a[~good].ravel()[:3].tolist()
            rule = ">= 0 (0: a pixel that does not count)" if zero_ok else "> 0"
            raise ShapesValueError(f"{name} must be finite and {rule} everywhere; {where} has {bad}")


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
        validate: stream once over the noise to check it is finite and > 0 everywhere (a
            weight map may hold zeros: pixels that do not count, whose values may be NaN).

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
            _check_noise_values(src.locator["noise_name"], arrays["noise"], src.noise_layout, src.n,
                                zero_ok=src.noise == "weight" and src.noise_layout in ("shared", "pixel"))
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
        i_psf, psf_shape = None, None
        if "PSF" in names:
            i_psf = names.index("PSF")
            if not hdul[i_psf].is_image:
                raise ShapesShapeError(f"psf: the PSF extension of {str(p)!r} must be an image HDU")
            psf_shape = tuple(int(v) for v in hdul[i_psf].shape)
            _check_psf_shape(f"psf (PSF extension of {str(p)!r})", psf_shape, n)
    return StampSource(str(p.resolve()), "fits", n, stamp, "weight" if has[0] == "WEIGHT" else "sigma", layout,
                       None, cols, has_id, {"images": i_img, "noise": i_noise, "meta": i_meta, "noise_name": noise_name,
                                            "psf": i_psf}, psf_shape)


def _check_psf_shape(name: str, shape: tuple, n: int) -> None:
    """One PSF image for the file, ``(py, px)``, or one per object, ``(n, py, px)``; at least 3 x 3."""
    if len(shape) == 3 and shape[0] != n:
        raise ShapesShapeError(f"{name}: one PSF image per object needs shape ({n}, py, px) (one star per stamp), got {shape}")
    if len(shape) not in (2, 3) or min(shape[-2:]) < 3:
        raise ShapesShapeError(f"{name} must be one (py, px) image, or one per object (n, py, px), of at least 3 x 3 pixels, "
                               f"got shape {shape}")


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
    psf = "psf" if "psf" in keys else None
    if psf is not None:
        _check_psf_shape(f"psf ({kind} key 'psf' of {str(p)!r})", shape_of(psf), n)
    has_id = "id" in keys
    if has_id and shape_of("id") != (n,):
        raise ShapesShapeError(f"id ({kind} key 'id' of {str(p)!r}) must have shape ({n},), got {shape_of('id')}")
    meta = {}
    for k in keys:
        if k in (img[0], nkey, "id", psf):
            continue
        s = shape_of(k)
        if s != (n,):
            raise ShapesShapeError(f"metadata ({kind} key {k!r} of {str(p)!r}) must have shape ({n},) (one value per object), got {s}")
        meta[k] = k
    members = {"images": img[0], "noise": nkey, "id": "id" if has_id else None, "psf": psf}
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
                       {"members": members, "meta": meta, "noise_name": noise_name},
                       shape_of("psf") if members["psf"] is not None else None)


def _read_zarr(p: Path) -> StampSource:
    group = _zarr_group(str(p))
    keys = list(group.array_keys())
    n, stamp, noise, layout, has_id, members, meta, noise_name = _split_members(p, keys, lambda k: tuple(group[k].shape), "zarr")
    return StampSource(str(p.resolve()), "zarr", n, stamp, noise, layout, None, tuple(meta), has_id,
                       {"members": members, "meta": meta, "noise_name": noise_name},
                       tuple(group["psf"].shape) if members["psf"] is not None else None)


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
