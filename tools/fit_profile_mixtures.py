r"""Fit the Gaussian-mixture tables of ``numpyro_shapes/profiles.py`` (exp, dev, Sérsic grid).

Each table approximates the circular Sérsic profile of half-light radius 1 and total flux 1,

$$
I_n(R) = \frac{b_n^{2n}}{2\pi n\,\Gamma(2n)\,e^{b_n}}\,\exp\!\big[-b_n(R^{1/n} - 1)\big],
\qquad \gamma(2n, b_n) = \tfrac12\,\Gamma(2n),
$$

by $K$ concentric circular Gaussians,

$$
M(R) = \sum_k \frac{a_k}{2\pi v_k}\,e^{-R^2/2v_k}, \qquad a_k \ge 0,\ \sum_k a_k = 1,
$$

($v_k$ in units of the half-light radius squared). The objective is a flux-weighted squared
residual in two parts, the surface brightness (area-weighted, out to ``R_MAX`` = 10 half-light
radii) and the enclosed flux $F$ (per $\ln R$, from $10^{-4}$ to ``R_FLUX[1]`` = 200, so the
wings of large $n$, which hold several per cent of the flux beyond 10, are put where they are
and not folded inwards):

$$
\chi^2 = \int_0^{R_\max} [M(R) - I_n(R)]^2\, 2\pi R\, dR
+ \int [F_M(R) - F_n(R)]^2\, d\ln R
\;+\; \lambda^2\,[F_M(1) - \tfrac12]^2 \;+\; \mu^2\,\lVert x - x_\mathrm{prev}\rVert^2,
$$

$F_M(R) = \sum_k a_k (1 - e^{-R^2/2v_k})$, $F_n(R) = P(2n, b_n R^{1/n})$. The flux term is what
a PSF-convolved, pixelised image sees (a pixel is an integral of the profile); with the
surface-brightness term alone the de Vaucouleurs table was 4x worse in the images of
``benchmarks/profile_accuracy.py`` for the same residual in $I$. The integrals are quadratures
on log-spaced grids ($2\pi R^2\,d\ln R$ resolves the central cusp of large $n$). The third term
asks the mixture's own half-light radius to be 1; after the fit the variances are rescaled so
that it is 1 to rounding (the rescaling's size is printed: it is the half-light-radius error the
fit itself left). The fourth (Sérsic grid only) is a small ridge towards the neighbouring grid
point's solution, so the components move smoothly with $n$ and the tables can be interpolated
(near $n = 1/2$, where the profile *is* one Gaussian, the best mixture is degenerate); the grid
is uniform in $u = \sqrt{\ln 2n}$, dense near $n = 1/2$. A last row, the mean of the logits,
fixes their gauge. Parameters are $x = (z, \log v)$ with $a = \mathrm{softmax}(z)$, so
positivity and unit flux hold exactly; the minimiser is ``scipy.optimize.least_squares``
(trust-region reflective) with the analytic Jacobian, from log-spaced variances with
non-negative least-squares amplitudes, five widths of start, the best kept.

Prints per table the residuals against the true profile (``max |M - I|/I(0)`` over
$R \le R_\max$, the half-light-radius error before rescaling, the flux within $R = 1$), and
with ``--write`` rewrites the data block of ``numpyro_shapes/profiles.py`` between the
``# BEGIN TABLES`` / ``# END TABLES`` markers.

Needs scipy (a test dependency, not the package's)::

    python tools/fit_profile_mixtures.py            # fit and print
    python tools/fit_profile_mixtures.py --write    # and rewrite the tables in profiles.py
"""

from __future__ import annotations

import argparse
import pathlib
import re

import numpy as np
from scipy.optimize import brentq, least_squares, nnls
from scipy.special import gammainc, gammaincinv, gammaln

