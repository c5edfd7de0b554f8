r"""NumPyro galaxy models: latent shape parameters and the observed pixel site ``image``.

The likelihood is the paper's: every pixel is Gaussian with mean the pixel-integrated model
$I^M_i(\beta)$ (:func:`numpyro_shapes.render.gaussian_image`) and standard deviation
$\sigma_i$ (one value, or a per-pixel map),

$$
\log p(\hat I \mid \beta) = -\sum_i \frac{[\hat I_i - I^M_i(\beta)]^2}{2\sigma_i^2}
 - \sum_i \log\!\left(\sqrt{2\pi}\,\sigma_i\right),
$$

summed over unmasked pixels only. The latent sites are

| site | when | support | default prior |
| --- | --- | --- | --- |
| ``e`` (shape ``(2,)``) | ``free="e"`` | unit disk | :class:`~numpyro_shapes.distributions.UniformDisk` (ML) |
| ``e1`` or ``e2`` (scalar) | ``free="e1"`` / ``"e2"`` | $(-1, 1)$ | ``Uniform(-1, 1)`` (ML) |
| ``size`` | ``size`` is a Distribution | user's | user's |
| ``flux`` | ``flux`` is a Distribution | user's | user's |
| ``centroid`` (``(2,)``, offset from the stamp centre, pixels of ``pixel_scale``) | ``centroid`` is a Distribution | user's | user's |

A flat prior on the ellipticity makes the posterior mode the maximum-likelihood estimate; an
:class:`~numpyro_shapes.distributions.EllipticityPrior` makes it the paper's MAP. Any site not
latent is fixed to the value given.
"""

from __future__ import annotations

import functools
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from numpyro.distributions import Distribution

from ._xla import jit
from .distributions import UniformDisk
from .errors import (
    ShapesShapeError,
    ShapesValueError,
    check_ellipticity,
    check_finite,
    check_image,
    check_noise_sigma,
    check_positive,
    is_concrete,
)
from .profiles import (
    Mixture,
    PSFMixture,
    check_sersic_n,
    half_light_radius_of_paper_gaussian,
    mixture_flux_from_peak,
    mixture_image,
    mixture_quad_orders,
    profile_mixture,
)
from .pixel_psf import PixelPSF, check_pixel_psf, pixel_psf_image
from .psf import _check_psf
from .render import DEFAULT_QUAD_ORDER, flux_from_peak, gaussian_image, quad_order_for, quad_order_for_cov

__all__ = ["galaxy_model", "pixel_noise", "render_mean", "FREE_CHOICES"]

#: Allowed values of ``galaxy_model(free=...)``.
FREE_CHOICES = ("e", "e1", "e2")


