"""numpyro_shapes: galaxy shapes and cosmic shear with NumPyro (Hall & Taylor's method).

Pixel-exact elliptical-Gaussian likelihoods and the intrinsic-ellipticity prior as NumPyro
models; MLE/MAP; the analytic noise-bias correction; shear with its m and c.

Importing the package changes no global JAX setting. Derivative-based results need float64:
call ``jax.config.update("jax_enable_x64", True)`` first.
"""

from . import bias, distributions, errors, fit, models, render, shear, sims
from .bias import correct, noise_bias
from .distributions import EllipticityPrior, EllipticityPrior1D, UniformDisk, unit_disk
from .errors import ShapesError, ShapesPrecisionError, ShapesShapeError, ShapesValueError
from .fit import FitStatus, MapFit, fit_map
from .models import galaxy_model

__version__ = "0.1.0"

__all__ = [
    "bias",
    "noise_bias",
    "correct",
    "distributions",
    "errors",
    "fit",
    "models",
    "render",
    "shear",
    "sims",
    "EllipticityPrior",
    "EllipticityPrior1D",
    "UniformDisk",
    "unit_disk",
    "galaxy_model",
    "fit_map",
    "FitStatus",
    "MapFit",
    "ShapesError",
    "ShapesValueError",
    "ShapesShapeError",
    "ShapesPrecisionError",
]
