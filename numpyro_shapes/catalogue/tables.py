r"""The output table: column descriptions, part files, assembly into Parquet or FITS, reading.

Each chunk is one Parquet part file ``part-<c>.parquet``; :func:`_assemble` streams the parts in
chunk order into the output (Parquet, or a FITS binary table ``CATALOGUE`` written row block by
row block), with the configuration and :func:`column_descriptions` in its metadata.
:func:`read_table` reads either back as a ``pyarrow.Table``.
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path

import numpy as np

from ..errors import ShapesValueError
from ..fit import FitStatus
from .config import _STEM_ORDER, _STEMS, CatalogueConfig, _flat_names, _is_per_object, _per_object_mixture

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
    per_pixel_noise = per_pixel_noise or _is_per_object(config.psf)  # no one reference galaxy
    d = {
        "row": ("", "row of the object in the input (0-based)"),
        "id": ("", "object id: the metadata's id column, else the row"),
        "snr": ("", "fitted-model S/N sqrt(sum mu_i^2/sigma_i^2) of the first estimator" if per_pixel_noise
                else "S/N nu = sqrt(sum I_i(e=(0.3,0))^2)/sigma_n of the reference galaxy (Miller et al.)"),
        "noise_sigma": ("image units", "effective pixel noise (mean 1/sigma_i^2)^(-1/2)" if per_pixel_noise else "pixel noise sigma_n"),
    }
    if _per_object_mixture(config.psf):
        d["psf_residual"] = ("", "max |mixture - star| / max star of the object's PSF mixture fit (NaN: no fit)")
        d["psf_ok"] = ("", "psf_residual <= PSF_RESIDUAL_LIMIT (else the object's estimates are not valid)")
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
# part files and the assembled table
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
