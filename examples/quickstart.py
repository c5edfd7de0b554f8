"""Quickstart: render a galaxy, simulate a noisy stamp, evaluate the model's log density.

Run: python examples/quickstart.py
"""

import jax

jax.config.update("jax_enable_x64", True)  # derivative-based results need float64

import jax.numpy as jnp
from numpyro.infer.util import log_density

import numpyro_shapes as ns


def main() -> dict:
    e_true = jnp.array([0.3, 0.0])
    flux = ns.render.flux_from_peak(e_true, 1.2, 1.0)  # the paper's I0 = 1 rule
    clean = ns.render.gaussian_image(e_true, 1.2, flux, shape=(10, 10))
    stamp = ns.sims.noisy_stamps(jax.random.PRNGKey(0), e_true, snr=20.0)
    kw = dict(image=stamp.image[0], noise_sigma=stamp.noise_sigma, flux=flux, prior=ns.EllipticityPrior(0.3))
    ld_true, _ = log_density(ns.galaxy_model, (), kw, {"e": e_true})
    ld_round, _ = log_density(ns.galaxy_model, (), kw, {"e": jnp.zeros(2)})
    print(f"peak pixel {float(clean.max()):.4f}, total flux {float(clean.sum()):.4f} (S_T = {float(flux):.4f})")
    print(f"noise sigma at S/N 20: {float(stamp.noise_sigma):.4f}")
    print(f"log posterior at the truth {float(ld_true):.3f}, at e = 0: {float(ld_round):.3f}")
    return {"clean": clean, "image": stamp.image[0], "log_density_true": ld_true, "log_density_round": ld_round}


if __name__ == "__main__":
    main()
