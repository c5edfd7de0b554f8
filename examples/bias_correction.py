"""Noise-bias correction of MAP shapes (the paper's post-processing transform), first and second order
(1-D as in the paper, and 2-D with the multivariate second order), and the fast fit with its
first-order correction in one pass (``bias.fit_and_correct``).

Run: python examples/bias_correction.py [n_galaxies]
"""

import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp

import numpyro_shapes as ns


def main(n: int = 8, snr: float = 20.0) -> dict:
    e_true = jnp.array([0.3, 0.0])
    flux = float(ns.render.flux_from_peak(e_true, 1.2))  # a number: a fixed model argument
    stamps = ns.sims.noisy_stamps(jax.random.PRNGKey(2), jnp.tile(e_true, (n, 1)), snr=snr)

    # 2-D MAP, first-order correction: e_hat - b1(e_hat) - F^-1 grad L_p(e_hat)
    fit = ns.fit_map(ns.galaxy_model, stamps.image, noise_sigma=stamps.noise_sigma, flux=flux,
                     prior=ns.EllipticityPrior(0.3), method="fast")
    cor = ns.correct(fit)
    # the bias predicted at the truth, for comparison
    at_truth = ns.noise_bias(ns.galaxy_model, {"e": e_true}, noise_sigma=stamps.noise_sigma, flux=flux,
                             prior=ns.EllipticityPrior(0.3))
    print(f"predicted first-order MAP bias at the truth: noise {at_truth.first_order}, prior {at_truth.prior}")
    print(f"truth          {e_true}")
    print(f"mean raw MAP   {jnp.nanmean(cor.raw, 0)}")
    print(f"mean corrected {jnp.nanmean(cor.estimate, 0)}  ({int(cor.valid.sum())}/{n} valid)")

    # 1-D e1 MAP (the paper's sections 3-4), second-order transform:
    # e_hat - b1 - b2 + b1[b1], every term with its prior part, all at e_hat
    one_d = dict(noise_sigma=stamps.noise_sigma, flux=flux, free="e1", prior=ns.EllipticityPrior1D(0.3))
    fit_1d = ns.fit_map(ns.galaxy_model, stamps.image, method="fast", **one_d)
    cor2 = ns.bias.correct(fit_1d, order=2)
    second = ns.bias.second_order_bias(ns.galaxy_model, {"e1": e_true[0]}, **one_d)
    conv = ns.bias.nu_min(second, ns.sims.snr_for_noise_sigma(stamps.noise_sigma))
    print(f"1-D e1 MAP at S/N {snr:g}: b1 {float(second.first_total):.3e}, b2 {float(second.second_total):.3e}, "
          f"b1[b1] {float(second.bias_on_bias_total):.3e} (at the truth)")
    print(f"  nu_min = {float(conv.equal):.1f} (second order = first order), {float(conv.ten_percent):.1f} (10%)")
    print(f"  truth {float(e_true[0]):.4f}, mean raw {float(jnp.nanmean(cor2.raw)):.4f}, "
          f"second-order corrected {float(jnp.nanmean(cor2.estimate)):.4f}")

    # beyond the paper: the same transform with both components free (multivariate second order)
    cor2_2d = ns.correct(fit, order=2)
    mv = ns.bias.multivariate_second_order(ns.galaxy_model, {"e": e_true}, noise_sigma=stamps.noise_sigma, flux=flux,
                                           prior=ns.EllipticityPrior(0.3))
    print(f"2-D MAP at the truth: b1 {mv.first_total}, b2 {mv.second_total}, b1[b1] {mv.bias_on_bias_total}")
    print(f"  mean second-order corrected {jnp.nanmean(cor2_2d.estimate, 0)}")
    # for a large catalogue: the fast fit and the first-order transform in one pass (the terms
    # come from the derivatives the fit's diagnosis already computed at the mode)
    fast_fit, fast_cor = ns.bias.fit_and_correct(ns.galaxy_model, stamps.image, noise_sigma=stamps.noise_sigma, flux=flux,
                                                 prior=ns.EllipticityPrior(0.3), method="fast")
    print(f"fast fit + correction in one pass: mean corrected {jnp.nanmean(fast_cor.estimate, 0)}")
    return {"fit": fit, "corrected": cor, "at_truth": at_truth, "corrected_order2": cor2, "second_at_truth": second,
            "nu_min": conv, "corrected_order2_2d": cor2_2d, "multivariate_at_truth": mv,
            "fast_fit": fast_fit, "fast_corrected": fast_cor}


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 8)
