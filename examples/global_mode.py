"""The fast fitter's global-mode screen at S/N 10: which galaxies it refits, and what it flags.

At S/N 10 a small galaxy's likelihood can have a second maximum in e; a local optimiser started
from the adaptive moments may stop there. ``fit_map(method="fast")`` screens every mode with a
grid of ellipticities and refits the galaxies where the grid shows a competing basin
(``docs/api/fit.md#the-global-mode-screen-screen_gap``). This example fits the same stamps with
and without the screen and prints the galaxies whose answer changed.

Run: python examples/global_mode.py [n]   (default 3000 stamps; 10000 holds the issue's stamp 8174)
"""

import sys

import jax

jax.config.update("jax_enable_x64", True)  # derivative-based results need float64

import jax.numpy as jnp
import numpy as np

import numpyro_shapes as ns


def main(n: int = 3000, extra_rows: tuple = ()) -> dict:
    """Fit ``n`` paper stamps (e = (0.3, 0), S/N 10, MLE) with and without the screen; with
    ``extra_rows``, only those rows of the 10^4-stamp simulation (the issue's stamp 8174 is one)."""
    key = jax.random.split(jax.random.PRNGKey(202), 3)[1]
    st = ns.sims.noisy_stamps(key, jnp.tile(jnp.array([0.3, 0.0]), (max(n, 10000), 1)), snr=10)
    rows = np.asarray(extra_rows) if len(extra_rows) else np.arange(n)
    images = np.asarray(st.image)[rows]
    kw = dict(noise_sigma=float(st.noise_sigma), peak=1.0, method="fast")
    screened = ns.fit_map(ns.galaxy_model, images, **kw)
    plain = ns.fit_map(ns.galaxy_model, images, screen_gap=None, quick=None, **kw)  # one pass: one program less to compile
    changed = np.flatnonzero(np.abs(np.asarray(screened.log_density) - np.asarray(plain.log_density)) > 1e-6)
    print(f"{len(rows)} stamps at S/N 10 (truth e = (0.3, 0)): {len(changed)} answers changed by the screen, "
          f"{int(np.sum(np.asarray(screened.status) == ns.FitStatus.MULTIMODAL))} flagged MULTIMODAL")
    for i in changed:
        print(f"  stamp {rows[i]}: e = {np.round(np.asarray(plain.params['e'][i]), 4)} (log density "
              f"{float(plain.log_density[i]):.3f}) -> {np.round(np.asarray(screened.params['e'][i]), 4)} "
              f"({float(screened.log_density[i]):.3f}), {screened.status_names()[i]}")
    return {"rows": rows, "screened": screened, "plain": plain, "changed": rows[changed]}


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 3000)
