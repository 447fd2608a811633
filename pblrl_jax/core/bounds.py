"""PAC-Bayes bounds on the expected cost of a distribution over policies.

Costs are in [0, 1]. With n tasks, a distribution P, a prior P0 fixed before the tasks were
seen, and confidence 1 - delta:

- `sqrt_bound` (the paper's eq. 5, McAllester/Maurer):
    mean_cost + sqrt((KL(P||P0) + ln(2 sqrt(n) / delta)) / (2 n)).
- `kl_inverse_bound` (Maurer 2004, tighter):
    kl^-1(mean_cost, (KL(P||P0) + ln(2 sqrt(n) / delta)) / n),
  with kl^-1(q, c) = sup {p in [q, 1] : kl(q || p) <= c}.

By Pinsker's inequality kl(q||p) >= 2 (p - q)^2, so kl^-1(q, c) <= q + sqrt(c / 2): the
kl-inverse bound is never above the square-root bound.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def kl_bernoulli(q: jax.Array, p: jax.Array) -> jax.Array:
    """kl(q || p) between Bernoulli(q) and Bernoulli(p), elementwise, in nats."""
    q = jnp.clip(q, 0.0, 1.0)
    p = jnp.clip(p, 0.0, 1.0)
    t1 = jax.scipy.special.xlogy(q, q) - jax.scipy.special.xlogy(q, p)
    t2 = jax.scipy.special.xlogy(1.0 - q, 1.0 - q) - jax.scipy.special.xlogy(1.0 - q, 1.0 - p)
    return t1 + t2


def kl_inverse(q: jax.Array, c: jax.Array, num_iters: int = 60) -> jax.Array:
    """A certified upper end of kl^-1(q, c) = sup {p in [q, 1] : kl(q || p) <= c}.

    Bisection on p in [q, 1], keeping `hi` on the side where kl(q || hi) > c is sure: `hi` moves
    down only when kl(q || mid) exceeds c by more than the float32 rounding of kl, so the
    returned value is never below the exact inverse. The result is also capped by Pinsker's
    q + sqrt(c / 2), itself an upper bound on the inverse.

    Args:
      q: f32[...] empirical mean cost in [0, 1].
      c: f32[...] right-hand side, >= 0.
      num_iters: bisection steps (float32 resolution is reached after ~30).
    Returns:
      f32[...] in [q, 1].
    """
    q = jnp.clip(jnp.asarray(q, jnp.float32), 0.0, 1.0)
    c = jnp.maximum(jnp.asarray(c, jnp.float32), 0.0)
    q, c = jnp.broadcast_arrays(q, c)
    tol = 1e-6 * c + 1e-7

    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        above = kl_bernoulli(q, mid) > c + tol
        return jnp.where(above, lo, mid), jnp.where(above, mid, hi)

    _, hi = jax.lax.fori_loop(0, num_iters, body, (q, jnp.ones_like(q)))
    return jnp.minimum(jnp.minimum(hi, q + jnp.sqrt(c / 2.0)), 1.0)


def complexity(kl_div: jax.Array, n: jax.Array, delta: jax.Array) -> jax.Array:
    """KL(P||P0) + ln(2 sqrt(n) / delta): the numerator both bounds share."""
    n = jnp.asarray(n, jnp.float32)
    return kl_div + jnp.log(2.0 * jnp.sqrt(n) / delta)


def sqrt_regularizer(kl_div: jax.Array, n: jax.Array, delta: jax.Array) -> jax.Array:
    """The paper's regulariser L = sqrt((KL + ln(2 sqrt(n) / delta)) / (2 n))."""
    n = jnp.asarray(n, jnp.float32)
    return jnp.sqrt(complexity(kl_div, n, delta) / (2.0 * n))


def sqrt_bound(mean_cost: jax.Array, kl_div: jax.Array, n: jax.Array, delta: jax.Array) -> jax.Array:
    """The paper's eq. 5: mean_cost + sqrt((KL + ln(2 sqrt(n) / delta)) / (2 n))."""
    return mean_cost + sqrt_regularizer(kl_div, n, delta)


def kl_inverse_bound(
    mean_cost: jax.Array, kl_div: jax.Array, n: jax.Array, delta: jax.Array
) -> jax.Array:
    """kl^-1(mean_cost, (KL + ln(2 sqrt(n) / delta)) / n), a certified upper end."""
    n = jnp.asarray(n, jnp.float32)
    return kl_inverse(mean_cost, complexity(kl_div, n, delta) / n)


def kl_bernoulli64(q: float, p: float) -> float:
    """kl(q || p) in float64 (host), with 0 log 0 = 0."""
    import math

    def term(a, b):
        if a <= 0.0:
            return 0.0
        if b <= 0.0:
            return math.inf
        return a * math.log(a / b)

    return term(q, p) + term(1.0 - q, 1.0 - p)


def kl_inverse64(q: float, c: float, num_iters: int = 200) -> float:
    """kl^-1(q, c) in float64 on the host, the upper end of a bisection (never below the exact
    inverse by more than float64 rounding), capped by Pinsker's q + sqrt(c / 2). For
    certificates computed outside the loop, where the float32 `kl_inverse` would add ~1e-6."""
    import math

    q = min(max(float(q), 0.0), 1.0)
    c = max(float(c), 0.0)
    lo, hi = q, 1.0
    for _ in range(num_iters):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if kl_bernoulli64(q, mid) > c:
            hi = mid
        else:
            lo = mid
    return min(hi, q + math.sqrt(c / 2.0), 1.0)
