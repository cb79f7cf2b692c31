"""Outputs carry their provenance, load back, export to CSV, and are written atomically: a
failed write leaves the earlier file intact and no temporary file (issue 13.6, issue 17 class
2); the command line checks its output folder before computing and reports file errors in one
line."""

import os

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

import ups3s_jax as ups  # noqa: E402
from ups3s_jax import io as uio  # noqa: E402
from ups3s_jax.provenance import provenance  # noqa: E402


@pytest.fixture(scope="module")
def traj():
    return ups.simulate(ups.default_params(), "pid", duration=0.05)


def test_trajectory_round_trip_with_provenance_and_csv(traj, tmp_path):
    from ups3s_jax.control import PID

    rec = provenance(params=ups.default_params(), controller=PID(), gains=PID().default_gains(),
                     seed=3, config=ups.RolloutConfig())
    path = ups.save_trajectory(traj, tmp_path / "t.npz", rec)
    back = ups.load_trajectory(path)
    for f in traj._fields:
        np.testing.assert_array_equal(np.asarray(getattr(back, f)), np.asarray(getattr(traj, f)))
    meta = ups.read_provenance(path)
    assert meta["seed"] == 3 and meta["controller"]["name"] == "pid"
    assert meta["gains"] == {"kp": 30.0, "ki": 400.0, "kd": 0.0}
    assert meta["config"]["substeps"] == 2 and "bulk_modulus" in meta["params"]
    assert meta["code_version"]["ups3s"] == ups.__version__
    csv = ups.trajectory_to_csv(traj, tmp_path / "t.csv")
    header = csv.read_text().splitlines()[0].split(",")
    table = np.loadtxt(csv, delimiter=",", skiprows=1)
    assert header[:4] == ["t_s", "q_roll", "q_pitch", "q_yaw"] and table.shape[0] == 50
    np.testing.assert_array_equal(table[:, header.index("pressure_a_2")],
                                  np.asarray(traj.pressure_a)[:, 1])
    with pytest.raises(ValueError, match="trajectory file .*x.npz: not found"):
        ups.load_trajectory(tmp_path / "x.npz")


def test_a_failed_write_keeps_the_earlier_file_and_leaves_no_temporary(traj, tmp_path,
                                                                         monkeypatch):
    path = ups.save_trajectory(traj, tmp_path / "t.npz")
    good = path.read_bytes()

    def full_disk(fh, **arrays):
        fh.write(b"half a file")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez", full_disk)
    with pytest.raises(OSError) as err:
        ups.save_trajectory(traj, path)
    assert err.value.filename == str(path) and "No space left" in err.value.strerror
    assert path.read_bytes() == good
    assert sorted(os.listdir(tmp_path)) == ["t.npz"]


def test_check_writable_names_the_folder(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(OSError) as err:
        uio.check_writable(tmp_path / "file")
    assert err.value.filename == str(tmp_path / "file")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):          # root ignores permissions
            pytest.skip("running as a user that can write anywhere")
        with pytest.raises(PermissionError):
            uio.check_writable(ro / "out")
    finally:
        ro.chmod(0o700)


