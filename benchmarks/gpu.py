"""Batched rollouts on an accelerator: samples/s in float32 and float64, and accuracy against
float64 on the CPU (issue 14 item 6).

Each batch is B closed-loop rollouts of the paper motion (compound controller by default, full
plant, the default RolloutConfig, ideal sensors so that the dtypes compare, one key per sample)
on plants whose
bulk modulus spans 2e8 .. 1.4e9 Pa and payload 0.5 .. 2x across the batch, reduced inside the
compiled function to the sweep metrics (``sweeps.metrics.sample_metrics``), as a sweep runs
them. Per (dtype, B): compile time, median wall time, samples/s, the XLA memory estimate
(``memory_analysis``: arguments + outputs + temporaries) per sample, and, for the first
``--check`` samples, the deviation of mean z_c and of the final attitude from a float64 run of
the same samples on the CPU.

    python benchmarks/gpu.py [--sizes 1024,4096,16384,65536] [--duration 2] [--dtypes float32,float64]
                             [--check 64] [--controller compound] [--out benchmarks/results/gpu]

Without an accelerator it runs on the CPU (the CI smoke test uses tiny sizes). The figures of a
GPU run go into docs/performance.md ("GPU").
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent


def plants(base, size: int, dtype):
    """(bulk modulus, platform mass) of the B samples, spread over the batch (Pa, kg)."""
    i = jnp.arange(size, dtype=dtype)
    frac = (i * 0.6180339887498949) % 1.0          # golden-ratio spread: any prefix covers it
    modulus = 2e8 * (1.4e9 / 2e8) ** frac
    mass = base.platform_mass * 0.5 * 4.0 ** ((i * 0.7548776662466927) % 1.0)
    return modulus.astype(dtype), mass.astype(dtype)


def batch_program(controller_name: str, duration: float, dtype, device):
    """jit of the batch (modulus (B,), mass (B,), keys (B, 2)) -> metrics {name: (B,)}."""
    import ups3s_jax as ups
    from ups3s_jax.control import get_controller
    from ups3s_jax.references import paper_motion
    from ups3s_jax.simulation import compiled_rollout, control_times
    from ups3s_jax.sweeps.metrics import sample_metrics

    base = ups.default_params(dtype)
    ctrl = get_controller(controller_name)
    gains = jax.tree.map(lambda g: jnp.asarray(g, dtype), ctrl.default_gains())
    ref = paper_motion(control_times(duration, 1e-3, dtype))
    # ideal sensors: float32 and float64 would draw different noise from one key
    sensors = jax.tree.map(lambda x: jnp.asarray(x, dtype), ups.SensorConfig.ideal())
    config = ups.RolloutConfig()

    def one(modulus, mass, key):
        p = base.replace(bulk_modulus=modulus, platform_mass=mass)
        traj = compiled_rollout(p, ctrl, gains, ref, key, sensors, config)
        m = sample_metrics(traj, p.stroke, 1.0 if duration > 1.0 else 0.0, 1e-3)
        return {"zc_mean": m["zc_mean"], "resolved": m["resolved"], "diverged": m["diverged"],
                "q_end": traj.q[-1]}

    return base, jax.jit(jax.vmap(one))


def run(size: int, dtype, duration: float, controller: str, device, repeats: int):
    base, prog = batch_program(controller, duration, dtype, device)
    modulus, mass = plants(base, size, dtype)
    keys = jax.random.split(jax.random.PRNGKey(0), size)
    args = jax.device_put((modulus, mass, keys), device)
    t0 = time.perf_counter()
    compiled = prog.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    mem = None
    try:
        ma = compiled.memory_analysis()
        mem = int(ma.argument_size_in_bytes + ma.output_size_in_bytes + ma.temp_size_in_bytes)
    except Exception:  # not every backend reports it
        pass
    return {"size": size, "dtype": jnp.dtype(dtype).name, "compile_s": compile_s,
            "median_s": statistics.median(times), "runs_s": times,
            "samples_per_s": size / statistics.median(times),
            "memory_bytes": mem, "memory_per_sample_bytes": None if mem is None else mem / size,
            "diverged": int(np.sum(np.asarray(out["diverged"]))),
            "unresolved": int(np.sum(~np.asarray(out["resolved"]))),
            "zc_mean": np.asarray(out["zc_mean"], np.float64),
            "q_end": np.asarray(out["q_end"], np.float64)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1024,4096,16384,65536")
    ap.add_argument("--dtypes", default="float32,float64")
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--check", type=int, default=64, help="samples checked against CPU float64")
    ap.add_argument("--controller", default="compound")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(HERE / "results" / "gpu"))
    a = ap.parse_args(argv)
    device = jax.devices()[0]
    cpu = jax.devices("cpu")[0]
    sizes = [int(s) for s in a.sizes.split(",")]
    check = min(a.check, min(sizes))
    ref = run(check, jnp.float64, a.duration, a.controller, cpu, 1)
    rows = []
    for dt in a.dtypes.split(","):
        for size in sizes:
            r = run(size, jnp.dtype(dt).type, a.duration, a.controller, device, a.repeats)
            zc, zr = r.pop("zc_mean")[:check], ref["zc_mean"]
            q, qr = r.pop("q_end")[:check], ref["q_end"]
            rel = np.abs(zc - zr) / np.abs(zr)
            r["check_samples"] = check
            r["zc_mean_rel_dev_max"] = float(np.nanmax(rel))
            r["q_end_dev_max_rad"] = float(np.nanmax(np.abs(q - qr)))
            rows.append(r)
            print(json.dumps(r), flush=True)
    res = {"device": str(device), "platform": device.platform, "host": platform.node(),
           "jax": jax.__version__, "duration_s": a.duration, "controller": a.controller,
           "rows": rows}
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(res, indent=1))
    lines = [f"# Batched rollouts on {device} ({device.platform}), {a.controller}, "
             f"{a.duration:g} s paper motion (benchmarks/gpu.py)", "",
             "| dtype | batch | samples/s | wall | compile | memory per sample | "
             f"vs CPU float64 ({check} samples): mean z_c rel. / final q (rad) | diverged | "
             "unresolved |", "|---|---:|---:|---:|---:|---:|---|---:|---:|"]
    for r in rows:
        mem = "n/a" if r["memory_per_sample_bytes"] is None else \
            f"{r['memory_per_sample_bytes'] / 2**20:.2f} MiB"
        lines.append(f"| {r['dtype']} | {r['size']} | {r['samples_per_s']:.1f} | "
                     f"{r['median_s']:.3g} s | {r['compile_s']:.1f} s | {mem} | "
                     f"{r['zc_mean_rel_dev_max']:.1e} / {r['q_end_dev_max_rad']:.1e} | "
                     f"{r['diverged']} | {r['unresolved']} |")
    text = "\n".join(lines) + "\n"
    out.with_suffix(".md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
