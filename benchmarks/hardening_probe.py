"""Hardening probe (issue 17): bad inputs and faults against every command and the Python API,
each outcome classified automatically.

Why here: the probe drives the command line (``ups3s``, the top layer) as a user would, so it
sits outside the layers (ups3s_jax < tuning < experiments < ups3s), with the other studies and
measurements in benchmarks/; its results go to benchmarks/results/hardening_probe.{md,json}.

Every case belongs to one of the issue's classes (1 gains, 2 files, 3 sweep resume, 4 all-diverge
tuning, 5 plausibility, 6 Ctrl-C and kills, 7 unconverged rollouts, 8 process-wide settings)
and ends in one outcome:

  clear error           non-zero exit (an exception for the API), one message naming what is
                        wrong (the needles of the case: path, key, value, ...), no traceback;
  handled               the documented behaviour (a warning or note said aloud, a resume that
                        gives the uninterrupted result, a refusal recomputed by name, ...);
  silent garbage        accepted without a word (exit 0 or a returned value) although wrong,
                        absurd or unflagged (a NaN in a printed summary);
  traceback/misleading  a Python traceback, an "unexpected error", a signal death, or a message
                        that does not name the cause;
  lost data             an earlier good file damaged, or temporary files left behind.

How it runs: the parent imports the toolkit once, then forks one child per case (a command
line case calls ``ups3s.cli.main(argv)`` with its stdout and stderr in files, as ``ups3s
...`` would; an API case calls the library). The parent never starts JAX's backend, so forking
is safe, and each case pays no import time. A few cases run ``python -m ups3s`` for real
(``exec``): a Ctrl-C during start-up, and settings read at import time. Signals are sent to
the child as a terminal would (SIGINT), or SIGKILL.

    nice -n 15 python benchmarks/hardening_probe.py               # all cases (1-2 h, 2 cores)
    python benchmarks/hardening_probe.py -k c5 -k c1.0            # cases whose id starts so
    python benchmarks/hardening_probe.py --list

Needs root for the full-disk and read-only cases (a small tmpfs is mounted); without it those
cases are reported "not run".
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import math
import os
import pathlib
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import traceback

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CLEAR, HANDLED, GARBAGE, TRACE, LOST, NOTRUN = ("clear error", "handled", "silent garbage",
                                               "traceback/misleading", "lost data", "not run")
OUTCOMES = (CLEAR, HANDLED, GARBAGE, TRACE, LOST, NOTRUN)
CLASSES = {1: "gains", 2: "files", 3: "sweep resume", 4: "all-diverge tuning",
           5: "plausibility", 6: "Ctrl-C and kills", 7: "unconverged rollout",
           8: "process-wide settings"}

D = "0.05"                                   # s of paper motion for a simulate case
SIM = ["simulate", "--controller", "pid", "--duration", D]
SWEEP = ["sweep", "--n-samples", "4", "--seed", "7", "--controller", "pid", "--duration", D,
         "--t-start", "0.01", "--chunk-size", "2", "--refine-substeps", "0", "--no-progress"]
TUNE = ["tune", "--controller", "pid", "--no-pid", "--horizon", "0.31", "--method",
        "nelder-mead", "--max-evals", "4", "--eval-duration", "1.01", "--sensors", "ideal",
        "--quiet"]
PID_OK = {"controller": "pid", "gains": {"kp": 30.0, "ki": 400.0, "kd": 0.0}}


# --------------------------------------------------------------------------------- running


@dataclasses.dataclass
class Run:
    rc: int | None           # exit status; negative: killed by that signal
    out: str
    err: str
    wall: float

    @property
    def text(self) -> str:
        return self.out + "\n" + self.err


class Ctx:
    """What a case gets: its own folder, and ways to run the command line or the library."""

    def __init__(self, base: pathlib.Path, cid: str, shared: dict):
        self.dir = base / cid.replace(".", "_")
        self.dir.mkdir(parents=True, exist_ok=True)
        self.shared = shared
        self.notes = []

    def path(self, name) -> pathlib.Path:
        return self.dir / name

    def write(self, name, data) -> pathlib.Path:
        p = self.path(name)
        p.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(data, bytes):
            p.write_bytes(data)
        elif isinstance(data, str):
            p.write_text(data)
        else:
            p.write_text(json.dumps(data))
        return p

    # a command line in a forked child (or a real process with exec=True)
    def cli(self, argv, env=None, timeout=900, exec_=False, signals=(), cwd=None) -> Run:
        argv = [str(a) for a in argv]
        out_f, err_f = self.dir / "stdout.txt", self.dir / "stderr.txt"
        t0 = time.perf_counter()
        cwd = str(cwd or self.dir)
        if exec_:
            full_env = {**os.environ, **(env or {}), "PYTHONPATH": str(ROOT)}
            full_env = {k: v for k, v in full_env.items() if v is not None}
            with open(out_f, "w") as fo, open(err_f, "w") as fe:
                proc = subprocess.Popen([sys.executable, "-m", "ups3s", *argv], stdout=fo,
                                        stderr=fe, env=full_env, cwd=cwd)
                pid = proc.pid
                rc = _drive(pid, signals, out_f, err_f, timeout, t0, proc=proc)
        else:
            pid = os.fork()
            if pid == 0:                                       # the child
                _child_cli(argv, env or {}, out_f, err_f, cwd)
            rc = _drive(pid, signals, out_f, err_f, timeout, t0)
        return Run(rc, out_f.read_text(errors="replace"), err_f.read_text(errors="replace"),
                   time.perf_counter() - t0)

    # a library call in a forked child: fn() -> JSON-able result of judge(...)
    def api(self, fn, timeout=600):
        res_f = self.dir / "api_result.json"
        pid = os.fork()
        if pid == 0:
            code = 0
            try:
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(os.open(str(self.dir / "api_stderr.txt"), os.O_WRONLY | os.O_CREAT), 2)
                os.dup2(devnull, 1)
                import jax
                jax.config.update("jax_enable_x64", True)
                outcome = fn()
                res_f.write_text(json.dumps(outcome))
            except BaseException:  # noqa: BLE001 - the probe's own failure
                res_f.write_text(json.dumps([TRACE, "probe: " + traceback.format_exc()[-600:]]))
                code = 1
            os._exit(code)
        rc = _wait(pid, timeout)
        if not res_f.exists():
            return [TRACE, f"the API call died (status {rc})"]
        return json.loads(res_f.read_text())


def _child_cli(argv, env, out_f, err_f, cwd):
    code = 1
    try:
        fo = os.open(str(out_f), os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        fe = os.open(str(err_f), os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        os.dup2(fo, 1)
        os.dup2(fe, 2)
        sys.stdout = io.TextIOWrapper(os.fdopen(1, "wb", 0), write_through=True)
        sys.stderr = io.TextIOWrapper(os.fdopen(2, "wb", 0), write_through=True)
        for k, v in env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        os.chdir(cwd)
        sys.argv = ["ups3s", *argv]
        from ups3s.cli import main

        code = main(argv)
    except SystemExit as e:                         # argparse
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:  # noqa: BLE001 - what a user would see: the traceback
        traceback.print_exc()
        code = 1
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        os._exit(code if isinstance(code, int) else 1)


def _wait(pid, timeout):
    t0 = time.perf_counter()
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            return os.waitstatus_to_exitcode(status)
        if time.perf_counter() - t0 > timeout:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            return None
        time.sleep(0.05)


def _drive(pid, signals, out_f, err_f, timeout, t0, proc=None):
    """Wait for the child, sending each (condition, signal) of ``signals`` when its condition
    holds: a float (s after start), a str (appears in the output), or a callable."""
    pending = list(signals)
    while True:
        if proc is not None:
            rc = proc.poll()
            if rc is not None:
                return rc
        else:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                return os.waitstatus_to_exitcode(status)
        if pending:
            cond, sig = pending[0]
            el = time.perf_counter() - t0
            if isinstance(cond, (int, float)):
                ok = el >= cond
            elif isinstance(cond, str):
                ok = cond in (_read(out_f) + _read(err_f))
            else:
                ok = cond()
            if ok:
                os.kill(pid, sig)
                pending.pop(0)
        if time.perf_counter() - t0 > timeout:
            os.kill(pid, signal.SIGKILL)
            if proc is not None:
                proc.wait()
            else:
                os.waitpid(pid, 0)
            return None
        time.sleep(0.05)


def _read(p):
    try:
        return pathlib.Path(p).read_text(errors="replace")
    except OSError:
        return ""


# --------------------------------------------------------------------------------- judging


def _last_line(text: str) -> str:
    lines = [ln.split("\r")[-1].strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln]
    return lines[-1] if lines else ""


def error_message(r: Run) -> str:
    """The message the user is left with: argparse's "error:" line or the last stderr line."""
    for ln in r.err.splitlines():
        if ": error: " in ln:
            return ln.strip()
    return _last_line(r.err)


def tb_found(r: Run):
    if "Traceback (most recent call last)" in r.text:
        return _last_line(r.err) or "Traceback"
    if "unexpected error" in r.err:
        return [ln for ln in r.err.splitlines() if "unexpected error" in ln][0]
    if r.rc is None:
        return "did not finish (timeout)"
    if r.rc < 0:
        return f"died of signal {-r.rc}"
    return None


def expect_error(r: Run, *needles, rc=None) -> list:
    tb = tb_found(r)
    if tb:
        return [TRACE, tb]
    if r.rc == 0:
        return [GARBAGE, "exit 0, accepted: " + _last_line(r.out)[:200]]
    msg = error_message(r)
    miss = [n for n in needles if str(n).lower() not in msg.lower()]
    if miss:
        return [TRACE, f"message does not name {miss}: {msg}"]
    if rc is not None and r.rc != rc:
        return [TRACE, f"exit {r.rc}, not {rc}: {msg}"]
    return [CLEAR, msg]


def expect_ok(r: Run, *needles, rc=0, absent=("nan",)) -> list:
    """Documented behaviour: exit ``rc``, the needles said, no unflagged NaN in stdout."""
    tb = tb_found(r)
    if tb:
        return [TRACE, tb]
    if r.rc != rc:
        return [TRACE if r.rc else GARBAGE, f"exit {r.rc}, expected {rc}: {error_message(r)}"]
    miss = [n for n in needles if str(n).lower() not in r.text.lower()]
    if miss:
        return [GARBAGE, f"not said: {miss}; " + _last_line(r.err or r.out)[:200]]
    for a in absent:
        if re.search(rf"(?<![a-z_]){a}(?![a-z_])", r.out.lower()):
            line = [ln for ln in r.out.splitlines() if re.search(rf"(?<![a-z_]){a}(?![a-z_])",
                                                                 ln.lower())][0]
            return [GARBAGE, f"unflagged {a!r} in the output: {line.strip()[:200]}"]
    found = [n for n in needles]
    lines = [ln for ln in r.text.splitlines() if any(str(n).lower() in ln.lower() for n in found)]
    return [HANDLED, (lines[0].split("\r")[-1].strip() if lines else _last_line(r.out))[:300]]


def tmp_files(folder) -> list:
    folder = pathlib.Path(folder)
    if not folder.exists():
        return []
    return sorted(str(p) for p in folder.rglob("*") if ".tmp" in p.name
                  or p.name.startswith(".ups3s-write-check"))


