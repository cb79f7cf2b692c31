"""Performance benchmarks of the ups3s JAX rollout against the NumPy/SciPy peer, in one run.

    python benchmarks/run.py [--quick] [--sections compile,single,...] [--xla-flags recommended]

Every timing is the median of several runs after a warm-up (the compile call); the JSON keeps all
runs. Sections (default: all):

  peer      benchmarks/numpy_peer.py: simulate_solve_ivp (LSODA, rtol 1e-6, one call per 1 ms
            control interval) and simulate_rk4 (h = 5e-4 s, the JAX step), PID, ideal sensors,
            over a short horizon scaled to 10 s, each checked against the JAX rollout of the same
            closed loop (max attitude and pressure difference).
  compile   trace + lower and XLA compile time of the 10 s closed-loop rollout, HLO size, fusions.
  single    one 10 s closed-loop rollout (full plant, 1 kHz, compound controller; PID too).
  substeps  1, 2 and 8 RK4 substeps per tick: separates the per-tick from the per-substep cost.
  batch     per-rollout time in vmapped batches of 64, 256, 1024 (bulk modulus 2e8 .. 1.4e9 Pa
            across the batch, one noise key per rollout), 2 s rollouts scaled to 10 s: on one
            host device (one core: XLA:CPU runs a rollout loop on one thread) and sharded over
            one host device per core (``shard_map``, as ``ups3s sweep`` runs a batch).
  horizon   single rollout at 1, 10, 60 s.
  solvers   before / after in one run: today's default RolloutConfig (RK4Embedded with its
            in-scan error estimate) against the former path (``RolloutConfig(solver=RK4())``,
            the same states without the estimate): a 10 s compound rollout, and a batch of 256 2 s rollouts sharded over the
            host devices (bulk modulus 2e8 .. 1.4e9 Pa), in ms per simulated second; ratios.
            Also rows for ETDRK4 at one step per tick, for the default with its stages
            written out (``stage_loop=False``, no substep loop), and a cost floor: one plant
            right-hand side per tick (explicit Euler, not a usable scheme).
  conditioning  a 64-sample x 10 s sweep (standard distributions) with and without the
            conditioning check (ups3s_jax/conditioning.py: two twins per sample), same process,
            alternating: wall time and ratio.
  gradient  gradient of a tuning loss (mean smooth z_c^2, w.r.t. the controller gains) through
            the rollout: time as a multiple of the forward loss, XLA memory analysis, and the
            process RSS from /proc (fresh subprocess; peak reset at its start, since a child
            inherits its parent's ru_maxrss): at start, after the forward, after the
            gradient's compile, and the growth while the compiled gradient runs.
  float32   the same rollout in float32 (fresh subprocess, jax_enable_x64 off, ideal sensors):
            speed and max attitude deviation from float64; and a vmapped batch of 256 (64 with
            --quick) 2 s rollouts on one host device in both dtypes: speed and final attitude
            deviation (ideal sensors: the two dtypes draw different noise from one key).

``--quick`` (CI smoke test, ~2-3 min): shorter horizons (said in the output), fewer repeats,
batches of 64 and 256 only, no substep/horizon sweeps. Results go to
benchmarks/results/performance[_quick].json and .md.

XLA flags. XLA:CPU emits each fusion of a while-loop body as a separate kernel launched by its
thunk runtime (~0.1 us each); loops whose buffers are below 1 kB are compiled into one function
instead. ``--xla-flags recommended`` (the default) raises that limit
(``--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000``) so that the
whole rollout loop is one compiled function; ``--xla-flags default`` leaves XLA as it is. A
user-set XLA_FLAGS is never overridden. See docs/performance.md.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import importlib.util
import json
import math
import os
import pathlib
import platform
import resource
import statistics
import subprocess
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
RECOMMENDED_XLA_FLAGS = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000"
ALL_SECTIONS = ("peer", "compile", "single", "substeps", "batch", "horizon", "solvers",
                "conditioning", "gradient", "float32")
QUICK_SECTIONS = ("peer", "compile", "single", "batch", "gradient", "float32")


@functools.lru_cache(maxsize=None)
def _euler_floor_class():
    """The solvers section's cost floor (defined on first use: this script sets XLA's flags
    before it imports jax)."""
    import dataclasses

    import jax

    from ups3s_jax.integrate import Solver

    @dataclasses.dataclass(frozen=True)
    class EulerFloor(Solver):
        """Explicit Euler without an estimate: one right-hand side per step."""

        name = "euler-floor"
        evaluations_in_loop = False

        def step(self, rhs, state, solver_state, h, stage_loop: bool = True):
            rate = rhs(state)
            return jax.tree.map(lambda s, r: s + h * r, state, rate), None, None

    return EulerFloor


def _EulerFloor():
    return _euler_floor_class()()


def _set_xla_flags(mode: str):
    """Set XLA_FLAGS before JAX is imported (no-op if the user set XLA_FLAGS). "recommended" is
    what ``import ups3s_jax`` applies by itself (ups3s_jax/runtime.py); "default" opts out of it
    (UPS3S_XLA_DEFAULTS=0), leaving XLA as it is."""
    if "XLA_FLAGS" in os.environ:
        return os.environ["XLA_FLAGS"], "user"
    if mode == "recommended":
        # plus one host device per core, as ``ups3s sweep`` sets (runtime.use_all_cpu_cores):
        # only the sharded batch rows use more than the first device
        flags = RECOMMENDED_XLA_FLAGS
        if (os.cpu_count() or 1) > 1:
            flags += f" --xla_force_host_platform_device_count={os.cpu_count()}"
        os.environ["XLA_FLAGS"] = flags
        return flags, "recommended"
    os.environ["UPS3S_XLA_DEFAULTS"] = "0"
    return "", "default"


def _devices(row):
    n = row.get("devices", 1)
    return "1 host device (1 core)" if n == 1 else f"sharded over {n} host devices ({n} cores)"


def _median(xs):
    return statistics.median(xs) if xs else float("nan")


def _timed(fn, repeats):
    """Run ``fn`` (which blocks on its result) ``repeats`` times; list of wall seconds."""
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _load_peer():
    spec = importlib.util.spec_from_file_location("numpy_peer", HERE / "numpy_peer.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def machine_info():
    cpu = "unknown"
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"nproc": os.cpu_count(), "cpu_model": cpu, "platform": platform.platform(),
            "python": sys.version.split()[0], "load_average_start": os.getloadavg()}


# ---------------------------------------------------------------------------------------------
# JAX side (imported lazily, after XLA_FLAGS is set)


class Bench:
    def __init__(self, quick: bool, x64: bool = True, controller: str | None = None):
        import jax
        jax.config.update("jax_enable_x64", x64)
        import jax.numpy as jnp
        import ups3s_jax as ups
        from ups3s_jax.simulation import compiled_rollout, control_times

        self.jax, self.jnp, self.ups = jax, jnp, ups
        self.compiled_rollout, self.control_times = compiled_rollout, control_times
        self.quick = quick
        self.p = ups.default_params()
        self.controller_name, self.controller_note = self._controller()
        if controller:
            self.controller_name, self.controller_note = controller, f"{controller} (--controller)"

    def _controller(self):
        try:
            from ups3s_jax.control import get_controller
            get_controller("compound")
            return "compound", "compound impedance (get_controller('compound'))"
        except Exception as e:  # the compound controller is not importable (yet)
            return "pid", f"PID: get_controller('compound') failed ({type(e).__name__}: {e})"

    def controller(self, name=None):
        from ups3s_jax.control import get_controller
        return get_controller(name or self.controller_name)

    def reference(self, duration, dtype=None):
        return self.ups.paper_motion(self.control_times(duration, dtype=dtype))

    def rollout_fn(self, name=None, sensors=None, config=None):
        """(compiled executable, args, thunk) of one closed-loop rollout."""
        ups, jax = self.ups, self.jax
        ctrl = self.controller(name)
        gains = ctrl.default_gains()
        sensors = ups.SensorConfig() if sensors is None else sensors
        config = ups.RolloutConfig() if config is None else config
        key = jax.random.PRNGKey(0)
        return ctrl, gains, sensors, config, key

    def compile_rollout(self, duration, name=None, sensors=None, config=None):
        ups, jax = self.ups, self.jax
        ctrl, gains, sensors, config, key = self.rollout_fn(name, sensors, config)
        ref = self.reference(duration, self.p.stroke.dtype)
        t0 = time.perf_counter()
        lowered = self.compiled_rollout.lower(self.p, ctrl, gains, ref, key, sensors, config)
        t1 = time.perf_counter()
        compiled = lowered.compile()
        t2 = time.perf_counter()
        run = lambda: jax.block_until_ready(compiled(self.p, gains, ref, key, sensors))  # noqa
        return compiled, run, {"trace_lower_s": t1 - t0, "compile_s": t2 - t1}

    # -- sections ---------------------------------------------------------------------------

    def section_compile(self, duration, repeats):
        out = {"duration_s": duration, "controller": self.controller_name, "runs": []}
        for _ in range(repeats):
            self.jax.clear_caches()
            compiled, run, t = self.compile_rollout(duration)
            text = compiled.as_text()
            t.update(hlo_chars=len(text), fusions=text.count(" fusion("),
                     while_loops=text.count(" while("))
            out["runs"].append(t)
        for k in ("trace_lower_s", "compile_s"):
            out[k] = _median([r[k] for r in out["runs"]])
        out["total_s"] = out["trace_lower_s"] + out["compile_s"]
        out["hlo_chars"] = out["runs"][-1]["hlo_chars"]
        out["fusions"] = out["runs"][-1]["fusions"]
        return out

    def section_single(self, duration, repeats, names):
        out = {"duration_s": duration, "repeats": repeats}
        for name in names:
            compiled, run, t = self.compile_rollout(duration, name)
            run()
            times = _timed(run, repeats)
            traj = run()
            out[name] = {"median_s": _median(times), "min_s": min(times), "runs_s": times,
                         "per_tick_us": _median(times) / round(duration * 1e3) * 1e6,
                         "compile_s": t["compile_s"], "diverged": bool(traj.diverged),
                         "z_c_mean": float(self.ups.comprehensive_error(traj).mean())}
        return out

    def section_substeps(self, duration, repeats, substeps_list):
        out = {"duration_s": duration, "controller": self.controller_name, "rows": []}
        for n in substeps_list:
            compiled, run, t = self.compile_rollout(duration,
                                                    config=self.ups.RolloutConfig(substeps=n))
            run()
            times = _timed(run, repeats)
            out["rows"].append({"substeps": n, "median_s": _median(times), "runs_s": times,
                                "per_tick_us": _median(times) / round(duration * 1e3) * 1e6})
        # least squares: per-tick time = a + b * substeps
        xs = [r["substeps"] for r in out["rows"]]
        ys = [r["per_tick_us"] for r in out["rows"]]
        if len(xs) >= 2:
            mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
            b = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
            out["per_tick_overhead_us"] = my - b * mx
            out["per_substep_us"] = b
        return out

    def section_solvers(self, duration, batch_duration, size, repeats):
        from ups3s_jax.integrate import ETDRK4, RK4
        jax, jnp, ups = self.jax, self.jnp, self.ups
        configs = {"before (RK4, no estimate)": ups.RolloutConfig(solver=RK4()),
                   "after (default)": ups.RolloutConfig()}
        if ups.RolloutConfig().switch_estimate:
            # the default's estimate without the friction switching part (the default until
            # 2026-12-24): what that part costs (docs/model.md section 6)
            configs["default, embedded estimate only"] = ups.RolloutConfig(switch_estimate=False)
        if ups.RolloutConfig().solver != ETDRK4():
            configs["ETDRK4, 1 step per tick"] = ups.RolloutConfig(solver=ETDRK4(), substeps=1)
        # the default scheme with its stages written out (no stage loop, no substep loop): the
        # same states to round-off, a longer compile (docs/performance.md)
        n = ups.RolloutConfig().substeps
        configs["default, stages written out"] = ups.RolloutConfig(stage_loop=False,
                                                                   substep_unroll=n)
        # a cost floor, not a scheme: one right-hand side per tick (explicit Euler at
        # h = 1 ms, inaccurate and unstable on stiff plants): what any scheme with at least
        # one plant evaluation per tick costs at least, with the same sensors, controller and
        # record around it (the bound of docs/performance.md on the speed target)
        configs["floor: 1 RHS per tick (explicit Euler, not usable)"] = ups.RolloutConfig(
            solver=_EulerFloor(), substeps=1)
        out = {"duration_s": duration, "batch_duration_s": batch_duration, "batch": size,
               "controller": self.controller_name, "rows": {}}
        devices = jax.local_devices()
        moduli = jnp.linspace(2e8, 1.4e9, size, dtype=self.p.bulk_modulus.dtype)
        keys = jax.random.split(jax.random.PRNGKey(1), size)
        for label, config in configs.items():
            compiled, run, t = self.compile_rollout(duration, config=config)
            run()
            single = _timed(run, repeats)
            batch = self.batch_fn(batch_duration, devices=devices, config=config)
            cb = batch.lower(moduli, keys).compile()
            brun = lambda: jax.block_until_ready(cb(moduli, keys))  # noqa: E731
            brun()
            btimes = _timed(brun, max(2, repeats // 2))
            _, _, div = brun()
            out["rows"][label] = {
                "single_median_s": _median(single), "single_runs_s": single,
                "single_ms_per_sim_s": _median(single) / duration * 1e3,
                "compile_s": t["compile_s"], "batch_median_s": _median(btimes),
                "batch_runs_s": btimes, "devices": len(devices),
                "batch_ms_per_sim_s_per_sample": _median(btimes) / batch_duration / size * 1e3,
                "batch_diverged": int(jnp.sum(div))}
        labels = list(configs)
        b, a = (out["rows"][k] for k in labels[:2])
        out["single_ratio_after_over_before"] = a["single_median_s"] / b["single_median_s"]
        out["batch_ratio_after_over_before"] = a["batch_median_s"] / b["batch_median_s"]
        for k in labels[1:]:
            r = out["rows"][k]
            r["single_over_before"] = r["single_median_s"] / b["single_median_s"]
            r["batch_over_before"] = r["batch_median_s"] / b["batch_median_s"]
        if "default, embedded estimate only" in out["rows"]:
            e = out["rows"]["default, embedded estimate only"]
            out["switch_estimate_cost"] = {"single": a["single_median_s"] / e["single_median_s"],
                                           "batch": a["batch_median_s"] / e["batch_median_s"]}
        out["load_average_end"] = os.getloadavg()
        return out

    def batch_fn(self, duration, name=None, devices=None, sensors=None, config=None):
        """jit of the vmapped batch; with ``devices`` (more than one) the batch axis is sharded
        over them by ``shard_map`` (each device runs its share as one vmapped rollout loop)."""
        jax, jnp, ups = self.jax, self.jnp, self.ups
        ctrl, gains, sensors, config, _ = self.rollout_fn(name, sensors, config)
        ref = self.reference(duration, self.p.stroke.dtype)
        base = self.p
        rollout = self.compiled_rollout

        def batch(moduli, keys):
            def one(modulus, key):
                traj = rollout(base.replace(bulk_modulus=modulus), ctrl, gains, ref, key,
                               sensors, config)
                return (jnp.mean(ups.comprehensive_error(traj)), traj.q[-1], traj.diverged)
            return jax.vmap(one)(moduli, keys)

        if devices is None or len(devices) == 1:
            return jax.jit(batch)  # the default device, jax.local_devices()[0]
        import numpy as np
        from jax.sharding import Mesh, PartitionSpec
        mesh = Mesh(np.array(devices), ("samples",))
        spec = PartitionSpec("samples")
        return jax.jit(jax.shard_map(batch, mesh=mesh, in_specs=(spec, spec), out_specs=spec,
                                     check_vma=False))

    def section_conditioning(self, duration, size, repeats):
        """A sweep (``run_sweep``, in memory, the standard distributions, the default step)
        with and without the conditioning check, alternating, after one warm-up call each
        (which compiles): wall s per call, medians, and their ratio."""
        import warnings

        from ups3s_jax.conditioning import ConditioningCheck
        from ups3s_jax.sweeps import run_sweep
        from ups3s_jax.sweeps.spec import SweepSpec
        from ups3s_jax.sweeps.standard import standard_distributions
        spec = SweepSpec(distributions=dict(standard_distributions()), n_samples=size, seed=0)
        kinds = {"without the check": None, "with the check (2 twins)": ConditioningCheck()}

        def call(check):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                t0 = time.perf_counter()
                r = run_sweep(spec, self.controller_name, duration=duration, chunk_size=size,
                              t_start=min(1.0, duration / 2),
                              refine_substeps=0, conditioning=check)
                return time.perf_counter() - t0, r

        times = {k: [] for k in kinds}
        first = {k: call(c)[0] for k, c in kinds.items()}
        for _ in range(repeats):
            for k, c in kinds.items():
                times[k].append(call(c)[0])
        _, with_check = call(kinds["with the check (2 twins)"])
        out = {"duration_s": duration, "samples": size, "controller": self.controller_name,
               "rows": {k: {"first_call_s": first[k], "runs_s": times[k],
                            "median_s": _median(times[k]),
                            "ms_per_sim_s_per_sample": _median(times[k]) / duration / size * 1e3}
                        for k in kinds},
               "n_ill_conditioned": with_check.summary()["n_ill_conditioned"]}
        a, b = (out["rows"][k]["median_s"] for k in kinds)
        out["ratio_with_over_without"] = b / a
        return out

    def section_batch(self, duration, sizes, repeats):
        jax, jnp = self.jax, self.jnp
        devices = jax.local_devices()
        layouts = [devices[:1]] + ([devices] if len(devices) > 1 else [])
        out = {"duration_s": duration, "controller": self.controller_name,
               "bulk_modulus_range_pa": [2e8, 1.4e9], "host_devices": len(devices), "rows": []}
        for layout in layouts:
            batch = self.batch_fn(duration, devices=layout)
            for b in sizes:
                moduli = jnp.linspace(2e8, 1.4e9, b, dtype=self.p.bulk_modulus.dtype)
                keys = jax.random.split(jax.random.PRNGKey(1), b)
                t0 = time.perf_counter()
                compiled = batch.lower(moduli, keys).compile()
                tc = time.perf_counter() - t0
                run = lambda: jax.block_until_ready(compiled(moduli, keys))  # noqa: E731
                run()
                times = _timed(run, repeats)
                zc, _, div = run()
                out["rows"].append({"batch": b, "devices": len(layout), "compile_s": tc,
                                    "median_s": _median(times), "runs_s": times,
                                    "per_rollout_s": _median(times) / b,
                                    "diverged": int(jnp.sum(div)),
                                    "z_c_mean_range": [float(jnp.min(zc)), float(jnp.max(zc))]})
        return out

    def section_horizon(self, durations, repeats):
        out = {"controller": self.controller_name, "rows": []}
        for d in durations:
            self.jax.clear_caches()  # a real compile per horizon (the 10 s one ran before)
            compiled, run, t = self.compile_rollout(d)
            run()
            times = _timed(run, repeats)
            out["rows"].append({"duration_s": d, "median_s": _median(times), "runs_s": times,
                                "compile_s": t["compile_s"],
                                "per_simulated_second_s": _median(times) / d})
        return out

    def trajectory(self, duration, name, sensors, substeps=None):
        config = self.ups.RolloutConfig() if substeps is None else \
            self.ups.RolloutConfig(substeps=substeps)
        compiled, run, t = self.compile_rollout(duration, name, sensors, config)
        run()
        times = _timed(run, 3)
        return run(), times


# ---------------------------------------------------------------------------------------------
# subprocess workers


def _proc_status_mib(field: str) -> float | None:
    """VmRSS / VmHWM of this process from /proc/self/status (MiB), None where there is none."""
    try:
        for line in pathlib.Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return float(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def _reset_peak_rss() -> bool:
    """Reset this process's peak RSS (VmHWM) to its current RSS (Linux: clear_refs 5). Needed
    because a subprocess inherits the parent's ru_maxrss through fork + exec: the worker's
    getrusage peak started at the benchmark driver's ~1.2 GB, which the second and third
    sessions misread as the JAX runtime's."""
    try:
        pathlib.Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def _peak_rss_mib() -> float:
    hwm = _proc_status_mib("VmHWM")
    return hwm if hwm is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def worker_gradient(args):
    """Forward loss vs value_and_grad through the rollout; memory; peak RSS (this process)."""
    b = Bench(args.quick, controller=args.controller)
    jax, jnp, ups = b.jax, b.jnp, b.ups
    ctrl, gains, sensors, config, key = b.rollout_fn()
    ref = b.reference(args.duration, b.p.stroke.dtype)
    rollout = b.compiled_rollout
    p = b.p

    def loss(g):
        traj = rollout(p, ctrl, g, ref, key, sensors, config)
        return jnp.mean(ups.smooth_comprehensive_error(traj) ** 2)

    resettable = _reset_peak_rss()
    rss0 = _peak_rss_mib()
    fwd = jax.jit(loss).lower(gains).compile()
    rss_before_fwd_run = _proc_status_mib("VmRSS")
    rss_fwd_compile = _peak_rss_mib()
    _reset_peak_rss()
    jax.block_until_ready(fwd(gains))
    t_fwd = _timed(lambda: jax.block_until_ready(fwd(gains)), args.repeats)
    rss_fwd_run_peak = _proc_status_mib("VmHWM") if resettable else None
    rss_fwd = max(_peak_rss_mib(), rss_fwd_compile)
    t0 = time.perf_counter()
    grad = jax.jit(jax.value_and_grad(loss)).lower(gains).compile()
    tc = time.perf_counter() - t0
    mem = grad.memory_analysis()  # before the reset below: it allocates ~100 MiB itself
    rss_compiled = _peak_rss_mib()
    # the gradient's own run: peak RSS while it runs, above the RSS the process holds before
    # (the runtime, the compiled programs and what the compiler left allocated)
    rss_before_run = _proc_status_mib("VmRSS")
    _reset_peak_rss()
    value, g = grad(gains)
    jax.block_until_ready(g)
    t_grad = _timed(lambda: jax.block_until_ready(grad(gains)), args.repeats)
    rss_run_peak = _proc_status_mib("VmHWM") if resettable else None
    rss_grad = max(_peak_rss_mib(), rss_compiled)
    fmem = fwd.memory_analysis()
    leaves = jax.tree.leaves(g)
    return {"duration_s": args.duration, "controller": b.controller_name,
            "loss": float(value), "grad_finite": all(bool(jnp.all(jnp.isfinite(x))) for x in leaves),
            "forward_median_s": _median(t_fwd), "forward_runs_s": t_fwd,
            "grad_median_s": _median(t_grad), "grad_runs_s": t_grad,
            "grad_over_forward": _median(t_grad) / _median(t_fwd),
            "grad_compile_s": tc,
            "xla_grad_temp_mib": mem.temp_size_in_bytes / 2**20,
            "xla_grad_total_mib": (mem.temp_size_in_bytes + mem.argument_size_in_bytes
                                   + mem.output_size_in_bytes) / 2**20,
            "xla_forward_temp_mib": fmem.temp_size_in_bytes / 2**20,
            "rss_start_mib": rss0, "rss_peak_after_forward_mib": rss_fwd,
            "rss_forward_run_growth_mib": (None if rss_fwd_run_peak is None
                                           or rss_before_fwd_run is None
                                           else rss_fwd_run_peak - rss_before_fwd_run),
            "rss_peak_after_grad_compile_mib": rss_compiled,
            "rss_before_grad_run_mib": rss_before_run,
            "rss_peak_during_grad_run_mib": rss_run_peak,
            "rss_grad_run_growth_mib": (None if rss_run_peak is None or rss_before_run is None
                                        else rss_run_peak - rss_before_run),
            "rss_peak_after_grad_mib": rss_grad}


