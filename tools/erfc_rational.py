"""Derive the renderer's rational approximation of erfc (``render._ERFC_P``, ``_ERFC_Q``).

    erfc(x) = exp(-x^2) P(t) / Q(t),   t = 2 / (2 + x),   x >= 0,   deg P = deg Q = 7.

The target is g(x) = exp(x^2) erfc(x) (smooth on t in (0, 1], g -> 0 as t -> 0). The fit
minimises the *absolute* error of erfc, i.e. erfc(x) |R - g| / g, by iterated linear least
squares (Sanathanan-Koerner: residual w (P - g Q) / Q_previous, Q(0) = 1) on 1500 Chebyshev
points of t covering x in [0, 9], in 50-digit arithmetic. Prints the coefficients and the
largest absolute error of erfc on a dense float64 grid against mpmath.

Needs mpmath (not a dependency of the package): ``pip install mpmath``.

    python tools/erfc_rational.py
"""

from __future__ import annotations

import mpmath as mp
import numpy as np


def fit(a: float = 2.0, m: int = 7, iters: int = 4, npts: int = 1500, x_max: float = 9.0):
    mp.mp.dps = 50
    a = mp.mpf(a)
    t_min = a / (a + x_max)
    ts = [t_min + (1 - t_min) * (1 - mp.cos(mp.pi * (k + mp.mpf(1) / 2) / npts)) / 2 for k in range(npts)]
    xs = [a * (1 - t) / t for t in ts]
    gs = [mp.exp(x * x) * mp.erfc(x) for x in xs]
    ws = [mp.erfc(x) for x in xs]
    q_prev = [mp.mpf(1)] * npts
    for _ in range(iters):
        rows, rhs = [], []
        for t, g, w, qp in zip(ts, gs, ws, q_prev):
            s = w / qp
            rows.append([s * t**i for i in range(m + 1)] + [-s * g * t**j for j in range(1, m + 1)])
            rhs.append(s * g)
        sol = mp.qr_solve(mp.matrix(rows), mp.matrix(rhs))[0]
        p = [sol[i] for i in range(m + 1)]
        q = [mp.mpf(1)] + [sol[m + 1 + j] for j in range(m)]
        q_prev = [mp.polyval(q[::-1], t) for t in ts]
    return [float(v) for v in p], [float(v) for v in q]


def horner(c, t):
    r = np.zeros_like(t) + c[-1]
    for ck in c[-2::-1]:
        r = r * t + ck
    return r


def main() -> None:
    a = 2.0
    p, q = fit(a)
    x = np.linspace(0.0, 9.0, 9001)
    approx = np.exp(-x * x) * horner(p, a / (a + x)) / horner(q, a / (a + x))
    ref = np.array([float(mp.erfc(v)) for v in x])
    print("_ERFC_P =", tuple(p))
    print("_ERFC_Q =", tuple(q))
    print(f"max |erfc error| on [0, 9]: {np.max(np.abs(approx - ref)):.2e}")


if __name__ == "__main__":
    main()