def api_error(fn, *needles, types=(ValueError, TypeError, OSError)) -> list:
    """Run inside the API child: the call must raise one of ``types`` naming the needles."""
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            value = fn()
    except types as e:
        msg = " ".join(str(e).split("\n"))
        miss = [n for n in needles if str(n).lower() not in msg.lower()]
        if miss:
            return [TRACE, f"{type(e).__name__} does not name {miss}: {msg[:300]}"]
        return [CLEAR, f"{type(e).__name__}: {msg[:300]}"]
    except Exception as e:  # noqa: BLE001
        return [TRACE, f"{type(e).__name__}: {' '.join(str(e).split())[:300]}"]
    return [GARBAGE, f"accepted, returned {_short(value)}"]


def api_warns(fn, *needles, check=None) -> list:
    """The call runs and warns (the needles in the warning); ``check(value)`` -> None or what is
    wrong."""
    import warnings

    try:
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            value = fn()
    except (ValueError, TypeError) as e:
        msg = " ".join(str(e).split("\n"))
        if all(str(n).lower() in msg.lower() for n in needles):
            return [CLEAR, f"{type(e).__name__}: {msg[:300]}"]
        return [TRACE, f"{type(e).__name__}: {msg[:300]}"]
    except Exception as e:  # noqa: BLE001
        return [TRACE, f"{type(e).__name__}: {' '.join(str(e).split())[:300]}"]
    msgs = [str(x.message) for x in w]
    hit = [m for m in msgs if all(str(n).lower() in m.lower() for n in needles)]
    if not hit:
        return [GARBAGE, f"no warning naming {list(needles)} (warnings: {msgs[:3]}); returned "
                         f"{_short(value)}"]
    if check is not None:
        bad = check(value)
        if bad:
            return [GARBAGE, bad]
    return [HANDLED, "warning: " + " ".join(hit[0].split())[:300]]


def _short(v) -> str:
    s = repr(v)
    return s[:160] + ("..." if len(s) > 160 else "")


# --------------------------------------------------------------------------------- fixtures


@contextlib.contextmanager
def tiny_fs(path: pathlib.Path, size="256k", ro=False):
    """A small tmpfs at ``path`` (root only); yields True if mounted."""
    path.mkdir(parents=True, exist_ok=True)
    opts = f"size={size}" + (",ro" if ro else "")
    ok = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)],
                        capture_output=True).returncode == 0
    try:
        yield ok
    finally:
        if ok:
            subprocess.run(["umount", "-l", str(path)], capture_output=True)


def fill(folder: pathlib.Path, leave: int = 0):
    """Fill the file system of ``folder`` up to ``leave`` free bytes."""
    st = os.statvfs(folder)
    free = st.f_bavail * st.f_frsize
    with open(folder / "filler", "wb") as fh:
        with contextlib.suppress(OSError):
            fh.write(b"\0" * max(free - leave, 0))


def shared_sweep(ctx: Ctx, name: str, extra=()):
    """A finished reference sweep (computed once per probe run), copied for a case."""
    key = ("sweep", name, tuple(extra))
    ref = ctx.dir.parent / f"_ref_sweep_{name}"
    if key not in ctx.shared:
        if ref.exists():
            shutil.rmtree(ref)
        r = ctx.cli(SWEEP + list(extra) + ["--out", ref])
        ctx.shared[key] = (r.rc == 0)
        if r.rc != 0:
            ctx.notes.append(f"reference sweep failed: {error_message(r)}")
    return ref if ctx.shared[key] else None


def sweep_metrics(folder):
    import numpy as np

    with np.load(pathlib.Path(folder) / "results.npz") as z:
        return {k: z[k].copy() for k in z.files if k.startswith("metric/")}


def same_metrics(a, b) -> bool:
    import numpy as np

    return set(a) == set(b) and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)


# --------------------------------------------------------------------------------- cases


CASES = []


def case(cid, cls, surface, what):
    def deco(fn):
        CASES.append((cid, cls, surface, what, fn))
        return fn
    return deco


def gains_file_case(cid, what, content, needles, controller="pid", cmd="simulate"):
    @case(cid, 1, cmd, what)
    def _c(ctx):
        g = ctx.write("g.json", content)
        needles_ = [str(g) if n == "PATH" else n for n in needles]
        if cmd == "simulate":
            argv = ["simulate", "--controller", controller, "--duration", D, "--gains", g,
                    "--out", ctx.path("out")]
        elif cmd == "sweep":
            argv = SWEEP + ["--gains", g, "--out", ctx.path("out")]
        else:
            argv = ["paper", "--duration", "2", "--gains", g, "--out", ctx.path("out")]
        r = ctx.cli(argv)
        res = expect_error(r, *needles_)
        if res[0] == CLEAR and "compiling" in r.err:
            return [TRACE, "refused only after compiling: " + res[1]]
        return res


# ---- class 1: gains
NAN_TEXT = '{"controller": "pid", "gains": {"kp": NaN, "ki": 400, "kd": 0}}'
gains_file_case("c1.01", "gains file kp = NaN", NAN_TEXT, ["PATH", "kp", "nan"])
gains_file_case("c1.02", "gains file kp = Infinity",
                '{"controller": "pid", "gains": {"kp": Infinity, "ki": 400, "kd": 0}}',
                ["PATH", "kp", "inf"])
gains_file_case("c1.03", "gains file kp = -30 (wrong sign)",
                {"controller": "pid", "gains": {"kp": -30, "ki": 400, "kd": 0}},
                ["PATH", "kp", "-30", ">= 0"])
gains_file_case("c1.04", "compound gains file K1 = -1", {"controller": "compound",
                                                         "gains": {"K1": -1.0}},
                ["PATH", "K1", "-1"], controller="compound")
gains_file_case("c1.05", "gains file kp of shape (2,)",
                {"controller": "pid", "gains": {"kp": [1, 2], "ki": 400, "kd": 0}},
                ["PATH", "kp", "shape"])
gains_file_case("c1.06", "gains file kp = 'thirty'",
                {"controller": "pid", "gains": {"kp": "thirty", "ki": 400, "kd": 0}},
                ["PATH", "kp", "thirty"])
gains_file_case("c1.07", "gains file kp = null",
                {"controller": "pid", "gains": {"kp": None, "ki": 400, "kd": 0}},
                ["PATH", "kp"])
gains_file_case("c1.08", "gains file kp = true (a bool)",
                {"controller": "pid", "gains": {"kp": True, "ki": 400, "kd": 0}},
                ["PATH", "kp"])
gains_file_case("c1.09", "gains file with an extra key K1 for pid",
                {"controller": "pid", "gains": {"kp": 30, "ki": 400, "kd": 0, "K1": 3e5}},
                ["PATH", "K1"])
gains_file_case("c1.10", "compound gains file given to --controller pid",
                {"controller": "compound", "gains": {"K1": 3e5}}, ["PATH", "compound", "pid"])
gains_file_case("c1.11", "'gains' is a list",
                {"controller": "pid", "gains": [1, 2, 3]}, ["PATH", "gains"])
gains_file_case("c1.12", "no 'gains' key", {"controller": "pid", "format": "ups3s-gains-1"},
                ["PATH", "gains"])
gains_file_case("c1.13", "'controller' is a number", {"controller": 5, "gains": {"kp": 1}},
                ["PATH", "controller"])
gains_file_case("c1.14", "compound K with 2 values",
                {"controller": "compound", "gains": {"K": [1.0, 2.0]}}, ["PATH", "K", "shape"],
                controller="compound")
gains_file_case("c1.15", "compound K as a 2x3 matrix",
                {"controller": "compound", "gains": {"K": [[1, 2, 3], [4, 5, 6]]}},
                ["PATH", "K", "shape"], controller="compound")
gains_file_case("c1.16", "sweep --gains with kp = NaN (refused before the run)", NAN_TEXT,
                ["PATH", "kp", "nan"], cmd="sweep")
gains_file_case("c1.17", "paper --gains with kp = NaN", NAN_TEXT, ["PATH", "kp", "nan"],
                cmd="paper")


@case("c1.18", 1, "simulate", "gains file missing keys: filled and said aloud")
def _(ctx):
    g = ctx.write("g.json", {"controller": "pid", "gains": {"kp": 12.0}})
    r = ctx.cli(SIM + ["--gains", g, "--out", ctx.path("out")])
    return expect_ok(r, "not given", "ki", "kd", "hand-set")


@case("c1.19", 1, "simulate", "gains file FILE#LABEL with an unknown label")
def _(ctx):
    g = ctx.write("g.json", {**PID_OK, "candidates": {"a": PID_OK["gains"]}})
    r = ctx.cli(SIM + ["--gains", f"{g}#nolabel", "--out", ctx.path("out")])
    return expect_error(r, str(g), "nolabel")


def tune_toml_case(cid, what, toml, needles, cls=1):
    @case(cid, cls, "tune", what)
    def _c(ctx):
        t = ctx.write("cfg.toml", toml)
        r = ctx.cli(TUNE + ["--config", t, "--out", ctx.path("out")])
        return expect_error(r, *[str(t) if n == "PATH" else n for n in needles])


tune_toml_case("c1.20", "tune TOML init kp = -5", 'controller = "pid"\n[init]\nkp = -5.0\n',
               ["PATH", "init", "kp", "-5"])
tune_toml_case("c1.21", "tune TOML init kp = nan", 'controller = "pid"\n[init]\nkp = nan\n',
               ["PATH", "kp", "nan"])
tune_toml_case("c1.22", "tune TOML bounds kp = [10, 1] (low above high)",
               'controller = "pid"\n[bounds]\nkp = [10.0, 1.0]\n', ["PATH", "bounds", "kp"])
tune_toml_case("c1.23", "tune TOML free = ['nope']", 'controller = "pid"\nfree = ["nope"]\n',
               ["PATH", "nope"])


@case("c1.24", 1, "tune", "tune --free kp,zz (unknown gain)")
def _(ctx):
    return expect_error(ctx.cli(TUNE + ["--free", "kp,zz", "--out", ctx.path("out")]), "zz")


@case("c1.25", 1, "api", "simulate(gains=PIDGains(-30, 400, 0))")
def _(ctx):
    def f():
        import ups3s_jax as ups
        from ups3s_jax.control import PIDGains
        return api_error(lambda: ups.simulate(ups.default_params(), "pid",
                                              gains=PIDGains(-30.0, 400.0, 0.0), duration=0.05),
                         "kp", "-30")
    return ctx.api(f)


@case("c1.26", 1, "api", "simulate(gains=PIDGains(nan, 400, 0))")
def _(ctx):
    def f():
        import ups3s_jax as ups
        from ups3s_jax.control import PIDGains
        return api_error(lambda: ups.simulate(ups.default_params(), "pid",
                                              gains=PIDGains(math.nan, 400.0, 0.0),
                                              duration=0.05), "kp", "nan")
    return ctx.api(f)


@case("c1.27", 1, "api", "simulate('pid', gains=<compound gains>)")
def _(ctx):
    def f():
        import ups3s_jax as ups
        from ups3s_jax.control import get_controller
        g = get_controller("compound").default_gains()
        return api_error(lambda: ups.simulate(ups.default_params(), "pid", gains=g,
                                              duration=0.05), "PIDGains")
    return ctx.api(f)


@case("c1.28", 1, "api", "save_gains with kp = NaN (nothing written)")
def _(ctx):
    path = ctx.path("g.json")

    def f():
        from ups3s_jax.control import PIDGains, get_controller, save_gains
        res = api_error(lambda: save_gains(path, get_controller("pid"),
                                           PIDGains(math.nan, 400.0, 0.0)), "kp", "nan")
        if path.exists():
            return [GARBAGE, "a gains file with NaN was written"]
        return res
    return ctx.api(f)


