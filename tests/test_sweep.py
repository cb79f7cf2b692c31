"""Sweeps (ups3s_jax.sweeps): specs and sampling, chunked runs that resume, divergence
accounting, sharding over two host devices (subprocess), the CLI, plots and the sensitivity
gradient against finite differences.

Cost control: every in-process rollout uses ONE compiled chunk program (PID, 0.2 s horizon,
chunk size 2, default RolloutConfig), shared with tests/test_distributed.py. The two-device run
(XLA_FLAGS must be set before jax is imported) and the sensitivity gradient (its reverse-mode
compile takes minutes here) are subprocesses started when pytest imports this module, so they
compile while the other tests run; the tests that need them wait for them.
"""

import atexit
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile

import jax.numpy as jnp
import numpy as np
import pytest

import ups3s_jax as ups
import ups3s_jax.sweeps as sw
from ups3s_jax.sweeps import plots
from ups3s_jax.sweeps.metrics import sample_metrics

DURATION = 0.2     # s: short horizon, one compiled program for every test here
T_START = 0.05     # s: metric window start
CHUNK = 2
REPO = pathlib.Path(__file__).resolve().parents[1]
# valve gain x 561 (K_Q = 1e-4): the valve is so strong the loop goes unstable within 20 ms
# (diverged at t = 0.016 s), yet every parameter passes validate_params
DIVERGING_FACTOR = 1e-4 / float(ups.default_params().valve_flow_gain)


def small_spec():
    """5 samples (3 chunks of 2, the last one padded): a 5-point valve-gain grid with one
    diverging value, plus a friction distribution (so the draws matter)."""
    return sw.SweepSpec(grid={"valve_flow_gain": sw.values([1.0, 0.9, DIVERGING_FACTOR, 1.1, 1.05],
                                                           relative=True)},
                        distributions={"viscous_friction": sw.uniform(0.5, 2.0, relative=True)},
                        n_samples=1, seed=3)


SHARDED_ARGS = ["sweep", "--grid", "valve_flow_gain=rel:1,0.9,1.1", "--grid",
                "platform_mass=rel:0.8,1.2", "--dist", "coulomb_friction=rel:uniform(0.5,2)",
                "--controller", "pid", "--duration", str(DURATION), "--t-start", str(T_START),
                "--chunk-size", str(CHUNK), "--no-progress"]


def sharded_spec():
    return sw.SweepSpec(grid={"valve_flow_gain": sw.values([1, 0.9, 1.1], relative=True),
                              "platform_mass": sw.values([0.8, 1.2], relative=True)},
                        distributions={"coulomb_friction": sw.uniform(0.5, 2, relative=True)})


def _env(devices: int):
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    # a persistent compilation cache for the subprocesses only (not this pytest process): their
    # compiles take minutes on a loaded 2-core machine, a rerun of the tests loads them instead.
    # UPS3S_TEST_JAX_CACHE="" disables it.
    cache = os.environ.get("UPS3S_TEST_JAX_CACHE",
                           os.path.join(tempfile.gettempdir(), "ups3s_test_jax_cache"))
    if cache:
        env["JAX_COMPILATION_CACHE_DIR"] = cache
    else:
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
    return env


class _Background:
    """A subprocess started when this module is imported (pytest imports every test module
    before running any test), so its compile overlaps the other tests; killed at exit."""

    def __init__(self, name, args, devices=1):
        self.dir = pathlib.Path(tempfile.mkdtemp(prefix=f"ups3s_{name}_"))
        self.log_path = self.dir / "log.txt"
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen([sys.executable, *args], env=_env(devices), cwd=REPO,
                                     stdout=self._log, stderr=subprocess.STDOUT)
        atexit.register(self.close)

    def wait(self, timeout):
        try:
            rc = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise
        self._log.flush()
        return rc, self.log_path.read_text()

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._log.close()
        shutil.rmtree(self.dir, ignore_errors=True)


