"""Micro-benchmarks behind docs/performance.md's batch diagnosis (float64, one host device).

    python benchmarks/rhs_micro.py [--batch 256] [--steps 2000] [--bound] [--scaling] [--kernels]

1. The vmapped plant right-hand side (``plant_rhs_components``, full plant, dynamic valve) on a
   batch of states with bulk moduli 2e8..1.4e9 Pa, iterated ``--steps`` times in a ``fori_loop``
   (state += 1e-7 rate, so nothing is hoisted): ns per sample and evaluation, median of 5.
2. In-loop cost per element of the elementwise functions the RHS uses, on 768-element arrays (a
   batch of 256 x 3 legs): shows which are vectorised by XLA:CPU and which are scalar libm calls.

3. The reverse mode of the same right-hand side: ``jax.vjp`` (its forward evaluation and the
   pullback of a cotangent) in the same loop, as a multiple of the forward evaluation alone. The
   gradient of a rollout runs the forward once, recomputes each tick's substeps and pulls back
   through them, so its cost relative to the forward rollout is about 1 + this ratio
   (docs/performance.md).

``--scaling`` times the RHS alone at B = 1, 2, 4, 8, 16, 64: per evaluation, a fixed cost per
kernel shows as a per-sample time that falls with B toward the arithmetic's (docs/performance.md).

``--kernels`` compiles the loop of 1. and 3. at B = 1 (and the same with ``jax.jvp``, the
tuner's forward mode) and counts, in the optimized HLO of the loop body, the XLA:CPU kernels
(fusions) and the transcendental operations, next to the time per evaluation: at B = 1 about
7 ns of an evaluation is fixed per kernel (docs/performance.md, "the pullback's kernels").

``--bound`` replaces sin, cos, tanh and softplus by a cheap odd polynomial inside the RHS before
timing it (wrong physics; a lower bound on what faster transcendentals could give).
"""

from __future__ import annotations

import argparse
import collections
import re
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

import ups3s_jax as ups  # noqa: E402
from ups3s_jax.plant import initial_state, plant_rhs_components, state_components  # noqa: E402


def _median_time(fn, *args, repeats=5):
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _rhs_loop(batch: int, steps: int, mode: str = "forward"):
    """(jitted loop, its argument): ``steps`` evaluations of the vmapped RHS; ``mode`` "forward",
    "vjp" (forward + pullback of a cotangent) or "jvp" (forward + one tangent)."""
    p = ups.default_params()
    s0 = state_components(initial_state(jnp.zeros(3), p))
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + jnp.shape(x)), s0)
    moduli = jnp.linspace(2e8, 1.4e9, batch)
    valve = jnp.zeros((batch, 3)) + s0.spool_position

    @jax.jit
    def loop(states, moduli):
        def one(s, m, u):
            return plant_rhs_components(s, u, p.replace(bulk_modulus=m))

        def body(_, s):
            rhs = lambda st: jax.vmap(one)(st, moduli, valve)  # noqa: E731
            if mode == "forward":
                return jax.tree.map(lambda a, r: a + 1e-7 * r, s, rhs(s))
            if mode == "jvp":
                rates, extra = jax.jvp(rhs, (s,), (jax.tree.map(lambda x: 1e-3 * x, s),))
            else:
                rates, pullback = jax.vjp(rhs, s)
                (extra,) = pullback(jax.tree.map(lambda r: 1e-3 * r, rates))
            return jax.tree.map(lambda a, r, c: a + 1e-7 * r + 1e-12 * c, s, rates, extra)

        return jax.lax.fori_loop(0, steps, body, states)

    return loop, (states, moduli)


def rhs_per_sample_ns(batch: int, steps: int, reverse: bool = False) -> float:
    loop, args = _rhs_loop(batch, steps, "vjp" if reverse else "forward")
    return _median_time(loop, *args) / (steps * batch) * 1e9


TRANSCENDENTALS = ("exponential", "log", "log-plus-one", "sqrt", "rsqrt", "tanh", "sine",
                   "cosine", "logistic", "power")