@case("c1.29", 1, "api", "run_sweep with gains {'kp': NaN}")
def _(ctx):
    def f():
        import ups3s_jax.sweeps as sw
        return api_error(lambda: sw.run_sweep(sw.SweepSpec(n_samples=2), "pid",
                                              {"controller": "pid", "gains": {"kp": math.nan}},
                                              duration=0.05, t_start=0.01), "kp", "nan")
    return ctx.api(f)


@case("c1.30", 1, "api", "validate_gains(PIDGains('a', 400, 0))")
def _(ctx):
    def f():
        from ups3s_jax.control import PIDGains, validate_gains
        return api_error(lambda: validate_gains(PIDGains("a", 400.0, 0.0)), "kp")
    return ctx.api(f)


@case("c1.31", 1, "simulate", "gains file kd = 1e30 (absurd but finite): flagged")
def _(ctx):
    g = ctx.write("g.json", {"controller": "pid", "gains": {"kp": 30, "ki": 400, "kd": 1e30}})
    r = ctx.cli(SIM + ["--gains", g, "--out", ctx.path("out")])
    tb = tb_found(r)
    if tb:
        return [TRACE, tb]
    if r.rc != 0 and ("DIVERGED" in r.out or "kd" in error_message(r)):
        return [HANDLED if "DIVERGED" in r.out else CLEAR,
                ([ln for ln in r.out.splitlines() if "DIVERGED" in ln] or [error_message(r)])[0]]
    if "NOT RESOLVED" in r.text or "warning" in r.err:
        return [HANDLED, _last_line(r.err)]
    return [GARBAGE, f"exit {r.rc}: {_last_line(r.out)}"]


# ---- class 2: files
def file_variants(ctx, name):
    """(label, path, what the message must say) of the usual damaged files."""
    ctx.write(f"empty_{name}", "")
    ctx.write(f"bin_{name}", b"\x89PNG\r\n\x1a\n\xff\xfe\x00")
    (ctx.dir / f"dir_{name}").mkdir(exist_ok=True)
    return [("missing", ctx.path(f"none_{name}"), "not found"),
            ("a directory", ctx.dir / f"dir_{name}", "directory"),
            ("empty", ctx.path(f"empty_{name}"), "empty"),
            ("binary", ctx.path(f"bin_{name}"), "")]


for i, kind in enumerate(("missing", "a directory", "empty", "binary")):
    def _mk(kind=kind, i=i):
        @case(f"c2.{i + 1:02d}", 2, "simulate", f"--gains file {kind}")
        def _c(ctx):
            label, path, say = [v for v in file_variants(ctx, "g.json") if v[0] == kind][0]
            r = ctx.cli(SIM + ["--gains", path, "--out", ctx.path("out")])
            return expect_error(r, str(path), *([say] if say else []))

        @case(f"c2.{i + 6:02d}", 2, "sweep", f"--spec file {kind}")
        def _s(ctx):
            label, path, say = [v for v in file_variants(ctx, "s.json") if v[0] == kind][0]
            r = ctx.cli(["sweep", "--spec", path, "--duration", D, "--out", ctx.path("out")])
            return expect_error(r, str(path), *([say] if say else []))

        @case(f"c2.{i + 11:02d}", 2, "tune", f"--config TOML file {kind}")
        def _t(ctx):
            label, path, say = [v for v in file_variants(ctx, "c.toml") if v[0] == kind][0]
            if kind == "empty":           # an empty TOML file is valid: all defaults
                r = ctx.cli(TUNE + ["--config", path, "--horizon", "0", "--out",
                                    ctx.path("out")])
                return expect_error(r, "horizon")
            r = ctx.cli(TUNE + ["--config", path, "--out", ctx.path("out")])
            return expect_error(r, str(path), *([say] if say else []))
    _mk()


@case("c2.05", 2, "simulate", "--gains file is not valid JSON")
def _(ctx):
    g = ctx.write("g.json", '{"controller": "pid", "gains": {')
    return expect_error(ctx.cli(SIM + ["--gains", g, "--out", ctx.path("out")]), str(g), "JSON")


@case("c2.10", 2, "sweep", "--spec file: not JSON / unknown key / a list")
def _(ctx):
    res = []
    for name, text, say in (("a.json", "{grid", "JSON"), ("b.json", '{"sead": 1}', "sead"),
                            ("c.json", "[1, 2]", "object")):
        p = ctx.write(name, text)
        res.append(expect_error(ctx.cli(["sweep", "--spec", p, "--duration", D, "--out",
                                         ctx.path("out")]), str(p), say))
    worst = [r for r in res if r[0] != CLEAR]
    return worst[0] if worst else [CLEAR, " | ".join(r[1] for r in res)]


@case("c2.15", 2, "tune", "--config TOML: not TOML / unknown key / wrong type")
def _(ctx):
    res = []
    for name, text, say in (("a.toml", "horizon = = 3", "TOML"),
                            ("b.toml", "horizn = 3.0", "horizn"),
                            ("c.toml", 'horizon = "abc"', "horizon")):
        p = ctx.write(name, text)
        res.append(expect_error(ctx.cli(TUNE + ["--config", p, "--out", ctx.path("out")]),
                                str(p), say))
    worst = [r for r in res if r[0] != CLEAR]
    return worst[0] if worst else [CLEAR, " | ".join(r[1] for r in res)]


def out_is_file_case(cid, cmd, argv):
    @case(cid, 2, cmd, f"{cmd} --out is an existing file")
    def _c(ctx):
        f = ctx.write("file", "x")
        r = ctx.cli(argv + ["--out", f])
        res = expect_error(r, str(f))
        if res[0] == CLEAR and "compiling" in r.err:
            return [TRACE, "refused only after compiling: " + res[1]]
        return res


out_is_file_case("c2.16", "simulate", SIM)
out_is_file_case("c2.17", "sweep", SWEEP)
out_is_file_case("c2.18", "tune", TUNE)
out_is_file_case("c2.19", "paper", ["paper", "--duration", "2"])
out_is_file_case("c2.20", "analyze", ["analyze", "--quick"])


@case("c2.21", 2, "simulate", "--out below a file (FILE/sub)")
def _(ctx):
    f = ctx.write("file", "x")
    return expect_error(ctx.cli(SIM + ["--out", f / "sub"]), str(f))


def ro_case(cid, cmd, argv):
    @case(cid, 2, cmd, f"{cmd} --out on a read-only file system")
    def _c(ctx):
        mnt = ctx.path("ro")
        with tiny_fs(mnt, ro=True) as ok:
            if not ok:
                return [NOTRUN, "cannot mount a tmpfs (not root)"]
            r = ctx.cli(argv + ["--out", mnt / "out"])
        res = expect_error(r, str(mnt), "read-only")
        if res[0] == CLEAR and "compiling" in r.err:
            return [TRACE, "refused only after compiling: " + res[1]]
        return res


ro_case("c2.22", "simulate", SIM)
ro_case("c2.23", "sweep", SWEEP)
ro_case("c2.24", "tune", TUNE)


def good_simulate(ctx):
    """A finished simulate run's folder (computed once)."""
    key = ("simulate-ok",)
    ref = ctx.dir.parent / "_ref_simulate"
    if key not in ctx.shared:
        if ref.exists():
            shutil.rmtree(ref)
        r = ctx.cli(SIM + ["--out", ref])
        ctx.shared[key] = r.rc == 0
    return ref if ctx.shared[key] else None


@case("c2.25", 2, "simulate", "full disk: simulate into a full file system that holds an "
                              "earlier result")
def _(ctx):
    ref = good_simulate(ctx)
    if ref is None:
        return [NOTRUN, "the reference simulate run failed"]
    mnt = ctx.path("full")
    with tiny_fs(mnt, "256k") as ok:
        if not ok:
            return [NOTRUN, "cannot mount a tmpfs (not root)"]
        shutil.copy(ref / "pid_trajectory.npz", mnt / "pid_trajectory.npz")
        good = (mnt / "pid_trajectory.npz").read_bytes()
        fill(mnt, leave=8192)
        r = ctx.cli(SIM + ["--seed", "3", "--out", mnt])
        kept = (mnt / "pid_trajectory.npz").read_bytes() == good
        left = tmp_files(mnt)
    res = expect_error(r, str(mnt), "No space left")
    if not kept:
        return [LOST, "the earlier pid_trajectory.npz was changed: " + res[1]]
    if left:
        return [LOST, f"temporary files left: {left}"]
    return res


@case("c2.26", 2, "simulate", "full disk while writing the CSV")
def _(ctx):
    mnt = ctx.path("full")
    with tiny_fs(mnt, "64k") as ok:
        if not ok:
            return [NOTRUN, "cannot mount a tmpfs (not root)"]
        fill(mnt, leave=20000)
        r = ctx.cli(SIM + ["--csv", "--out", mnt])
        left = tmp_files(mnt)
    res = expect_error(r, str(mnt), "No space left")
    return [LOST, f"temporary files left: {left}"] if left else res


@case("c2.27", 2, "sweep", "full disk during a sweep, then rerun with space: resumes")
def _(ctx):
    ref = shared_sweep(ctx, "seed7")
    mnt = ctx.path("full")
    with tiny_fs(mnt, "128k") as ok:
        if not ok:
            return [NOTRUN, "cannot mount a tmpfs (not root)"]
        fill(mnt, leave=12000)
        r = ctx.cli(SWEEP + ["--out", mnt / "sw"])
        res = expect_error(r, str(mnt), "No space left")
        left = tmp_files(mnt)
        os.unlink(mnt / "filler")
        r2 = ctx.cli(SWEEP + ["--out", mnt / "sw"])
        ok2 = r2.rc == 0 and ref is not None and same_metrics(sweep_metrics(mnt / "sw"),
                                                              sweep_metrics(ref))
        left += tmp_files(mnt)
    if left:
        return [LOST, f"temporary files left: {left}"]
    if res[0] == CLEAR and not ok2:
        return [GARBAGE, f"the rerun after freeing space did not give the reference result "
                         f"(exit {r2.rc}: {error_message(r2)})"]
    return res


@case("c2.28", 2, "tune", "full disk during tune")
def _(ctx):
    mnt = ctx.path("full")
    with tiny_fs(mnt, "64k") as ok:
        if not ok:
            return [NOTRUN, "cannot mount a tmpfs (not root)"]
        fill(mnt, leave=6000)
        r = ctx.cli(TUNE + ["--out", mnt])
        left = tmp_files(mnt)
    res = expect_error(r, str(mnt), "No space left")
    return [LOST, f"temporary files left: {left}"] if left else res


@case("c2.29", 2, "sweep", "damaged config.json: rewritten, chunks checked")
def _(ctx):
    ref = shared_sweep(ctx, "seed7")
    out = ctx.path("sw")
    shutil.copytree(ref, out)
    (out / "config.json").write_text("{not json")
    r = ctx.cli(SWEEP + ["--out", out])
    res = expect_ok(r, "config.json")
    if res[0] == HANDLED and not same_metrics(sweep_metrics(out), sweep_metrics(ref)):
        return [GARBAGE, "results differ from the reference"]
    return res


@case("c2.30", 2, "sweep", "damaged results.npz with all chunks present: rerun rewrites it")
def _(ctx):
    ref = shared_sweep(ctx, "seed7")
    out = ctx.path("sw")
    shutil.copytree(ref, out)
    (out / "results.npz").write_bytes(b"garbage")
    r = ctx.cli(SWEEP + ["--out", out])
    res = expect_ok(r, "wrote")
    if res[0] == HANDLED and not same_metrics(sweep_metrics(out), sweep_metrics(ref)):
        return [GARBAGE, "results differ from the reference"]
    return res