# the sensitivity gradient (its reverse-mode compile takes minutes on a loaded 2-core machine)
# and the finite differences of the top leaves, in float64 with ideal sensors
SENSITIVITY_SCRIPT = """
import json, sys, jax
jax.config.update("jax_enable_x64", True)
import numpy as np, ups3s_jax as ups, ups3s_jax.sweeps as sw
res = sw.sensitivity("pid", duration=%r, t_start=%r, sensors=ups.SensorConfig.ideal())
fd = [sw.finite_difference(res, r["field"], r["index"], rel_step=1e-4) for r in res.rows[:3]]
n_leaves = sum(int(np.size(getattr(res.nominal, f))) for f in sw.spec.PARAM_FIELDS)
json.dump({**res.as_dict(), "fd": fd, "n_leaves": n_leaves, "table": res.table(5)},
          open(sys.argv[1], "w"))     # as_dict must be JSON-serialisable (benchmark.json)
""" % (DURATION, T_START)

_SHARDED = _SENSITIVITY = None


def _start_background():
    global _SHARDED, _SENSITIVITY
    d = pathlib.Path(tempfile.mkdtemp(prefix="ups3s_sweep_out_"))
    atexit.register(shutil.rmtree, d, True)
    _SHARDED = _Background("sharded", ["-m", "ups3s", *SHARDED_ARGS,
                                       "--out", str(d / "sharded")], devices=2)
    _SHARDED.out = d / "sharded"
    _SENSITIVITY = _Background("sensitivity", ["-c", SENSITIVITY_SCRIPT,
                                               str(d / "sensitivity.json")])
    _SENSITIVITY.out = d / "sensitivity.json"


_start_background()


def run(spec, **kw):
    kw.setdefault("duration", DURATION)
    kw.setdefault("t_start", T_START)
    kw.setdefault("chunk_size", CHUNK)
    return sw.run_sweep(spec, "pid", **kw)


# ---------------------------------------------------------------------------------------------
# specification (no rollouts)


@pytest.mark.parametrize("kwargs, field", [
    (dict(distributions={"bulk_modulus": {"kind": "uniform", "low": 2e9, "high": 1e9}}),
     "bulk_modulus"),
    (dict(distributions={"bulk_modulos": sw.uniform(1, 2)}), "bulk_modulos"),
    (dict(distributions={"platform_com": sw.normal([0, 0], [1, 1])}), "platform_com"),
    (dict(distributions={"external_torque": sw.uniform(0.5, 2, relative=True)}),
     "external_torque"),
    (dict(distributions={"viscous_friction": {"kind": "normal", "mean": 1500}}),
     "viscous_friction"),
    (dict(distributions={"coulomb_friction": {"kind": "gamma", "k": 1}}), "coulomb_friction"),
    (dict(distributions={"sensors.inclinometer_noise_std": sw.normal(1e-3, -1)}),
     "sensors.inclinometer_noise_std"),
    (dict(grid={"bulk_modulus": [1e9]}, distributions={"bulk_modulus": sw.uniform(1, 2)}),
     "bulk_modulus"),
    (dict(grid={"platform_com[2]": [0.1]}, distributions={"platform_com": sw.normal(0, 1)}),
     "platform_com"),
    (dict(grid={"bulk_modulus[1]": [1.0]}), "bulk_modulus[1]"),
])
def test_bad_spec_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field.replace("[", r"\[").replace("]", r"\]")):
        sw.SweepSpec(**kwargs).check(ups.default_params(), ups.SensorConfig())


def test_invalid_samples_rejected_before_running():
    # a normal around 1e8 with std 2e8 draws negative bulk moduli: validate_params rejects them
    spec = sw.SweepSpec(distributions={"bulk_modulus": sw.normal(1e8, 2e8)}, n_samples=64)
    with pytest.raises(ValueError, match=r"sweep sample \d+: Params.bulk_modulus"):
        run(spec)
    spec = sw.SweepSpec(grid={"sensors.displacement_noise_std": [1e-5, -1e-5]})
    with pytest.raises(ValueError, match=r"sweep sample 1: SensorConfig.displacement_noise_std"):
        run(spec)


