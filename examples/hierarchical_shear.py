"""Hierarchical shear: per-galaxy posteriors (stage 1) reweighted into the posterior of g (stage 2).

The paper's stamps (10x10, r = 1.2, peak I0 = 1) of galaxies whose intrinsic ellipticities are
drawn from EllipticityPrior(0.3), lensed by a constant shear g and observed at S/N --snr:

1. stage 1: draws of each galaxy's lensed e under an interim prior, EllipticityPrior(0.3), with
   ``posterior.sample(method="laplace-is")`` on the generative model (size and peak brightness
   fixed, so the flux follows e);
2. stage 2: ``hierarchical.shear_posterior`` reweights the draws by p(e | g) / interim(e) and
   samples g with NUTS; ``hierarchical.shear_laplace`` gives the Newton mode and covariance, and
   ``hierarchical.shear_moments`` the posterior mean and covariance by quadrature (no sampler noise).

    python examples/hierarchical_shear.py                 # 32 galaxies, S/N 20, g = (0.05, -0.03)
    python examples/hierarchical_shear.py --n 2048 --snr 10
"""

from __future__ import annotations

import argparse
import warnings

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np

from numpyro_shapes import hierarchical, posterior, shear, sims
from numpyro_shapes.distributions import EllipticityPrior
from numpyro_shapes.models import galaxy_model


def main(n: int = 32, snr: float = 20.0, g=(0.05, -0.03), draws: int = 128, seed: int = 0) -> dict:
    """Simulate, sample per galaxy, infer g. Returns the truth, the NUTS posterior, the Laplace summary and the
    quadrature moments."""
    k_shape, k_noise, k_post, k_nuts = jax.random.split(jax.random.PRNGKey(seed), 4)
    g = jnp.asarray(g, dtype=float)
    e_true = shear.lens(sims.population(k_shape, n, 0.3), g)
    stamps = sims.noisy_stamps(k_noise, e_true, snr=snr)  # peak I0 = 1: the flux follows e
    interim = EllipticityPrior(0.3)
    idata = posterior.sample(galaxy_model, stamps.image, noise_sigma=stamps.noise_sigma, method="laplace-is",
                             num_draws=draws, key=k_post, peak=1.0, prior=interim, batch_size=32, fit_kwargs={"batch_size": 32})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", hierarchical.ReweightingWarning)  # reported below instead
        post = hierarchical.shear_posterior(idata, interim, sigma_e=0.3, key=k_nuts)
        lap = hierarchical.shear_laplace(idata, interim, sigma_e=0.3)
        moments = hierarchical.shear_moments(idata, interim, sigma_e=0.3)
    lo68, hi68 = post.interval(0.68).T
    print(f"{n} galaxies at S/N {snr:g}, true g = {np.asarray(g)}")
    print(f"posterior mean g = {post.mean} ± {post.stderr} (68%: [{lo68[0]:.4f}, {hi68[0]:.4f}], [{lo68[1]:.4f}, {hi68[1]:.4f}])")
    print(f"Newton mode      = {lap.mode} ± {lap.stderr}; interim Monte Carlo error {post.interim_stderr}")
    print(f"quadrature mean  = {moments.mean} ± {moments.stderr} (NUTS - quadrature: {post.mean - moments.mean}, "
          f"chains' error {post.mcmc_stderr})")
    print(f"reweighting ESS per galaxy: median {np.median(post.ess):.0f} of {draws}, min {post.ess.min():.1f}; R-hat {post.r_hat}")
    return {"g": np.asarray(g), "posterior": post, "laplace": lap, "moments": moments, "idata": idata}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--snr", type=float, default=20.0)
    ap.add_argument("--draws", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    main(n=a.n, snr=a.snr, draws=a.draws, seed=a.seed)