@case("c2.31", 2, "api", "load_sweep of a folder whose results.npz is damaged")
def _(ctx):
    ref = shared_sweep(ctx, "seed7")
    out = ctx.path("sw")
    shutil.copytree(ref, out)
    (out / "results.npz").write_bytes(b"PK\x03\x04garbage")

    def f():
        import ups3s_jax.sweeps as sw
        return api_error(lambda: sw.load_sweep(out), "results.npz", "damaged")
    return ctx.api(f)


@case("c2.32", 2, "sweep", "damaged chunk file: recomputed by name")
def _(ctx):
    ref = shared_sweep(ctx, "seed7")
    out = ctx.path("sw")
    shutil.copytree(ref, out)
    (out / "results.npz").unlink()
    (out / "chunks" / "chunk_000001.npz").write_bytes(b"\x00\x01garbage")
    r = ctx.cli(SWEEP + ["--out", out])
    res = expect_ok(r, "chunk_000001.npz")
    if res[0] == HANDLED and not same_metrics(sweep_metrics(out), sweep_metrics(ref)):
        return [GARBAGE, "results differ from the reference"]
    return res


@case("c2.33", 2, "sweep", "damaged refined.npz: recomputed by name")
def _(ctx):
    ref = shared_sweep(ctx, "seed7")
    out = ctx.path("sw")
    shutil.copytree(ref, out)
    (out / "results.npz").unlink()
    (out / "refined.npz").write_bytes(b"\x00garbage")
    argv = [a if a != "0" or SWEEP[i - 1] != "--refine-substeps" else "8"
            for i, a in enumerate(SWEEP)]
    r = ctx.cli(argv + ["--out", out])
    return expect_ok(r, "refined.npz")


@case("c2.34", 2, "tune", "damaged tune checkpoint with --resume")
def _(ctx):
    out = ctx.path("out")
    out.mkdir()
    (out / "checkpoint_pid.npz").write_bytes(b"PK\x03\x04 not really")
    r = ctx.cli(TUNE + ["--resume", "--out", out])
    return expect_error(r, "checkpoint_pid.npz")


@case("c2.35", 2, "api", "load_trajectory: missing / not an npz / an npz of something else")
def _(ctx):
    bad = ctx.write("bad.npz", b"hello")
    other = ctx.path("other.npz")
    import numpy as np
    np.savez(other, x=np.zeros(3))

    def f():
        import ups3s_jax as ups
        res = [api_error(lambda: ups.load_trajectory(ctx.path("none.npz")), "none.npz"),
               api_error(lambda: ups.load_trajectory(bad), "bad.npz"),
               api_error(lambda: ups.load_trajectory(other), "other.npz")]
        worst = [x for x in res if x[0] != CLEAR]
        return worst[0] if worst else [CLEAR, " | ".join(x[1] for x in res)]
    return ctx.api(f)


@case("c2.36", 2, "api", "read_provenance of an npz without provenance")
def _(ctx):
    import numpy as np
    other = ctx.path("other.npz")
    np.savez(other, x=np.zeros(3))

    def f():
        import ups3s_jax as ups
        try:
            v = ups.read_provenance(other)
        except (ValueError, OSError) as e:
            return [CLEAR, str(e)] if "other.npz" in str(e) else [TRACE, str(e)]
        except Exception as e:  # noqa: BLE001
            return [TRACE, f"{type(e).__name__}: {e}"]
        return [HANDLED, f"returned {v!r} (documented: no provenance)"] if v in ({}, None) \
            else [GARBAGE, repr(v)]
    return ctx.api(f)


@case("c2.37", 2, "api", "save_trajectory into a path below a file")
def _(ctx):
    f_ = ctx.write("file", "x")

    def f():
        import ups3s_jax as ups
        traj = ups.simulate(ups.default_params(), "pid", duration=0.05)
        return api_error(lambda: ups.save_trajectory(traj, f_ / "t.npz"), str(f_))
    return ctx.api(f)


@case("c2.38", 2, "simulate", "a second simulate over an earlier result: replaced atomically")
def _(ctx):
    out = ctx.path("out")
    r1 = ctx.cli(SIM + ["--out", out])
    r2 = ctx.cli(SIM + ["--seed", "1", "--out", out])
    res = expect_ok(r2, "wrote")
    if tmp_files(out):
        return [LOST, f"temporary files left: {tmp_files(out)}"]
    return res if r1.rc == 0 else [TRACE, "first run failed: " + error_message(r1)]


# ---- class 3: sweep resume
@case("c3.01", 3, "sweep", "config.json deleted, rerun with another seed: foreign chunks not "
                           "reused")
def _(ctx):
    ref7 = shared_sweep(ctx, "seed7")
    ref8 = shared_sweep(ctx, "seed8", ["--seed", "8"])
    out = ctx.path("sw")
    shutil.copytree(ref7, out)
    (out / "config.json").unlink()
    (out / "results.npz").unlink()
    r = ctx.cli(SWEEP + ["--seed", "8", "--out", out])
    res = expect_ok(r, "another sweep")
    if res[0] == HANDLED:
        if not same_metrics(sweep_metrics(out), sweep_metrics(ref8)):
            return [GARBAGE, "results.npz is not the seed-8 result"]
        cfg = json.loads((out / "config.json").read_text())
        if "8" not in json.dumps(cfg.get("spec", cfg)):
            return [GARBAGE, "config.json does not say seed 8"]
    return res


@case("c3.02", 3, "sweep", "an edited chunk (a metric changed): recomputed by name")
def _(ctx):
    import numpy as np
    ref = shared_sweep(ctx, "seed7")
    out = ctx.path("sw")
    shutil.copytree(ref, out)
    (out / "results.npz").unlink()
    p = out / "chunks" / "chunk_000000.npz"
    with np.load(p) as z:
        d = {k: z[k].copy() for k in z.files}
    d["metric/zc_mean"] = d["metric/zc_mean"] * 0.5
    np.savez(p, **d)
    r = ctx.cli(SWEEP + ["--out", out])
    res = expect_ok(r, "chunk_000000.npz")
    if res[0] == HANDLED and not same_metrics(sweep_metrics(out), sweep_metrics(ref)):
        return [GARBAGE, "the edited value reached results.npz"]
    return res


@case("c3.03", 3, "sweep", "a foreign chunk (of the seed-8 sweep) in the seed-7 folder")
def _(ctx):
    ref7 = shared_sweep(ctx, "seed7")
    ref8 = shared_sweep(ctx, "seed8", ["--seed", "8"])
    out = ctx.path("sw")
    shutil.copytree(ref7, out)
    (out / "results.npz").unlink()
    shutil.copy(ref8 / "chunks" / "chunk_000001.npz", out / "chunks" / "chunk_000001.npz")
    r = ctx.cli(SWEEP + ["--out", out])
    res = expect_ok(r, "chunk_000001.npz")
    if res[0] == HANDLED and not same_metrics(sweep_metrics(out), sweep_metrics(ref7)):
        return [GARBAGE, "the foreign chunk reached results.npz"]
    return res


@case("c3.04", 3, "sweep", "chunk 1 copied over chunk 0 (wrong sample indices)")
def _(ctx):
    ref = shared_sweep(ctx, "seed7")
    out = ctx.path("sw")
    shutil.copytree(ref, out)
    (out / "results.npz").unlink()
    shutil.copy(out / "chunks" / "chunk_000001.npz", out / "chunks" / "chunk_000000.npz")
    r = ctx.cli(SWEEP + ["--out", out])
    res = expect_ok(r, "chunk_000000.npz")
    if res[0] == HANDLED and not same_metrics(sweep_metrics(out), sweep_metrics(ref)):
        return [GARBAGE, "the misplaced chunk reached results.npz"]
    return res


@case("c3.05", 3, "sweep", "rerun of a finished sweep: loads, same results")
def _(ctx):
    ref = shared_sweep(ctx, "seed7")
    out = ctx.path("sw")
    shutil.copytree(ref, out)
    r = ctx.cli(SWEEP + ["--out", out])
    res = expect_ok(r, "loaded from disk")
    if res[0] == HANDLED and not same_metrics(sweep_metrics(out), sweep_metrics(ref)):
        return [GARBAGE, "results differ"]
    return res


@case("c3.06", 3, "sweep", "--max-chunks 1 then a rerun: resumes to the uninterrupted result")
def _(ctx):
    ref = shared_sweep(ctx, "seed7")
    out = ctx.path("sw")
    r1 = ctx.cli(SWEEP + ["--max-chunks", "1", "--out", out])
    if r1.rc != 2:
        return [TRACE, f"first run exit {r1.rc}, expected 2 (partial): {error_message(r1)}"]
    r = ctx.cli(SWEEP + ["--out", out])
    res = expect_ok(r, "1 chunks loaded")
    if res[0] == HANDLED and not same_metrics(sweep_metrics(out), sweep_metrics(ref)):
        return [GARBAGE, "resumed results differ from the uninterrupted run"]
    return res


@case("c3.07", 3, "sweep", "rerun in the same folder with another --duration: refused")
def _(ctx):
    ref = shared_sweep(ctx, "seed7")
    out = ctx.path("sw")
    shutil.copytree(ref, out)
    argv = list(SWEEP)
    argv[argv.index("--duration") + 1] = "0.06"
    return expect_error(ctx.cli(argv + ["--out", out]), "different sweep")


@case("c3.08", 3, "sweep", "--restart discards the old chunks")
def _(ctx):
    ref = shared_sweep(ctx, "seed7")
    out = ctx.path("sw")
    shutil.copytree(ref, out)
    r = ctx.cli(SWEEP + ["--restart", "--out", out])
    res = expect_ok(r, "0 chunks loaded")
    if res[0] == HANDLED and not same_metrics(sweep_metrics(out), sweep_metrics(ref)):
        return [GARBAGE, "results differ"]
    return res


@case("c3.09", 3, "tune", "--resume with no checkpoint: says it starts fresh")
def _(ctx):
    return expect_ok(ctx.cli(TUNE + ["--resume", "--out", ctx.path("out")]), "starting fresh")


@case("c3.10", 3, "tune", "--resume with the checkpoint of another horizon: refused by name")
def _(ctx):
    out = ctx.path("out")
    r1 = ctx.cli(TUNE + ["--out", out])
    if r1.rc != 0:
        return [TRACE, "first tune failed: " + error_message(r1)]
    argv = list(TUNE)
    argv[argv.index("--horizon") + 1] = "0.32"
    return expect_error(ctx.cli(argv + ["--resume", "--out", out]), "checkpoint_pid.npz",
                        "another tuning run")


@case("c3.11", 3, "tune", "--resume of a finished tune: replays, same tuned gains")
def _(ctx):
    out = ctx.path("out")
    r1 = ctx.cli(TUNE + ["--out", out])
    if r1.rc != 0:
        return [TRACE, "first tune failed: " + error_message(r1)]
    g1 = json.loads((out / "pid_tuned_gains.json").read_text())["gains"]
    r = ctx.cli(TUNE + ["--resume", "--out", out])
    res = expect_ok(r, "resuming from")
    if res[0] == HANDLED:
        g2 = json.loads((out / "pid_tuned_gains.json").read_text())["gains"]
        if g1 != g2:
            return [GARBAGE, f"resumed gains differ: {g1} vs {g2}"]
    return res