def test_samples_are_pure_functions_of_seed_replicate_and_target():
    p, s = ups.default_params(), ups.SensorConfig()
    spec = sw.SweepSpec(grid={"bulk_modulus": sw.linspace(2e8, 1.4e9, 3)},
                        distributions={"platform_com": sw.normal([0, 0, 0.1], [0.03, 0.03, 0.03]),
                                       "platform_mass": sw.uniform(0.5, 2, relative=True)},
                        n_samples=4, seed=7)
    all_ = sw.sample_points(spec, np.arange(spec.size), p, s)
    part = sw.sample_points(spec, np.arange(5, 9), p, s)
    for k in all_["values"]:
        np.testing.assert_array_equal(all_["values"][k][5:9], part["values"][k])
    np.testing.assert_array_equal(all_["noise_keys"][5:9], part["noise_keys"])
    v = all_["values"]
    # grid in C order, replicates fastest; every grid point sees the same replicates
    np.testing.assert_allclose(v["bulk_modulus"], np.repeat([2e8, 8e8, 1.4e9], 4))
    np.testing.assert_array_equal(v["platform_mass"][:4], v["platform_mass"][4:8])
    assert np.all((v["platform_mass"] >= 100) & (v["platform_mass"] <= 400))
    assert v["platform_com"].shape == (12, 3)
    # more samples or another distribution do not change the existing draws
    bigger = sw.SweepSpec(grid=dict(spec.grid), distributions={**dict(spec.distributions),
                                                                "viscous_friction": sw.uniform(1, 2)},
                          n_samples=4, seed=7)
    w = sw.sample_points(bigger, np.arange(spec.size), p, s)["values"]
    np.testing.assert_array_equal(w["platform_com"], v["platform_com"])
    # a component target
    c = sw.sample_points(sw.SweepSpec(grid={"platform_com[2]": [0.05, 0.2]}), [0, 1], p, s)
    assert c["values"]["platform_com[2]"].tolist() == [0.05, 0.2]
    pb, _ = sw.spec.apply_values(c["values"], p, s, 2)
    np.testing.assert_allclose(pb.platform_com, [[0, 0, 0.05], [0, 0, 0.2]])


def test_sample_metrics_on_a_synthetic_trajectory():
    n, dt = 100, 1e-3
    t = jnp.arange(n) * dt
    q = jnp.zeros((n, 3)).at[:, 0].set(1e-3).at[:, 2].set(2e-3)
    x = jnp.full((n, 3), 0.2).at[10:15, 1].set(-0.001).at[20:22, 2].set(0.46)
    u = jnp.zeros((n, 3)).at[30:40, 0].set(1.0).at[35:45, 1].set(-1.5)
    pa = jnp.full((n, 3), 5e6).at[50, 2].set(9e6)
    traj = ups.Trajectory(t, q, q, jnp.zeros((n, 3)), jnp.zeros((n, 3)), x, x, x, x, pa, pa,
                          u, u, jnp.full((n, 3), 100.0).at[60, 0].set(-500.0), jnp.asarray(False),
                          jnp.asarray(jnp.inf))
    m = sample_metrics(traj._replace(q_ref=jnp.zeros((n, 3))), 0.45, 0.05, dt)
    assert float(m["zc_mean"]) == pytest.approx(1e-3)
    assert float(m["yaw_error_peak"]) == pytest.approx(2e-3)
    assert float(m["saturation_time"]) == pytest.approx(15 * dt)   # samples 30..44
    assert float(m["end_stop_time"]) == pytest.approx(7 * dt)      # 10..14 and 20..21
    assert float(m["max_overtravel"]) == pytest.approx(0.01)
    assert bool(m["end_stop"]) and not bool(m["diverged"])
    assert float(m["peak_pressure"]) == 9e6 and float(m["peak_leg_force"]) == 500.0
    bad = traj._replace(q_ref=jnp.zeros((n, 3)), diverged=jnp.asarray(True),
                        first_bad_time=jnp.asarray(0.012))
    m = sample_metrics(bad, 0.45, 0.05, dt)
    assert np.isnan(float(m["zc_mean"])) and np.isnan(float(m["peak_pressure"]))
    assert float(m["end_stop_time"]) == pytest.approx(2 * dt)      # only before t = 0.012 s
    assert bool(m["diverged"])


# ---------------------------------------------------------------------------------------------
# rollouts (one compiled program)


