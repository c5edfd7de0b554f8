"""The ``numpyro-shapes`` command line.

    numpyro-shapes reproduce                 # --quick: every figure and the claims table, ≤ 3 min
    numpyro-shapes reproduce --full          # the paper's sample sizes (1000·ν² stamps per S/N)
    numpyro-shapes reproduce --out DIR --seed 1 --stages analytic ring --force
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for documentation and tests)."""
    from .reproduce import STAGES

    ap = argparse.ArgumentParser(prog="numpyro-shapes", description="Galaxy shapes and shear with NumPyro (Hall & Taylor).")
    sub = ap.add_subparsers(dest="command", required=True)
    rp = sub.add_parser("reproduce", help="reproduce the paper's experiments: figures and a claims table",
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
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``numpyro-shapes`` console script."""
    args = build_parser().parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)  # the application, not the library, sets x64
    if args.command == "reproduce":
        from .reproduce import run

        out = args.out or f"reproduce_{args.mode}"
        report = run(out, args.mode, seed=args.seed, stages=args.stages, force=args.force,
                     show_progress=False if args.no_progress else None)
        counts = {}
        for c in report.claims:
            counts[c.verdict] = counts.get(c.verdict, 0) + 1
        print(f"claims: {report.claims_md}  ({', '.join(f'{n} {v}' for v, n in counts.items())})")
        print(f"figures: {report.out / 'figures'}")
        return 0
    return 2  # pragma: no cover (argparse requires a command)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