#: Outer radius of the intensity term of the objective, in half-light radii.
R_MAX = 10.0
#: Radii of the enclosed-flux term (half-light radii): far enough out to hold the wings of n = 6.
R_FLUX = (1e-4, 200.0)
#: Weight of the half-light-radius term (flux units).
LAMBDA = 3.0
#: Ridge towards the neighbouring grid point (Sérsic grid), per parameter.
MU = 1e-6
#: Components per table.
K_EXP, K_DEV, K_SERSIC = 6, 10, 10
#: The Sérsic grid: uniform in u = sqrt(ln 2n) over n in [0.5, 6] (dense near n = 1/2, where
#: the best mixture changes fastest: it collapses onto one Gaussian at n = 1/2).
SERSIC_U = tuple(np.linspace(0.0, np.sqrt(np.log(12.0)), 41))
SERSIC_N = tuple(0.5 * np.exp(u * u) for u in SERSIC_U)


def sersic_b(n: float) -> float:
    """$b_n$: half the flux inside $R = 1$, $P(2n, b_n) = 1/2$."""
    return float(gammaincinv(2.0 * n, 0.5))


def sersic_profile(r: np.ndarray, n: float) -> np.ndarray:
    """Unit-flux, unit-half-light-radius circular Sérsic profile $I_n(R)$."""
    b = sersic_b(n)
    log_norm = 2.0 * n * np.log(b) - np.log(2.0 * np.pi * n) - gammaln(2.0 * n) - b
    return np.exp(log_norm - b * (r ** (1.0 / n) - 1.0))


def mixture_profile(r, amp, var):
    r = np.asarray(r)[..., None]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        terms = amp / (2.0 * np.pi * var) * np.exp(-0.5 * r * r / var)
    return np.sum(np.where(np.isfinite(terms), terms, 0.0), axis=-1)


def mixture_enclosed(r, amp, var):
    r = np.asarray(r)[..., None]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        terms = amp * -np.expm1(-0.5 * r * r / var)
    return np.sum(np.where(np.isfinite(terms), terms, amp), axis=-1)


def mixture_half_light_radius(amp, var) -> float:
    return brentq(lambda r: mixture_enclosed(r, amp, var) - 0.5, 1e-6, 1e3, xtol=1e-15, rtol=1e-15)


def _grid(n_pts: int = 1600, r_min: float = 1e-5):
    """Log-spaced radii and weights of $\\int f\\, 2\\pi R\\, dR = \\int f\\, 2\\pi R^2\\, d\\ln R$."""
    t = np.linspace(np.log(r_min), np.log(R_MAX), n_pts)
    w = np.full(n_pts, t[1] - t[0])
    w[0] *= 0.5
    w[-1] *= 0.5
    r = np.exp(t)
    return r, 2.0 * np.pi * r * r * w


def sersic_enclosed(r, n: float):
    """Flux of the unit Sérsic profile inside radius ``r``: $P(2n, b_n R^{1/n})$."""
    return gammainc(2.0 * n, sersic_b(n) * np.asarray(r) ** (1.0 / n))


def _flux_grid(n_pts: int = 1200):
    t = np.linspace(np.log(R_FLUX[0]), np.log(R_FLUX[1]), n_pts)
    return np.exp(t), np.full(n_pts, np.sqrt(t[1] - t[0]))


def _softmax(z):
    z = z - z.max()
    a = np.exp(z)
    return a / a.sum()


