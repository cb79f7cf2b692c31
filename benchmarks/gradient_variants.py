"""Reverse-mode gradient against the forward rollout for variants of the per-tick integration,
in one process (same load, same compile settings): the ratio target of docs/performance.md.

    python benchmarks/gradient_variants.py [--duration 2] [--repeats 5] [--variants a,b,...]

The loss is benchmarks/run.py's gradient section's (mean smooth z_c^2 of the compound
controller's paper-motion rollout, prototype sensors, w.r.t. the gains), here over
``--duration`` s (2 s: the ratio does not depend on the horizon, the compiles do not either).
For each variant: forward loss time, value_and_grad time, their ratio, the ratio to the first
variant's forward (list the default first: what a user compares against), compile times and the
compiled gradient's XLA temp memory. XLA_FLAGS as the process has them (ups3s_jax applies the
small-while-loop option on import unless UPS3S_XLA_DEFAULTS=0).

Variants (RolloutConfig unless said):
  default         RolloutConfig(): each tick under jax.checkpoint saving only the stage states
                  (integrate.STAGE_STATE), each RHS of the stage loop rematerialised
  advance         the checkpoint before 2026-12-18 #10: on the plant's integration alone,
                  nothing saved (the controller's residuals stored, the stages recomputed)
  no_rhs_remat    the default without the per-RHS rematerialisation
  unrolled        stage_loop=False, substep_unroll=2: no loop inside the tick
  substep_loop    stage_loop=False: a loop over the substeps, stages written out
  rk4             solver=RK4() (no estimate)
  no_checkpoint   checkpoint=False (every residual of every tick stored but the RHS's)
  tick            the whole tick under one jax.checkpoint that saves nothing
  rhs_transcendentals  the default, with the per-RHS rematerialisation saving the outputs of
                  its transcendental functions (sin, cos, exp, log, log1p, sqrt, tanh, logistic)

``--open-loop``: the integration alone, an open-loop rollout of the tick's integration
(``integrate_tick`` under ``jax.checkpoint``, with the rollout's policy but for ``advance``, in
a scan over given valve inputs from rest at home; no sensors, no controller), gradient of a loss
of its states w.r.t. the inputs.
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
from ups3s_jax import rollout as rollout_module  # noqa: E402
from ups3s_jax.control import get_controller  # noqa: E402
from ups3s_jax.integrate import RK4  # noqa: E402
from ups3s_jax.plant import initial_state, state_components  # noqa: E402
from ups3s_jax.rollout import integrate_tick  # noqa: E402
from ups3s_jax.simulation import compiled_rollout, control_times  # noqa: E402

VARIANTS = {
    "default": ups.RolloutConfig(),
    "advance": ups.RolloutConfig(checkpoint=False),
    "rhs_transcendentals": ups.RolloutConfig(),
    "no_rhs_remat": ups.RolloutConfig(),
    "unrolled": ups.RolloutConfig(stage_loop=False, substep_unroll=2),
    "substep_loop": ups.RolloutConfig(stage_loop=False),
    "rk4": ups.RolloutConfig(solver=RK4()),
    "no_checkpoint": ups.RolloutConfig(checkpoint=False),
    "tick": ups.RolloutConfig(checkpoint=False),
}


_TRANSCENDENTAL = {jax.lax.sin_p, jax.lax.cos_p, jax.lax.exp_p, jax.lax.log_p, jax.lax.log1p_p,
                   jax.lax.sqrt_p, jax.lax.tanh_p, jax.lax.logistic_p}


def _save_transcendentals(prim, *_, **__):
    """A checkpoint policy: save the outputs of the transcendental functions."""
    return prim in _TRANSCENDENTAL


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
    ap.add_argument("--variants", default="default,advance,no_checkpoint")
    ap.add_argument("--open-loop", action="store_true", help="the tick's integration alone")
    args = ap.parse_args()
    print(f"# XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}; load {os.getloadavg()}", flush=True)
    p = ups.default_params()
    ctrl = get_controller("compound")
    gains = ctrl.default_gains()
    sensors = ups.SensorConfig()
    key = jax.random.PRNGKey(0)
    ref = ups.paper_motion(control_times(args.duration, dtype=p.stroke.dtype))
    rest = initial_state(ups.home_attitude(p), p)
    s0 = state_components(rest)
    t = jnp.arange(round(args.duration * 1e3)) * 1e-3
    inputs = rest.spool_position + 0.3 * jnp.stack(
        [jnp.sin(2 * jnp.pi * f * t) for f in (1.0, 1.3, 0.7)], -1)
    arg = inputs if args.open_loop else gains
    first = None
    for name in args.variants.split(","):
        config = VARIANTS[name]
        # the rollout is a jit of its own: without this its traced program would be reused by
        # a later variant with the same RolloutConfig (the patches below act when tracing)
        jax.clear_caches()

        def loss(g, config=config):
            traj = compiled_rollout(p, ctrl, g, ref, key, sensors, config)
            return jnp.mean(ups.smooth_comprehensive_error(traj) ** 2)

        if args.open_loop:
            # the tick's checkpoint as the rollout's (saving the stage states), or as before
            policy = None if name == "advance" else rollout_module._SAVE_STAGE_STATES

            def loss(u, config=config, policy=policy):
                adv = jax.checkpoint(lambda s, uu: integrate_tick(p, s, uu, None, config)[0],
                                     policy=policy)

                def step(s, uu):
                    new = adv(s, uu)
                    return new, new.q[0] ** 2 + new.q[1] ** 2 + 1e-14 * jnp.sum(new.pressure_a)
                return jnp.sum(jax.lax.scan(step, s0, u)[1])

        remat, scan = rollout_module._plant_rhs_remat, jax.lax.scan
        tick_integration = rollout_module.integrate_tick
        if name == "no_rhs_remat":
            rollout_module._plant_rhs_remat = rollout_module.plant_rhs_components
        if name == "rhs_transcendentals":
            rollout_module._plant_rhs_remat = jax.checkpoint(
                rollout_module.plant_rhs_components, static_argnums=(4,), prevent_cse=False,
                policy=_save_transcendentals)
        if name == "advance":
            rollout_module.integrate_tick = jax.checkpoint(tick_integration, static_argnums=(4,))
        if name == "tick":
            def patched(f, *a, **kw):
                return scan(jax.checkpoint(f) if f.__name__ == "tick" else f, *a, **kw)
            jax.lax.scan = patched
        try:
            t0 = time.perf_counter()
            fwd = jax.jit(loss).lower(arg).compile()
            tcf = time.perf_counter() - t0
            t0 = time.perf_counter()
            grad = jax.jit(jax.value_and_grad(loss)).lower(arg).compile()
            tcg = time.perf_counter() - t0
        finally:
            rollout_module._plant_rhs_remat, jax.lax.scan = remat, scan
            rollout_module.integrate_tick = tick_integration
        mem = grad.memory_analysis().temp_size_in_bytes / 2**20
        tf = timed(lambda: jax.block_until_ready(fwd(arg)), args.repeats)
        tg = timed(lambda: jax.block_until_ready(grad(arg)), args.repeats)
        value, g = grad(arg)
        first = first or (tf, g)
        rel = max(float(jnp.max(jnp.abs(a - b) / (jnp.abs(b) + 1e-300)))
                  for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(first[1])))
        print(f"{name:14s} forward {tf * 1e3:7.2f} ms  grad {tg * 1e3:7.2f} ms  grad/own fwd "
              f"{tg / tf:5.2f}x  grad/first fwd {tg / first[0]:5.2f}x  compile fwd {tcf:5.1f} s "
              f"grad {tcg:5.1f} s  XLA temp {mem:5.2f} MiB  loss {float(value):.12e}  "
              f"grad vs first {rel:.1e}  load {os.getloadavg()[0]:.2f}", flush=True)


if __name__ == "__main__":
    main()
