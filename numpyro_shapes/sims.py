r"""Simulated galaxy stamps: the paper's setup, noisy stamps at a given S/N, rings, populations.

The paper's setup (:data:`PAPER`): a 10×10 stamp of unit pixels, scale length $r = 1.2$ px,
peak surface brightness $I_0 = S_T/(2\pi\sqrt{\det Q}) = 1$ for each galaxy at its own true
ellipticity, centroid at the stamp centre, iid Gaussian pixel noise of standard deviation
$\sigma_n$ set from the signal-to-noise ratio (Miller et al. 2013)

$$
\nu = \frac{\sqrt{\sum_i I_i(\beta_0)^2}}{\sigma_n},
$$

with the reference galaxy $\beta_0$ the setup's galaxy at $e = (0.3, 0)$. So $\sigma_n$ is one
number per S/N, shared by every galaxy of a simulation whatever its ellipticity.

Everything is keyed by a JAX PRNG key: the same key gives the same noise, so estimators run on
the same stamps see common noise realisations (their differences are measured with correlated
errors, as the paper exploits).
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._xla import jit
from .distributions import EllipticityPrior, EllipticityPrior1D
from .errors import ShapesShapeError, ShapesValueError, check_ellipticity, check_integer, check_positive
from .models import render_mean
from .render import flux_from_peak, quad_order_for
from .shear import lens

__all__ = [
    "Setup",
    "PAPER",
    "reference_norm",
    "noise_sigma_for_snr",
    "snr_for_noise_sigma",
    "Stamps",
    "noiseless_stamps",
    "noisy_stamps",
    "ring",
    "rotated_pairs",
    "population",
    "apply_shear",
]


class Setup(NamedTuple):
    """A simulation setup: stamp, galaxy size, brightness rule and S/N reference.

    Attributes:
        shape: stamp ``(ny, nx)``.
        size: scale length $r$ (units of ``pixel_scale``).
        peak: peak surface brightness $I_0$ of every galaxy (its flux follows its $e$).
        e_ref: ellipticity of the S/N reference galaxy.
        pixel_scale: pixel size.
        psf_sigma: Gaussian PSF width or ``None``.
    """

    shape: tuple[int, int] = (10, 10)
    size: float = 1.2
    peak: float = 1.0
    e_ref: tuple[float, float] = (0.3, 0.0)
    pixel_scale: float = 1.0
    psf_sigma: float | None = None

    def flux(self, e: jax.Array) -> jax.Array:
        """Total flux $S_T = \\pi r^2 \\sqrt{1-|e|^2}\\, I_0$ of a galaxy at ellipticity ``e``."""
        return flux_from_peak(e, self.size, self.peak)


#: Hall & Taylor's setup: 10×10, r = 1.2, I0 = 1, S/N reference e = (0.3, 0), no PSF.
PAPER = Setup()


def _quad_order(e, size, setup: Setup) -> int:
    return quad_order_for(e, size, psf_sigma=setup.psf_sigma, pixel_scale=setup.pixel_scale)


def reference_norm(setup: Setup = PAPER) -> float:
    r"""$\sqrt{\sum_i I_i(\beta_0)^2}$ of the setup's reference galaxy (numerator of $\nu$)."""
    try:
        return _cached_reference_norm(setup)
    except TypeError:  # a setup holding arrays (unhashable): rendered every time
        return _reference_norm(setup)


def _reference_norm(setup: Setup) -> float:
    e = np.asarray(setup.e_ref, float)
    img = render_mean(
        jnp.asarray(e), jnp.asarray(setup.size), setup.flux(jnp.asarray(e)), jnp.zeros(2),
        shape=setup.shape, psf_sigma=setup.psf_sigma, pixel_scale=setup.pixel_scale,
        quad_order=_quad_order(e, setup.size, setup),
    )
    return float(jnp.sqrt(jnp.sum(img**2)))


#: :func:`reference_norm` rendered once per setup (a NamedTuple of numbers) and process: every
#: :func:`noise_sigma_for_snr` would otherwise render it again.
_cached_reference_norm = functools.lru_cache(maxsize=64)(_reference_norm)


def noise_sigma_for_snr(snr: float | jax.Array, setup: Setup = PAPER) -> jax.Array:
    r"""Pixel noise $\sigma_n = \sqrt{\sum_i I_i(\beta_0)^2}/\nu$ for S/N ``snr`` (> 0)."""
    check_positive("snr", snr)
    return reference_norm(setup) / jnp.asarray(snr, dtype=float)