# ---- class 4: all-diverge tuning
DIVERGE_TOML = ('controller = "pid"\nfree = ["kp"]\npid_baseline = false\n'
                '[bounds]\nkp = [1e5, 1e6]\n[init]\nkp = 5e5\n')


@case("c4.01", 4, "tune", "every evaluation diverges: failed, no tuned gains file, strict JSON")
def _(ctx):
    t = ctx.write("cfg.toml", DIVERGE_TOML)
    out = ctx.path("out")
    r = ctx.cli(TUNE + ["--config", t, "--out", out])
    tb = tb_found(r)
    if tb:
        return [TRACE, tb]
    if r.rc == 0:
        return [GARBAGE, "exit 0 although every rollout diverged"]
    if (out / "pid_tuned_gains.json").exists():
        return [GARBAGE, "a tuned gains file was written"]
    bad_json = []
    for p in out.glob("*.json"):
        try:
            json.loads(p.read_text(), parse_constant=lambda c: (_ for _ in ()).throw(
                ValueError(c)))
        except ValueError as e:
            bad_json.append(f"{p.name}: {e}")
    if bad_json:
        return [GARBAGE, f"not strict JSON: {bad_json}"]
    if not (out / "table.md").exists() or not (out / "summary.json").exists():
        return [LOST, "table.md or summary.json not written"]
    if "FAILED" not in r.out:
        return [GARBAGE, "the failure is not said"]
    return [HANDLED, [ln for ln in r.out.splitlines() if "FAILED" in ln][0]]


@case("c4.02", 4, "simulate", "simulate with diverging gains (kp = 5e5): flagged (DIVERGED and "
                              "exit 1, or the step NOT RESOLVED warning)")
def _(ctx):
    g = ctx.write("g.json", {"controller": "pid", "gains": {"kp": 5e5, "ki": 400, "kd": 0}})
    r = ctx.cli(SIM + ["--gains", g, "--out", ctx.path("out")])
    if "DIVERGED" in r.out:
        return expect_ok(r, "DIVERGED", rc=1)
    return expect_ok(r, "NOT RESOLVED")


@case("c4.03", 4, "sweep", "sweep with diverging gains: every sample flagged (diverged or not "
                           "resolved)")
def _(ctx):
    g = ctx.write("g.json", {"controller": "pid", "gains": {"kp": 5e5, "ki": 400, "kd": 0}})
    r = ctx.cli(SWEEP + ["--gains", g, "--out", ctx.path("out")])
    if "failures: 4 (4 diverged" in r.out:
        return expect_ok(r, "failures: 4 (4 diverged", absent=())
    return expect_ok(r, "4 sample(s) NOT RESOLVED", absent=())


@case("c4.04", 4, "api", "tune() where every evaluation diverges: status failed")
def _(ctx):
    def f():
        from tuning.methods import NelderMead, tune
        from tuning.problem import make_problem
        pr = make_problem("pid", horizon=0.31, free=["kp"], bounds={"kp": (1e5, 1e6)},
                          init={"kp": 5e5}, sensors="ideal")
        res = tune(pr, NelderMead(), max_evals=4)
        if res.status == "failed" and "none of the" in res.message:
            return [HANDLED, res.message]
        return [GARBAGE, f"status {res.status}, loss {res.best_loss}"]
    return ctx.api(f)


# ---- class 5: plausibility
def sim_error_case(cid, what, extra, needles, base=SIM):
    @case(cid, 5, base[0], what)
    def _c(ctx):
        r = ctx.cli(base + list(extra) + ["--out", ctx.path("out")])
        res = expect_error(r, *needles)
        if res[0] == CLEAR and "compiling" in r.err and base[0] != "tune":
            return [TRACE, "refused only after compiling: " + res[1]]
        return res


for i, (what, extra, needles) in enumerate([
        ("--duration 1e7 (cannot fit in memory)", ["--duration", "1e7"], ["duration", "needs"]),
        ("--duration 0", ["--duration", "0"], ["duration"]),
        ("--duration -1", ["--duration", "-1"], ["duration", "-1"]),
        ("--duration nan", ["--duration", "nan"], ["duration", "nan"]),
        ("--duration inf", ["--duration", "inf"], ["duration", "inf"]),
        ("--duration 0.0004 (shorter than one control period)", ["--duration", "0.0004"],
         ["duration"]),
        ("--substeps 0", ["--substeps", "0"], ["substeps", "0"]),
        ("--substeps -2", ["--substeps", "-2"], ["substeps", "-2"]),
        ("--seed -1", ["--seed", "-1"], ["seed", "-1"]),
        ("--set bulk_modulus=-1", ["--set", "bulk_modulus=-1"], ["bulk_modulus", "-1"]),
        ("--set bulk_modulus=abc", ["--set", "bulk_modulus=abc"], ["bulk_modulus", "abc"]),
        ("--set bulk_modulus=nan", ["--set", "bulk_modulus=nan"], ["bulk_modulus", "nan"]),
        ("--set bulk_modulu=7e8 (typo)", ["--set", "bulk_modulu=7e8"],
         ["bulk_modulu", "bulk_modulus"]),
        ("--set platform_com[5]=0.1 (index out of range)", ["--set", "platform_com[5]=0.1"],
         ["platform_com", "5"]),
        ("--set platform_com=1,2 (two values for three)", ["--set", "platform_com=1,2"],
         ["platform_com"]),
        ("--set external_torque=0,0,2000 (no static equilibrium)",
         ["--set", "external_torque=0,0,2000"], ["equilibrium"]),
        ("--set stroke=5 (longer than twice the leg)", ["--set", "stroke=5"], ["stroke"]),
        ("--set supply_pressure=1e3 (below tank)", ["--set", "supply_pressure=1e3"],
         ["supply_pressure"]),
        ("--set sensors.displacement_noise_std=-1", ["--set", "sensors.displacement_noise_std=-1"],
         ["displacement_noise_std", "-1"]),
        ("--set sensors.nope=1", ["--set", "sensors.nope=1"], ["nope"]),
        ("--set bulk_modulus (no value)", ["--set", "bulk_modulus"], ["bulk_modulus"]),
        ("--set platform_mass=-1", ["--set", "platform_mass=-1"], ["platform_mass", "-1"]),
        ("--model nope", ["--model", "nope"], ["model", "nope"]),
        ("--controller pdi (typo)", ["--controller", "pdi"], ["pdi", "pid"]),
        ("--duratoin 1 (typo of an option)", ["--duratoin", "1"], ["--duratoin", "--duration"]),
]):
    sim_error_case(f"c5.{i + 1:02d}", "simulate " + what, extra, needles)


@case("c5.26", 5, "simulate", "--set bulk_modulus=1e-30 (absurd): warned with the plausible "
                              "range")
def _(ctx):
    r = ctx.cli(SIM + ["--set", "bulk_modulus=1e-30", "--out", ctx.path("out")])
    tb = tb_found(r)
    if tb:
        return [TRACE, tb]
    if "bulk_modulus" in r.err and ("plausible" in r.err or "warning" in r.err):
        return [HANDLED if r.rc == 0 else CLEAR,
                [ln for ln in r.err.splitlines() if "bulk_modulus" in ln][0][:300]]
    return [GARBAGE, f"no word about bulk_modulus (exit {r.rc})"]


@case("c5.27", 5, "simulate", "--duration 0.05, shorter than the 1 s metric window: no bare nan")
def _(ctx):
    return expect_ok(ctx.cli(SIM + ["--out", ctx.path("out")]), "wrote")


for i, (what, extra, needles) in enumerate([
        ("--t-start -3", ["--t-start", "-3"], ["t_start", "-3"]),
        ("--t-start 99 (after the run)", ["--t-start", "99"], ["t_start", "99"]),
        ("--t-start nan", ["--t-start", "nan"], ["t_start", "nan"]),
        ("--chunk-size 0", ["--chunk-size", "0"], ["chunk_size", "0"]),
        ("--n-samples 0", ["--n-samples", "0"], ["n_samples", "0"]),
        ("--n-samples -3", ["--n-samples", "-3"], ["n_samples", "-3"]),
        ("--refine-substeps -1", ["--refine-substeps", "-1"], ["refine-substeps", "-1"]),
        ("--max-chunks -1", ["--max-chunks", "-1"], ["max_chunks", "-1"]),
        ("--duration 0", ["--duration", "0"], ["duration"]),
        ("--duration -1", ["--duration", "-1"], ["duration"]),
        ("--seed -1", ["--seed", "-1"], ["seed", "-1"]),
        ("--substeps 0", ["--substeps", "0"], ["substeps"]),
        ("--grid bulk_modulus=abc", ["--grid", "bulk_modulus=abc"], ["bulk_modulus", "abc"]),
        ("--grid nope=1,2 (unknown parameter)", ["--grid", "nope=1,2"], ["nope"]),
        ("--grid bulk_modulus=-1e9,7e8 (negative modulus)", ["--grid", "bulk_modulus=-1e9,7e8"],
         ["bulk_modulus"]),
        ("--grid bulk_modulus=1e8:1e9:0 (zero points)", ["--grid", "bulk_modulus=1e8:1e9:0"],
         ["bulk_modulus"]),
        ("--dist bulk_modulus=uniform(9e8,1e8) (low above high)",
         ["--dist", "bulk_modulus=uniform(9e8,1e8)"], ["bulk_modulus"]),
        ("--dist bulk_modulus=gauss(1,2) (unknown kind)", ["--dist", "bulk_modulus=gauss(1,2)"],
         ["gauss"]),
        ("--dist bulk_modulus=uniform(-1e9,1e9) (negative samples)",
         ["--dist", "bulk_modulus=uniform(-1e9,1e9)"], ["bulk_modulus"]),
        ("--grid platform_mass=-5,200 (a negative mass)", ["--grid", "platform_mass=-5,200"],
         ["platform_mass", "-5"]),
]):
    sim_error_case(f"c5.{i + 28:02d}", "sweep " + what, extra, needles, base=SWEEP)


@case("c5.104", 5, "sweep", "sweep --grid bulk_modulus=1e-30,7e8 (implausible): warned")
def _(ctx):
    r = ctx.cli(SWEEP + ["--grid", "bulk_modulus=1e-30,7e8", "--out", ctx.path("out")])
    tb = tb_found(r)
    if tb:
        return [TRACE, tb]
    lines = [ln for ln in r.err.splitlines() if "bulk_modulus" in ln and "plausible" in ln]
    if lines:
        return [HANDLED if r.rc == 0 else CLEAR, lines[0][:300]]
    return [GARBAGE, f"no word about the implausible bulk_modulus (exit {r.rc})"]


@case("c5.105", 5, "api", "simulate with a batch of two bulk moduli (a sweep's Params)")
def _(ctx):
    def f():
        import jax.numpy as jnp
        import ups3s_jax as ups
        p = ups.default_params().replace(bulk_modulus=jnp.array([1e9, 2e9]))
        return api_error(lambda: ups.simulate(p, "pid", duration=0.05), "bulk_modulus")
    return ctx.api(f)


@case("c5.48", 5, "sweep", "sweep with nothing to sweep")
def _(ctx):
    return expect_error(ctx.cli(["sweep", "--duration", D, "--out", ctx.path("out")]),
                        "nothing to sweep")


for i, (what, extra, needles) in enumerate([
        ("--duration 1 (below 2 s)", ["--duration", "1"], ["duration", "2 s"]),
        ("--duration nan", ["--duration", "nan"], ["duration", "nan"]),
]):
    sim_error_case(f"c5.{i + 49:02d}", "paper " + what, extra, needles, base=["paper"])