def fit_table(n: float, k: int, x_start: np.ndarray | None = None, mu: float = 0.0):
    """Fit one table; returns ``(amp, var, x)`` with the variances sorted ascending."""
    r, w = _grid()
    target = sersic_profile(r, n)
    sw = np.sqrt(w)
    rf, sf = _flux_grid()
    target_f = sersic_enclosed(rf, n)

    def unpack(x):
        return _softmax(x[:k]), np.exp(x[k:])

    def resid(x):
        a, v = unpack(x)
        main = sw * (mixture_profile(r, a, v) - target)
        flux = sf * (mixture_enclosed(rf, a, v) - target_f)
        hl = LAMBDA * (mixture_enclosed(1.0, a, v) - 0.5)
        out = [main, flux, [hl], [np.mean(x[:k])]]  # the last fixes the gauge of the logits
        if x_start is not None and mu:
            out.append(mu * (x - x_start))
        return np.concatenate(out)

    def jac(x):
        a, v = unpack(x)
        g = np.exp(-0.5 * r[:, None] ** 2 / v) / (2.0 * np.pi * v)  # (m, k)
        da = a[:, None] * (np.eye(k) - a[None, :])  # da_i/dz_j
        j_z = (sw[:, None] * g) @ da
        j_lv = sw[:, None] * a * g * (0.5 * r[:, None] ** 2 / v - 1.0)
        gf = np.exp(-0.5 * rf[:, None] ** 2 / v)
        jf_z = (sf[:, None] * -np.expm1(-0.5 * rf[:, None] ** 2 / v)) @ da
        jf_lv = sf[:, None] * a * (-gf * 0.5 * rf[:, None] ** 2 / v)
        f1 = -np.expm1(-0.5 / v)
        hl_z = LAMBDA * (f1 @ da)
        hl_lv = LAMBDA * a * (-np.exp(-0.5 / v) * 0.5 / v)
        gauge = np.concatenate([np.full(k, 1.0 / k), np.zeros(k)])[None, :]
        rows = [np.hstack([j_z, j_lv]), np.hstack([jf_z, jf_lv]), np.hstack([hl_z, hl_lv])[None, :], gauge]
        if x_start is not None and mu:
            rows.append(mu * np.eye(2 * k))
        return np.vstack(rows)

    starts = []
    if x_start is not None:
        starts.append(np.asarray(x_start, float))
    else:
        for lo, hi in ((1e-4, 3.0), (1e-6, 5.0), (1e-8, 8.0), (1e-3, 2.0), (1e-7, 30.0)):
            v0 = np.exp(np.linspace(np.log(lo), np.log(hi), k))
            a0, _ = nnls((sw[:, None] * np.exp(-0.5 * r[:, None] ** 2 / v0) / (2 * np.pi * v0)), sw * target)
            a0 = np.maximum(a0, 1e-8)
            a0 = a0 / a0.sum()
            starts.append(np.concatenate([np.log(a0), np.log(v0)]))
    best = None
    for x0 in starts:
        sol = least_squares(resid, x0, jac=jac, method="trf", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=4000)
        if best is None or sol.cost < best.cost:
            best = sol
    x = best.x
    order = np.argsort(x[k:])
    x = np.concatenate([x[:k][order], x[k:][order]])
    a, v = unpack(x)
    return a, v, x


def report(n: float, amp, var) -> dict:
    """Residuals of a (rescaled) table against the true profile."""
    r = np.concatenate([np.linspace(0.0, R_MAX, 20001), np.exp(np.linspace(np.log(1e-6), np.log(1e-2), 400))])
    true = sersic_profile(r, n)
    i0 = sersic_profile(np.array([0.0]), n)[0]
    diff = np.abs(mixture_profile(r, amp, var) - true)
    return {
        "n": n,
        "K": len(amp),
        "max_abs_diff_over_peak": float(diff.max() / i0),
        "max_abs_diff_over_peak_R_ge_0.1": float(diff[r >= 0.1].max() / i0),
        "flux_within_1": float(mixture_enclosed(1.0, amp, var)),
    }


def rescale(amp, var):
    """Variances rescaled so the mixture's half-light radius is exactly 1; returns the error it removed."""
    h = mixture_half_light_radius(amp, var)
    return amp, var / h**2, h - 1.0


def fit_all() -> dict:
    tables = {}
    for name, n, k in (("exp", 1.0, K_EXP), ("dev", 4.0, K_DEV)):
        a, v, _ = fit_table(n, k)
        a, v, dh = rescale(a, v)
        tables[name] = dict(amp=a, var=v, hlr_error=dh, **report(n, a, v))
    # Sérsic grid: fit the largest n cold, then walk down in n, each warm-started from (and
    # ridged towards) its neighbour
    ns = sorted(SERSIC_N, reverse=True)
    grid, x_prev = {}, None
    for n in ns:
        a, v, x = fit_table(n, K_SERSIC, x_start=x_prev, mu=MU if x_prev is not None else 0.0)
        x_prev = x
        a, v, dh = rescale(a, v)
        grid[n] = dict(amp=a, var=v, hlr_error=dh, **report(n, a, v))
    tables["sersic"] = [grid[n] for n in sorted(grid)]
    return tables