def hlo_kernels(compiled_text: str) -> tuple:
    """(kernels, transcendental ops by name) of the largest computation of an optimized HLO
    module (the loop body): fusions are counted as kernels, the operations inside the fused
    computations they call as operations."""
    comps = re.split(r"\n(?=\S)", compiled_text)
    body = max(comps, key=lambda c: c.count(" fusion("))
    called = set(re.findall(r"calls=%?([\w.\-]+)", body))
    ops = collections.Counter()
    for c in comps:
        m = re.match(r"%?([\w.\-]+) ", c)
        if m and m.group(1) in called:
            for op in re.findall(r"= \S+ ([\w\-]+)\(", c):
                if op in TRANSCENDENTALS:
                    ops[op] += 1
    return len(re.findall(r" fusion\(", body)), dict(sorted(ops.items()))


def kernel_report(steps: int = 20000):
    """Per mode at B = 1: ns per evaluation, kernels and transcendental ops of the loop body."""
    out = {}
    for mode in ("forward", "jvp", "vjp"):
        loop, args = _rhs_loop(1, steps, mode)
        kernels, ops = hlo_kernels(loop.lower(*args).compile().as_text())
        out[mode] = (_median_time(loop, *args) / steps * 1e9, kernels, ops)
    return out


def elementwise_ns(steps: int = 20000) -> dict:
    x = jnp.linspace(-3.0, 3.0, 768)
    functions = {"add": lambda v: v + 1.0, "multiply": lambda v: v * 1.0001,
                 "divide": lambda v: 1.0 / (2.0 + v), "sqrt": lambda v: jnp.sqrt(jnp.abs(v)),
                 "exp": jnp.exp, "log1p": lambda v: jnp.log1p(jnp.abs(v)), "tanh": jnp.tanh,
                 "sin": jnp.sin, "cos": jnp.cos, "softplus": jax.nn.softplus,
                 "sigmoid": jax.nn.sigmoid}
    out = {}
    for name, f in functions.items():
        @jax.jit
        def loop(x0, f=f):
            return jax.lax.fori_loop(0, steps, lambda i, y: f(y) * 1e-3 + x0, x0)
        out[name] = _median_time(loop, x) / (steps * x.size) * 1e9
    return out


def _poly(v):
    return v * (1.0 - 0.1 * v * v)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--bound", action="store_true",
                    help="time the RHS with sin/cos/tanh/softplus replaced by a polynomial")
    ap.add_argument("--scaling", action="store_true",
                    help="only the RHS per evaluation at B = 1 .. 64")
    ap.add_argument("--kernels", action="store_true",
                    help="only B = 1: forward, jvp, vjp: time, kernels, transcendentals")
    a = ap.parse_args(argv)
    if a.kernels:
        rep = kernel_report()
        for mode, (ns, kernels, ops) in rep.items():
            print(f"{mode:7s} B = 1: {ns:6.0f} ns per evaluation = {ns / rep['forward'][0]:.2f}x "
                  f"the forward; {kernels} kernels in the loop body; transcendentals {ops}")
        return
    if a.scaling:
        for b in (1, 2, 4, 8, 16, 64):
            ns = rhs_per_sample_ns(b, 20000 if b <= 16 else 4000)
            print(f"B = {b:3d}: {ns:7.1f} ns per sample, {ns * b:8.1f} ns per evaluation")
        return
    if a.bound:
        for name in ("sin", "cos", "tanh"):
            setattr(jnp, name, _poly)
        jax.nn.softplus = lambda v: jnp.maximum(v, 0.0) + 0.5 * _poly(jnp.minimum(jnp.abs(v), 1.0))
    ns = rhs_per_sample_ns(a.batch, a.steps)
    print(f"vmapped plant RHS, B = {a.batch}{' (--bound: polynomial transcendentals)' if a.bound else ''}: "
          f"{ns:.0f} ns per sample and evaluation")
    if not a.bound:
        for b in (1, a.batch):
            steps = a.steps if b == a.batch else 10 * a.steps
            fwd, rev = rhs_per_sample_ns(b, steps), rhs_per_sample_ns(b, steps, reverse=True)
            print(f"reverse mode (jax.vjp: forward + pullback), B = {b}: {rev:.0f} ns per sample "
                  f"= {rev / fwd:.2f}x the forward evaluation ({fwd:.0f} ns)")
        print("in-loop cost per element (768-element float64 arrays):")
        for name, t in elementwise_ns().items():
            print(f"  {name:9s} {t:6.2f} ns")


if __name__ == "__main__":
    main()
