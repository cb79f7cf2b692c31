"""Smoke run of benchmarks/run.py (the issue asks for one in CI; the full run is not a test):
the script runs end to end for one section and writes a consistent JSON and report."""

import json
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_benchmark_script_single_section(tmp_path):
    cmd = [sys.executable, str(ROOT / "benchmarks" / "run.py"), "--quick", "--sections", "single",
           "--out", str(tmp_path), "--tag", "smoke"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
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