def snr_for_noise_sigma(noise_sigma: float | jax.Array, setup: Setup = PAPER) -> jax.Array:
    r"""S/N $\nu = \sqrt{\sum_i I_i(\beta_0)^2}/\sigma_n$ for pixel noise ``noise_sigma`` (> 0)."""
    check_positive("noise_sigma", noise_sigma)
    return reference_norm(setup) / jnp.asarray(noise_sigma, dtype=float)


class Stamps(NamedTuple):
    """A batch of simulated stamps and the truth behind them.

    Attributes:
        image: ``(n, ny, nx)`` noisy (or noiseless) pixel values.
        e: ``(n, 2)`` true ellipticities.
        size: ``(n,)`` true sizes.
        flux: ``(n,)`` true total fluxes.
        centroid: ``(n, 2)`` true offsets from the stamp centre.
        noise_sigma: the pixel noise used (scalar; 0 for noiseless stamps).
    """

    image: jax.Array
    e: jax.Array
    size: jax.Array
    flux: jax.Array
    centroid: jax.Array
    noise_sigma: jax.Array


def _truth(e, setup: Setup, size, flux, centroid):
    """The true parameters as ``(n, 2)``, ``(n,)``, ``(n,)``, ``(n, 2)`` float64 arrays, checked.
    Shaped on the host (numpy): eager ``jnp`` reshapes would compile a small program for
    every new count of galaxies."""
    e = np.atleast_2d(np.asarray(e, dtype=float))
    if e.ndim != 2 or e.shape[-1] != 2:
        raise ShapesShapeError(f"e must be (2,) or (n, 2), got shape {np.shape(e)}")
    check_ellipticity("e", e)
    n = e.shape[0]
    size = np.broadcast_to(np.asarray(setup.size if size is None else size, dtype=float), (n,))
    check_positive("size", size)
    flux = np.asarray(flux_from_peak(e, size, setup.peak) if flux is None else np.asarray(flux, dtype=float))
    flux = np.broadcast_to(flux, (n,))
    centroid = np.broadcast_to(np.asarray((0.0, 0.0) if centroid is None else centroid, dtype=float), (n, 2))
    return tuple(jnp.asarray(a) for a in (e, size, flux, centroid))


def noiseless_stamps(
    e: jax.Array,
    *,
    setup: Setup = PAPER,
    size: jax.Array | None = None,
    flux: jax.Array | None = None,
    centroid: jax.Array | None = None,
) -> Stamps:
    """Noise-free model stamps for true parameters (vectorised over galaxies).

    Args:
        e: ``(2,)`` or ``(n, 2)`` true ellipticities, ``|e| < 1``.
        setup: stamp, size and brightness rule (default :data:`PAPER`).
        size: true sizes (default ``setup.size``).
        flux: true total fluxes (default: peak brightness ``setup.peak`` at each galaxy's own
            ``e`` and ``size``, i.e. $S_T = \\pi r^2\\sqrt{1-|e|^2} I_0$).
        centroid: ``(2,)`` or ``(n, 2)`` offsets from the stamp centre (default 0).

    Returns:
        :class:`Stamps` with ``noise_sigma = 0``.
    """
    e, size, flux, centroid = _truth(e, setup, size, flux, centroid)
    order = _quad_order(np.asarray(e), np.asarray(size), setup)
    image = render_mean(
        e, size, flux, centroid, shape=setup.shape, psf_sigma=setup.psf_sigma,
        pixel_scale=setup.pixel_scale, quad_order=order,
    )
    return Stamps(image, e, size, flux, centroid, jnp.zeros(()))


def noisy_stamps(
    key: jax.Array,
    e: jax.Array,
    *,
    snr: float | None = None,
    noise_sigma: float | None = None,
    setup: Setup = PAPER,
    size: jax.Array | None = None,
    flux: jax.Array | None = None,
    centroid: jax.Array | None = None,
) -> Stamps:
    r"""Noisy stamps: model + iid Gaussian noise $\sigma_n$ (from ``snr`` or given).

    Args:
        key: JAX PRNG key (the same key gives the same noise).
        e: ``(2,)`` or ``(n, 2)`` true ellipticities.
        snr: S/N $\nu$ (sets $\sigma_n$ by :func:`noise_sigma_for_snr`).
        noise_sigma: pixel noise, instead of ``snr``.
        setup: the setup (default :data:`PAPER`).
        size: true sizes, as in :func:`noiseless_stamps`.
        flux: true fluxes, as in :func:`noiseless_stamps`.
        centroid: true centroid offsets, as in :func:`noiseless_stamps`.

    Returns:
        :class:`Stamps` with ``image`` of shape ``(n, ny, nx)``.

    Raises:
        ShapesValueError: neither or both of ``snr``/``noise_sigma``, or either not > 0.
    """
    if (snr is None) == (noise_sigma is None):
        raise ShapesValueError(f"give exactly one of snr and noise_sigma, got snr={snr!r}, noise_sigma={noise_sigma!r}")
    sigma = noise_sigma_for_snr(snr, setup) if snr is not None else jnp.asarray(noise_sigma, dtype=float)
    check_positive("noise_sigma", sigma)
    clean = noiseless_stamps(e, setup=setup, size=size, flux=flux, centroid=centroid)
    return clean._replace(image=_add_noise(key, clean.image, jnp.asarray(sigma)), noise_sigma=jnp.asarray(sigma))


