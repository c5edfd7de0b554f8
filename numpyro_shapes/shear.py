r"""Lensing of ellipticity by reduced shear (shear estimators and m, c land here next).

Ellipticity is the distortion $e$ (GalSim's ``Shear(e1=, e2=)``), written as a complex number
$e = e_1 + i e_2$, and $g = g_1 + i g_2$ is the reduced shear. The lensed ellipticity of a
source with intrinsic ellipticity $e_s$ is (Seitz & Schneider 1997; the paper's section 5)

$$
e = \frac{e_s + 2g + g^2 e_s^*}{1 + |g|^2 + 2\,\mathrm{Re}(g\,e_s^*)} .
$$

To first order in $g$ with everything real this is $e \approx e_s + 2g(1 - e_s^2)$. Because
the lensing Jacobian for $g$ is proportional to the inverse of the one for $-g$, lensing by
$-g$ undoes lensing by $g$: $e_s = \mathrm{lens}(e, -g)$.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["lens", "unlens"]


def lens(e_s: jax.Array, g: jax.Array) -> jax.Array:
    r"""Lensed distortion $e = (e_s + 2g + g^2 e_s^*) / (1 + |g|^2 + 2\,\mathrm{Re}(g e_s^*))$.

    Args:
        e_s: intrinsic ellipticities ``(..., 2)`` with ``|e_s| < 1``.
        g: reduced shear ``(..., 2)`` with ``|g| < 1`` (broadcast against ``e_s``).

    Returns:
        ``(..., 2)`` lensed ellipticities. Pure ``jnp``: jit/vmap/grad-able.
    """
    e_s = jnp.asarray(e_s)
    g = jnp.asarray(g)
    a, b = e_s[..., 0], e_s[..., 1]
    g1, g2 = g[..., 0], g[..., 1]
    re_g2, im_g2 = g1**2 - g2**2, 2.0 * g1 * g2  # g^2
    num1 = a + 2.0 * g1 + re_g2 * a + im_g2 * b  # Re(e_s + 2g + g^2 e_s*)
    num2 = b + 2.0 * g2 + im_g2 * a - re_g2 * b  # Im(...)
    den = 1.0 + g1**2 + g2**2 + 2.0 * (g1 * a + g2 * b)  # 1 + |g|^2 + 2 Re(g e_s*)
    return jnp.stack([num1 / den, num2 / den], axis=-1)


def unlens(e: jax.Array, g: jax.Array) -> jax.Array:
    """Intrinsic ellipticity from the lensed one: $e_s = \\mathrm{lens}(e, -g)$."""
    return lens(e, -jnp.asarray(g))
