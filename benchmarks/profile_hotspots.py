"""Where the batch time goes: a ``jax.profiler`` trace of the vmapped plant right-hand side, per
compiled XLA fusion (float64, one host device).

    python benchmarks/profile_hotspots.py [--batch 256] [--top 12]
                                          [--out benchmarks/results/profile_hotspots.md]

Why a separate process setting: with ups3s's default XLA option (ups3s_jax/runtime.py) a whole
while loop is compiled into one function, and the profiler sees one event per loop. This script
sets ``UPS3S_XLA_DEFAULTS=0`` before importing JAX, so XLA:CPU's thunk runtime dispatches every
fusion separately and the trace has one event per fusion and iteration. The fusions are the same
(the option changes how a loop is run, not what is fused), but dispatch adds a fixed cost per
kernel: absolute times here are higher than in benchmarks/run.py, the shares are what counts.

The vmapped ``plant_rhs_components`` (full plant, dynamic valve) on ``--batch`` states with bulk
moduli 2e8..1.4e9 Pa, iterated 200 times: time per fusion, with the expensive operations each
contains (exp, log1p, sin, cos, tanh, sqrt, divide), read from the compiled HLO, and the share of
the fusions that call a transcendental function. In a batch the kernels are compute-bound, so the
trace attributes the cost; a single rollout's kernels (and its gradient's) are a few elements
wide and dispatch dominates the thunk runtime, so they are not profiled this way (the gradient's
cost is decomposed by ``benchmarks/rhs_micro.py`` instead: the VJP of the right-hand side as a
multiple of its forward evaluation).
"""

from __future__ import annotations

import os

os.environ["UPS3S_XLA_DEFAULTS"] = "0"  # one profiler event per fusion (see the docstring)
# ... and drop the option if a parent process (e.g. one that imported ups3s_jax) put it there
os.environ["XLA_FLAGS"] = " ".join(
    f for f in os.environ.get("XLA_FLAGS", "").split()
    if "xla_cpu_small_while_loop_byte_threshold" not in f)

import argparse  # noqa: E402
import collections  # noqa: E402
import glob  # noqa: E402
import gzip  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import re  # noqa: E402
import tempfile  # noqa: E402

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

import ups3s_jax as ups  # noqa: E402
from ups3s_jax.plant import initial_state, plant_rhs_components, state_components  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
EXPENSIVE = ("exponential", "log-plus-one", "log", "sine", "cosine", "tanh", "sqrt", "divide",
             "power", "atan2")
TRANSCENDENTAL = ("exponential", "log-plus-one", "log", "sine", "cosine", "tanh", "power",
                  "atan2")


def trace_fusions(fn, *args) -> dict:
    """Run ``fn(*args)`` (already compiled) under the profiler; {event name: (total us, count)}."""
    jax.block_until_ready(fn(*args))
    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp, create_perfetto_trace=True)
        jax.block_until_ready(fn(*args))
        jax.profiler.stop_trace()
        files = sorted(glob.glob(f"{tmp}/**/*.json.gz", recursive=True))
        events = json.load(gzip.open(files[-1]))
    events = events["traceEvents"] if isinstance(events, dict) else events
    total, count = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X":
            total[e["name"]] += e.get("dur", 0.0)
            count[e["name"]] += 1
    return {k: (total[k], count[k]) for k in total}


def hlo_fusions(hlo: str) -> dict:
    """{fusion instruction name: {"ops": Counter of opcodes inside, "op_names": set}} from the
    compiled HLO text (the called computation of each fusion, and the metadata op_names)."""
    computations = {}
    for m in re.finditer(r"^(?:%)?([\w.\-]+) [^\n]*\{\n(.*?)^\}", hlo, re.M | re.S):
        computations[m.group(1)] = m.group(2)
    out = {}
    for m in re.finditer(r"^\s*(?:ROOT )?%?([\w.\-]+) = [^\n]*? fusion\([^\n]*calls=%?([\w.\-]+)"
                         r"[^\n]*", hlo, re.M):
        body = computations.get(m.group(2), "")
        ops = collections.Counter(re.findall(r"= [\w\[\]{},:.()\s]*?\s([a-z][\w-]*)\(", body))
        names = set(re.findall(r'op_name="([^"]*)"', body + m.group(0)))
        out[m.group(1)] = {"ops": ops, "op_names": names}
    return out


