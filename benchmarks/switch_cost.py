"""What the friction switching estimate costs (docs/model.md section 6, "The estimate at friction
reversals"): the default RolloutConfig() against RolloutConfig(switch_estimate=False) (the same
states, the embedded estimate alone), timed interleaved (A B A B ...) so that a drifting load
on a shared machine hits both alike: a single 10 s compound rollout and a batch of 256 2 s
rollouts sharded over the host devices (bulk modulus 2e8 .. 1.4e9 Pa), as
``benchmarks/run.py --sections solvers`` builds them. Run it under the timing lock:

    flock /tmp/ups3s-timing.lock python benchmarks/switch_cost.py [--rounds 7]

Writes benchmarks/results/switch_cost.md (medians, the per-round ratios, load average).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import pathlib
import statistics
import time

HERE = pathlib.Path(__file__).resolve().parent


def _run_module():
    spec = importlib.util.spec_from_file_location("ups3s_bench_run", HERE / "run.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--batch-duration", type=float, default=2.0)
    ap.add_argument("--out", default=str(HERE / "results" / "switch_cost.md"))
    a = ap.parse_args(argv)
    run = _run_module()
    flags, _ = run._set_xla_flags("recommended")
    load0, t_start = os.getloadavg(), time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())
    bench = run.Bench(quick=False)
    jax, jnp, ups = bench.jax, bench.jnp, bench.ups
    configs = {"default (with the switching estimate)": ups.RolloutConfig(),
               "switch_estimate=False": ups.RolloutConfig(switch_estimate=False)}
    devices = jax.local_devices()
    moduli = jnp.linspace(2e8, 1.4e9, a.batch, dtype=bench.p.bulk_modulus.dtype)
    keys = jax.random.split(jax.random.PRNGKey(1), a.batch)
    thunks = {}
    for label, cfg in configs.items():
        _, single, _ = bench.compile_rollout(a.duration, config=cfg)
        cb = bench.batch_fn(a.batch_duration, devices=devices, config=cfg).lower(
            moduli, keys).compile()
        batch = lambda cb=cb: jax.block_until_ready(cb(moduli, keys))  # noqa: E731
        single(), batch()                                   # warm-up
        thunks[label] = (single, batch)
    times = {label: {"single": [], "batch": []} for label in configs}
    for _ in range(a.rounds):
        for label, (single, batch) in thunks.items():
            for kind, fn in (("single", single), ("batch", batch)):
                t0 = time.perf_counter()
                fn()
                times[label][kind].append(time.perf_counter() - t0)
    load1 = os.getloadavg()
    on, off = (times[k] for k in configs)
    lines = ["# The friction switching estimate's cost (benchmarks/switch_cost.py)", "",
             f"{t_start} UTC; load average {', '.join(f'{x:.2f}' for x in load0)} (start) / "
             f"{', '.join(f'{x:.2f}' for x in load1)} (end); XLA_FLAGS `{flags}`; "
             f"{a.rounds} interleaved rounds after a warm-up; compound controller, prototype "
             f"sensors; single: one {a.duration:g} s rollout; batch: {a.batch} rollouts of "
             f"{a.batch_duration:g} s sharded over {len(devices)} host devices.", "",
             "| config | single: ms per simulated s (median) | batch: ms per simulated s per "
             "sample (median) |", "|---|---:|---:|"]
    for label in configs:
        t = times[label]
        lines.append(f"| {label} | {statistics.median(t['single']) / a.duration * 1e3:.2f} | "
                     f"{statistics.median(t['batch']) / a.batch_duration / a.batch * 1e3:.3f} |")
    for kind in ("single", "batch"):
        ratios = [x / y for x, y in zip(on[kind], off[kind])]
        lines += ["", f"{kind}: default / switch_estimate=False per round: "
                  + ", ".join(f"{r:.3f}" for r in ratios)
                  + f"; median {statistics.median(ratios):.3f}"]
    text = "\n".join(lines) + "\n"
    pathlib.Path(a.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
