"""numpyro_shapes: galaxy shapes and cosmic shear with NumPyro (Hall & Taylor's method).

Pixel-exact elliptical-Gaussian likelihoods and the intrinsic-ellipticity prior as NumPyro
models; MLE/MAP; the analytic noise-bias correction; shear with its m and c.

Importing the package changes no global JAX setting. Derivative-based results need float64:
call ``jax.config.update("jax_enable_x64", True)`` first.
"""

from . import bias, distributions, errors, expansion, fit, hierarchical, models, pixel_psf, posterior, profiles, psf, render, shear, sims
from .bias import (
    MultivariateSecondOrder,
    SecondOrderTerms,
    continuum_galaxy_model,
    correct,
    correct_global,
    fit_and_correct,
    global_bias,
    multivariate_second_order,
    noise_bias,
    nu_min,
    second_order_bias,
)
from .distributions import EllipticityPrior, EllipticityPrior1D, UniformDisk, unit_disk
from .errors import ShapesError, ShapesPrecisionError, ShapesShapeError, ShapesValueError
from ._xla import default_cache_dir, enable_compilation_cache
from .fit import FitStatus, MapFit, PerGalaxy, fit_map, per_galaxy
from .models import galaxy_model
from .pixel_psf import PixelPSF
from .profiles import Mixture, PSFMixture, mixture_image, profile_mixture

__version__ = "0.1.0"

__all__ = [
    "bias",
    "noise_bias",
    "second_order_bias",
    "SecondOrderTerms",
    "multivariate_second_order",
    "MultivariateSecondOrder",
    "nu_min",
    "correct",
    "fit_and_correct",
    "global_bias",
    "correct_global",
    "continuum_galaxy_model",
    "distributions",
    "errors",
    "expansion",
    "fit",
    "hierarchical",
    "models",
    "posterior",
    "profiles",
    "psf",
    "pixel_psf",
    "PixelPSF",
    "Mixture",
    "PSFMixture",
    "profile_mixture",
    "mixture_image",
    "render",
    "shear",
    "sims",
    "EllipticityPrior",
    "EllipticityPrior1D",
    "UniformDisk",
    "unit_disk",
    "galaxy_model",
    "fit_map",
    "per_galaxy",
    "PerGalaxy",
    "FitStatus",
    "MapFit",
    "ShapesError",
    "ShapesValueError",
    "ShapesShapeError",
    "ShapesPrecisionError",
    "enable_compilation_cache",
    "default_cache_dir",
]