def worker_float32(args):
    """Single rollout in the dtype of this process (x64 off -> float32), ideal sensors; saves q."""
    import numpy as np
    b = Bench(args.quick, x64=args.x64, controller=args.controller)
    ups = b.ups
    traj, times = b.trajectory(args.duration, None, ups.SensorConfig.ideal())
    np.save(args.save, np.asarray(traj.q))
    out = {"duration_s": args.duration, "dtype": str(traj.q.dtype), "median_s": _median(times),
           "runs_s": times, "diverged": bool(traj.diverged)}
    if args.batch:
        # a vmapped batch on one host device (bulk moduli 2e8..1.4e9 Pa) as in the batch section,
        # where SIMD width matters; ideal sensors, since the noise draws differ between dtypes
        jax, jnp = b.jax, b.jnp
        duration = 2.0 if not args.quick else 1.0
        batch = b.batch_fn(duration, devices=jax.local_devices()[:1],
                           sensors=ups.SensorConfig.ideal())
        moduli = jnp.linspace(2e8, 1.4e9, args.batch, dtype=b.p.bulk_modulus.dtype)
        keys = jax.random.split(jax.random.PRNGKey(1), args.batch)
        compiled = batch.lower(moduli, keys).compile()
        run = lambda: jax.block_until_ready(compiled(moduli, keys))  # noqa: E731
        run()
        batch_times = _timed(run, args.repeats)
        _, q_end, div = run()
        np.save(args.save.replace(".npy", "_batch.npy"), np.asarray(q_end))
        out["batch"] = {"size": args.batch, "duration_s": duration,
                        "per_rollout_s": _median(batch_times) / args.batch,
                        "runs_s": batch_times, "diverged": int(np.sum(np.asarray(div)))}
    return out


