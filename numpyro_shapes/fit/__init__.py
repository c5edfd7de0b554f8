r"""MAP and MLE shapes with NumPyro's optimisers, for one stamp or a million.

The estimate is the mode of the posterior density **in the model's own parameters**
$\theta = (e_1, e_2, r, S_T, \ldots)$:

$$
\hat\theta = \arg\max_\theta \left[\log p(\hat I \mid \theta) + \log p(\theta)\right],
$$

which is the MLE when the prior is flat (``prior=None`` in
:func:`~numpyro_shapes.models.galaxy_model`). NumPyro's ``potential_energy`` lives in the
unconstrained space $x$ with $\theta = T(x)$ and adds $\log|\det \partial T/\partial x|$: its
minimum is a *different* point (the mode ``AutoLaplaceApproximation`` finds). Here the objective
is $f(x) = -\log p(\hat I, T(x))$ **without** the Jacobian, whose minimiser is
$T^{-1}(\hat\theta)$ exactly: $T$ only keeps the search inside the support (e.g. the unit disk).

Per galaxy, from several starts (an adaptive-moments estimate of $e$, the round galaxy, and a ring of
ellipticities), BFGS (``numpyro.optim.Minimize``) runs to convergence; each end point is then
polished by Newton steps on the exact Hessian with a backtracking line search, and the best is
kept. Convergence is checked here (``Minimize`` discards the optimiser's own flag) with the Newton decrement in the
model's parameters,

$$
\lambda^2 = \nabla\log p^\top\,[-\nabla^2 \log p]^{-1}\,\nabla\log p ,
$$

the squared distance to the mode in units of the posterior width (Laplace approximation).
Every galaxy gets a :class:`FitStatus`; a failing galaxy never stops the batch.

The package, one idea per module (imports flow down this list, never up):

* ``contract``: :func:`canonical_model`, a model with the caller's names for its data, noise
  and observed site, seen under the package's;
* ``results``: :class:`FitStatus`, :class:`FitSpec`, :class:`MapFit`;
* ``moments``: :func:`image_moments`, :func:`adaptive_moments` (the starting values);
* ``per_galaxy``: :func:`per_galaxy`, model arguments with one value per galaxy (a PSF per
  object);
* ``problem``: one galaxy as an optimisation problem (latent sites, objective, candidate
  starts) and :func:`gaussian_observation`;
* ``status``: the diagnosis (status code, gradient norm, Newton decrement);
* ``screen``: the fast path's global-mode screen (a grid of ellipticities at the mode);
* ``robust`` and ``fast``: the two fitting paths (``method="robust"`` and ``"fast"``);
* ``chunks``: chunked, threaded execution (:func:`map_chunks`, :func:`auto_batch_size`,
  :func:`~numpyro_shapes.fit.chunks.default_threads`);
* ``runners``: the compiled fits and their caches;
* ``api``: :func:`fit_map`.
"""

from . import api, chunks, contract, fast, moments, per_galaxy, problem, results, robust, runners, screen, status  # noqa: F401 (the modules, by name)
from .api import fit_map
from .contract import canonical_model
from .chunks import MIN_CHUNK, auto_batch_size, chunk_size, default_threads, map_chunks
from .moments import Moments, adaptive_moments, image_moments, moments_ellipticity
from .per_galaxy import PerGalaxy, per_galaxy
from .problem import GaussianObservation, gaussian_observation
from .results import ELLIPTICITY_SITES, FitSpec, FitStatus, MapFit
from .robust import START_GROUP
from .screen import (SCREEN_ANGLES, SCREEN_FLAT, SCREEN_FLAT_RISE, SCREEN_NEAR, SCREEN_RADII, SCREEN_RADIUS, SCREEN_RING_ANGLES, SCREEN_RING_NEAR, SCREEN_ROTATED_NEAR, SCREEN_STAGGER,
                     SCREEN_VALLEY_EDGE, SCREEN_VALLEY_STEPS, SCREEN_VALLEY_WIDE, ScreenGrid, ScreenResult, flat_rival, rival_basin, screen_grid,
                     ring_points, ring_rival, second_rival, valley_points, valley_rival)

# the intermediate results, settings and private helpers, importable from the package as from
# the module it replaces (the caches are the very objects the modules use)
from .api import FitOptions, FitRun, _auto_coarse, _batch, _Batch, _fit_map, _fit_with, _quick_schedule  # noqa: F401
from .chunks import _AUTO_BATCH_BUDGET, _FALLBACK_CHUNK, _REFIT_CHUNK, _WARM, Runner, _chunk_length, _run_chunks, _set_rows  # noqa: F401
from .fast import _F_SLACK, RIVAL_START, FastFit, FastSettings, _fast_path_refusal, _fit_one_fast, _LMState, _no_worse, _Terms  # noqa: F401
from .problem import _abstract_sites, _candidates, _flat_inverse, _holds_tracer, _latent_sites, _Problem, _problem  # noqa: F401
from .problem import _spec_of, _unwrap_normal  # noqa: F401
from .results import GalaxyFit  # noqa: F401
from .robust import RobustSettings, StartEnd, Starts, _fit_from_start, _fit_pick, _fit_starts, _group_size, _robust_batch  # noqa: F401
from .runners import _FIXED_SCALE, _MAX_RUNNERS, _RUNNERS, _check_fixed_scale, _freeze, _Ref, _runner  # noqa: F401
from .runners import _split_distributions, _stable_key  # noqa: F401
from .status import Diagnosis, _status  # noqa: F401

__all__ = [
    "FitStatus",
    "FitSpec",
    "MapFit",
    "fit_map",
    "per_galaxy",
    "PerGalaxy",
    "moments_ellipticity",
    "image_moments",
    "adaptive_moments",
    "Moments",
    "ELLIPTICITY_SITES",
    "gaussian_observation",
    "auto_batch_size",
    "MIN_CHUNK",
    "chunk_size",
    "map_chunks",
    "default_threads",
    "START_GROUP",
    "GaussianObservation",
    "screen_grid",
    "rival_basin",
    "second_rival",
    "flat_rival",
    "valley_points",
    "valley_rival",
    "ring_points",
    "ring_rival",
    "ScreenGrid",
    "ScreenResult",
]
