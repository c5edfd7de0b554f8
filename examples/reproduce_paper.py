"""Reproduce Hall & Taylor from Python (the same as ``numpyro-shapes reproduce``).

    python examples/reproduce_paper.py                       # --quick: ≤ 3 min on 2 cores
    python examples/reproduce_paper.py --mode full           # the paper's sample sizes (≤ 1 h)
    python examples/reproduce_paper.py --mode tiny --stages analytic

Prints the claims table; figures and ``claims.md``/``claims.csv`` land in ``--out``.
"""

from __future__ import annotations

import argparse

import jax

jax.config.update("jax_enable_x64", True)

from numpyro_shapes import reproduce


def main(mode: str = "quick", out: str | None = None, stages=None, seed: int = 0, show_progress: bool = True):
    """Run the reproduction and print the claims it checked; returns the :class:`~numpyro_shapes.reproduce.Report`."""
    report = reproduce.run(out or f"reproduce_{mode}", mode, seed=seed, stages=stages, show_progress=show_progress)
    for c in report.claims:
        print(f"{c.verdict:>12}  {c.where:<14} {c.paper[:60]:<60}  paper {c.paper_value:<10} ours {c.ours}")
    return report


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mode", choices=tuple(reproduce.MODES), default="quick")
    ap.add_argument("--out", default=None)
    ap.add_argument("--stages", nargs="+", default=None, choices=tuple(reproduce.STAGES))
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    main(a.mode, a.out, a.stages, a.seed)
