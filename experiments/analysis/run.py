"""The linear-analysis study of docs/analysis.md: hand-set and tuned compound impedance,
joint-only impedance and PID (``ups3s analyze`` runs it; or ``python -m experiments.analysis.run
[out_dir] [--quick] [--cases=LABEL,LABEL] [--sections=cases,along,frf,open_loop_frf] [--equilibrium=0]
[--rollouts=0]``).

The tuned gains are those of the robust-tuning comparison (benchmarks/results/
tuning_nominal_vs_robust_{compound,pid}_gains.json, docs/tuning.md): nominal-tuned and
robust-tuned (4 samples per step, mean).
"""

from __future__ import annotations

import pathlib
import sys

from ups3s_jax.analysis.report import SECTIONS, Case, run_analysis

RESULTS = pathlib.Path(__file__).resolve().parents[2] / "benchmarks" / "results"


def _tuned(name: str, which: str) -> str:
    return str(RESULTS / f"tuning_nominal_vs_robust_{name}_gains.json") + f"#{which}"


CASES = (
    Case("compound hand-set", "compound"),
    Case("compound nominal-tuned", "compound", _tuned("compound", "nominal-tuned")),
    Case("compound robust-tuned", "compound",
         _tuned("compound", "robust-tuned (4 samples/step, mean)")),
    Case("joint hand-set", "joint"),
    Case("pid hand-set", "pid"),
    Case("pid nominal-tuned", "pid", _tuned("pid", "nominal-tuned")),
    Case("pid robust-tuned", "pid", _tuned("pid", "robust-tuned (4 samples/step, mean)")),
)


def run_study(out_dir="out/analysis", quick: bool = False, progress=print, cases=None,
              sections=SECTIONS, **options) -> dict:
    """``run_analysis`` over :data:`CASES` (or the cases whose labels are in ``cases``)."""
    if cases is not None:
        unknown = [c for c in cases if c not in [k.label for k in CASES]]
        if unknown:
            raise ValueError(f"cases {unknown} are not allowed: must be among "
                             f"{[k.label for k in CASES]}")
    chosen = CASES if cases is None else tuple(c for c in CASES if c.label in cases)
    return run_analysis(out_dir, chosen, quick=quick, progress=progress, sections=sections,
                        **options)


if __name__ == "__main__":
    import jax

    jax.config.update("jax_enable_x64", True)
    from ups3s_jax.runtime import enable_compilation_cache

    enable_compilation_cache()      # as the ups3s command: a rerun loads the compiled programs
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    opts = dict(a[2:].split("=", 1) for a in sys.argv[1:] if a.startswith("--") and "=" in a)
    import time

    t0 = time.perf_counter()

    def progress(msg, done, total):
        print(f"[{done}/{total}] {time.perf_counter() - t0:6.0f} s  {msg}", flush=True)

    result = run_study(args[0] if args else "out/analysis", quick="--quick" in sys.argv,
                       progress=progress,
                       cases=opts["cases"].split(",") if "cases" in opts else None,
                       sections=tuple(opts.get("sections", ",".join(SECTIONS)).split(",")),
                       equilibrium=opts.get("equilibrium", "1") != "0",
                       rollouts=opts.get("rollouts", "1") != "0")
    print(result["summary"])
    for path in result["files"]:
        print(f"  {path}")