def test_interrupted_sweep_resumes_with_identical_results(tmp_path):
    spec = small_spec()
    full = run(spec, out_dir=tmp_path / "full")
    assert full.complete and full.timing["chunks_computed"] == 3
    assert full.timing["batch_per_call"] == CHUNK

    part = run(spec, out_dir=tmp_path / "cut", max_chunks=1)       # stop after 1 of 3 chunks
    assert not part.complete and part.done.tolist() == [True, True, False, False, False]
    assert not (tmp_path / "cut" / "results.npz").exists()

    class Interrupt(Exception):
        pass

    def boom(info):        # an exception injected after the next chunk is written
        raise Interrupt

    with pytest.raises(Interrupt):
        run(spec, out_dir=tmp_path / "cut", progress=boom)
    assert len(list((tmp_path / "cut" / "chunks").glob("chunk_*.npz"))) == 2

    resumed = run(spec, out_dir=tmp_path / "cut")
    assert resumed.complete
    assert resumed.timing["chunks_loaded"] == 2 and resumed.timing["chunks_computed"] == 1
    for k in sw.METRICS:
        np.testing.assert_array_equal(resumed.metrics[k], full.metrics[k], err_msg=k)
    for k in spec.targets:
        np.testing.assert_array_equal(resumed.values[k], full.values[k])
    loaded = sw.load_sweep(tmp_path / "cut")
    for k in sw.METRICS:
        np.testing.assert_array_equal(loaded.metrics[k], full.metrics[k], err_msg=k)
    summary = json.loads((tmp_path / "cut" / "summary.json").read_text())
    assert summary["controller"] == "pid" and summary["seed"] == 3
    assert summary["code_version"]["ups3s"] == ups.__version__
    assert "git_commit" in summary["code_version"]
    assert summary["spec"]["distributions"]["viscous_friction"]["kind"] == "uniform"
    assert summary["gains"] == {"kp": 30.0, "ki": 400.0, "kd": 0.0}
    # a different sweep in the same folder is refused, naming what differs
    with pytest.raises(ValueError, match="different sweep"):
        run(sw.SweepSpec(grid={"bulk_modulus": [5e8]}), out_dir=tmp_path / "cut")


def test_diverged_samples_are_failures_excluded_and_reported(tmp_path):
    res = run(small_spec(), out_dir=tmp_path)
    div = res.metrics["diverged"]
    assert div.tolist() == [False, False, True, False, False]
    assert 0 < res.metrics["first_bad_time"][2] < DURATION
    assert np.isnan(res.metrics["zc_mean"][2]) and np.all(np.isfinite(res.metrics["zc_mean"][~div]))
    s = res.summary()
    assert s["n_diverged"] == 1 and s["diverged_samples"] == [2] and s["n_failed"] >= 1
    assert s["metrics"]["zc_mean"]["n"] == 4
    assert s["metrics"]["zc_mean"]["mean"] == pytest.approx(np.mean(res.metrics["zc_mean"][~div]))
    assert s["diverged_values"]["valve_flow_gain"][0] == pytest.approx(1e-4)
    assert res.failed[2] and plots.failure_category(res)[2] == 3
    on_disk = json.loads((tmp_path / "summary.json").read_text())["summary"]
    assert on_disk["n_diverged"] == 1 and on_disk["diverged_samples"] == [2]
    # the healthy samples are sane: mm-level errors, no end-stop contact
    assert np.all(res.metrics["zc_mean"][~div] < 0.05)
    assert not res.metrics["end_stop"][~div].any()


def test_cli_sweep_progress_and_summary(tmp_path, capsys):
    from ups3s.cli import main

    args = ["sweep", "--grid", "bulk_modulus=3e8,1e9", "--n-samples", "2", "--controller", "pid",
            "--duration", str(DURATION), "--t-start", str(T_START), "--chunk-size", str(CHUNK),
            "--out", str(tmp_path / "cli"), "--plots"]
    assert main(args + ["--max-chunks", "1"]) == 2               # partial: resumable
    first = capsys.readouterr()
    assert "\r" in first.err and "1/2 chunks" in first.err and "PARTIAL" in first.out
    assert main(args) == 0
    out = capsys.readouterr()
    assert "2/2 chunks" in out.err
    assert "4/4 samples done" in out.out and "mean z_c" in out.out and "failures: 0" in out.out
    assert (tmp_path / "cli" / "results.npz").exists()
    assert (tmp_path / "cli" / "zc_distribution.png").exists()
    assert main(["sweep", "--dist", "bulk_modulus=uniform(2e9,1e9)",
                 "--out", str(tmp_path / "x")]) == 1
    assert "bulk_modulus" in capsys.readouterr().err


