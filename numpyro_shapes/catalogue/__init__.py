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

**Modules.** :mod:`.config` (what is fitted: :class:`CatalogueConfig`, :func:`make_config`),
:mod:`.sources` (stamp files: :func:`read_stamps`, :class:`StampSource`), :mod:`.chunk`
(:func:`fit_chunk`), :mod:`.tables` (columns, part files, the assembled table,
:func:`read_table`) and :mod:`.run` (manifest, resume, :func:`run_catalogue` and its serial and
Dask runners); each imports only those before it. Every name is importable from
``numpyro_shapes.catalogue``.
"""

from . import chunk, config, run, sources, tables  # noqa: F401 (the modules, by name)
# in dependency order, which is also the order of the API page (members_order: source)
from .config import ESTIMATORS, FREE_PARAMETERS, PROFILES, CatalogueConfig, config_psf, make_config, psf_json, psf_mixture
from .sources import StampChunk, StampSource, read_stamps
from .chunk import fit_chunk
from .tables import column_descriptions, read_table
from .run import CatalogueSummary, run_catalogue

# the constants and private helpers, importable from the package as from the module it replaces
from .chunk import _KWARGS, _laplace_sd, _meta_name, _model_kwargs, _reference_setup  # noqa: F401
from .config import _STATUS_WIDTH, _STEM_ORDER, _STEMS, _as_names, _config_json, _flat_names, _positive_float  # noqa: F401
from .run import CHUNK_DELAY_ENV, FORMAT_VERSION, _FIT_LOCK, _looks_like_parts, _manifest, _manifest_diff  # noqa: F401
from .run import _run_dask, _run_part, _run_serial, _take, _versions, _write_json  # noqa: F401
from .sources import _FULL_HASH_BYTES, _IMAGE_KEYS, _META_EXTNAMES, _SIGMA_KEYS, _WEIGHT_KEYS  # noqa: F401
from .sources import _attach_meta, _check_images_shape, _check_noise_values, _column, _fingerprint  # noqa: F401
from .sources import _meta_hdu, _meta_table_info, _noise_layout, _npz_member, _npz_member_cached, _opened  # noqa: F401
from .sources import _read_fits, _read_meta_rows, _read_npz, _read_zarr, _split_members, _zarr_group  # noqa: F401
from .tables import _PARAM_TEXT, _UNITS, _arrow_table, _assemble, _fits_format, _output_format, _part_name  # noqa: F401
from .tables import _write_fits  # noqa: F401

__all__ = [
    "ESTIMATORS",
    "FREE_PARAMETERS",
    "PROFILES",
    "CatalogueConfig",
    "make_config",
    "psf_json",
    "psf_mixture",
    "config_psf",
    "StampSource",
    "StampChunk",
    "read_stamps",
    "fit_chunk",
    "column_descriptions",
    "CatalogueSummary",
    "run_catalogue",
    "read_table",
]
