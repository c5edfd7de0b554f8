"""The ``numpyro-shapes`` command line.

    numpyro-shapes reproduce                 # --quick: every figure and the claims table, ≤ 3 min
    numpyro-shapes reproduce --full          # the paper's sample sizes (1000·ν² stamps per S/N)
    numpyro-shapes reproduce --out DIR --seed 1 --stages analytic ring --force
    numpyro-shapes fit stamps.fits shapes.parquet          # MAP + MLE, first-order corrected, one row per object
    numpyro-shapes fit stamps.npz shapes.fits --dask 4     # chunks on a local Dask cluster of 4 workers
    numpyro-shapes fit stamps.fits out.parquet --scheduler tcp://host:8786 --chunk-size 4096

Every subcommand keeps JAX's persistent compilation cache in a user cache folder
(:func:`numpyro_shapes.default_cache_dir`: ``$NUMPYRO_SHAPES_COMPILE_CACHE``, else
``~/.cache/numpyro_shapes/jax``), so a second run loads its compiled programs instead of
compiling them again; ``--compile-cache DIR`` names another folder and ``--no-compile-cache``
turns it off. A cache folder the calling application has already configured is kept.
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

__all__ = ["main", "build_parser", "compile_cache"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for documentation and tests)."""
    from .reproduce import STAGES

    ap = argparse.ArgumentParser(prog="numpyro-shapes", description="Galaxy shapes and shear with NumPyro (Hall & Taylor).")
    common = argparse.ArgumentParser(add_help=False)
    cache = common.add_mutually_exclusive_group()
    cache.add_argument("--compile-cache", default=None, metavar="DIR",
                       help="JAX persistent compilation cache folder, shared by runs and Dask workers "
                            "(default: $NUMPYRO_SHAPES_COMPILE_CACHE, else ~/.cache/numpyro_shapes/jax)")
    cache.add_argument("--no-compile-cache", action="store_true", help="compile everything afresh, keep nothing")
    sub = ap.add_subparsers(dest="command", required=True)
    rp = sub.add_parser("reproduce", parents=[common], help="reproduce the paper's experiments: figures and a claims table",
                        description="Run the paper's experiments and write figures (PNG) and the claims table "
                                    "(Markdown and CSV) to --out. Finished stages are cached there and reused.")
    size = rp.add_mutually_exclusive_group()
    size.add_argument("--quick", dest="mode", action="store_const", const="quick",
                      help="small samples, same plots, wider error bars (default; ≤ 3 min on 2 cores)")
    size.add_argument("--full", dest="mode", action="store_const", const="full",
                      help="the paper's sample sizes (1000·ν² stamps per S/N point; ≤ 1 h on 2 cores)")
    size.add_argument("--tiny", dest="mode", action="store_const", const="tiny",
                      help="a few galaxies per point: checks the pipeline end to end in seconds (tests)")
    rp.set_defaults(mode="quick")
    rp.add_argument("--out", default=None, help="output folder (default: reproduce_<mode>)")
    rp.add_argument("--seed", type=int, default=0, help="master seed (default 0)")
    rp.add_argument("--stages", nargs="+", choices=tuple(STAGES), default=None, help="run only these stages")
    rp.add_argument("--force", action="store_true", help="recompute stages even if cached")
    rp.add_argument("--no-progress", action="store_true", help="no progress bars")

    fp = sub.add_parser("fit", parents=[common], help="fit a file of postage stamps: one table row per object (MAP/MLE, bias-corrected)",
                        description="Fit every stamp of INPUT (FITS cube with a NOISE or WEIGHT extension, .npz or zarr) "
                                    "with the MAP and/or MLE, apply the first-order noise-bias correction and write one "
                                    "row per object to OUTPUT (.parquet or .fits). Chunks are written as they finish to "
                                    "OUTPUT.parts/, so a killed run restarted with the same command finishes the rest.")
    fp.add_argument("input", help="stamp file: .fits (IMAGES cube + NOISE/WEIGHT [+ META table]), .npz or .zarr")
    fp.add_argument("output", help="output table: .parquet or .fits")
    fp.add_argument("--meta", default=None, help="per-object metadata table (.parquet or FITS) with n rows; its 'id' column names the rows")
    fp.add_argument("--estimators", default="map,mle", help="comma-separated subset of map,mle (default map,mle)")
    fp.add_argument("--free", default="e", help="free parameters: e plus any of size,flux,centroid (default e)")
    fp.add_argument("--sigma-e", type=float, default=0.3, help="width of the MAP's ellipticity prior (default 0.3)")
    fp.add_argument("--size", type=float, default=1.2, help="fixed scale length r in pixels, and the S/N reference's (default 1.2)")
    bright = fp.add_mutually_exclusive_group()
    bright.add_argument("--peak", type=float, default=None, help="fixed peak surface brightness I0; flux follows e (default 1)")
    bright.add_argument("--flux", type=float, default=None, help="fixed total flux instead of --peak")
    fp.add_argument("--method", choices=("fast", "robust"), default="fast", help="fit_map method (default fast, robust fallback)")
    fp.add_argument("--profile", choices=("gauss", "exp", "dev", "sersic"), default="gauss",
                    help="galaxy profile (default gauss, the paper's; --size is then the half-light radius)")
    fp.add_argument("--sersic-n", type=float, default=None, help="Sersic index of --profile sersic")
    fp.add_argument("--psf-sigma", type=float, default=None,
                    help="Gaussian PSF width in pixels (default: the input's PSF image, fitted, if it has one; else none)")
    fp.add_argument("--psf-components", type=int, default=None, help="Gaussians fitted to the input's PSF image, or to each object's star (default 3)")
    fp.add_argument("--psf-model", choices=("mixture", "pixel"), default="mixture",
                    help="the input's PSF image as a fitted Gaussian mixture (default) or as its own pixels, "
                         "convolved by FFT (for PSFs with rings)")
    fp.add_argument("--psf-oversample", type=int, default=1,
                    help="the stamps' pixel over the PSF image's, an integer (default 1; a star at half the pixel: 2)")
    fp.add_argument("--chunk-size", type=int, default=1024, help="objects per chunk: unit of work, resume and memory (default 1024)")
    fp.add_argument("--seed", type=int, default=0, help="seed of the fixed PRNG key (default 0)")
    where = fp.add_mutually_exclusive_group()
    where.add_argument("--scheduler", default=None, metavar="ADDRESS", help="run chunks on this dask.distributed scheduler")
    where.add_argument("--dask", type=int, default=None, metavar="N", help="run chunks on a local Dask cluster of N worker processes")
    fp.add_argument("--parts-dir", default=None, help="folder for the per-chunk part files (default OUTPUT.parts)")
    fp.add_argument("--keep-parts", action="store_true", help="keep the part files after assembling OUTPUT")
    fp.add_argument("--no-resume", action="store_true", help="refuse to continue from existing part files")
    fp.add_argument("--overwrite", action="store_true", help="replace OUTPUT and discard existing part files")
    fp.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def compile_cache(args: argparse.Namespace) -> str | None:
    """The compilation-cache folder of a parsed command line, turned on in this process.

    ``--no-compile-cache``: none. ``--compile-cache DIR``: ``DIR``. Otherwise a folder that the
    calling process has already configured (``jax_compilation_cache_dir``) is kept, else
    :func:`numpyro_shapes.default_cache_dir` (``None`` when ``$NUMPYRO_SHAPES_COMPILE_CACHE``
    is ``0``/``off``).
    """
    import jax

    from ._xla import enable_compilation_cache

    if args.no_compile_cache:
        return None
    if args.compile_cache is None and jax.config.jax_compilation_cache_dir:
        return str(jax.config.jax_compilation_cache_dir)
    folder = enable_compilation_cache(args.compile_cache)
    return None if folder is None else str(folder)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``numpyro-shapes`` console script."""
    args = build_parser().parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)  # the application, not the library, sets x64
    cache = compile_cache(args)
    if args.command == "reproduce":
        from .errors import ShapesError
        from .reproduce import run

        out = args.out or f"reproduce_{args.mode}"
        try:
            report = run(out, args.mode, seed=args.seed, stages=args.stages, force=args.force,
                         show_progress=False if args.no_progress else None)
        except ShapesError as err:
            print(f"numpyro-shapes reproduce: error: {err}", file=sys.stderr)
            return 2
        counts = {}
        for c in report.claims:
            counts[c.verdict] = counts.get(c.verdict, 0) + 1
        print(f"claims: {report.claims_md}  ({', '.join(f'{n} {v}' for v, n in counts.items())})")
        print(f"figures: {report.out / 'figures'}")
        return 0
    if args.command == "fit":
        from .catalogue import run_catalogue
        from .errors import ShapesError

        try:
            summary = run_catalogue(
                args.input, args.output, meta=args.meta, estimators=args.estimators, free=args.free,
                sigma_e=args.sigma_e, size=args.size, peak=args.peak, flux=args.flux, method=args.method,
                chunk_size=args.chunk_size, seed=args.seed, profile=args.profile, sersic_n=args.sersic_n,
                psf_sigma=args.psf_sigma, psf_components=args.psf_components, psf_model=args.psf_model,
                psf_oversample=args.psf_oversample, scheduler=args.scheduler, dask_workers=args.dask,
                resume=not args.no_resume, overwrite=args.overwrite, keep_parts=args.keep_parts,
                parts_dir=args.parts_dir, compile_cache=cache, progress=False if args.no_progress else None,
            )
        except ShapesError as err:
            print(f"numpyro-shapes fit: error: {err}", file=sys.stderr)
            return 2
        print(f"wrote {summary.output}: {summary.n_objects} objects in {summary.n_chunks} chunks "
              f"({summary.chunks_computed} computed, {summary.chunks_reused} reused) in {summary.wall_s:.1f} s")
        if summary.psf_residual is not None:
            print(f"  PSF: the input's PSF image fitted to {summary.psf_residual:.1e} of its peak")
        elif args.psf_model == "pixel":
            print("  PSF: the input's PSF image, its own pixels (FFT)")
        for est, counts in summary.status_counts.items():
            print(f"  {est}: " + ", ".join(f"{k} {v}" for k, v in counts.items() if v))
        return 0
    return 2  # pragma: no cover (argparse requires a command)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
