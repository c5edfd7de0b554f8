"""Figures and tables of docs/posterior.md ("Posterior vs MAP").

    python benchmarks/posterior_figures.py --out docs/posterior [--n-pop 2000] [--n-sbc 128]

Writes ``corner.png`` (NUTS posteriors of three galaxies with the MAP, the first-order corrected
MAP, the posterior mean and the truth), ``sbc.png`` (rank histograms: NUTS on the 2-D e model,
laplace-is on the 6-parameter model), ``khat.png`` (Pareto k-hat of laplace-is vs S/N) and
``estimators.md`` (bias and MSE of MAP, corrected MAP and posterior mean vs S/N, with standard
errors, galaxies drawn from the prior), and prints what it writes.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpyro.distributions as dist  # noqa: E402

import numpyro_shapes as ns  # noqa: E402
from numpyro_shapes import posterior as P  # noqa: E402

FLUX = float(ns.render.flux_from_peak(jnp.array([0.3, 0.0]), 1.2, 1.0))
KW = dict(flux=FLUX, prior=ns.EllipticityPrior(0.3))


def corner(out: pathlib.Path):
    e = np.array([[0.3, 0.0], [0.55, 0.35], [0.05, -0.1]])
    st = ns.sims.noisy_stamps(jax.random.PRNGKey(5), e, snr=10.0)
    fit = ns.fit_map(ns.galaxy_model, st.image, noise_sigma=st.noise_sigma, method="fast", **KW)
    cor = ns.correct(fit, order=1)
    idata = P.sample(ns.galaxy_model, st.image, noise_sigma=st.noise_sigma, fit=fit, key=jax.random.PRNGKey(1), **KW)
    t, lw, _ = P.draws(idata)
    mean = P.posterior_mean(idata)
    fig = plt.figure(figsize=(13, 4.6))
    outer = fig.add_gridspec(1, 3, wspace=0.3)
    marks = [("truth", e, "k*", 12), ("MAP", np.asarray(fit.flat), "o", 7), ("corrected MAP", np.asarray(cor.estimate), "s", 7), ("posterior mean", mean, "^", 7)]
    colors = {"truth": "k", "MAP": "C0", "corrected MAP": "C1", "posterior mean": "C2"}
    for g in range(3):
        inner = outer[g].subgridspec(2, 2, width_ratios=(4, 1), height_ratios=(1, 4), hspace=0.05, wspace=0.05)
        ax = fig.add_subplot(inner[1, 0])
        top = fig.add_subplot(inner[0, 0], sharex=ax)
        right = fig.add_subplot(inner[1, 1], sharey=ax)
        ax.hexbin(t[g, :, 0], t[g, :, 1], gridsize=35, cmap="Greys", mincnt=1)
        top.hist(t[g, :, 0], bins=40, color="0.6")
        right.hist(t[g, :, 1], bins=40, color="0.6", orientation="horizontal")
        for label, val, style, ms in marks:
            ax.plot(*val[g], style, color=colors[label], ms=ms, label=label)
            top.axvline(val[g][0], color=colors[label], lw=1)
            right.axhline(val[g][1], color=colors[label], lw=1)
        top.axis("off")
        right.axis("off")
        ax.set_xlabel("e1")
        ax.set_ylabel("e2")
        top.set_title(f"galaxy {g}, S/N 10: max R-hat {float(idata['diagnostics']['r_hat'].values[g].max()):.3f}", fontsize=9)
        if g == 0:
            ax.legend(fontsize=7, loc="lower left")
    fig.savefig(out / "corner.png", dpi=110)
    plt.close(fig)


def sbc_figure(out: pathlib.Path, n: int):
    sig = float(ns.sims.noise_sigma_for_snr(20.0))
    t0 = time.perf_counter()
    r2 = P.sbc(ns.galaxy_model, jax.random.PRNGKey(42), n_stamps=n, noise_sigma=sig, method="nuts", n_rank_draws=49, num_warmup=200, num_samples=250, num_chains=2, **KW)
    t1 = time.perf_counter()
    r6 = P.sbc(
        ns.galaxy_model, jax.random.PRNGKey(7), n_stamps=2 * n, noise_sigma=sig, method="laplace-is", n_rank_draws=49, num_draws=1000,
        prior=ns.EllipticityPrior(0.3), size=dist.LogNormal(math.log(1.2), 0.1), flux=dist.LogNormal(math.log(FLUX), 0.1),
        centroid=dist.Normal(0.0, 0.3).expand([2]).to_event(1),
    )
    t2 = time.perf_counter()
    fig, axes = plt.subplots(2, 6, figsize=(15, 5))
    for row, (res, label) in enumerate(((r2, "NUTS, 2-D e"), (r6, "laplace-is, 6 free"))):
        for j in range(6):
            ax = axes[row, j]
            if j >= len(res.names):
                ax.axis("off")
                continue
            ax.hist(res.ranks[:, j], bins=10, range=(0, res.n_rank_draws + 1), color="C0" if row == 0 else "C1")
            ax.axhline(len(res.ranks) / 10, color="k", lw=1)
            ax.set_title(f"{label}\n{res.names[j]}: p = {res.p_value[j]:.2f}", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "sbc.png", dpi=110)
    plt.close(fig)
    lines = [f"| {lab} | {len(r.ranks)} | {', '.join(f'{nm}: {p:.2f}' for nm, p in zip(r.names, r.p_value))} | {dt:.0f} s |" for lab, r, dt in (("NUTS, 2-D e", r2, t1 - t0), ("laplace-is, 6 free", r6, t2 - t1))]
    return ["| SBC | stamps | chi-square p-value per parameter | time |", "| --- | --- | --- | --- |"] + lines


def population(out: pathlib.Path, n: int, snrs=(10.0, 15.0, 20.0, 40.0)):
    rows = ["| S/N | estimator | bias e1 | bias e2 | MSE e1 | MSE e2 | galaxies |", "| --- | --- | --- | --- | --- | --- | --- |"]
    khats = {}
    for snr in snrs:
        e = ns.sims.population(jax.random.PRNGKey(int(snr)), n, 0.3)
        st = ns.sims.noisy_stamps(jax.random.PRNGKey(int(snr) + 100), e, snr=snr)
        fit = ns.fit_map(ns.galaxy_model, st.image, noise_sigma=st.noise_sigma, method="fast", **KW)
        idata = P.sample(ns.galaxy_model, st.image, noise_sigma=st.noise_sigma, method="laplace-is", fit=fit, num_draws=1000, **KW)
        khats[snr] = idata["diagnostics"]["pareto_k"].values
        c = P.check_consistency(idata, ns.galaxy_model, st.image, fit=fit, truth=np.asarray(e), **KW)
        tab = c.table.set_index("check")
        m = int(np.sum(np.asarray(fit.status) == 0) - np.sum((np.asarray(fit.status) == 0) & ~idata["diagnostics"]["reliable"].values))
        for est in ("map", "corrected_map", "posterior_mean"):
            def f(kind, p):
                r = tab.loc[f"{kind}[{p}] {est}"]
                return f"{r['value']:+.4f} ± {r['threshold']:.4f}" if kind == "bias" else f"{r['value']:.5f} ± {r['threshold']:.5f}"

            rows.append(f"| {snr:g} | {est} | {f('bias', 'e[0]')} | {f('bias', 'e[1]')} | {f('mse', 'e[0]')} | {f('mse', 'e[1]')} | {m} |")
        for p in ("e[0]", "e[1]"):
            r = tab.loc[f"smallest_mse[{p}]"]
            rows.append(f"| {snr:g} | MSE(corrected) − MSE(mean), {p} | | | {r['value']:+.5f} ± {r['threshold']:.5f} | | {r['detail'].split(';')[0]} smallest |")
        print(f"S/N {snr}: done", flush=True)
    fig, ax = plt.subplots(figsize=(6, 4))
    for snr, k in khats.items():
        ax.hist(k, bins=40, range=(-0.6, 1.2), histtype="step", label=f"S/N {snr:g}: {np.mean(k > 0.7) * 100:.1f}% > 0.7")
    ax.axvline(0.7, color="k", ls="--")
    ax.set_xlabel("Pareto k-hat (laplace-is, 1000 draws)")
    ax.set_ylabel("galaxies")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "khat.png", dpi=110)
    plt.close(fig)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="docs/posterior")
    ap.add_argument("--n-pop", type=int, default=2000)
    ap.add_argument("--n-sbc", type=int, default=128)
    ap.add_argument("--only-corner", action="store_true")
    a = ap.parse_args(argv)
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    corner(out)
    print("corner done", flush=True)
    if a.only_corner:
        return
    sbc_rows = sbc_figure(out, a.n_sbc)
    print("\n".join(sbc_rows), flush=True)
    pop_rows = population(out, a.n_pop)
    text = "\n".join(pop_rows) + "\n\n" + "\n".join(sbc_rows) + "\n"
    (out / "estimators.md").write_text(text)
    print(text)
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