def render_mean(
    e: jax.Array,
    size: jax.Array,
    flux: jax.Array,
    centroid: jax.Array,
    *,
    shape: Sequence[int],
    psf_sigma: float | None = None,
    pixel_scale: float = 1.0,
    quad_order: int | tuple[int, ...] = DEFAULT_QUAD_ORDER,
    render_dtype: str | None = None,
    mixture: Mixture | None = None,
    psf: PSFMixture | PixelPSF | None = None,
) -> jax.Array:
    """Model image for any batch of galaxies (broadcast over leading axes).

    Args:
        e: ``(..., 2)`` ellipticities.
        size: ``(...)`` sizes.
        flux: ``(...)`` total fluxes.
        centroid: ``(..., 2)`` offsets ``(dx, dy)`` from the stamp centre, in units of
            ``pixel_scale``.
        shape: stamp ``(ny, nx)``.
        psf_sigma: Gaussian PSF width or ``None``.
        pixel_scale: pixel size.
        quad_order: Gauss–Legendre nodes per pixel (static).
        render_dtype: ``compute_dtype`` of :func:`~numpyro_shapes.render.gaussian_image`.
        mixture: ``None`` (the paper's Gaussian, ``size`` = $r$) or a
            :class:`~numpyro_shapes.profiles.Mixture` rendered by
            :func:`~numpyro_shapes.profiles.mixture_image` (``size`` = half-light radius,
            ``psf_sigma`` a Gaussian PSF; ``quad_order`` may then be one per component).
        psf: ``None`` or a :class:`~numpyro_shapes.profiles.PSFMixture` (instead of
            ``psf_sigma``): the galaxy is rendered by :func:`~numpyro_shapes.profiles.mixture_image`
            with it, the paper's Gaussian (``mixture=None``) as
            ``profile_mixture("gauss")`` at its half-light radius
            (:func:`~numpyro_shapes.profiles.half_light_radius_of_paper_gaussian`); or a
            :class:`~numpyro_shapes.pixel_psf.PixelPSF` (a star image), convolved by FFT
            (:func:`~numpyro_shapes.pixel_psf.pixel_psf_image`; ``quad_order`` unused).

    Returns:
        ``(..., ny, nx)`` pixel-integrated model images.
    """
    ny, nx = (int(s) for s in shape)
    if quad_order is not None:  # hashable: a static setting of the compiled render
        quad_order = int(quad_order) if np.ndim(quad_order) == 0 else tuple(int(q) for q in quad_order)
    return _render_mean(e, size, flux, centroid, psf_sigma, pixel_scale, mixture, psf, shape=(ny, nx),
                        quad_order=quad_order, render_dtype=render_dtype)


@functools.partial(jit, static_argnames=("shape", "quad_order", "render_dtype"), inline_when_traced=True)
def _render_mean(e, size, flux, centroid, psf_sigma, pixel_scale, mixture, psf, *, shape, quad_order, render_dtype):
    """:func:`render_mean` with its settings normalised: one compiled program per static setting
    when called on concrete arrays (a simulation), the same operations inline in a model."""
    ny, nx = shape
    c0 = jnp.array([0.5 * nx * pixel_scale, 0.5 * ny * pixel_scale])

    def one(e_, s_, f_, c_):
        if psf is not None:
            if mixture is None:  # the paper's Gaussian, in the half-light convention
                mix, hlr = profile_mixture("gauss"), half_light_radius_of_paper_gaussian(e_, s_)
            else:
                mix, hlr = mixture, s_
            if isinstance(psf, PixelPSF):
                return pixel_psf_image(e_, hlr, f_, mix, psf, shape=(ny, nx), center=c0 + c_, pixel_scale=pixel_scale)
            return mixture_image(
                e_, hlr, f_, mix, shape=(ny, nx), center=c0 + c_, psf=psf,
                pixel_scale=pixel_scale, quad_order=quad_order, compute_dtype=render_dtype,
            )
        if mixture is not None:
            return mixture_image(
                e_, s_, f_, mixture, shape=(ny, nx), center=c0 + c_, psf=psf_sigma,
                pixel_scale=pixel_scale, quad_order=quad_order, compute_dtype=render_dtype,
            )
        return gaussian_image(
            e_, s_, f_, shape=(ny, nx), center=c0 + c_, psf_sigma=psf_sigma,
            pixel_scale=pixel_scale, quad_order=quad_order, compute_dtype=render_dtype,
            positive_flux=False,  # a latent flux site may be sampled < 0; a fixed flux is checked by the model
        )

    return jnp.vectorize(one, signature="(2),(),(),(2)->(ny,nx)")(e, size, flux, centroid)


