"""Smoke run of benchmarks/run.py (the issue asks for one in CI; the full run is not a test):
the script runs end to end for one section and writes a consistent JSON and report."""

import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _env(**extra):
    """The child's environment: this checkout first on the path, so a script under benchmarks/
    (whose own folder is sys.path[0]) imports the code under test, not whatever ups3s is
    installed."""
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path, **extra}


def test_benchmark_script_single_section(tmp_path):
    cmd = [sys.executable, str(ROOT / "benchmarks" / "run.py"), "--quick", "--sections", "single",
           "--out", str(tmp_path), "--tag", "smoke"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT, env=_env())
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    res = json.loads((tmp_path / "performance_quick_smoke.json").read_text())
    single = res["single"]
    for name in ("compound", "pid"):
        r = single[name]
        assert len(r["runs_s"]) == single["repeats"] and r["median_s"] > 0
        assert not r["diverged"]
        # the paper motion with hand-set gains tracks to the few-mrad level (docs/paper_results.md)
        assert 1e-4 < r["z_c_mean"] < 2e-2, r
    assert res["config"]["xla_flags_mode"] in ("recommended", "user")
    report = (tmp_path / "performance_quick_smoke.md").read_text()
    assert "one 10 s rollout, compound" in report and "one 10 s rollout, pid" in report


def test_profile_script_attributes_the_rhs_kernels(tmp_path):
    """benchmarks/profile_hotspots.py traces the batched right-hand side (thunk runtime) and names
    its kernels: a real trace has one event per fusion per evaluation, and the bulk-modulus
    softplus (exp and log1p in one fusion) is among them."""
    out = tmp_path / "profile.md"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "profile_hotspots.py"), "--batch", "8",
           "--top", "40", "--out", str(out)]
    # as after `import ups3s_jax` in the parent: the script must drop the whole-loop option that
    # the child inherits, or the trace has no per-fusion events
    from ups3s_jax.runtime import SMALL_WHILE_LOOP_OPTION
    env = _env(XLA_FLAGS=f"--xla_backend_extra_options={SMALL_WHILE_LOOP_OPTION}")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT, env=env)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    summary = json.loads(proc.stdout[proc.stdout.index("\n{") + 1:])["rhs"]
    # the right-hand side is ~750 elementwise operations in dozens of fusions (docs/performance.md)
    assert summary["kernels"] > 20, summary
    assert 0.0 < summary["transcendental_share"] < 1.0, summary
    report = out.read_text()
    rows = [line for line in report.splitlines() if line.startswith("| `")]
    shares = [float(line.split("|")[2].strip().rstrip(" %")) for line in rows]
    assert len(rows) == min(40, summary["kernels"]) and sum(shares) <= 100.0 + 1e-6
    assert shares == sorted(shares, reverse=True)
    assert any("exponential" in line and "log-plus-one" in line for line in rows), report


def test_gpu_script_cpu_smoke(tmp_path):
    """benchmarks/gpu.py at tiny sizes on the CPU: both dtypes run, float64 on the CPU matches
    its own CPU reference exactly and float32 stays close (the paper motion, 0.3 s)."""
    out = tmp_path / "gpu"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "gpu.py"), "--sizes", "4", "--duration",
           "0.3", "--check", "4", "--repeats", "1", "--controller", "pid", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT, env=_env())
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    res = json.loads(out.with_suffix(".json").read_text())
    rows = {r["dtype"]: r for r in res["rows"]}
    assert set(rows) == {"float32", "float64"}
    for r in rows.values():
        assert r["samples_per_s"] > 0 and r["diverged"] == 0 and r["size"] == 4
    assert rows["float64"]["q_end_dev_max_rad"] == 0.0
    assert 0.0 < rows["float32"]["q_end_dev_max_rad"] < 1e-5
    assert "float32" in out.with_suffix(".md").read_text()