for i, (what, extra, needles) in enumerate([
        ("--horizon 0", ["--horizon", "0"], ["horizon", "0"]),
        ("--horizon nan", ["--horizon", "nan"], ["horizon", "nan"]),
        ("--horizon 100", ["--horizon", "100"], ["horizon", "100"]),
        ("--steps 0", ["--method", "adam", "--steps", "0"], ["steps", "0"]),
        ("--starts 0", ["--starts", "0"], ["starts", "0"]),
        ("--lr -1", ["--lr", "-1"], ["learning_rate", "-1"]),
        ("--lr nan", ["--lr", "nan"], ["learning_rate", "nan"]),
        ("--max-time -1", ["--max-time", "-1"], ["max_time_s", "-1"]),
        ("--max-evals -1", ["--max-evals", "-1"], ["max_evals", "-1"]),
        ("--eval-duration 0.5", ["--eval-duration", "0.5"], ["eval_duration", "0.5"]),
        ("--force-max -1", ["--force-max", "-1"], ["force_max", "-1"]),
        ("--p-min=-2e5 (below -1 bar)", ["--p-min=-2e5"], ["p_min", "-200000"]),
        ("--saturation-max -1", ["--saturation-max", "-1"], ["saturation_max", "-1"]),
        ("--robust -1", ["--robust", "-1"], ["samples", "-1"]),
        ("--checkpoint-every -1", ["--checkpoint-every", "-1"], ["checkpoint_every", "-1"]),
        ("--seed -1", ["--seed", "-1"], ["seed", "-1"]),
        ("--method sgd", ["--method", "sgd"], ["sgd"]),
]):
    sim_error_case(f"c5.{i + 51:02d}", "tune " + what, extra, needles, base=TUNE)


def api_case(cid, cls, what, body):
    @case(cid, cls, "api", what)
    def _c(ctx):
        return ctx.api(body)


def _params(**kw):
    import ups3s_jax as ups
    return ups.validate_params(ups.default_params().replace(**kw))


for i, (what, kw, needles) in enumerate([
        ("bulk_modulus='abc'", {"bulk_modulus": "abc"}, ["bulk_modulus", "abc"]),
        ("bulk_modulus=None", {"bulk_modulus": None}, ["bulk_modulus", "None"]),
        ("bulk_modulus=1+1j (complex)", {"bulk_modulus": 1 + 1j}, ["bulk_modulus"]),
        ("platform_com=(0, 0) (two components for three)", {"platform_com": (0.0, 0.0)},
         ["platform_com"]),
        ("bulk_modulus=True (a bool)", {"bulk_modulus": True}, ["bulk_modulus"]),
        ("platform_mass=-5", {"platform_mass": -5.0}, ["platform_mass", "-5"]),
        ("platform_inertia=(1, 1, 5) (triangle inequality)", {"platform_inertia": (1.0, 1.0, 5.0)},
         ["platform_inertia"]),
        ("nonexistent=1 (unknown field)", {"nonexistent": 1.0}, ["nonexistent"]),
]):
    api_case(f"c5.{i + 68:02d}", 5, f"validate_params(Params.replace({what}))",
             lambda kw=kw, needles=needles: api_error(lambda: _params(**kw), *needles))

api_case("c5.76", 5, "validate_params(bulk_modulus=1e-30): plausibility warning",
         lambda: api_warns(lambda: _params(bulk_modulus=1e-30), "bulk_modulus", "plausible"))


def _fk(lengths):
    import jax.numpy as jnp
    import ups3s_jax as ups
    return ups.forward_kinematics(jnp.asarray(lengths), ups.default_params())


api_case("c5.77", 5, "forward_kinematics([1, 1, 1]) (unreachable)",
         lambda: api_error(lambda: _fk([1.0, 1.0, 1.0]), "forward_kinematics", "converge"))
api_case("c5.78", 5, "forward_kinematics([nan, 1.2, 1.2])",
         lambda: api_error(lambda: _fk([math.nan, 1.2, 1.2]), "forward_kinematics"))
api_case("c5.79", 5, "forward_kinematics of 2 lengths (wrong shape)",
         lambda: api_error(lambda: _fk([1.2, 1.2]), "3"))
api_case("c5.80", 5, "forward_kinematics([-1.2, 1.2, 1.2]) (negative length)",
         lambda: api_error(lambda: _fk([-1.2, 1.2, 1.2]), "forward_kinematics"))


def _sim(**kw):
    import ups3s_jax as ups
    return ups.simulate(ups.default_params(), "pid", **kw)


api_case("c5.81", 5, "simulate(duration=nan)", lambda: api_error(lambda: _sim(duration=math.nan),
                                                                  "duration", "nan"))
api_case("c5.82", 5, "simulate(duration=-1)", lambda: api_error(lambda: _sim(duration=-1.0),
                                                                 "duration", "-1"))
api_case("c5.83", 5, "simulate(duration='10')", lambda: api_error(lambda: _sim(duration="10"),
                                                                   "duration"))
api_case("c5.84", 5, "simulate(duration=1e7)", lambda: api_error(lambda: _sim(duration=1e7),
                                                                  "duration", "needs about"))


def _ref_case(kind):
    import jax.numpy as jnp
    import ups3s_jax as ups
    t = ups.control_times(0.05)
    if kind == "coarse":
        return _sim(reference=ups.paper_motion(jnp.arange(0.0, 2.0, 0.1)))
    if kind == "stroke":
        return _sim(reference=ups.sine_motion(t, (1.0, 0.0, 0.0), 0.5, phase=math.pi / 2))
    if kind == "nan":
        ref = ups.paper_motion(t)
        return _sim(reference=ref._replace(q=ref.q.at[10, 0].set(jnp.nan)))
    if kind == "backwards":
        ref = ups.paper_motion(t)
        return _sim(reference=ref._replace(t=ref.t[::-1]))
    if kind == "resample":
        from ups3s_jax.references import resample
        return resample(ups.paper_motion(jnp.arange(0.0, 2.0, 0.1)), -1.0)
    if kind == "shape":
        ref = ups.paper_motion(t)
        return _sim(reference=ref._replace(q=ref.q[:, :2]))
    raise AssertionError(kind)


for i, (what, kind, needles) in enumerate([
        ("reference sampled every 0.1 s", "coarse", ["0.1 s", "resample"]),
        ("sine reference of 1 rad roll (beyond the stroke)", "stroke", ["stroke"]),
        ("reference with a NaN attitude", "nan", ["reference", "nan"]),
        ("reference whose times run backwards", "backwards", ["reference"]),
        ("resample(reference, dt=-1)", "resample", ["dt", "-1"]),
        ("reference with q of shape (N, 2)", "shape", ["reference", "q", "shape"]),
]):
    api_case(f"c5.{i + 85:02d}", 5, "simulate " + what if kind != "resample" else what,
             lambda kind=kind, needles=needles: api_error(lambda: _ref_case(kind), *needles))


def _spec(**kw):
    """A spec through run_sweep (checked as a sweep would be; max_chunks=0: nothing runs)."""
    import ups3s_jax.sweeps as sw
    if kw.pop("uniform_bad", False):
        kw["distributions"] = {"bulk_modulus": sw.uniform(5.0, 1.0)}
    return sw.run_sweep(sw.SweepSpec(**kw), "pid", duration=0.05, t_start=0.01, max_chunks=0)


for i, (what, kw, needles) in enumerate([
        ("SweepSpec(grid={'nope': [1]})", {"grid": {"nope": [1.0]}}, ["nope"]),
        ("SweepSpec(n_samples=0)", {"n_samples": 0}, ["n_samples", "0"]),
        ("run_sweep with uniform(5, 1) for bulk_modulus", {"uniform_bad": True},
         ["bulk_modulus", "low"]),
        ("SweepSpec(grid={'bulk_modulus': []})", {"grid": {"bulk_modulus": []}},
         ["bulk_modulus"]),
        ("SweepSpec(grid={'bulk_modulus': [nan]})", {"grid": {"bulk_modulus": [math.nan]}},
         ["bulk_modulus", "nan"]),
        ("SweepSpec(seed=-1)", {"seed": -1}, ["seed", "-1"]),
        ("SweepSpec(n_samples=2.5)", {"n_samples": 2.5}, ["n_samples"]),
]):
    api_case(f"c5.{i + 92:02d}", 5, what,
             lambda kw=kw, needles=needles: api_error(lambda: _spec(**dict(kw)), *needles))

api_case("c5.99", 5, "get_controller('nope')",
         lambda: api_error(lambda: __import__("ups3s_jax.control", fromlist=["x"])
                           .get_controller("nope"), "nope", "pid"))


def _sensor_bad():
    import ups3s_jax as ups
    return _sim(duration=0.05, sensors=ups.SensorConfig(displacement_noise_std=-1.0))


api_case("c5.100", 5, "simulate with SensorConfig(displacement_noise_std=-1)",
         lambda: api_error(_sensor_bad, "displacement_noise_std", "-1"))


def _torque():
    import jax.numpy as jnp
    import ups3s_jax as ups
    p = ups.default_params().replace(external_torque=jnp.array([0.0, 0.0, 2000.0]))
    return ups.simulate(p, "pid", duration=0.05)


api_case("c5.101", 5, "simulate with a 2000 N m yaw torque",
         lambda: api_error(_torque, "equilibrium", "force"))


def _rfr_nan():
    import jax
    import jax.numpy as jnp
    import ups3s_jax as ups
    from ups3s_jax.rollout import reference_samples, run_from_rest
    p = ups.default_params().replace(bulk_modulus=jnp.asarray(math.nan))
    ctrl = __import__("ups3s_jax.control", fromlist=["x"]).get_controller("pid")
    refs = reference_samples(ups.paper_motion(ups.control_times(0.05)), p)
    try:
        traj = run_from_rest(p, ctrl, ctrl.default_gains(), refs, jax.random.PRNGKey(0),
                             ups.SensorConfig())
    except (ValueError, TypeError) as e:
        return [CLEAR, str(e)[:300]] if "bulk_modulus" in str(e) else [TRACE, str(e)[:300]]
    if bool(traj.diverged) or not bool(traj.resolved):
        return [HANDLED, f"pure function (no validation, docs): the NaN run is flagged "
                         f"diverged={bool(traj.diverged)}, resolved={bool(traj.resolved)}"]
    return [GARBAGE, "NaN bulk modulus ran unflagged"]


api_case("c5.102", 5, "run_from_rest with bulk_modulus = NaN (pure, unvalidated)", _rfr_nan)


# ---- class 6: Ctrl-C and kills
KILL_SWEEP = ["sweep", "--n-samples", "48", "--seed", "3", "--controller", "pid", "--duration",
              "3", "--t-start", "1", "--chunk-size", "2", "--refine-substeps", "0",
              "--no-progress"]


def kill_reference(ctx):
    key = ("kill-ref",)
    ref = ctx.dir.parent / "_ref_kill_sweep"
    if key not in ctx.shared:
        if ref.exists():
            shutil.rmtree(ref)
        r = ctx.cli(KILL_SWEEP + ["--out", ref])
        ctx.shared[key] = r.rc == 0
    return ref if ctx.shared[key] else None


def _chunk_exists(folder):
    return lambda: any((folder / "chunks").glob("chunk_*.npz")) if (folder / "chunks").exists() \
        else False


@case("c6.01", 6, "sweep", "SIGINT during a sweep: message, exit 130, no temporary file; "
                           "rerun resumes to the uninterrupted result")