def pixel_noise(mean: jax.Array, noise_sigma: jax.Array, mask: jax.Array | None = None) -> Distribution:
    r"""Independent Gaussian pixel noise over the last two axes, with zero-weight pixels.

    $\hat I_p \sim \mathcal N(\mu_p, \sigma_p^2)$ for every pixel with $\sigma_p < \infty$
    (and ``mask`` true); a pixel with $\sigma_p = \infty$ (weight $w_p = 1/\sigma_p^2 = 0$) or
    ``mask`` false does not count: it is masked out of the log density,

    $$ \log p(\hat I\mid\mu) = -\sum_{p:\,w_p>0}\Big[\tfrac12 w_p(\hat I_p-\mu_p)^2
       + \log\big(\sqrt{2\pi}\,\sigma_p\big)\Big]. $$

    This is the observation of :func:`galaxy_model`; a model of one's own that writes
    ``numpyro.sample("image", pixel_noise(mean, noise_sigma), obs=image)`` takes masks and
    weight maps from :func:`~numpyro_shapes.fit.fit_map` (``mask=``, ``weight=``) the same way,
    and its fit, noise-bias correction and posterior use only the pixels that count.

    Args:
        mean: ``(..., ny, nx)`` model image.
        noise_sigma: per-pixel standard deviation broadcasting to ``mean`` (> 0; ``inf``: zero
            weight).
        mask: optional boolean map broadcasting to ``mean``, ``True`` where a pixel counts.

    Returns:
        ``Normal(mean, σ').mask(w > 0).to_event(2)`` with $\sigma' = \sigma$ where finite, else 1
        (a placeholder the mask removes: the log density stays finite and differentiable);
        ``Normal(mean, σ).to_event(2)`` when ``σ`` is concrete, finite everywhere and there is no
        ``mask``.
    """
    if mask is None and is_concrete(noise_sigma) and bool(np.all(np.isfinite(np.asarray(noise_sigma, dtype=float)))):
        sigma = jnp.asarray(noise_sigma, dtype=jnp.result_type(mean, float))
        return dist.Normal(mean, sigma).to_event(2)  # every pixel counts: no mask in the trace
    sigma = jnp.asarray(noise_sigma, dtype=jnp.result_type(mean, float))
    counts = jnp.isfinite(sigma)
    if mask is not None:
        counts = counts & jnp.asarray(mask, dtype=bool)
    base = dist.Normal(mean, jnp.where(jnp.isfinite(sigma), sigma, 1.0))
    shape = jnp.broadcast_shapes(jnp.shape(counts), base.batch_shape)
    return base.expand(shape).mask(jnp.broadcast_to(counts, shape)).to_event(2)


def _site_or_value(name: str, value: Any) -> jax.Array:
    """A latent site when ``value`` is a Distribution, else the fixed value."""
    if isinstance(value, Distribution):
        return numpyro.sample(name, value)
    return jnp.asarray(value)


