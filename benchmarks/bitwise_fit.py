"""Bit-for-bit check of the fitter's public results across two versions of the code.

``--save out.npz`` runs a fixed set of fits through the public API (``fit_map`` fast and robust,
2 and 6 free parameters, MLE and MAP, S/N 20 and 10, a per-galaxy noise; ``fit_and_correct``;
``correct(order=2)``; ``posterior.sample(method="laplace-is")``) and saves every array leaf of
the results. ``--compare a.npz b.npz`` asserts that every array of ``a`` equals ``b``'s bit for
bit (NaN equal to NaN) and prints the largest absolute difference of any that does not.

Run it once per version of the code, in the same environment::

    PYTHONPATH=/path/to/old python benchmarks/bitwise_fit.py --save old.npz
    PYTHONPATH=/path/to/new python benchmarks/bitwise_fit.py --save new.npz
    python benchmarks/bitwise_fit.py --compare old.npz new.npz
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def _leaves(prefix: str, tree, out: dict) -> None:
    """Every array leaf of a (nested) NamedTuple / dict / sequence, under a dotted name."""
    if tree is None or isinstance(tree, (str, bytes)):
        return
    if hasattr(tree, "_asdict"):
        for k, v in tree._asdict().items():
            _leaves(f"{prefix}.{k}", v, out)
    elif isinstance(tree, dict):
        for k in sorted(tree):
            _leaves(f"{prefix}.{k}", tree[k], out)
    elif isinstance(tree, (list, tuple)):
        for i, v in enumerate(tree):
            _leaves(f"{prefix}[{i}]", v, out)
    elif hasattr(tree, "shape") or isinstance(tree, (int, float, bool, np.generic)):
        out[prefix] = np.asarray(tree)


def _idata_leaves(prefix: str, idata, out: dict) -> None:
    from numpyro_shapes.posterior import _group

    for g in ("posterior", "sample_stats", "diagnostics", "map"):
        ds = _group(idata, g)
        for v in sorted(ds.data_vars):
            out[f"{prefix}.{g}.{v}"] = np.asarray(ds[v].values)


def run() -> dict:
    import jax
    import jax.numpy as jnp
    import numpyro.distributions as dist

    jax.config.update("jax_enable_x64", True)
    import numpyro_shapes
    from numpyro_shapes import EllipticityPrior, galaxy_model, posterior, sims
    from numpyro_shapes.bias import correct, fit_and_correct
    from numpyro_shapes.fit import fit_map
    from numpyro_shapes.render import flux_from_peak

    print("numpyro_shapes from", numpyro_shapes.__file__, flush=True)
    e_ref = jnp.array([0.3, 0.0])
    flux = float(flux_from_peak(e_ref, 1.2))
    out: dict = {}
    pop = sims.population(jax.random.PRNGKey(3), 64)
    st20 = sims.noisy_stamps(jax.random.PRNGKey(1), pop, snr=20.0)
    st10 = sims.noisy_stamps(jax.random.PRNGKey(2), pop[:16], snr=10.0)
    map_kw = dict(flux=flux, prior=EllipticityPrior(0.3))
    six_kw = dict(prior=EllipticityPrior(0.3), size=dist.LogNormal(jnp.log(1.2), 0.5), flux=dist.Normal(flux, 10 * flux),
                  centroid=dist.Normal(jnp.zeros(2), 2.0).to_event(1))
    t0 = time.perf_counter()

    def fit(name, st, n=None, **kw):
        t = time.perf_counter()
        img = st.image if n is None else st.image[:n]
        res = fit_map(galaxy_model, img, noise_sigma=st.noise_sigma, **kw)
        _leaves(name, res._replace(spec=None), out)
        print(f"  {name}: {time.perf_counter() - t:.1f} s {res.status_counts()}", flush=True)
        return res

    fit("fast2_mle_s20", st20, method="fast", flux=flux)
    map20 = fit("fast2_map_s20", st20, method="fast", **map_kw)
    fit("fast2_mle_s10", st10, method="fast", flux=flux)  # unconverged rows go to the robust fallback
    fit("fast2_map_s10_noquick", st10, method="fast", quick=None, coarse_kwargs=None, **map_kw)
    fit("robust2_mle_s10", st10, method="robust", flux=flux)
    fit("robust2_map_s20", st20, n=16, method="robust", **map_kw)
    fit("fast6_map_s20", st20, n=32, method="fast", **six_kw)
    fit("robust6_map_s20", st20, n=8, method="robust", n_starts=1, **six_kw)
    sig_per_gal = np.full(16, float(st20.noise_sigma)) * np.linspace(0.9, 1.1, 16)
    t = time.perf_counter()
    res = fit_map(galaxy_model, st20.image[:16], noise_sigma=sig_per_gal, method="fast", **map_kw)
    _leaves("fast2_map_pergal", res._replace(spec=None), out)
    print(f"  fast2_map_pergal: {time.perf_counter() - t:.1f} s", flush=True)

    t = time.perf_counter()
    f, c = fit_and_correct(galaxy_model, st20.image, noise_sigma=st20.noise_sigma, method="fast", **map_kw)
    _leaves("fit_and_correct.fit", f._replace(spec=None), out)
    _leaves("fit_and_correct.corrected", c._replace(names=None), out)
    _leaves("correct2", correct(map20, order=2)._replace(names=None), out)
    print(f"  fit_and_correct, correct(order=2): {time.perf_counter() - t:.1f} s", flush=True)

    t = time.perf_counter()
    idata = posterior.sample(galaxy_model, st20.image[:4], noise_sigma=st20.noise_sigma, method="laplace-is", num_draws=64,
                             key=jax.random.PRNGKey(5), **map_kw)
    _idata_leaves("laplace_is", idata, out)
    print(f"  posterior.sample laplace-is: {time.perf_counter() - t:.1f} s", flush=True)
    print(f"total {time.perf_counter() - t0:.1f} s, {len(out)} arrays", flush=True)
    return out


def compare(a_path: str, b_path: str) -> int:
    a, b = np.load(a_path), np.load(b_path)
    bad = 0
    if set(a.files) != set(b.files):
        print("different arrays:", sorted(set(a.files) ^ set(b.files)))
        bad += 1
    for k in sorted(set(a.files) & set(b.files)):
        x, y = a[k], b[k]
        if x.shape != y.shape or x.dtype != y.dtype:
            print(f"{k}: shape/dtype {x.shape} {x.dtype} vs {y.shape} {y.dtype}")
            bad += 1
        elif not np.array_equal(x, y, equal_nan=x.dtype.kind in "fc"):
            d = np.nanmax(np.abs(x.astype(float) - y.astype(float))) if x.size else 0.0
            print(f"{k}: differs, max |a - b| = {d:.3e}")
            bad += 1
    print(f"{len(a.files)} arrays compared, {bad} differ" + ("" if bad else ": bit for bit equal"))
    return 1 if bad else 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--save", metavar="OUT.npz")
    g.add_argument("--compare", nargs=2, metavar=("A.npz", "B.npz"))
    args = ap.parse_args(argv)
    if args.compare:
        return compare(*args.compare)
    np.savez(args.save, **run())
    return 0


if __name__ == "__main__":
    sys.exit(main())
