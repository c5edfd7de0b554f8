"""Throughput of ``posterior.sample``: NUTS and laplace-is on the paper's stamps.

Prints galaxies/s and ESS/s per galaxy for NUTS (4 chains x 500 draws after 500 warmup, galaxies
x chains in one vmap) and for laplace-is, after compilation; NUTS's time against the cost of its
gradient evaluations (each transition's ``n_steps`` gradients, one vmapped gradient of the
model timed separately): lockstep (the chunk waits for its longest trajectory) and per-lane;
and the same galaxies through ``numpyro.infer.MCMC(NUTS, chain_method="vectorized")`` one
galaxy at a time (the alternative the batched sampler was chosen against).

    python benchmarks/bench_posterior.py                       # defaults below
    python benchmarks/bench_posterior.py --n-nuts 64 --n-is 100,1000 --mcmc-loop 4
"""

from __future__ import annotations

import argparse
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import numpyro  # noqa: E402
from numpyro.infer import MCMC, NUTS  # noqa: E402

import numpyro_shapes as ns  # noqa: E402
from numpyro_shapes import posterior as P  # noqa: E402


def stamps(n, snr, seed=0):
    e = ns.sims.population(jax.random.PRNGKey(seed), n, 0.3)
    st = ns.sims.noisy_stamps(jax.random.PRNGKey(seed + 1), e, snr=snr)
    return st.image, st.noise_sigma


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--snr", type=float, default=20.0)
    ap.add_argument("--n-nuts", type=int, default=128)
    ap.add_argument("--n-is", default="100,1000,10000")
    ap.add_argument("--num-draws", type=int, default=256)
    ap.add_argument("--mcmc-loop", type=int, default=4, help="galaxies through numpyro MCMC one at a time")
    ap.add_argument("--warmup", type=int, default=500)
    ap.add_argument("--samples", type=int, default=500)
    ap.add_argument("--chains", type=int, default=4)
    a = ap.parse_args(argv)
    print(f"machine: {platform.machine()}, {jax.device_count()} x {jax.devices()[0].platform}, jax {jax.__version__}, numpyro {numpyro.__version__}")
    flux = float(ns.render.flux_from_peak(jnp.array([0.3, 0.0]), 1.2, 1.0))
    kw = dict(flux=flux, prior=ns.EllipticityPrior(0.3))
    nuts_kw = dict(num_warmup=a.warmup, num_samples=a.samples, num_chains=a.chains)

    # ---- laplace-is ------------------------------------------------------------------------
    for n in [int(x) for x in a.n_is.split(",") if x]:
        img, sig = stamps(n, a.snr, seed=n)
        ns.fit_map(ns.galaxy_model, img, noise_sigma=sig, method="fast", **kw)  # compile the fit's chunk lengths
        P.sample(ns.galaxy_model, img[:32], noise_sigma=sig, method="laplace-is", num_draws=a.num_draws, **kw)  # compile
        t0 = time.perf_counter()
        fit = ns.fit_map(ns.galaxy_model, img, noise_sigma=sig, method="fast", **kw)
        t1 = time.perf_counter()
        idata = P.sample(ns.galaxy_model, img, noise_sigma=sig, method="laplace-is", fit=fit, num_draws=a.num_draws, **kw)
        t2 = time.perf_counter()
        dg = idata["diagnostics"]
        ess = float(np.mean(dg["ess_is"].values))
        print(
            f"laplace-is n={n:6d} draws={a.num_draws}: sample {n / (t2 - t1):8.1f} gal/s, fit+sample {n / (t2 - t0):8.1f} gal/s, "
            f"mean ESS {ess:6.1f} ({ess * n / (t2 - t1):9.0f} ESS/s), k-hat > 0.7: {int((~dg['reliable'].values).sum())}/{n}"
        )

    # ---- NUTS, batched -----------------------------------------------------------------------
    n = a.n_nuts
    img, sig = stamps(n, a.snr, seed=7)
    fit = ns.fit_map(ns.galaxy_model, img, noise_sigma=sig, method="fast", **kw)
    small = ns.fit_map(ns.galaxy_model, img[:1], noise_sigma=sig, method="fast", **kw)
    t0 = time.perf_counter()
    P.sample(ns.galaxy_model, img[:1], noise_sigma=sig, fit=small, **nuts_kw, **kw)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    idata = P.sample(ns.galaxy_model, img, noise_sigma=sig, fit=fit, **nuts_kw, **kw)
    dt = time.perf_counter() - t0
    dg = idata["diagnostics"]
    ess = np.min(dg["ess_bulk"].values, -1)
    print(
        f"NUTS n={n} ({a.chains} chains x {a.samples} draws, {a.warmup} warmup): {n / dt:.2f} gal/s, "
        f"ESS/s per galaxy {np.mean(ess) / (dt / n):.0f} (mean min-ESS {np.mean(ess):.0f}), compile {compile_s:.0f} s, "
        f"not mixed {int((~dg['mixed'].values).sum())}/{n}"
    )
    # gradient cost of one vmapped chunk (32 galaxies x chains), the mode NUTS uses
    flat = P._flat_model(ns.galaxy_model, kw, img[0], fit.noise_sigma[0])
    gen = P._potential_gen(ns.galaxy_model, kw, flat)
    lanes = 32 * a.chains
    u = jnp.repeat(jax.vmap(lambda t: P._unconstrain(flat, t))(fit.flat[:32]), a.chains, 0)
    im = jnp.repeat(img[:32], a.chains, 0)
    sg = jnp.repeat(fit.noise_sigma[:32], a.chains, 0)
    fwd = fit.flat.shape[1] <= 3

    def vg(uu, ii, ss):
        f = gen(ii, ss)
        return (f(uu), jax.jacfwd(f)(uu)) if fwd else jax.value_and_grad(f)(uu)

    g = jax.jit(jax.vmap(vg))
    jax.block_until_ready(g(u, im, sg))
    t0 = time.perf_counter()
    for _ in range(20):
        jax.block_until_ready(g(u, im, sg))
    t_grad = (time.perf_counter() - t0) / 20
    steps = np.concatenate([idata["warmup_sample_stats"]["n_steps"].values, idata["sample_stats"]["n_steps"].values], 1)  # chain, draw, galaxy
    n_chunks = int(np.ceil(n / 32))
    lock = sum(np.max(steps[:, :, c * 32 : (c + 1) * 32], axis=(0, 2)).sum() for c in range(n_chunks))
    ideal_lock = lock * t_grad / 2  # two chunks run at once on two threads
    ideal_lane = steps.sum() * (t_grad / lanes) / 2
    print(
        f"  one vmapped gradient over {lanes} lanes: {t_grad * 1e3:.2f} ms ({'forward' if fwd else 'reverse'} mode); "
        f"mean n_steps {steps.mean():.2f}, lockstep n_steps {lock / (n_chunks * steps.shape[1]):.2f}"
    )
    print(f"  time / (lockstep gradient evaluations x cost) = {dt / ideal_lock:.2f};  time / (per-lane gradient evaluations x cost) = {dt / ideal_lane:.2f}")

    # ---- numpyro MCMC, one galaxy at a time ---------------------------------------------------
    if a.mcmc_loop:
        mc = MCMC(NUTS(ns.galaxy_model), num_warmup=a.warmup, num_samples=a.samples, num_chains=a.chains, chain_method="vectorized", progress_bar=False, jit_model_args=True)
        mc.run(jax.random.PRNGKey(0), image=img[0], noise_sigma=sig, **kw)  # compile
        t0 = time.perf_counter()
        for i in range(a.mcmc_loop):
            # a second vectorized run on the same MCMC object fails in numpyro 0.22 unless its
            # last state is cleared (the next run then starts from fresh initial values)
            mc._last_state, mc._warmup_state = None, None
            mc.run(jax.random.PRNGKey(i), image=img[i], noise_sigma=sig, **kw)
            jax.block_until_ready(mc.get_samples()["e"])
        dt2 = time.perf_counter() - t0
        print(f"numpyro MCMC(NUTS, chain_method='vectorized') one galaxy at a time: {a.mcmc_loop / dt2:.2f} gal/s  (batched sampler: {n / dt:.2f} gal/s, ratio {n / dt / (a.mcmc_loop / dt2):.1f}x)")


if __name__ == "__main__":
    main()