def galaxy_model(
    image: jax.Array | None = None,
    *,
    noise_sigma: jax.Array,
    shape: Sequence[int] | None = None,
    prior: Distribution | None = None,
    free: str = "e",
    e_fixed: jax.Array = (0.0, 0.0),
    size: float | Distribution = 1.2,
    flux: float | Distribution | None = None,
    peak: float | None = None,
    centroid: jax.Array | Distribution | None = None,
    psf_sigma: float | None = None,
    psf: PSFMixture | PixelPSF | None = None,
    pixel_scale: float = 1.0,
    mask: jax.Array | None = None,
    quad_order: int | tuple[int, ...] | None = None,
    render_dtype: str | None = None,
    profile: str | Mixture = "gauss",
    sersic_n: float | None = None,
) -> None:
    r"""Elliptical galaxy (Gaussian by default, or a Gaussian-mixture profile) with Gaussian pixel noise, as a NumPyro model.

    ``image=None`` simulates (the ``image`` site is sampled); ``image=x`` conditions on ``x``.
    Works with ``numpyro.handlers`` (seed, trace, condition, substitute), ``Predictive``,
    ``MCMC`` and inside a ``numpyro.plate`` over galaxies (then ``image`` is ``(n, ny, nx)``).

    The observation site is ``image ~ pixel_noise(I^M(β), σ, mask)``, i.e.
    ``Normal(I^M(β), σ).mask(mask & (σ < inf)).to_event(2)``: the bias engine reads its mean,
    ``σ`` and mask from a trace.

    Args:
        image: observed stamp ``image[y, x]`` (or a batch inside a plate), or ``None``.
        noise_sigma: pixel noise standard deviation ``σ_n`` (> 0): a scalar, a ``(ny, nx)``
            map, or anything broadcasting to the image (batch) without enlarging it. ``inf``
            marks a pixel of zero weight ($w_p = 1/\sigma_p^2 = 0$), left out of the likelihood
            (:func:`pixel_noise`).
        shape: ``(ny, nx)`` when simulating (default: from ``image``, else from a
            ``noise_sigma`` map, else ``(10, 10)``).
        prior: prior on the free ellipticity. ``None`` is flat (so the mode is the MLE):
            :class:`~numpyro_shapes.distributions.UniformDisk` for ``free="e"``,
            ``Uniform(-1, 1)`` for one component. For the MAP use
            :class:`~numpyro_shapes.distributions.EllipticityPrior` (2-D) or
            :class:`~numpyro_shapes.distributions.EllipticityPrior1D` (1-D).
        free: ``"e"`` (both components, site ``e``) or ``"e1"``/``"e2"`` (site of that
            name; the other component is fixed to its value in ``e_fixed``).
        e_fixed: ``(e1, e2)`` used for the fixed component in the 1-D models.
        size: scale length $r$ (fixed value) or a Distribution (latent site ``size``).
        flux: total flux $S_T$ (fixed, held constant as $e$ varies, as in the paper's
            bias functions $b(e, r^2, S_T)$) or a Distribution (site ``flux``).
        peak: alternative to ``flux``: fixed peak surface brightness $I_0$, so that
            $S_T = \pi r^2\sqrt{1-|e|^2}\,I_0$ follows the model's $e$ and $r$. Give exactly
            one of ``flux`` and ``peak``.
        centroid: offset ``(dx, dy)`` from the stamp centre (fixed; default ``(0, 0)``) or
            a Distribution with event shape ``(2,)`` (site ``centroid``).
        psf_sigma: Gaussian PSF width, or ``None``.
        psf: a Gaussian-mixture PSF (:class:`~numpyro_shapes.profiles.PSFMixture`, e.g. from
            :func:`~numpyro_shapes.psf.fit_psf_image` or :func:`~numpyro_shapes.psf.moffat_psf`),
            instead of ``psf_sigma``: the galaxy of any ``profile`` is convolved with it and
            rendered by :func:`~numpyro_shapes.profiles.mixture_image` (``"gauss"`` as the
            paper's Gaussian of scale length ``size``, at its half-light radius). Its offsets
            shift the galaxy (a fitted star's centroid: :func:`~numpyro_shapes.psf.centred_psf`).
            Or a :class:`~numpyro_shapes.pixel_psf.PixelPSF` (:func:`~numpyro_shapes.pixel_psf.pixel_psf`
            of a star image, at the galaxy's pixel or a fraction of it): the galaxy is convolved
            with the star's pixels by FFT (:func:`~numpyro_shapes.pixel_psf.pixel_psf_image`),
            for PSFs a mixture cannot follow (an Airy's rings); ``quad_order`` is then unused.
        pixel_scale: pixel size (in the units of ``size`` and ``centroid``).
        mask: boolean map broadcasting to the image (batch), ``True`` where a pixel is used
            (default all). Per-galaxy masks of a batch are best given to
            :func:`~numpyro_shapes.fit.fit_map` (``mask=``), which folds them into
            ``noise_sigma`` (``inf`` where masked).
        quad_order: Gauss–Legendre nodes per pixel (static). Default: enough for every
            $|e| \le 0.95$ at the fixed ``size`` (see
            :func:`~numpyro_shapes.render.quad_order_for`); when ``size`` is latent, enough for
            every size through a ``psf`` mixture (each component's order from the PSF
            component's narrowest width, which the galaxy only widens), else
            :data:`~numpyro_shapes.render.DEFAULT_QUAD_ORDER`.
        render_dtype: floating type the renderer computes in (default: the parameters',
            float64). ``"float32"`` is a cheaper approximation (~1e-7 of the peak pixel) for
            the Gauss–Newton steps of a fit only:
            ``fit_map(..., method="fast", coarse_kwargs={"render_dtype": "float32"})``.
        profile: ``"gauss"`` (default: the paper's Gaussian, ``size`` is its $r$, rendered by
            :func:`~numpyro_shapes.render.gaussian_image` as always), ``"exp"``, ``"dev"``,
            ``"sersic"`` (with ``sersic_n``), or a :class:`~numpyro_shapes.profiles.Mixture`.
            For these ``size`` is the circularised half-light radius, the galaxy is
            ``galsim.Sersic(n, half_light_radius=size).shear(e1=, e2=)`` as a Gaussian mixture
            (:func:`~numpyro_shapes.profiles.mixture_image`; ``docs/realistic.md``), and ``peak``
            is the central surface brightness of the mixture.
        sersic_n: Sérsic index in ``[0.5, 6]``, for ``profile="sersic"`` only.

    Raises:
        ShapesValueError: bad ``free``, both/neither of ``flux``/``peak``, ``noise_sigma``
            not > 0, a NaN pixel, a fixed ``|e| >= 1``, ``size <= 0``, ``flux <= 0`` or ``peak <= 0``;
            both ``psf`` and ``psf_sigma``, or a ``psf`` that is not a ``PSFMixture`` or
            ``PixelPSF``.
        ShapesShapeError: image not 2-D/3-D, or ``noise_sigma``/``mask`` not broadcasting to
            the stamp.
    """
    if free not in FREE_CHOICES:
        raise ShapesValueError(f"free must be one of {FREE_CHOICES}, got {free!r}")
    if (flux is None) == (peak is None):
        raise ShapesValueError(
            "give exactly one of flux (total flux S_T, held fixed) and peak (peak surface "
            f"brightness I0, flux follows e); got flux={flux!r}, peak={peak!r}"
        )
    if psf is not None:
        if psf_sigma is not None:
            raise ShapesValueError(
                f"give psf (a PSFMixture or PixelPSF) or psf_sigma (a Gaussian PSF width), not both; got psf_sigma={psf_sigma!r}"
            )
        if isinstance(psf, PixelPSF):
            check_pixel_psf("psf", psf)
        else:
            _check_psf("psf", psf)
    shape = _stamp_shape(image, noise_sigma, shape)
    _validate(image, noise_sigma, shape, mask, e_fixed, size, flux, peak, psf_sigma, pixel_scale)
    mixture = _profile_mixture(profile, sersic_n)
    if quad_order is None:
        quad_order = _default_quad_order(size, psf_sigma, pixel_scale, mixture, psf)

    # --- ellipticity -------------------------------------------------------------------
    if free == "e":
        e_prior = UniformDisk() if prior is None else prior
        if e_prior.event_shape != (2,):
            raise ShapesValueError(
                f"prior for free='e' must have event_shape (2,) (e.g. EllipticityPrior), got {e_prior.event_shape}"
            )
        e = numpyro.sample("e", e_prior)
    else:
        e_prior = dist.Uniform(-1.0, 1.0) if prior is None else prior
        if e_prior.event_shape != ():
            raise ShapesValueError(
                f"prior for free={free!r} must be scalar (e.g. EllipticityPrior1D), got event_shape {e_prior.event_shape}"
            )
        ei = numpyro.sample(free, e_prior)
        ej = jnp.broadcast_to(jnp.asarray(e_fixed, dtype=jnp.result_type(ei, float))[1 if free == "e1" else 0], jnp.shape(ei))
        e = jnp.stack([ei, ej] if free == "e1" else [ej, ei], axis=-1)

    # --- nuisance parameters -----------------------------------------------------------
    r = _site_or_value("size", size)
    if peak is not None and mixture is not None:
        s_t = mixture_flux_from_peak(r, mixture, jnp.asarray(peak))
    elif peak is not None:
        s_t = flux_from_peak(e, r, jnp.asarray(peak))
    else:
        s_t = _site_or_value("flux", flux)
    xc = _site_or_value("centroid", (0.0, 0.0) if centroid is None else centroid)

    batch = jnp.broadcast_shapes(jnp.shape(e)[:-1], jnp.shape(r), jnp.shape(s_t), jnp.shape(xc)[:-1])
    mean = render_mean(
        jnp.broadcast_to(e, batch + (2,)),
        jnp.broadcast_to(r, batch),
        jnp.broadcast_to(s_t, batch),
        jnp.broadcast_to(xc, batch + (2,)),
        shape=shape, psf_sigma=psf_sigma, pixel_scale=pixel_scale, quad_order=quad_order,
        render_dtype=render_dtype, mixture=mixture, psf=psf,
    )

    # --- observation -------------------------------------------------------------------
    numpyro.sample("image", pixel_noise(mean, noise_sigma, mask), obs=image)