def _(ctx):
    ref = kill_reference(ctx)
    out = ctx.path("sw")
    r = ctx.cli(KILL_SWEEP + ["--out", out], signals=[(_chunk_exists(out), signal.SIGINT)])
    left = tmp_files(out)
    res = expect_error(r, "interrupted", "saved", "rerun", rc=130)
    if left:
        return [LOST, f"temporary files left: {left}"]
    if res[0] != CLEAR:
        return res
    r2 = ctx.cli(KILL_SWEEP + ["--out", out])
    if r2.rc != 0 or ref is None or not same_metrics(sweep_metrics(out), sweep_metrics(ref)):
        return [LOST, f"the resumed sweep differs from the uninterrupted one (exit {r2.rc})"]
    return [HANDLED, res[1]]


@case("c6.02", 6, "sweep", "SIGKILL during a sweep; rerun resumes to the uninterrupted result")
def _(ctx):
    ref = kill_reference(ctx)
    out = ctx.path("sw")
    r = ctx.cli(KILL_SWEEP + ["--out", out], signals=[(_chunk_exists(out), signal.SIGKILL)])
    if r.rc != -9:
        return [NOTRUN, f"the sweep ended before the kill (exit {r.rc})"]
    r2 = ctx.cli(KILL_SWEEP + ["--out", out])
    left = tmp_files(out)
    if left:
        return [LOST, f"temporary files left after the rerun: {left}"]
    if r2.rc != 0 or ref is None or not same_metrics(sweep_metrics(out), sweep_metrics(ref)):
        return [LOST, f"the resumed sweep differs from the uninterrupted one (exit {r2.rc}: "
                      f"{error_message(r2)})"]
    m = re.search(r"\((\d+) chunks loaded", r2.out)
    return [HANDLED, f"resumed: {m.group(1) if m else '?'} chunks loaded, results identical"]


@case("c6.03", 6, "sweep", "two SIGINTs in a row during a sweep")
def _(ctx):
    out = ctx.path("sw")
    t_first = []

    def first():
        if _chunk_exists(out)():
            t_first.append(time.perf_counter())
            return True
        return False

    r = ctx.cli(KILL_SWEEP + ["--out", out], signals=[
        (first, signal.SIGINT), (lambda: time.perf_counter() - t_first[0] > 0.1, signal.SIGINT)])
    left = tmp_files(out)
    res = expect_error(r, "interrupted", rc=130)
    return [LOST, f"temporary files left: {left}"] if left else res


TUNE_LONG = ["tune", "--controller", "pid", "--no-pid", "--horizon", "0.31", "--method",
             "nelder-mead", "--max-evals", "60", "--max-time", "0", "--eval-duration", "1.01",
             "--sensors", "ideal"]


@case("c6.04", 6, "tune", "SIGINT during tuning: message, exit 130, checkpoint kept, no "
                          "temporary file; --resume continues from it")
def _(ctx):
    out = ctx.path("out")
    # the progress bar shows "best" once an evaluation is done
    r = ctx.cli(TUNE_LONG + ["--out", out],
                signals=[(lambda: re.search(r"best \d", _read(ctx.dir / "stderr.txt"))
                          is not None, signal.SIGINT)])
    left = tmp_files(out)
    res = expect_error(r, "interrupted", "resume", rc=130)
    if left:
        return [LOST, f"temporary files left: {left}"]
    if res[0] != CLEAR:
        return res
    if not (out / "checkpoint_pid.npz").exists():
        return [LOST, "no checkpoint kept: " + res[1]]
    r2 = ctx.cli(TUNE_LONG + ["--max-evals", "6", "--resume", "--quiet", "--out", out])
    m = re.search(r"resuming from .*\((\d+) logged calls\)", r2.text)
    if not m or int(m.group(1)) == 0:
        return [LOST, f"the rerun did not resume from the evaluations done (exit {r2.rc}): "
                      f"{_last_line(r2.out)}"]
    if r2.rc != 0:
        return [TRACE, f"resumed run exit {r2.rc}: {error_message(r2)}"]
    return [HANDLED, res[1] + f" / rerun: resumed {m.group(1)} logged calls"]


@case("c6.05", 6, "tune", "SIGKILL during tuning, then --resume")
def _(ctx):
    out = ctx.path("out")
    r = ctx.cli(TUNE_LONG + ["--out", out],
                signals=[(lambda: re.search(r"best \d", _read(ctx.dir / "stderr.txt"))
                          is not None, signal.SIGKILL)])
    if r.rc != -9:
        return [NOTRUN, f"tuning ended before the kill (exit {r.rc})"]
    # a checkpoint every 5 evaluations (the default): killed before one, the rerun starts fresh
    kept = (out / "checkpoint_pid.npz").exists()
    r2 = ctx.cli(TUNE_LONG + ["--max-evals", "6", "--resume", "--quiet", "--out", out])
    left = tmp_files(out)
    if left:
        return [LOST, f"temporary files left after the rerun: {left}"]
    return expect_ok(r2, "resuming from" if kept else "starting fresh")


@case("c6.10", 6, "tune", "SIGKILL during tuning with --checkpoint-every 1: --resume continues "
                          "from the evaluations done")
def _(ctx):
    out = ctx.path("out")
    r = ctx.cli(TUNE_LONG + ["--checkpoint-every", "1", "--out", out],
                signals=[(lambda: re.search(r"best \d", _read(ctx.dir / "stderr.txt"))
                          is not None and (out / "checkpoint_pid.npz").exists(),
                          signal.SIGKILL)], timeout=600)
    if r.rc != -9:
        return [LOST if r.rc is None else NOTRUN,
                "no checkpoint appeared while tuning (killed at the timeout)" if r.rc is None
                else f"tuning ended before the kill (exit {r.rc})"]
    r2 = ctx.cli(TUNE_LONG + ["--checkpoint-every", "1", "--max-evals", "6", "--resume",
                              "--quiet", "--out", out])
    m = re.search(r"resuming from .*\((\d+) logged calls\)", r2.text)
    if not m or int(m.group(1)) == 0:
        return [LOST, f"the rerun did not resume (exit {r2.rc}): {_last_line(r2.out)}"]
    left = tmp_files(out)
    if left:
        return [LOST, f"temporary files left after the rerun: {left}"]
    res = expect_ok(r2, "resuming from")
    return [res[0], f"killed; rerun resumed {m.group(1)} logged calls"] if res[0] == HANDLED \
        else res


@case("c6.06", 6, "simulate", "SIGINT during simulate: exit 130, no traceback, no file")
def _(ctx):
    out = ctx.path("out")
    argv = ["simulate", "--controller", "pid", "--duration", "30", "--out", out]
    r = ctx.cli(argv, signals=[("compiling", signal.SIGINT)])
    left = tmp_files(out)
    res = expect_error(r, "interrupted", rc=130)
    if left:
        return [LOST, f"temporary files left: {left}"]
    if (out / "pid_trajectory.npz").exists():
        return [GARBAGE, "a trajectory file was written after the interrupt"]
    return res


@case("c6.07", 6, "info", "SIGINT during start-up (a real `python -m ups3s info`)")
def _(ctx):
    r = ctx.cli(["info"], exec_=True, signals=[(0.8, signal.SIGINT)])
    if r.rc == 0 and not tb_found(r):
        return [NOTRUN, "finished before the signal"]
    if r.rc == 0:               # the interrupt was printed as "Exception ignored" and dropped
        return [TRACE, f"exit 0 after a dropped interrupt: {tb_found(r)}"]
    return expect_error(r, "interrupted", rc=130)


@case("c6.08", 6, "analyze", "SIGINT during analyze")
def _(ctx):
    out = ctx.path("out")
    r = ctx.cli(["analyze", "--quick", "--out", out], signals=[("compiling", signal.SIGINT)])
    left = tmp_files(out)
    res = expect_error(r, "interrupted", rc=130)
    return [LOST, f"temporary files left: {left}"] if left else res


@case("c6.09", 6, "paper", "SIGINT during paper")
def _(ctx):
    out = ctx.path("out")
    r = ctx.cli(["paper", "--duration", "2", "--out", out], signals=[("compiling", signal.SIGINT)])
    left = tmp_files(out)
    res = expect_error(r, "interrupted", rc=130)
    return [LOST, f"temporary files left: {left}"] if left else res


# ---- class 7: unconverged rollouts
KP3000 = {"controller": "pid", "gains": {"kp": 3000.0, "ki": 400.0, "kd": 0.0}}


@case("c7.01", 7, "simulate", "PID kp = 3000 (unresolved at the default step): warned")
def _(ctx):
    g = ctx.write("g.json", KP3000)
    r = ctx.cli(["simulate", "--controller", "pid", "--duration", "1.05", "--gains", g,
                 "--out", ctx.path("out")])
    return expect_ok(r, "NOT RESOLVED", rc=r.rc if r.rc in (0, 1) else 0)


@case("c7.02", 7, "simulate", "PID kp = 3000 with --substeps 1: warned or DIVERGED")
def _(ctx):
    g = ctx.write("g.json", KP3000)
    r = ctx.cli(["simulate", "--controller", "pid", "--duration", "1.05", "--substeps", "1",
                 "--gains", g, "--out", ctx.path("out")])
    if "DIVERGED" in r.out:                  # one substep is too coarse: it blows up, flagged
        return expect_ok(r, "DIVERGED", rc=1)
    return expect_ok(r, "NOT RESOLVED", rc=r.rc if r.rc in (0, 1) else 0)


@case("c7.03", 7, "sweep", "sweep with kp = 3000, no refinement: unresolved samples counted")
def _(ctx):
    g = ctx.write("g.json", KP3000)
    argv = list(SWEEP)
    argv[argv.index("--duration") + 1] = "0.3"
    argv[argv.index("--t-start") + 1] = "0.1"
    r = ctx.cli(argv + ["--gains", g, "--out", ctx.path("out")])
    tb = tb_found(r)
    if tb:
        return [TRACE, tb]
    lines = [ln for ln in r.out.splitlines() if "resolved" in ln.lower()]
    if r.rc == 0 and lines:
        return [HANDLED, lines[0].strip()]
    return [GARBAGE, f"exit {r.rc}; nothing said about unresolved samples"]


@case("c7.04", 7, "api", "simulate(pid kp = 3000): UnresolvedStepWarning, traj.resolved False")
def _(ctx):
    def f():
        import ups3s_jax as ups
        from ups3s_jax.control import PIDGains
        return api_warns(lambda: _sim(duration=1.05, gains=PIDGains(3000.0, 400.0, 0.0)),
                         "may not resolve",
                         check=lambda t: None if not bool(t.resolved) else "resolved is True")
    return ctx.api(f)


@case("c7.05", 7, "simulate", "hand-set gains: the diagnostic says resolved")
def _(ctx):
    return expect_ok(ctx.cli(SIM + ["--out", ctx.path("out")]), "step: resolved")


# ---- class 8: process-wide settings
@case("c8.01", 8, "sweep", "resume with another XLA option (XLA_FLAGS): refused, naming it")
def _(ctx):
    ref = shared_sweep(ctx, "seed7")
    out = ctx.path("sw")
    shutil.copytree(ref, out)
    flags = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1"
    r = ctx.cli(SWEEP + ["--out", out], env={"XLA_FLAGS": flags})
    return expect_error(r, "different sweep", "xla")