def _ops_text(ops) -> str:
    parts = [f"{k} {ops[k]}" for k in EXPENSIVE if ops.get(k)]
    return ", ".join(parts) if parts else "-"


def rhs_section(batch: int, top: int) -> tuple[str, dict]:
    p = ups.default_params()
    s0 = state_components(initial_state(jnp.zeros(3), p))
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + jnp.shape(x)), s0)
    moduli = jnp.linspace(2e8, 1.4e9, batch)
    valve = jnp.zeros((batch, 3)) + s0.spool_position
    iterations = 200

    @jax.jit
    def loop(states, moduli):
        def one(s, m, u):
            return plant_rhs_components(s, u, p.replace(bulk_modulus=m))

        def body(_, s):
            rates = jax.vmap(one)(s, moduli, valve)
            return jax.tree.map(lambda a, r: a + 1e-7 * r, s, rates)

        return jax.lax.fori_loop(0, iterations, body, states)

    compiled = loop.lower(states, moduli).compile()
    fusions = hlo_fusions(compiled.as_text())
    events = trace_fusions(compiled, states, moduli)
    # the kernels run once per evaluation; the runtime's own events ("$..." Python frames,
    # "ThunkExecutor..." wrappers) are not kernels
    kernels = {k: v for k, v in events.items()
               if v[1] >= iterations and not k.startswith(("$", "Thunk"))}
    total = sum(v[0] for v in kernels.values())
    if not kernels or total <= 0:
        raise SystemExit("profile_hotspots: the trace has no per-fusion events (is the whole loop "
                         f"compiled as one function? XLA_FLAGS={os.environ.get('XLA_FLAGS')!r})")
    trans = sum(v[0] for k, v in kernels.items()
                if k in fusions and any(fusions[k]["ops"].get(t) for t in TRANSCENDENTAL))
    per_sample = total / iterations / batch * 1e3
    lines = [f"## Batched plant right-hand side (B = {batch}, {iterations} evaluations, "
             f"thunk runtime)", "",
             f"{len(kernels)} kernels per evaluation, {per_sample:.0f} ns per sample and "
             f"evaluation in them; the kernels that call a transcendental function (exp, log1p, "
             f"sin, cos, tanh, pow) take **{100 * trans / total:.0f} %** of the time.", "",
             "| kernel | share | us per evaluation | expensive operations inside | "
             "operations |", "|---|---:|---:|---|---:|"]
    for name, (t, _) in sorted(kernels.items(), key=lambda kv: -kv[1][0])[:top]:
        ops = fusions.get(name, {"ops": collections.Counter()})["ops"]
        lines.append(f"| `{name}` | {100 * t / total:.1f} % | {t / iterations:.1f} | "
                     f"{_ops_text(ops)} | {sum(ops.values()) or 1} |")
    return "\n".join(lines) + "\n", {"kernels": len(kernels), "ns_per_sample": per_sample,
                                     "transcendental_share": trans / total}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--top", type=int, default=12)
    ap.add_argument("--out", default=str(HERE / "results" / "profile_hotspots.md"))
    a = ap.parse_args(argv)
    text, rhs = rhs_section(a.batch, a.top)
    parts = [f"# Profile: where the time goes (jax {jax.__version__}, {jax.devices()[0].platform}, "
             f"float64; `python benchmarks/profile_hotspots.py`)\n", text]
    summary = {"rhs": rhs}
    report = "\n".join(parts)
    pathlib.Path(a.out).write_text(report)
    print(report)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