#: The cheaper model ``fit_map(method="fast")`` uses in its Gauss–Newton steps by default
#: (``coarse_kwargs="auto"``): 4 Gauss–Legendre nodes per pixel. The exact-Hessian steps and the
#: diagnosis render with the model as given, so the mode is the model's own (``docs/api/fit.md``).
galaxy_model.coarse_kwargs = {"quad_order": 4}

#: Model arguments of the fast path's global-mode screen (``fit_map(screen_gap=...)``): the
#: objective on a grid of ellipticities needs only its basins, not its value to rounding, and
#: 2 Gauss–Legendre nodes per pixel cost about half the 4 of ``coarse_kwargs``.
galaxy_model.screen_kwargs = {"quad_order": 2}


def _stamp_shape(image, noise_sigma, shape) -> tuple[int, int]:
    if image is not None:
        s = check_image("image", image)
        img_shape = tuple(s[-2:])
        if shape is not None and tuple(int(v) for v in shape) != img_shape:
            raise ShapesShapeError(f"shape {tuple(shape)} does not match image shape {img_shape}")
        return img_shape
    if shape is not None:
        ny, nx = (int(v) for v in shape)
        if ny < 1 or nx < 1:
            raise ShapesShapeError(f"shape must have ny, nx >= 1, got {tuple(shape)!r}")
        return ny, nx
    if jnp.ndim(noise_sigma) >= 2:
        return tuple(int(v) for v in jnp.shape(noise_sigma)[-2:])
    return (10, 10)