def _fmt(values) -> str:
    return "(" + ", ".join(repr(float(x)) for x in values) + ("," if len(values) == 1 else "") + ")"


def render_block(tables: dict) -> str:
    lines = ["# BEGIN TABLES (written by tools/fit_profile_mixtures.py --write; do not edit by hand)"]
    for name in ("exp", "dev"):
        t = tables[name]
        lines.append(f"_{name.upper()}_AMPLITUDES = {_fmt(t['amp'])}")
        lines.append(f"_{name.upper()}_VARIANCES = {_fmt(t['var'])}")
    g = tables["sersic"]
    lines.append(f"_SERSIC_N = {_fmt([t['n'] for t in g])}")
    lines.append("_SERSIC_AMPLITUDES = (")
    lines += [f"    {_fmt(t['amp'])}," for t in g]
    lines.append(")")
    lines.append("_SERSIC_VARIANCES = (")
    lines += [f"    {_fmt(t['var'])}," for t in g]
    lines.append(")")
    lines.append("# END TABLES")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--write", action="store_true", help="rewrite the tables in numpyro_shapes/profiles.py")
    args = p.parse_args(argv)
    tables = fit_all()
    print(f"{'table':>8} {'n':>7} {'K':>3} {'max|M-I|/I(0)':>14} {'(R>=0.1)':>10} {'hlr err (fit)':>14} {'F(<1)':>12}")
    rows = [("exp", tables["exp"]), ("dev", tables["dev"])] + [("sersic", t) for t in tables["sersic"]]
    for name, t in rows:
        print(f"{name:>8} {t['n']:7.4g} {t['K']:3d} {t['max_abs_diff_over_peak']:14.3e} "
              f"{t['max_abs_diff_over_peak_R_ge_0.1']:10.3e} {t['hlr_error']:14.2e} {t['flux_within_1']:12.10f}")
    if args.write:
        path = pathlib.Path(__file__).resolve().parents[1] / "numpyro_shapes" / "profiles.py"
        src = path.read_text()
        new, count = re.subn(r"# BEGIN TABLES.*?# END TABLES", lambda m: render_block(tables), src, flags=re.S)
        if count != 1:
            raise SystemExit(f"{path}: expected one '# BEGIN TABLES ... # END TABLES' block, found {count}")
        path.write_text(new)
        print(f"wrote {path}")
        check_interpolation()
    return tables


def check_interpolation() -> list[dict]:
    """Residuals of the package's interpolated Sérsic tables (``numpyro_shapes.profiles.sersic_mixture``)
    half-way (in log n) between grid points, against the true profile."""
    import importlib

    import jax

    jax.config.update("jax_enable_x64", True)
    import numpyro_shapes.profiles as prof

    prof = importlib.reload(prof)
    u = np.sqrt(np.log(2.0 * np.asarray(prof._SERSIC_N)))
    rows = []
    print(f"{'off-grid n':>10} {'max|M-I|/I(0) (R>=0.1)':>24} {'hlr - 1':>10}")
    for n in 0.5 * np.exp((0.5 * (u[1:] + u[:-1])) ** 2):
        m = prof.sersic_mixture(float(n))
        a, v = np.asarray(m.amplitudes), np.asarray(m.variances)
        rep = report(float(n), a, v)
        rep["hlr_error"] = mixture_half_light_radius(a, v) - 1.0
        rows.append(rep)
        print(f"{n:10.4g} {rep['max_abs_diff_over_peak_R_ge_0.1']:24.3e} {rep['hlr_error']:10.1e}")
    return rows


if __name__ == "__main__":
    main()
