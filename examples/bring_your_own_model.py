"""Bring your own model: a galaxy written by the user, with a sky background and a prior on its
size, fitted, noise-bias corrected and sampled by the package's own machinery.

The model is plain NumPyro. What the package needs from it:

* keywords ``image`` (the data, ``None`` to simulate) and ``noise_sigma``, and the observed site
  ``"image"``;
* the observation written with :func:`numpyro_shapes.models.pixel_noise`, so masks and weight
  maps (``fit_map(mask=..., weight=...)``: ``noise_sigma = inf`` on the pixels that do not count)
  leave those pixels out of the fit, the bias terms and the posterior;
* a latent site ``e`` (or ``e1``/``e2``) for the ellipticity, which gets the fitter's
  ellipticity starts, its boundary checks and the global-mode screen.

Everything else (other latent sites, their priors, fixed arguments passed through
``model_kwargs=``) is the user's. Run: python examples/bring_your_own_model.py
"""

import jax

jax.config.update("jax_enable_x64", True)  # derivative-based results need float64

import math

import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from numpyro import handlers

import numpyro_shapes as ns
from numpyro_shapes import posterior
from numpyro_shapes.models import pixel_noise
from numpyro_shapes.render import gaussian_image


def galaxy_on_sky(image=None, *, noise_sigma, shape=(12, 12), flux=30.0, psf_sigma=0.8):
    """An elliptical Gaussian galaxy (scale length ``size``, a LogNormal prior around 1.2 px) on
    a flat sky background ``sky``, behind a Gaussian PSF, with the paper's ellipticity prior."""
    e = numpyro.sample("e", ns.EllipticityPrior(0.3))
    size = numpyro.sample("size", dist.LogNormal(math.log(1.2), 0.2))
    sky = numpyro.sample("sky", dist.Normal(0.0, 1.0))
    mean = gaussian_image(e, size, flux, shape=shape, psf_sigma=psf_sigma) + sky
    numpyro.sample("image", pixel_noise(mean, noise_sigma), obs=image)


def main(n: int = 8, noise_sigma: float = 0.1, n_posterior: int = 1, seed: int = 0) -> dict:
    """Simulate ``n`` galaxies from the model, mask a bad column in each, fit (MAP), correct to
    first order and sample the first ``n_posterior`` posteriors (Laplace + importance sampling).

    Returns a dict with the truth, the fit, the corrected estimates and the posterior result.
    """
    key = jax.random.PRNGKey(seed)
    # simulate from the model itself: the truth is the trace's latent values
    sims = []
    for k in jax.random.split(key, n):
        tr = handlers.trace(handlers.seed(galaxy_on_sky, k)).get_trace(noise_sigma=noise_sigma)
        sims.append({s: tr[s]["value"] for s in ("e", "size", "sky", "image")})
    truth = {s: jnp.stack([t[s] for t in sims]) for s in ("e", "size", "sky")}
    images = np.array(jnp.stack([t["image"] for t in sims]))
    # a bad column per stamp (a different one for each galaxy), marked in a per-galaxy mask
    mask = np.ones(images.shape, bool)
    for i in range(n):
        col = i % images.shape[2]
        mask[i, :, col] = False
        images[i, :, col] = np.nan  # its values do not matter
    fit = ns.fit_map(galaxy_on_sky, images, noise_sigma=noise_sigma, mask=mask, method="fast")
    cor = ns.correct(fit, order=1)  # the noise-bias and prior terms of this model, at each mode
    names = fit.spec.flat_names
    i_e = [names.index("e[0]"), names.index("e[1]")]
    print("galaxy  e true            e MAP             e corrected       size true/fit   sky true/fit   S/N   status")
    for i in range(n):
        et, em, ec = np.asarray(truth["e"][i]), np.asarray(fit.params["e"][i]), np.asarray(cor.estimate[i])[i_e]
        print(f"{i:6d}  ({et[0]:+.3f}, {et[1]:+.3f})  ({em[0]:+.3f}, {em[1]:+.3f})  ({ec[0]:+.3f}, {ec[1]:+.3f})"
              f"  {float(truth['size'][i]):.2f}/{float(fit.params['size'][i]):.2f}"
              f"      {float(truth['sky'][i]):+.2f}/{float(fit.params['sky'][i]):+.2f}"
              f"   {float(fit.s2n[i]):4.1f}  {fit.status_names()[i]}")
    post = None
    if n_posterior:
        m = n_posterior
        post = posterior.sample(galaxy_on_sky, images[:m], noise_sigma=np.asarray(fit.noise_sigma[:m]), method="laplace-is",
                                num_draws=256, key=jax.random.PRNGKey(seed + 1))
        draws = np.asarray(post["posterior"]["e"])[..., 0, :].reshape(-1, 2)  # galaxy 0, (chain x draw, 2)
        lw = np.asarray(post["sample_stats"]["log_weight"])[..., 0].reshape(-1)  # importance weights
        w = np.exp(lw - lw.max())
        mean = (w[:, None] * draws).sum(0) / w.sum()
        print(f"galaxy 0: posterior mean e = ({mean[0]:+.3f}, {mean[1]:+.3f}), MAP e = "
              f"({float(fit.params['e'][0, 0]):+.3f}, {float(fit.params['e'][0, 1]):+.3f}), "
              f"truth ({float(truth['e'][0, 0]):+.3f}, {float(truth['e'][0, 1]):+.3f})")
    return {"truth": truth, "fit": fit, "corrected": cor, "posterior": post, "mask": mask}


if __name__ == "__main__":
    main()