def _run_worker(kind, args, extra):
    cmd = [sys.executable, str(pathlib.Path(__file__).resolve()), "--worker", kind,
           "--duration", str(args["duration"]), "--repeats", str(args["repeats"])] + extra
    if args.get("controller"):
        cmd += ["--controller", args["controller"]]
    if args.get("quick"):
        cmd.append("--quick")
    env = dict(os.environ)
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=str(ROOT),
                          timeout=3600)
    if proc.returncode != 0:
        raise RuntimeError(f"worker {kind} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------------------------------
# the peer


def section_peer(bench, duration, repeats):
    import numpy as np
    peer = _load_peer()
    prm = peer.prepare(peer.params_from_jax(bench.p))
    ups = bench.ups
    jax_traj, jax_times = bench.trajectory(duration, "pid", ups.SensorConfig.ideal())
    jq = np.asarray(jax_traj.q)
    jpa, jpb = np.asarray(jax_traj.pressure_a), np.asarray(jax_traj.pressure_b)
    runs = {}
    for label, fn in (("solve_ivp LSODA rtol 1e-6", lambda: peer.simulate_solve_ivp(
            prm, duration, method="LSODA", rtol=1e-6)),
            ("NumPy RK4 h = 5e-4 s", lambda: peer.simulate_rk4(prm, duration, dt_plant=5e-4))):
        times, res = [], None
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = fn()
            times.append(time.perf_counter() - t0)
        dq = float(np.max(np.abs(res["q"] - jq)))
        dp = float(max(np.max(np.abs(res["pressure_a"] - jpa)),
                       np.max(np.abs(res["pressure_b"] - jpb))))
        runs[label] = {"median_s": _median(times), "runs_s": times,
                       "per_10s_s": _median(times) * 10.0 / duration, "nfev": int(res["nfev"]),
                       "max_attitude_diff_rad": dq, "max_pressure_diff_pa": dp}
    return {"duration_s": duration, "scaled_to_s": 10.0, "controller": "pid (ideal sensors)",
            "jax_same_loop_median_s": _median(jax_times), "jax_same_loop_runs_s": jax_times,
            "jax_same_loop_per_10s_s": _median(jax_times) * 10.0 / duration,
            "attitude_tolerance_rad": 1e-6, "runs": runs}


# ---------------------------------------------------------------------------------------------
# report


def _fmt(x, unit="s"):
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    if unit == "s":
        return f"{x:.3g} s" if x >= 1e-3 else f"{x * 1e3:.3g} ms"
    return f"{x:.3g} {unit}"


def markdown(res) -> str:
    m, cfg = res["machine"], res["config"]
    lines = [f"# ups3s performance ({'quick' if cfg['quick'] else 'full'} run)", "",
             f"- date: {res['date']}",
             f"- machine: {m['nproc']} CPUs, {m['cpu_model']}, {m['platform']}; load average "
             f"{', '.join(f'{x:.2f}' for x in m['load_average_start'])} (start) / "
             f"{', '.join(f'{x:.2f}' for x in m['load_average_end'])} (end)",
             f"- jax {res['versions']['jax']}, numpy {res['versions']['numpy']}, scipy "
             f"{res['versions']['scipy']}, float64 unless said",
             f"- XLA_FLAGS: `{cfg['xla_flags'] or '(none)'}` ({cfg['xla_flags_mode']})",
             f"- command: `{cfg['command']}`",
             f"- controller: {res.get('controller_note', '')}; full plant, 1 kHz control, "
             "RK4 2 substeps (h = 5e-4 s), prototype sensors unless said",
             "- every figure: median of the runs listed in the JSON, after a warm-up", ""]
    peer = res.get("peer")
    ref = None
    if peer:
        lsoda = peer["runs"]["solve_ivp LSODA rtol 1e-6"]
        ref = lsoda["per_10s_s"]
        lines += ["## Peer (NumPy/SciPy, benchmarks/numpy_peer.py), PID, ideal sensors", "",
                  f"Measured over {peer['duration_s']:g} s of simulated time and scaled to 10 s "
                  "(x 10 / duration). Same closed loop as the JAX rollout of the same duration "
                  f"(JAX: {_fmt(peer['jax_same_loop_median_s'])} for {peer['duration_s']:g} s).",
                  "", "| peer | wall, scaled to 10 s | rhs calls | max attitude diff to JAX | "
                  "max pressure diff |", "|---|---|---|---|---|"]
        for label, r in peer["runs"].items():
            lines.append(f"| {label} | {_fmt(r['per_10s_s'])} | {r['nfev']} | "
                         f"{r['max_attitude_diff_rad']:.2e} rad | "
                         f"{r['max_pressure_diff_pa']:.2e} Pa |")
        lines.append("")

    def ratio(x):
        return f"{ref / x:.0f}x faster" if (ref and x) else "n/a"

    lines += ["## Results", "", "| figure | value | target | vs LSODA peer (10 s) |",
              "|---|---|---|---|"]
    if "compile" in res:
        c = res["compile"]
        lines.append(f"| compile, {c['duration_s']:g} s {c['controller']} rollout (trace+lower "
                     f"{_fmt(c['trace_lower_s'])} + XLA {_fmt(c['compile_s'])}) | "
                     f"{_fmt(c['total_s'])} | <= 10 s | |")
    if "single" in res:
        s = res["single"]
        for name in (k for k in s if k not in ("duration_s", "repeats")):
            r = s[name]
            lines.append(f"| one {s['duration_s']:g} s rollout, {name} | {_fmt(r['median_s'])} "
                         f"({r['per_tick_us']:.1f} us/tick) | <= 0.25 s (10 s) | "
                         f"{ratio(r['median_s'] * 10.0 / s['duration_s'])} |")
    if "batch" in res:
        bt = res["batch"]
        for r in bt["rows"]:
            per10 = r["per_rollout_s"] * 10.0 / bt["duration_s"]
            lines.append(f"| per rollout, vmapped batch of {r['batch']} ({bt['duration_s']:g} s "
                         f"each), {_devices(r)} | {_fmt(r['per_rollout_s'])} ({_fmt(per10)} "
                         "scaled to 10 s) | "
                         "<= 0.025 s (10 s, B = 256) | "
                         f"{ratio(per10)} |")
    if "gradient" in res:
        g = res["gradient"]
        lines.append(f"| gradient of the tuning loss, {g['duration_s']:g} s | "
                     f"{_fmt(g['grad_median_s'])} = {g['grad_over_forward']:.2f} x forward "
                     f"({_fmt(g['forward_median_s'])}) | <= 4 x | "
                     f"{ratio(g['grad_median_s'] * 10.0 / g['duration_s'])} |")
        run_growth = g.get("rss_grad_run_growth_mib")
        during = ("" if run_growth is None else
                  f"; running it raises the process RSS by {run_growth:.0f} MiB (peak "
                  f"{g['rss_peak_during_grad_run_mib']:.0f} MiB while it runs)")
        lines.append(f"| gradient memory, {g['duration_s']:g} s | XLA temp "
                     f"{g['xla_grad_temp_mib']:.1f} MiB, total {g['xla_grad_total_mib']:.1f} MiB"
                     f"{during}; process peak RSS {g['rss_peak_after_grad_mib']:.0f} MiB with "
                     f"the gradient's compile ({g.get('rss_start_mib', 0):.0f} MiB at start, "
                     f"{g['rss_peak_after_forward_mib']:.0f} MiB after the forward) | "
                     "<= 300 MB | |")
    if "float32" in res:
        f = res["float32"]
        lines.append(f"| float32 vs float64, {f['duration_s']:g} s, ideal sensors | "
                     f"{_fmt(f['float32_median_s'])} vs {_fmt(f['float64_median_s'])} "
                     f"({f['float64_median_s'] / f['float32_median_s']:.2f}x); max attitude "
                     f"deviation {f['max_attitude_deviation_rad']:.2e} rad | within 1e-4 rad, "
                     "faster | |")
        fb = f.get("batch")
        if fb:
            dev = fb["final_attitude_deviation_rad"]
            lines.append(f"| float32 vs float64, vmapped batch of {fb['size']} on one core "
                         f"({fb['duration_s']:g} s rollouts, ideal sensors, E' 2e8..1.4e9 Pa) | "
                         f"{_fmt(fb['float32_per_rollout_s'])} vs "
                         f"{_fmt(fb['float64_per_rollout_s'])} per rollout "
                         f"({fb['float64_per_rollout_s'] / fb['float32_per_rollout_s']:.2f}x); "
                         f"final attitude deviation median {dev['median']:.1e}, max "
                         f"{dev['max']:.1e} rad | faster | |")
    lines.append("")
    if "substeps" in res:
        s = res["substeps"]
        lines += [f"## Per-tick vs per-substep cost ({s['duration_s']:g} s, {s['controller']})",
                  "", "| substeps | rollout | per tick |", "|---|---|---|"]
        for r in s["rows"]:
            lines.append(f"| {r['substeps']} | {_fmt(r['median_s'])} | "
                         f"{r['per_tick_us']:.1f} us |")
        if "per_substep_us" in s:
            lines += ["", f"Least-squares fit: per tick {s['per_tick_overhead_us']:.1f} us + "
                      f"{s['per_substep_us']:.1f} us per RK4 substep."]
        lines.append("")
    if "horizon" in res:
        h = res["horizon"]
        lines += ["## Growth with horizon (single rollout)", "",
                  "| horizon | rollout | per simulated second | compile |", "|---|---|---|---|"]
        for r in h["rows"]:
            lines.append(f"| {r['duration_s']:g} s | {_fmt(r['median_s'])} | "
                         f"{_fmt(r['per_simulated_second_s'])} | {_fmt(r['compile_s'])} |")
        lines.append("")
    if "batch" in res:
        bt = res["batch"]
        lines += [f"## Growth with batch size ({bt['duration_s']:g} s rollouts)", "",
                  "| batch | devices | whole batch | per rollout | compile | diverged |",
                  "|---|---|---|---|---|---|"]
        if "single" in res and res["single"]["duration_s"] == bt["duration_s"]:
            r = res["single"][bt["controller"]]
            lines.append(f"| 1 (not vmapped) | 1 | {_fmt(r['median_s'])} | {_fmt(r['median_s'])} "
                         f"| {_fmt(r['compile_s'])} | {int(r['diverged'])} |")
        for r in bt["rows"]:
            lines.append(f"| {r['batch']} | {r.get('devices', 1)} | {_fmt(r['median_s'])} "
                         f"| {_fmt(r['per_rollout_s'])} "
                         f"| {_fmt(r['compile_s'])} | {r['diverged']} |")
        lines.append("")
    cd = res.get("conditioning")
    if cd:
        lines += [f"## The conditioning check's cost (same run; {cd['controller']}, sweep of "
                  f"{cd['samples']} samples x {cd['duration_s']:g} s, standard distributions, "
                  "in memory)", "",
                  "| sweep | median wall s | ms per simulated s per sample | first call (compile) |",
                  "|---|---:|---:|---:|"]
        for label, r in cd["rows"].items():
            lines.append(f"| {label} | {r['median_s']:.2f} | {r['ms_per_sim_s_per_sample']:.2f}"
                         f" | {r['first_call_s']:.1f} s |")
        lines += ["", f"with / without: {cd['ratio_with_over_without']:.2f}x; "
                  f"ill-conditioned samples: {cd['n_ill_conditioned']}", ""]
    sv = res.get("solvers")
    if sv:
        lines += [f"## Solvers, before / after (same run; {sv['controller']}, single "
                  f"{sv['duration_s']:g} s rollout, batch of {sv['batch']} "
                  f"{sv['batch_duration_s']:g} s rollouts sharded over the host devices)", "",
                  "| config | single: ms per simulated s | / before | compile | batch: ms per "
                  "simulated s per sample | / before | devices |",
                  "|---|---:|---:|---:|---:|---:|---:|"]
        for label, r in sv["rows"].items():
            lines.append(f"| {label} | {r['single_ms_per_sim_s']:.2f} | "
                         f"{r.get('single_over_before', 1.0):.2f} | {_fmt(r['compile_s'])} "
                         f"| {r['batch_ms_per_sim_s_per_sample']:.2f} | "
                         f"{r.get('batch_over_before', 1.0):.2f} | {r['devices']} |")
        lines += ["", f"after / before: single {sv['single_ratio_after_over_before']:.2f}x, "
                  f"batch {sv['batch_ratio_after_over_before']:.2f}x", ""]
        if "switch_estimate_cost" in sv:
            c = sv["switch_estimate_cost"]
            lines += [f"default / its embedded estimate only (the friction switching estimate's "
                      f"cost): single {c['single']:.3f}x, batch {c['batch']:.3f}x", ""]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="CI smoke test, ~2-3 minutes")
    ap.add_argument("--sections", default=None, help=f"comma list of {','.join(ALL_SECTIONS)}")
    ap.add_argument("--xla-flags", choices=("recommended", "default"), default="recommended")
    ap.add_argument("--out", default=str(HERE / "results"))
    ap.add_argument("--tag", default=None, help="suffix of the result file names")
    # worker mode (internal)
    ap.add_argument("--worker", default=None)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--save", default=None)
    ap.add_argument("--x64", type=int, default=1)
    ap.add_argument("--batch", type=int, default=0, help="(float32 worker) also time a batch")
    ap.add_argument("--controller", default=None, help="override the controller (default "
                    "compound, pid if compound is not importable)")
    args = ap.parse_args(argv)

    if args.worker:
        out = {"gradient": worker_gradient, "float32": worker_float32}[args.worker](args)
        print(json.dumps(out))
        return 0

    flags, mode = _set_xla_flags(args.xla_flags)
    quick = args.quick
    sections = args.sections.split(",") if args.sections else list(
        QUICK_SECTIONS if quick else ALL_SECTIONS)
    horizon = 1.0 if quick else 10.0
    reps = 3 if quick else 5
    res = {"date": datetime.datetime.now().isoformat(timespec="seconds"),
           "machine": machine_info(),
           "config": {"quick": quick, "sections": sections, "xla_flags": flags,
                      "xla_flags_mode": mode,
                      "command": "python benchmarks/run.py" + (" --quick" if quick else "")
                      + ("" if args.xla_flags == "recommended" else " --xla-flags default")
                      + (f" --sections {args.sections}" if args.sections else "")}}
    t_start = time.perf_counter()
    bench = Bench(quick, controller=args.controller)
    import jax
    import numpy
    import scipy
    res["versions"] = {"jax": jax.__version__, "numpy": numpy.__version__,
                       "scipy": scipy.__version__}
    res["controller_note"] = bench.controller_note

    def log(msg):
        print(f"[{time.perf_counter() - t_start:6.1f} s] {msg}", flush=True)

    if "peer" in sections:
        log("peer ...")
        res["peer"] = section_peer(bench, 0.2 if quick else 1.0, 1 if quick else 3)
    if "compile" in sections:
        log("compile ...")
        res["compile"] = bench.section_compile(10.0, 1 if quick else 3)
    if "single" in sections:
        log("single ...")
        names = [bench.controller_name] + (["pid"] if bench.controller_name != "pid" else [])
        res["single"] = bench.section_single(10.0, reps, names)
    if "substeps" in sections:
        log("substeps ...")
        res["substeps"] = bench.section_substeps(horizon, reps, [1, 2, 8])
    if "batch" in sections:
        log("batch ...")
        sizes = [64, 256] if quick else [64, 256, 1024]
        # 2 s rollouts (1 s quick), scaled to 10 s in the report: cost is linear in the horizon
        # (section "horizon"), and 1024 x 10 s x 4 calls would take ~15 min on 2 cores
        res["batch"] = bench.section_batch(1.0 if quick else 2.0, sizes, 2)
    if "horizon" in sections:
        log("horizon ...")
        res["horizon"] = bench.section_horizon([1.0, 10.0, 60.0], 3)
    if "solvers" in sections:
        log("solvers ...")
        res["solvers"] = bench.section_solvers(horizon, 0.5 if quick else 2.0,
                                               64 if quick else 256, reps)
    if "conditioning" in sections:
        log("conditioning ...")
        res["conditioning"] = bench.section_conditioning(1.0 if quick else 10.0,
                                                         16 if quick else 64, 3)
    if "gradient" in sections:
        log("gradient (subprocess) ...")
        res["gradient"] = _run_worker("gradient", {"duration": horizon, "repeats": 3,
                                                   "quick": quick}, [])
    if "float32" in sections:
        log("float32 (subprocess) ...")
        import numpy as np
        tmp = pathlib.Path(args.out)
        tmp.mkdir(parents=True, exist_ok=True)
        size = "64" if quick else "256"
        f32 = _run_worker("float32", {"duration": horizon, "repeats": 3, "quick": quick},
                          ["--x64", "0", "--save", str(tmp / "_q32.npy"), "--batch", size])
        f64 = _run_worker("float32", {"duration": horizon, "repeats": 3, "quick": quick},
                          ["--x64", "1", "--save", str(tmp / "_q64.npy"), "--batch", size])
        q32, q64 = np.load(tmp / "_q32.npy"), np.load(tmp / "_q64.npy")
        b32, b64 = np.load(tmp / "_q32_batch.npy"), np.load(tmp / "_q64_batch.npy")
        for f in ("_q32.npy", "_q64.npy", "_q32_batch.npy", "_q64_batch.npy"):
            (tmp / f).unlink()
        batch_dev = np.max(np.abs(b32.astype(np.float64) - b64), axis=-1)
        res["float32"] = {"duration_s": horizon, "float32_median_s": f32["median_s"],
                          "float64_median_s": f64["median_s"], "float32_runs_s": f32["runs_s"],
                          "float64_runs_s": f64["runs_s"], "dtypes": [f32["dtype"], f64["dtype"]],
                          "max_attitude_deviation_rad": float(np.max(np.abs(
                              q32.astype(np.float64) - q64))),
                          "diverged": [f32["diverged"], f64["diverged"]],
                          "batch": {"size": f32["batch"]["size"],
                                    "duration_s": f32["batch"]["duration_s"],
                                    "float32_per_rollout_s": f32["batch"]["per_rollout_s"],
                                    "float64_per_rollout_s": f64["batch"]["per_rollout_s"],
                                    "diverged": [f32["batch"]["diverged"],
                                                 f64["batch"]["diverged"]],
                                    "final_attitude_deviation_rad": {
                                        "median": float(np.median(batch_dev)),
                                        "max": float(np.max(batch_dev))}}}
    res["machine"]["load_average_end"] = os.getloadavg()
    res["wall_s"] = time.perf_counter() - t_start
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = "performance" + ("_quick" if quick else "") + (f"_{args.tag}" if args.tag else "")
    (out / f"{stem}.json").write_text(json.dumps(res, indent=1))
    md = markdown(res)
    (out / f"{stem}.md").write_text(md)
    log(f"wrote {out / stem}.json and .md")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
