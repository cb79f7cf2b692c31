"""Peak memory of a reverse-mode gradient through a closed-loop rollout, and its growth with the
horizon.

    python benchmarks/gradient_memory.py [--duration 20] [--controller pid] [--no-checkpoint]
    python benchmarks/gradient_memory.py --controller compound --duration 1,10,60

Reports XLA's compiled memory analysis of jit(grad(loss)) (temporaries + arguments + outputs:
exact and repeatable) for the rollout's per-tick checkpoint (``RolloutConfig.checkpoint``) or
without it, per horizon and per simulated second (a constant per-second figure is memory that
grows linearly with the horizon by a fixed amount per tick), and the process peak RSS after
running it (includes the Python/JAX runtime itself and every earlier horizon of the run).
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
    ap.add_argument("--duration", default="20", help="s; several as a comma-separated list")
    ap.add_argument("--controller", default="pid")
    ap.add_argument("--no-checkpoint", action="store_true")
    a = ap.parse_args()
    p = ups.default_params()
    controller = get_controller(a.controller)
    gains = controller.default_gains()
    config = ups.RolloutConfig(checkpoint=not a.no_checkpoint)
    grad = jax.jit(jax.value_and_grad(loss_fn), static_argnames=("controller", "config"))
    for duration in (float(d) for d in a.duration.split(",")):
        reference = ups.paper_motion(control_times(duration))
        compiled = grad.lower(gains, p, controller=controller, reference=reference,
                              config=config).compile()
        mem = compiled.memory_analysis()
        total = (mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes)
        t0 = time.perf_counter()
        value, g = compiled(gains, p, reference=reference)
        jax.block_until_ready(g)
        wall = time.perf_counter() - t0
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        temp = mem.temp_size_in_bytes / 2**20
        print(f"{a.controller}, {duration:g} s, checkpoint={not a.no_checkpoint}: "
              f"XLA temp {temp:.2f} MiB ({temp / duration:.3f} MiB per simulated s), total "
              f"{total / 2**20:.2f} MiB; process peak RSS {rss:.0f} MiB; gradient wall "
              f"{wall:.2f} s; loss {float(value):.3e}", flush=True)


if __name__ == "__main__":
    main()