def test_cli_reports_file_errors_in_one_line_before_computing(tmp_path, capsys):
    from ups3s.cli import main

    (tmp_path / "file").write_text("x")
    rc = main(["simulate", "--controller", "pid", "--duration", "0.05",
               "--out", str(tmp_path / "file")])
    err = capsys.readouterr().err
    assert rc == 1 and err.strip() == f"ups3s simulate: {tmp_path / 'file'}: exists and is not a folder"
    assert "compiling" not in err                       # refused before the long computation
    bad = tmp_path / "g.json"
    bad.write_text('{"controller": "pid", "gains": {"kp": -1}}')
    rc = main(["simulate", "--controller", "pid", "--gains", str(bad), "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 1 and "gain kp = -1 is not allowed: must be finite, >= 0 (1/m)" in err
    assert len(err.strip().splitlines()) == 1
    rc = main(["simulate", "--controller", "pid", "--duration", "0.05", "--seed", "4", "--csv",
               "--out", str(tmp_path / "sim")])
    assert rc == 0
    # a run shorter than the 1 s metric window says so instead of printing "nan" (issue 17)
    captured = capsys.readouterr()
    out, err = captured.out, captured.err
    assert "[from 1 s]: no samples (the run ends at 0.049 s)" in out and "nan" not in out, out
    assert all(f"{k}/50 ticks" in err for k in range(0, 51, 5)), err   # the bar advances
    meta = ups.read_provenance(tmp_path / "sim" / "pid_trajectory.npz")
    assert meta["seed"] == 4 and meta["controller"]["name"] == "pid" and "command" in meta
    assert (tmp_path / "sim" / "pid_trajectory.csv").exists()
    assert (tmp_path / "sim" / "pid_attitude.png").exists()


def test_spec_file_errors_name_the_file(tmp_path):
    from ups3s_jax.sweeps.options import spec_from_options

    (tmp_path / "s.json").write_text('{"grid": {}, "n_samples": 2, "sead": 1}')
    (tmp_path / "b.json").write_bytes(b"\xff\xfe\x00")
    for path, text in ((tmp_path / "none.json", "not found"), (tmp_path, "is a directory"),
                       (tmp_path / "b.json", "not a text"),
                       (tmp_path / "s.json", "unknown key(s) ['sead']")):
        with pytest.raises(ValueError) as err:
            spec_from_options(path)
        assert str(err.value).startswith(f"spec file {path}: ") and text in str(err.value)


def test_ctrl_c_before_a_subcommand_starts_and_bad_paper_gains(tmp_path, capsys, monkeypatch):
    # Ctrl-C while the command line still imports or parses: one line, exit 130, no traceback
    from ups3s import cli

    def interrupted():
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(cli, "build_parser", interrupted)
        assert cli.main(["info"]) == 130
    assert capsys.readouterr().err.strip() == "ups3s: interrupted"
    # `ups3s paper` refuses a bad gains file before it announces any compiling (issue 17)
    bad = tmp_path / "g.json"
    bad.write_text('{"controller": "pid", "gains": {"kp": NaN}}')
    assert cli.main(["paper", "--duration", "2", "--gains", str(bad), "--out",
                     str(tmp_path / "p")]) == 1
    err = capsys.readouterr().err
    assert err.strip() == (f"ups3s paper: gains file {bad}: gain kp = nan is not allowed: must "
                           "be finite, >= 0 (1/m), shape () or (3,)"), err


def test_analysis_record_carries_provenance_of_each_case():
    # analysis.json's "provenance" entry (ups3s_jax.analysis.report): plant, code version, and
    # per case the controller, the gains' values and the gains file they came from
    from experiments.analysis.run import CASES
    from ups3s_jax.analysis.report import _provenance
    from ups3s_jax.control import gains_to_dict

    rec = _provenance(ups.default_params(), CASES, quick=False)
    assert rec["code_version"]["ups3s"] == ups.__version__ and "bulk_modulus" in rec["params"]
    assert rec["config"] == {"quick": False}
    assert set(rec["cases"]) == {c.label for c in CASES}
    for case in CASES:
        ctrl, gains = case.build()
        entry = rec["cases"][case.label]
        assert entry["controller"]["name"] == ctrl.name and entry["gains_file"] == case.gains
        assert entry["gains"] == gains_to_dict(gains)


def test_ctrl_c_where_python_cannot_raise_it_is_sent_again(monkeypatch):
    # a KeyboardInterrupt in a gc callback (JAX has one), destructor or weakref callback is
    # dropped by Python (found by the hardening probe: `ups3s info` printed a traceback and went
    # on, exit 0); the command line's hook sends the signal again instead
    import signal
    import threading
    import types

    from ups3s import cli

    sent, shown = [], []

    class Timer:
        def __init__(self, delay, fn, args):
            self.call = (fn, args)

        def start(self):
            sent.append(self.call)

    monkeypatch.setattr(threading, "Timer", Timer)
    ctrl_c = types.SimpleNamespace(exc_type=KeyboardInterrupt, exc_value=KeyboardInterrupt())
    cli._unraisable_hook(ctrl_c, _previous=shown.append)
    assert len(sent) == 1 and sent[0][1][1] == signal.SIGINT and not shown
    other = types.SimpleNamespace(exc_type=ValueError, exc_value=ValueError("x"))
    cli._unraisable_hook(other, _previous=shown.append)
    assert shown == [other] and len(sent) == 1


def test_ctrl_c_while_python_imports_the_command_line_is_one_line():
    """A Ctrl-C while ``ups3s`` imports NumPy, JAX and the command line used to end in a
    traceback from the import machinery; SIGINT is now held back during those imports and lands
    in main's reach: one line, exit 130 (ups3s.run). The child sends itself SIGINT at the moment
    it starts importing JAX, so the check does not depend on timing. (A Ctrl-C during Python's
    own start-up, before any ups3s code runs, is beyond the program's reach.)"""
    import pathlib
    import subprocess
    import sys

    # the child starts with Python's own SIGINT handler, as under a terminal: a process started
    # in the background by a non-interactive shell inherits SIGINT ignored, and Python keeps it
    # ignored (then no Ctrl-C reaches the program at all, which is not what is checked here)
    child = (
        "import builtins, os, signal, sys\n"
        "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
        "import ups3s\n"
        "real = builtins.__import__\n"
        "def hook(name, *args, **kwargs):\n"
        "    if name == 'jax' and not getattr(hook, 'sent', False):\n"
        "        hook.sent = True\n"
        "        os.kill(os.getpid(), signal.SIGINT)\n"
        "    return real(name, *args, **kwargs)\n"
        "builtins.__import__ = hook\n"
        "sys.argv = ['ups3s', 'info']\n"
        "sys.exit(ups3s.run())\n")
    env = dict(os.environ, PYTHONPATH=str(pathlib.Path(__file__).resolve().parents[1]))
    proc = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True,
                          env=env, timeout=300)
    assert proc.returncode == 130, proc.stderr[-800:]
    assert "Traceback" not in proc.stderr and proc.stderr.strip() == "ups3s: interrupted", \
        proc.stderr