def _validate(image, noise_sigma, shape, mask, e_fixed, size, flux, peak, psf_sigma, pixel_scale):
    stamp = tuple(shape)
    check_noise_sigma("noise_sigma", noise_sigma)
    # With an image, noise_sigma and mask must broadcast *to* it without enlarging it: a stack
    # of (n, ny, nx) masks beside one stamp would otherwise sum the stamp's log density n times.
    target = stamp if image is None else tuple(jnp.shape(image))
    for name, arr in (("noise_sigma", noise_sigma), ("mask", mask)):
        if arr is None:
            continue
        try:
            ok = jnp.broadcast_shapes(jnp.shape(arr), target) == target or image is None
        except ValueError:
            ok = False
        if not ok:
            what = "the stamp" if image is None else "the image of shape"
            raise ShapesShapeError(
                f"{name} of shape {jnp.shape(arr)} does not broadcast to {what} {target}"
                + ("" if image is None else " (one value per pixel of this image; per-galaxy maps go with a batch of images)")
            )
    check_ellipticity("e_fixed", e_fixed)
    if not isinstance(size, Distribution):
        check_positive("size", size)
    if flux is not None and not isinstance(flux, Distribution):
        check_positive("flux", flux)
    if peak is not None:
        check_positive("peak", peak)
    check_positive("psf_sigma", psf_sigma, allow_none=True)
    check_positive("pixel_scale", pixel_scale)


