"""Reproduce Hall & Taylor's experiments: ``numpyro-shapes reproduce [--quick|--full]``.

Stages (one module each, run in this order, each cached in the output folder):

* :mod:`.analytic` -- exact bias curves: first order, second order, ν_min, continuum limit
  (MLE figs 1-3, MAP figs 5-7) and the predicted 1-D shear bias (fig 1Dm).
* :mod:`.ellipticity` -- simulated 1-D ellipticity bias vs S/N, raw and first/second-order
  corrected, MLE and MAP (figs 4, 8, simbnpests, simbpests).
* :mod:`.shear1d` -- 1-D shear m of the MLE and MAP from a prior population (sim1DMLE, sim1DMAP).
* :mod:`.ring` -- 2-D ring test m11 for the MLE and the MAP with priors A and B (m11MLE, m11MAP).

Each writes figures named after the paper's and claims: the paper's statements beside our
numbers with errors and a verdict (``claims.md``, ``claims.csv``).
"""

from ._common import MODES, Claim, Config
from .runner import STAGES, Report, StageResult, run, write_claims

__all__ = ["run", "Report", "StageResult", "STAGES", "MODES", "Config", "Claim", "write_claims"]