@case("c8.02", 8, "sweep", "resume with UPS3S_XLA_DEFAULTS=0 (real process): refused")
def _(ctx):
    ref = shared_sweep(ctx, "seed7")
    out = ctx.path("sw")
    shutil.copytree(ref, out)
    r = ctx.cli(SWEEP + ["--out", out], env={"UPS3S_XLA_DEFAULTS": "0", "XLA_FLAGS": None},
                exec_=True)
    return expect_error(r, "different sweep", "xla")


@case("c8.03", 8, "simulate", "determinism: the same command twice gives identical arrays")
def _(ctx):
    import numpy as np
    a, b = ctx.path("a"), ctx.path("b")
    ra = ctx.cli(SIM + ["--seed", "5", "--out", a])
    rb = ctx.cli(SIM + ["--seed", "5", "--out", b])
    if ra.rc or rb.rc:
        return [TRACE, error_message(ra if ra.rc else rb)]
    with np.load(a / "pid_trajectory.npz") as za, np.load(b / "pid_trajectory.npz") as zb:
        same = all(np.array_equal(za[k], zb[k]) for k in za.files if k != "provenance")
    return [HANDLED, "bit-identical trajectories"] if same else [GARBAGE, "runs differ"]


@case("c8.04", 8, "sweep", "chunk size 2 vs 4: the same results")
def _(ctx):
    ref = shared_sweep(ctx, "seed7")
    argv = list(SWEEP)
    argv[argv.index("--chunk-size") + 1] = "4"
    out = ctx.path("sw")
    r = ctx.cli(argv + ["--out", out])
    if r.rc:
        return [TRACE, error_message(r)]
    a, b = sweep_metrics(out), sweep_metrics(ref)
    import numpy as np
    if same_metrics(a, b):
        return [HANDLED, "bit-identical across chunk sizes"]
    worst = max(float(np.nanmax(np.abs(a[k] - b[k]) / np.maximum(np.abs(b[k]), 1e-300)))
                for k in a if a[k].dtype.kind == "f")
    doc = (ROOT / "docs" / "sweeps.md").read_text()
    if worst < 1e-12 and "chunk" in doc:
        return [HANDLED, f"differs by {worst:.1e} relative (rounding; docs/sweeps.md)"]
    return [GARBAGE, f"results depend on the chunk size (relative {worst:.1e})"]


@case("c8.05", 8, "simulate", "JAX_ENABLE_X64=0 in the environment: still float64, same result")
def _(ctx):
    import numpy as np
    ref = good_simulate(ctx)
    out = ctx.path("out")
    r = ctx.cli(SIM + ["--out", out], env={"JAX_ENABLE_X64": "0"}, exec_=True)
    if r.rc or ref is None:
        return [TRACE, error_message(r)]
    with np.load(out / "pid_trajectory.npz") as za, np.load(ref / "pid_trajectory.npz") as zb:
        same = all(np.array_equal(za[k], zb[k]) for k in za.files if k != "provenance")
    return [HANDLED, "identical to the default run"] if same else [GARBAGE, "result changed"]


@case("c8.06", 8, "info", "UPS3S_COMPILATION_CACHE pointing at a file: runs, says so")
def _(ctx):
    f = ctx.write("cachefile", "x")
    r = ctx.cli(["info"], env={"UPS3S_COMPILATION_CACHE": str(f)})
    return expect_ok(r, "compilation cache", absent=())


@case("c8.07", 8, "info", "a read-only cache folder (XDG_CACHE_HOME): runs")
def _(ctx):
    mnt = ctx.path("ro")
    with tiny_fs(mnt, ro=True) as ok:
        if not ok:
            return [NOTRUN, "cannot mount a tmpfs (not root)"]
        r = ctx.cli(["info"], env={"XDG_CACHE_HOME": str(mnt), "UPS3S_COMPILATION_CACHE": None},
                    exec_=True)
    return expect_ok(r, "compilation cache", absent=())


@case("c8.08", 8, "info", "info reports the XLA setting and the cache")
def _(ctx):
    return expect_ok(ctx.cli(["info"]), "XLA loop setting", "compilation cache", absent=())


# ---- the command line itself
@case("c5.103", 5, "cli", "no subcommand / unknown subcommand")
def _(ctx):
    r1 = ctx.cli([])
    r2 = ctx.cli(["simulat"])
    a = expect_error(r1, "command")
    b = expect_error(r2, "simulat", "simulate")
    return a if a[0] != CLEAR else b


# --------------------------------------------------------------------------------- main


def run_cases(selected, base, shared, log, results=None, after=None):
    results = [] if results is None else results
    for cid, cls, surface, what, fn in selected:
        t0 = time.perf_counter()
        ctx = Ctx(base, cid, shared)
        try:
            outcome, detail = fn(ctx)
        except Exception:  # noqa: BLE001 - a bug of the probe, shown as such
            outcome, detail = NOTRUN, "probe error: " + traceback.format_exc()[-400:]
        wall = time.perf_counter() - t0
        if ctx.notes:
            detail += " [" + "; ".join(ctx.notes) + "]"
        results.append({"id": cid, "class": cls, "surface": surface, "case": what,
                        "outcome": outcome, "detail": " ".join(str(detail).split()),
                        "wall_s": round(wall, 1)})
        log(f"{cid:7s} {outcome:21s} {wall:6.1f} s  {what}  ->  {results[-1]['detail'][:160]}")
        if after is not None:
            after(results)
    return results


def merge(files):
    """The cases of several result files (later files replace earlier ones per case id), each
    marked with the run it comes from."""
    by_id, walls, argvs = {}, [], []
    for i, f in enumerate(files):
        data = json.loads(pathlib.Path(f).read_text())
        walls.append(data["wall_s"])
        argvs.append(f"run {i + 1}: {' '.join(data['argv']) or '(all cases)'} "
                     f"at {data.get('commit', '?')}")
        for r in data["cases"]:
            by_id[r["id"]] = {**r, "run": i + 1}
    order = {c[0]: (c[1], c[0]) for c in CASES}
    dropped = sorted(set(by_id) - set(order))      # cases since removed from the probe
    if dropped:
        argvs.append(f"left out: {dropped} (no longer cases of this probe)")
    results = sorted((r for r in by_id.values() if r["id"] in order),
                     key=lambda r: order[r["id"]])
    return results, sum(walls), argvs


def _commit():
    try:
        return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True).stdout.strip() + (
            "+changes" if subprocess.run(["git", "-C", str(ROOT), "diff", "--quiet", "HEAD",
                                          "--", "ups3s", "ups3s_jax", "tuning", "experiments"]
                                         ).returncode else "")
    except OSError:
        return "?"


def report(results, wall, out_md, out_json, argv, runs=None, commit=None):
    counts = {o: sum(r["outcome"] == o for r in results) for o in OUTCOMES}
    by_class = {c: {o: sum(r["outcome"] == o for r in results if r["class"] == c)
                    for o in OUTCOMES} for c in CLASSES}
    lines = ["# Hardening probe (issue 17)", "",
             f"`python benchmarks/hardening_probe.py {' '.join(argv)}`: {len(results)} cases, "
             f"{wall / 60:.0f} min wall{' summed over the runs' if runs else ''} (niced, on a "
             "2-core machine shared with other jobs). Outcomes are classified by the "
             "script itself (see its docstring); 'detail' is what the user sees (the message, "
             "warning or check)."]
    if runs:
        lines += ["", "Merged from these runs (a later run's result replaces an earlier one's "
                  "for the same case; column 'run'):", ""] + [f"- {r}" for r in runs]
    lines += ["", "| Outcome | Cases |", "|---|---|"]
    lines += [f"| {o} | {counts[o]} |" for o in OUTCOMES if counts[o] or o != NOTRUN]
    lines += ["", "| Class | " + " | ".join(OUTCOMES) + " |",
              "|---|" + "---|" * len(OUTCOMES)]
    for c, name in CLASSES.items():
        lines.append(f"| {c} {name} | " + " | ".join(str(by_class[c][o]) for o in OUTCOMES)
                     + " |")
    surfaces = sorted({r["surface"] for r in results})
    lines += ["", "Cases per surface: " + ", ".join(
        f"{s} {sum(r['surface'] == s for r in results)}" for s in surfaces), "",
        "| id | class | surface | case | outcome | detail |" + (" run |" if runs else ""),
        "|---|---|---|---|---|---|" + ("---|" if runs else "")]
    for r in results:
        d = r["detail"].replace("|", "\\|")
        lines.append(f"| {r['id']} | {r['class']} | {r['surface']} | {r['case']} | "
                     f"{r['outcome']} | {d[:400]} |" + (f" {r['run']} |" if runs else ""))
    out_md.write_text("\n".join(lines) + "\n")
    out_json.write_text(json.dumps({"counts": counts, "by_class": by_class, "wall_s": wall,
                                    "argv": argv, "commit": commit or _commit(), "runs": runs,
                                    "cases": results}, indent=1) + "\n")
    return counts


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-k", action="append", default=[], help="run the cases whose id starts so")
    ap.add_argument("--list", action="store_true")
    ap.add_argument("--work", default=None, help="scratch folder (default: a temporary one)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "hardening_probe"),
                    help="results file stem (.md and .json are written)")
    ap.add_argument("--merge", nargs="+", metavar="JSON",
                    help="write one report from these result files (no case is run)")
    args = ap.parse_args(argv)
    if args.merge:
        results, wall, runs = merge(args.merge)
        stem = pathlib.Path(args.out)
        counts = report(results, wall, stem.with_suffix(".md"), stem.with_suffix(".json"),
                        ["--merge", *[pathlib.Path(f).name for f in args.merge]], runs)
        print(json.dumps(counts))
        return 0
    selected = [c for c in CASES if not args.k or any(c[0].startswith(k) for k in args.k)]
    selected.sort(key=lambda c: (c[1], c[0]))
    if args.list:
        for cid, cls, surface, what, _ in selected:
            print(f"{cid:7s} {cls} {surface:9s} {what}")
        print(len(selected), "cases")
        return 0
    # Ctrl-C as in a terminal: a probe started in the background (`cmd &` in a script) has
    # SIGINT ignored, which its children would inherit, and the Ctrl-C cases would test nothing
    signal.signal(signal.SIGINT, signal.default_int_handler)
    # the parent imports everything once (no JAX backend started: forking stays safe)
    import matplotlib
    matplotlib.use("Agg")
    import numpy  # noqa: F401
    import ups3s.cli  # noqa: F401
    import ups3s_jax  # noqa: F401
    import ups3s_jax.sweeps  # noqa: F401
    import tuning.pipeline  # noqa: F401
    import experiments.paper.run  # noqa: F401
    import experiments.analysis.run  # noqa: F401
    import jax
    assert not jax._src.xla_bridge.backends_are_initialized() \
        if hasattr(jax._src.xla_bridge, "backends_are_initialized") else True
    os.environ.setdefault("UPS3S_COMPILATION_CACHE", str(pathlib.Path(tempfile.gettempdir())
                                                         / "ups3s-probe-cache"))
    work = pathlib.Path(args.work or tempfile.mkdtemp(prefix="ups3s-probe-"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    stem = pathlib.Path(args.out)
    given = sys.argv[1:] if argv is None else argv
    commit = _commit()            # the code the cases run (imported now, before any case)

    def write(results):           # after every case: an interrupted probe keeps its results
        return report(results, time.perf_counter() - t0, stem.with_suffix(".md"),
                      stem.with_suffix(".json"), given, commit=commit)

    results = run_cases(selected, work, {}, lambda s: print(s, flush=True), after=write)
    counts = write(results)
    print(json.dumps(counts))
    print(f"wrote {stem.with_suffix('.md')} and {stem.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
