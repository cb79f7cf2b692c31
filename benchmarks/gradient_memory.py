"""Peak memory of a reverse-mode gradient through a closed-loop rollout.

    python benchmarks/gradient_memory.py [--duration 20] [--controller pid]

Reports XLA's compiled memory analysis of jit(grad(loss)) (temporaries + arguments + outputs:
exact and repeatable) with and without ``jax.checkpoint`` on the substep block, and the process
peak RSS after running it (includes the Python/JAX runtime itself).
"""

import argparse
import resource
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

import ups3s_jax as ups  # noqa: E402
from ups3s_jax.control import get_controller  # noqa: E402
from ups3s_jax.simulation import compiled_rollout, control_times  # noqa: E402


def loss_fn(gains, p, controller, reference, config):
    traj = compiled_rollout(p, controller, gains, reference, jax.random.PRNGKey(0),
                            ups.SensorConfig(), config)
    return jnp.mean(ups.smooth_comprehensive_error(traj) ** 2)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--controller", default="pid")
    ap.add_argument("--no-checkpoint", action="store_true")
    a = ap.parse_args()
    p = ups.default_params()
    controller = get_controller(a.controller)
    gains = controller.default_gains()
    reference = ups.paper_motion(control_times(a.duration))
    config = ups.RolloutConfig(checkpoint=not a.no_checkpoint)
    grad = jax.jit(jax.value_and_grad(loss_fn), static_argnames=("controller", "config"))
    compiled = grad.lower(gains, p, controller=controller, reference=reference,
                          config=config).compile()
    mem = compiled.memory_analysis()
    total = (mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes)
    t0 = time.perf_counter()
    value, g = compiled(gains, p, reference=reference)
    jax.block_until_ready(g)
    wall = time.perf_counter() - t0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"{a.controller}, {a.duration:g} s, checkpoint={not a.no_checkpoint}: "
          f"XLA temp {mem.temp_size_in_bytes / 2**20:.1f} MiB, total {total / 2**20:.1f} MiB; "
          f"process peak RSS {rss:.0f} MiB; gradient wall {wall:.2f} s; loss {float(value):.3e}")


if __name__ == "__main__":
    main()