@jit
def _add_noise(key: jax.Array, image: jax.Array, sigma: jax.Array) -> jax.Array:
    r"""$d_p = \mu_p + \sigma_n\,\epsilon_p$, $\epsilon_p \sim N(0, 1)$ iid from ``key``: one compiled program per stamp batch shape."""
    return image + sigma * jax.random.normal(key, image.shape, dtype=image.dtype)


def ring(n: int, e_mod: float, *, angle0: float = 0.0) -> jax.Array:
    r"""A ring test: ``n`` ellipticities of modulus ``e_mod`` at evenly spaced position angles.

    Position angles $\theta_k = \theta_0 + \pi k / n$ over $[0, \pi)$, so
    $e_k = |e|(\cos 2\theta_k, \sin 2\theta_k)$ and $\sum_k e_k = 0$ exactly (``n >= 2``).
    For even ``n`` each galaxy's 90°-rotated partner ($-e_k$) is in the ring.

    Args:
        n: number of orientations (>= 2).
        e_mod: $|e_s|$ in $[0, 1)$.
        angle0: position angle of the first galaxy (radians).

    Returns:
        ``(n, 2)`` ellipticities.
    """
    check_integer("n", n, minimum=2)
    if not (0.0 <= float(e_mod) < 1.0):
        raise ShapesValueError(f"e_mod must lie in [0, 1), got {e_mod!r}")
    # on the host: eager jnp would compile a few small programs for every new n
    theta = float(angle0) + np.pi * np.arange(int(n)) / n
    return jnp.asarray(float(e_mod) * np.stack([np.cos(2.0 * theta), np.sin(2.0 * theta)], axis=-1))


def rotated_pairs(e: jax.Array) -> jax.Array:
    """Interleave each ellipticity with its 90°-rotated partner: ``[e0, -e0, e1, -e1, ...]``.

    Rotating a galaxy by 90° maps $e \\to -e$; averaging a pair cancels the intrinsic shape
    to first order in the shear (shape-noise cancellation).
    """
    e = jnp.atleast_2d(jnp.asarray(e, dtype=float))
    if e.shape[-1] != 2:
        raise ShapesShapeError(f"e must be (n, 2), got shape {e.shape}")
    return jnp.stack([e, -e], axis=1).reshape(-1, 2)


def population(key: jax.Array, n: int, sigma_e: float = 0.3, *, component: str | None = None) -> jax.Array:
    r"""Intrinsic ellipticities drawn from the prior $p(e) \propto (1-|e|^2)e^{-|e|^2/2\sigma_e^2}$.

    Args:
        key: JAX PRNG key.
        n: number of galaxies.
        sigma_e: the prior's $\sigma_e$ (> 0).
        component: ``None`` for 2-D draws from
            :class:`~numpyro_shapes.distributions.EllipticityPrior`; ``"e1"`` or ``"e2"`` for
            the paper's 1-D population (that component from
            :class:`~numpyro_shapes.distributions.EllipticityPrior1D`, the other zero).

    Returns:
        ``(n, 2)`` ellipticities.
    """
    check_positive("sigma_e", sigma_e)
    if component is None:
        return EllipticityPrior(sigma_e).sample(key, (int(n),))
    if component not in ("e1", "e2"):
        raise ShapesValueError(f"component must be None, 'e1' or 'e2', got {component!r}")
    x = EllipticityPrior1D(sigma_e).sample(key, (int(n),))
    zero = jnp.zeros_like(x)
    return jnp.stack([x, zero] if component == "e1" else [zero, x], axis=-1)


def apply_shear(e_s: jax.Array, g: Sequence[float] | jax.Array) -> jax.Array:
    """Lens intrinsic ellipticities by a reduced shear with the exact formula (:func:`numpyro_shapes.shear.lens`)."""
    g = jnp.asarray(g, dtype=float)
    if g.shape[-1:] != (2,):
        raise ShapesShapeError(f"g must have a trailing axis (g1, g2), got shape {g.shape}")
    check_ellipticity("g", g)
    check_ellipticity("e_s", e_s)
    return lens(e_s, g)
