"""Full posteriors beside the MAP: NUTS and laplace-is on the same galaxies, and the checks.

    python examples/posterior_vs_map.py              # 4 galaxies at S/N 15 (tiny default)
    python examples/posterior_vs_map.py --n 32 --snr 10

Fits the MAP, samples each galaxy's posterior with NUTS (galaxies x chains in one vmap, started
from the Laplace approximation) and with Laplace importance sampling (PSIS-smoothed weights),
prints per-galaxy R-hat / ESS / Pareto k-hat and the consistency table: MAP vs the posterior's
mode, the Laplace covariance vs the posterior's, and the bias/MSE of MAP, corrected MAP and
posterior mean against the truth.
"""

from __future__ import annotations

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import numpyro_shapes as ns  # noqa: E402
from numpyro_shapes import posterior  # noqa: E402


def main(n: int = 4, snr: float = 15.0, seed: int = 0, num_samples: int = 300) -> dict:
    e = ns.sims.population(jax.random.PRNGKey(seed), n, 0.3)
    st = ns.sims.noisy_stamps(jax.random.PRNGKey(seed + 1), e, snr=snr)
    flux = float(ns.render.flux_from_peak(jnp.array([0.3, 0.0]), 1.2, 1.0))
    kw = dict(flux=flux, prior=ns.EllipticityPrior(0.3))
    fit = ns.fit_map(ns.galaxy_model, st.image, noise_sigma=st.noise_sigma, method="fast", **kw)
    nuts = posterior.sample(ns.galaxy_model, st.image, noise_sigma=st.noise_sigma, fit=fit, num_warmup=num_samples, num_samples=num_samples, num_chains=2, **kw)
    lis = posterior.sample(ns.galaxy_model, st.image, noise_sigma=st.noise_sigma, method="laplace-is", fit=fit, **kw)
    check = posterior.check_consistency(nuts, ns.galaxy_model, st.image, fit=fit, truth=np.asarray(e), **kw)
    print(nuts["diagnostics"][["r_hat", "ess_bulk", "mixed"]].to_dataframe().unstack().round(3))
    print(lis["diagnostics"][["pareto_k", "ess_is", "reliable"]].to_dataframe().round(3))
    print("truth:\n", np.asarray(e).round(4))
    print("MAP:\n", np.asarray(fit.params["e"]).round(4))
    print("posterior mean (NUTS):\n", posterior.posterior_mean(nuts).round(4))
    print("posterior mean (laplace-is):\n", posterior.posterior_mean(lis).round(4))
    print(check.table[["check", "value", "threshold", "passed"]].to_string(index=False))
    return dict(truth=np.asarray(e), fit=fit, nuts=nuts, laplace_is=lis, check=check)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=4)
    ap.add_argument("--snr", type=float, default=15.0)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    main(a.n, a.snr, a.seed)
