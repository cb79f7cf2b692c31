"""The integration part of the gradient alone: an open-loop rollout (valve inputs given, no
sensors, no controller) of the per-tick integration the closed loop uses (``integrate_tick``
under ``jax.checkpoint``), reverse-mode gradient of a loss of its states with respect to the
inputs, as a multiple of the forward; for RolloutConfig variants, one process.

    python benchmarks/gradient_open_loop.py [--duration 2] [--variants default,unrolled]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

import ups3s_jax as ups  # noqa: E402
from ups3s_jax.integrate import RK4  # noqa: E402
from ups3s_jax.plant import initial_state, state_components  # noqa: E402
from ups3s_jax.rollout import integrate_tick  # noqa: E402

VARIANTS = {"default": ups.RolloutConfig(),
            "unrolled": ups.RolloutConfig(stage_loop=False, substep_unroll=2),
            "rk4": ups.RolloutConfig(solver=RK4()),
            "rk4_unrolled": ups.RolloutConfig(solver=RK4(), stage_loop=False, substep_unroll=2)}


def timed(fn, repeats):
    fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--variants", default="default,unrolled")
    args = ap.parse_args()
    print(f"# XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}; load {os.getloadavg()}", flush=True)
    p = ups.default_params()
    s0 = initial_state(ups.home_attitude(p), p)
    n = round(args.duration * 1e3)
    t = jnp.arange(n) * 1e-3
    u = s0.spool_position + 0.3 * jnp.stack([jnp.sin(2 * jnp.pi * f * t) for f in (1.0, 1.3, 0.7)], -1)
    for name in args.variants.split(","):
        jax.clear_caches()
        config = VARIANTS[name]
        adv = jax.checkpoint(lambda s, uu: integrate_tick(p, s, uu, None, config)[0])

        def loss(u):
            def tick(s, uu):
                new = adv(s, uu)
                return new, new.q[0] ** 2 + new.q[1] ** 2 + 1e-14 * jnp.sum(new.pressure_a)
            _, r = jax.lax.scan(tick, state_components(s0), u)
            return jnp.sum(r)

        t0 = time.perf_counter()
        fwd = jax.jit(loss).lower(u).compile()
        tcf = time.perf_counter() - t0
        t0 = time.perf_counter()
        grad = jax.jit(jax.value_and_grad(loss)).lower(u).compile()
        tcg = time.perf_counter() - t0
        tf = timed(lambda: jax.block_until_ready(fwd(u)), args.repeats)
        tg = timed(lambda: jax.block_until_ready(grad(u)), args.repeats)
        print(f"open loop {name:14s} forward {tf * 1e3:7.2f} ms  grad {tg * 1e3:7.2f} ms  "
              f"ratio {tg / tf:5.2f}x  per tick fwd {tf / n * 1e6:5.2f} us  compile fwd "
              f"{tcf:5.1f} s grad {tcg:5.1f} s  load {os.getloadavg()[0]:.2f}", flush=True)


if __name__ == "__main__":
    main()