def test_sharded_over_two_devices_equals_unsharded():
    ref = run(sharded_spec())
    rc, log = _SHARDED.wait(timeout=600)
    assert rc == 0, log
    summary = json.loads((_SHARDED.out / "summary.json").read_text())
    assert summary["timing"]["n_local_devices"] == 2, log
    two = sw.load_sweep(_SHARDED.out)
    assert ref.timing["n_local_devices"] == 1 and two.complete and two.n == 6
    for k in sw.METRICS:
        np.testing.assert_allclose(two.metrics[k], ref.metrics[k], rtol=1e-9, atol=1e-12,
                                   err_msg=k)


# ---------------------------------------------------------------------------------------------
# plots (synthetic results, no rollouts)


def _fake_result(spec):
    rng = np.random.default_rng(0)
    n = spec.size
    pts = sw.sample_points(spec, np.arange(n), ups.default_params(), ups.SensorConfig())
    metrics = {k: rng.uniform(1e-3, 5e-3, n) for k in sw.METRICS}
    metrics["diverged"] = np.zeros(n, bool)
    metrics["diverged"][3] = True
    metrics["end_stop"] = np.zeros(n, bool)
    metrics["end_stop"][5] = True
    metrics["saturation_time"] = np.where(np.arange(n) % 4 == 0, 0.1, 0.0)
    cfg = {"controller": "pid", "nominal_params": {"platform_mass": 200.0}}
    return sw.SweepResult(spec, metrics, pts["values"], pts["grid_index"], pts["mc_index"],
                          np.zeros(n, np.int32), np.ones(n, bool), cfg)


def test_plots_write_files(tmp_path):
    grid = _fake_result(sw.SweepSpec(grid=sw.standard_grid(3, 4), n_samples=2))
    mc = _fake_result(sw.SweepSpec(distributions=sw.standard_distributions(), n_samples=40))
    assert grid.grid_stat("zc_mean").shape == (3, 4)
    assert grid.grid_stat("diverged_fraction").sum() == pytest.approx(0.5)  # 1 of 2 replicates
    import matplotlib
    from matplotlib.figure import Figure

    from ups3s_jax.plotting import save_figure

    backend = matplotlib.get_backend()
    figs = {"h": plots.plot_heatmap(grid), "f": plots.plot_failure_map(grid),
            "fm": plots.plot_failure_map(mc, "bulk_modulus", "platform_mass"),
            "d": plots.plot_distribution({"pid": mc, "compound": grid}),
            "c": plots.plot_comparison({"pid": mc, "compound": grid})}
    assert matplotlib.get_backend() == backend          # the library leaves the backend alone
    for name, fig in figs.items():
        assert isinstance(fig, Figure)
        f = save_figure(fig, tmp_path / f"{name}.png")
        assert f.exists() and f.stat().st_size > 1000


def test_per_sample_table_exports_to_csv(tmp_path):
    mc = _fake_result(sw.SweepSpec(distributions=sw.standard_distributions(), n_samples=40))
    path = mc.to_csv(tmp_path / "samples.csv")
    header = path.read_text().splitlines()[0].split(",")
    table = np.loadtxt(path, delimiter=",", skiprows=1)
    assert header[:5] == ["sample", "grid_index", "mc_index", "done", "process_index"]
    assert table.shape == (40, len(header))
    for name, v in mc.values.items():
        v = np.asarray(v, float)
        cols = [name] if v.ndim == 1 else [f"{name}[{i}]" for i in range(v.shape[1])]
        np.testing.assert_array_equal(table[:, [header.index(c) for c in cols]],
                                      v.reshape(40, -1))
    for name, v in mc.metrics.items():
        np.testing.assert_array_equal(table[:, header.index(name)], np.asarray(v, float))


# ---------------------------------------------------------------------------------------------
# sensitivity


def test_sensitivity_gradient_matches_finite_differences():
    # the sweep's differentiable metric at the nominal plant (ideal sensors) is the same loss
    one = run(sw.SweepSpec(grid={"bulk_modulus": [float(ups.default_params().bulk_modulus)]}),
              sensors=ups.SensorConfig.ideal())
    rc, log = _SENSITIVITY.wait(timeout=900)
    assert rc == 0, log
    res = json.loads(_SENSITIVITY.out.read_text())
    names = [r["name"] for r in res["rows"]] + [r["name"] for r in res["zero_rows"]]
    # every component of every Params leaf, once, from one reverse pass
    assert len(names) == len(set(names)) == res["n_leaves"]
    assert {"external_torque[0]", "internal_leakage", "platform_com[0]"} <= \
        {r["name"] for r in res["zero_rows"]}
    mags = [abs(r["normalized"]) for r in res["rows"]]
    assert mags == sorted(mags, reverse=True)
    for r, fd in zip(res["rows"][:3], res["fd"]):
        assert r["derivative"] == pytest.approx(fd, rel=2e-3), r["name"]
        assert r["normalized"] == pytest.approx(r["value"] * r["derivative"] / res["loss"])
    assert one.metrics["zc_smooth_mean"][0] == pytest.approx(res["loss"], rel=1e-10)
    assert "| 1 |" in res["table"]


