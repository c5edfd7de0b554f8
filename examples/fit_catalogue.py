"""Fit MAP and ML shapes for a small simulated catalogue and report per-galaxy status.

Run: python examples/fit_catalogue.py [n_galaxies]
"""

import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp

import numpyro_shapes as ns


def main(n: int = 16, snr: float = 20.0) -> dict:
    e_true = jnp.array([0.3, 0.0])
    flux = float(ns.render.flux_from_peak(e_true, 1.2))  # a number: a fixed model argument
    stamps = ns.sims.noisy_stamps(jax.random.PRNGKey(1), jnp.tile(e_true, (n, 1)), snr=snr)
    mle = ns.fit_map(ns.galaxy_model, stamps.image, noise_sigma=stamps.noise_sigma, flux=flux)
    map_ = ns.fit_map(
        ns.galaxy_model, stamps.image, noise_sigma=stamps.noise_sigma, flux=flux,
        prior=ns.EllipticityPrior(0.3), n_starts=1,
    )
    for name, res in (("MLE", mle), ("MAP", map_)):
        ok = res.converged
        e = res.params["e"][ok]
        print(f"{name}: {res.status_counts()}  mean e over converged = {jnp.mean(e, 0)}  (truth {e_true})")
    return {"mle": mle, "map": map_, "truth": e_true}


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 16)
