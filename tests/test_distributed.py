"""Two processes on this machine (jax.distributed over 127.0.0.1) run one sweep: each computes its
own chunks, process_allgather brings every sample to process 0, which writes the results.

The in-process reference run compiles the same chunk program tests/test_sweep.py uses (PID,
0.2 s, chunk size 2), while the two subprocesses compile theirs.
"""

import json
import os
import pathlib
import socket
import subprocess
import sys
import tempfile

import numpy as np

import ups3s_jax.sweeps as sw

REPO = pathlib.Path(__file__).resolve().parents[1]
DURATION, T_START, CHUNK = 0.2, 0.05, 2
ARGS = ["sweep", "--grid", "valve_flow_gain=rel:1,0.9,1.1", "--grid", "bulk_modulus=5e8,1e9",
        "--dist", "viscous_friction=rel:uniform(0.5,2)", "--controller", "pid",
        "--duration", str(DURATION), "--t-start", str(T_START), "--chunk-size", str(CHUNK),
        "--no-progress"]
TIMEOUT = 480  # s, generous: two compiles on a loaded 2-core machine


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env():
    env = dict(os.environ)
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"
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


def test_two_processes_gather_every_sample_exactly_once(tmp_path):
    port = _free_port()
    out = tmp_path / "dist"
    procs, logs = [], []
    for rank in range(2):
        log = open(tmp_path / f"log{rank}.txt", "w")
        logs.append(log)
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "ups3s", *ARGS, "--out", str(out), "--distributed",
             "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
             "--process-id", str(rank)],
            env=_env(), cwd=REPO, stdout=log, stderr=subprocess.STDOUT))
    try:
        # meanwhile: the same sweep in this process (one process, one device)
        spec = sw.SweepSpec(grid={"valve_flow_gain": sw.values([1, 0.9, 1.1], relative=True),
                                  "bulk_modulus": sw.values([5e8, 1e9])},
                            distributions={"viscous_friction": sw.uniform(0.5, 2, relative=True)})
        ref = sw.run_sweep(spec, "pid", duration=DURATION, t_start=T_START, chunk_size=CHUNK)
        rcs = [p.wait(timeout=TIMEOUT) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        for log in logs:
            log.close()
    text = "\n".join((tmp_path / f"log{r}.txt").read_text() for r in range(2))
    assert rcs == [0, 0], text

    with np.load(out / "results.npz") as z:
        index, proc, done = z["sample_index"], z["process_index"], z["done"]
        metrics = {k: z[f"metric/{k}"] for k in sw.METRICS}
    n = spec.size
    assert n == 6 and sorted(index.tolist()) == list(range(n)) and done.all()
    # chunk c (samples 2c, 2c+1) belongs to process c % 2: every sample computed exactly once,
    # by the process that owns it, and both processes took part
    assert proc.tolist() == [0, 0, 1, 1, 0, 0]
    assert len(list((out / "chunks").glob("chunk_*.npz"))) == 3
    summary = json.loads((out / "summary.json").read_text())
    assert summary["timing"]["process_count"] == 2
    assert summary["summary"]["n_done"] == n
    for k in sw.METRICS:
        np.testing.assert_allclose(metrics[k], ref.metrics[k], rtol=1e-9, atol=1e-12, err_msg=k)
    assert "6/6 samples done" in text