def test_summary_reports_samples_the_step_does_not_resolve():
    """Samples whose accuracy diagnostic failed (metric ``resolved`` False) are listed;
    diverged ones are not, they are failures already. Results saved before the diagnostic
    (no ``resolved`` metric) fall back to the former -10 kPa rule."""
    from ups3s_jax.sweeps.metrics import METRICS
    from ups3s_jax.sweeps.runner import UNRESOLVED_PRESSURE_PA, SweepResult, summarize
    n = 5

    def summary(metrics):
        res = SweepResult(spec=small_spec(), metrics=metrics, values={},
                          grid_index=np.zeros(n, int), mc_index=np.arange(n),
                          process_index=np.zeros(n, int), done=np.ones(n, bool), config={})
        return summarize(res)

    metrics = {k: np.zeros(n) for k in METRICS}
    metrics["resolved"] = np.array([1, 0, 1, 0, 1], float)
    metrics["diverged"] = np.array([0, 0, 0, 1, 0], float)
    metrics["zc_mean_whole"] = np.array([1e-3, 1e-3, 1e-3, np.nan, 1e-3])
    metrics["zc_mean"] = np.array([1e-3, 5e-2, 3e-3, np.nan, 2e-3])
    s = summary(metrics)
    assert s["n_unresolved"] == 1 and s["unresolved_samples"] == [1]
    # the unresolved sample's number is not averaged in; metrics_all shows it for comparison
    assert s["metrics"]["zc_mean"]["n"] == 3
    assert s["metrics"]["zc_mean"]["mean"] == pytest.approx(2e-3)
    assert s["metrics_all"]["zc_mean"]["n"] == 4
    assert s["metrics_all"]["zc_mean"]["max"] == pytest.approx(5e-2)
    assert [w["resolved"] for w in s["worst_zc_mean"]][:1] == [False]
    old = {k: v for k, v in metrics.items() if k != "resolved"}
    old["min_pressure"] = np.array([1.6e6, -2e4, -5e3, -3e4, 2e5])
    assert UNRESOLVED_PRESSURE_PA == -1e4
    assert summary(old)["unresolved_samples"] == [1]


def test_suspect_samples_are_rerun_with_more_substeps_and_resumed(tmp_path):
    """The diverged sample of small_spec is rerun at 8 substeps once the sweep is done; the
    others keep the sweep's step. The rerun's metrics replace the sample's (here it diverges at
    8 substeps too: the valve gain is physically too high), they are saved and loaded on
    resume instead of recomputed."""
    res = run(small_spec(), out_dir=tmp_path, refine_substeps=8)
    ref = res.metrics["refined_substeps"]
    assert ref.tolist() == [0, 0, 8, 0, 0]
    assert res.metrics["diverged"].tolist() == [False, False, True, False, False]
    assert res.timing["refinement"]["samples"] == 1
    s = res.summary()
    assert s["n_refined"] == 1 and s["refined_samples"] == [2] and s["refine_substeps"] == 8
    saved = (tmp_path / "refined.npz").stat().st_mtime_ns
    again = run(small_spec(), out_dir=tmp_path, refine_substeps=8)
    assert again.timing["chunks_computed"] == 0
    assert (tmp_path / "refined.npz").stat().st_mtime_ns == saved   # loaded, not recomputed
    np.testing.assert_array_equal(again.metrics["first_bad_time"], res.metrics["first_bad_time"])
    loaded = sw.load_sweep(tmp_path)
    assert loaded.metrics["refined_substeps"].tolist() == [0, 0, 8, 0, 0]
    # off: nothing rerun, no refined_substeps metric
    plain = run(small_spec(), out_dir=tmp_path / "plain", refine_substeps=0)
    assert "refined_substeps" not in plain.metrics
