"""First-order noise-bias correction of MAP shapes (the paper's post-processing transform).

Run: python examples/bias_correction.py [n_galaxies]
"""

import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp

import numpyro_shapes as ns


def main(n: int = 8, snr: float = 20.0) -> dict:
    e_true = jnp.array([0.3, 0.0])
    flux = ns.render.flux_from_peak(e_true, 1.2)
    stamps = ns.sims.noisy_stamps(jax.random.PRNGKey(2), jnp.tile(e_true, (n, 1)), snr=snr)
    fit = ns.fit_map(ns.galaxy_model, stamps.image, noise_sigma=stamps.noise_sigma, flux=flux,
                     prior=ns.EllipticityPrior(0.3), n_starts=1)
    cor = ns.correct(fit)
    # the bias predicted at the truth, for comparison
    at_truth = ns.noise_bias(ns.galaxy_model, {"e": e_true}, noise_sigma=stamps.noise_sigma, flux=flux,
                             prior=ns.EllipticityPrior(0.3))
    print(f"predicted first-order MAP bias at the truth: noise {at_truth.first_order}, prior {at_truth.prior}")
    print(f"mean raw MAP  {jnp.nanmean(cor.raw, 0)}")
    print(f"mean corrected {jnp.nanmean(cor.estimate, 0)}  ({int(cor.valid.sum())}/{n} valid)")
    return {"fit": fit, "corrected": cor, "at_truth": at_truth}


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 8)