def _profile_mixture(profile, sersic_n) -> Mixture | None:
    """``None`` for the paper's Gaussian (``profile="gauss"``), else the profile's mixture."""
    if isinstance(profile, Mixture):
        if sersic_n is not None:
            raise ShapesValueError(f"sersic_n applies to profile='sersic' only, got a Mixture and sersic_n={sersic_n!r}")
        return profile
    if isinstance(profile, str) and profile == "gauss" and sersic_n is None:
        return None
    if isinstance(profile, str) and profile != "sersic" and sersic_n is not None:
        raise ShapesValueError(f"sersic_n applies to profile='sersic' only, got profile={profile!r}, sersic_n={sersic_n!r}")
    if isinstance(profile, str) and profile == "sersic":
        check_sersic_n("sersic_n", sersic_n)
    return profile_mixture(profile, sersic_n)


def _psf_bounded_quad_orders(mixture, psf, pixel_scale) -> tuple[int, ...] | None:
    r"""Orders for every size and ellipticity of the galaxy, from the PSF mixture alone.

    Component $(k, j)$ of the convolved profile has covariance $C = G_k + P_j$ with $G_k$
    positive semi-definite, so $C \succeq \lambda_{\min}(P_j)\,I$; the quadrature's
    width measure (:func:`~numpyro_shapes.render.quad_order_for_cov`: the larger diagonal
    and the sweep $\sqrt{\det C\,C_{qq}}/|C_{xy}|$) of $\lambda I + G$ is at least
    $\sqrt\lambda$ for any $G \succeq 0$ (since $C_{xy}^2 = G_{xy}^2 \le G_{xx}G_{yy}$), so
    the order of the circle $\lambda_{\min}(P_j)\,I$ suffices for every galaxy: a latent
    size need not fall back to :data:`~numpyro_shapes.render.DEFAULT_QUAD_ORDER`. ``None``
    when the PSF or the mixture is not concrete.
    """
    if mixture is None:
        mixture = profile_mixture("gauss")
    if not is_concrete(mixture, psf.covariances):
        return None
    lam = np.linalg.eigvalsh(np.asarray(psf.covariances, float)).min(axis=-1)
    per_psf = [quad_order_for_cov(l * np.eye(2), pixel_scale=pixel_scale) for l in lam]
    return tuple(per_psf) * int(np.shape(mixture.amplitudes)[0])


def _default_quad_order(size, psf_sigma, pixel_scale, mixture=None, psf=None) -> int | tuple[int, ...]:
    """Nodes enough for every |e| <= 0.95 at a fixed, concrete size (per component for a
    mixture, or per galaxy x PSF component with a ``PSFMixture``); with a ``PSFMixture`` and
    a latent size, enough for every size (:func:`_psf_bounded_quad_orders`); else the default
    (also for a ``PixelPSF``, whose FFT render has no quadrature)."""
    if isinstance(psf, PixelPSF):
        return DEFAULT_QUAD_ORDER
    if psf is not None and (isinstance(size, Distribution) or not is_concrete(size)):
        bounded = _psf_bounded_quad_orders(mixture, psf, pixel_scale)
        return DEFAULT_QUAD_ORDER if bounded is None else bounded
    if isinstance(size, Distribution) or not is_concrete(size, psf_sigma, psf):
        return DEFAULT_QUAD_ORDER
    worst = np.array([[0.95, 0.0], [0.0, 0.95], [0.95 / np.sqrt(2.0), 0.95 / np.sqrt(2.0)]])
    sizes = np.broadcast_to(np.min(np.asarray(size, float)), (3,))
    if psf is not None:
        if mixture is None:  # the paper's Gaussian, rendered at its half-light radius
            mixture, sizes = profile_mixture("gauss"), sizes * np.sqrt(np.log(2.0)) * (1.0 - 0.95**2) ** 0.25
        if not is_concrete(mixture):
            return DEFAULT_QUAD_ORDER
        return mixture_quad_orders(worst, sizes, mixture, psf, pixel_scale=pixel_scale)
    if mixture is not None:
        if not is_concrete(mixture):
            return DEFAULT_QUAD_ORDER
        return mixture_quad_orders(worst, sizes, mixture, psf_sigma, pixel_scale=pixel_scale)
    return quad_order_for(worst, sizes, psf_sigma=psf_sigma, pixel_scale=pixel_scale)
