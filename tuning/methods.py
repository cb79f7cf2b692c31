"""One tuning entry point, :func:`tune`, and the methods it runs.

    from tuning import make_problem, tune, LBFGS, GaussNewton, Adam, NelderMead, CMAES
    problem = make_problem("compound", horizon=2.0, sensors="ideal")
    result = tune(problem, GaussNewton(), max_time_s=60)
    result.best_gains, result.best_loss, result.history["elapsed_s"], result.compile_s

A method is a frozen, hashable configuration value (as optax's and diffrax's are): ``Adam()``,
``LBFGS()``, ``GaussNewton()``, ``NelderMead()``, ``CMAES()``, ``AugmentedLagrangian(inner)``.
Two equal configurations are the same method; there are no string switches. ``tune`` with
``method=None`` runs :data:`DEFAULT_METHOD` (the measured best, docs/tuning.md).

Every method talks to the problem through one :class:`Evaluator`, which

- compiles each program it needs ahead of time (``jit(...).lower(...).compile()``), so the
  compile time is measured apart (``TuneResult.compile_s``) and never counted in the budget;
- records, for every objective evaluation, ``elapsed_s`` (wall seconds since the start, compile
  excluded), ``loss`` (the tuning loss; NaN for a failure), ``best_loss`` (best so far, among the
  feasible evaluations when there are constraints), the augmented-Lagrangian value the method
  saw (``objective``), ``failed`` and the program (``kind``);
- stops the method (:class:`BudgetExhausted`) when ``max_time_s`` or ``max_evals`` is spent;
- counts a failed rollout (diverged, or not trusted: tuning/problem.py) as a failure: each
  method is told "worse than anything" (a line search backtracks, a simplex or an evolution
  strategy ranks it last, Adam skips the step), never given a loss value;
- checkpoints and resumes *every* method the same way: each call's inputs (a digest) and outputs
  (bytes) go into a log, written atomically to the checkpoint every ``checkpoint_every_s`` s and at
  the end. ``tune(..., checkpoint=path, resume=True)`` reruns the method from its start and
  answers each call from the log while the inputs match, then goes on computing. Every method is
  deterministic given the problem, the seed and the answers it gets, so the resumed run is
  bit-identical to an uninterrupted one (tested), scipy's and cma's included, whose internal
  state could not be saved otherwise. A checkpoint of another problem, method or seed is refused
  (ValueError naming what differs).

Keys: evaluation ``i`` of a stochastic problem (fresh plant samples or sensor noise) uses
``fold_in(PRNGKey(seed), key_index)``. Adam draws a fresh key every step (the Tuner's key
stream), CMA-ES one per generation (all candidates of a generation see the same plants: common
random numbers); L-BFGS, Gauss-Newton and Nelder-Mead keep key index 0, i.e. they minimise the
sample-average loss over one fixed batch of plant samples (sample average approximation), which
makes their objective deterministic.

Convergence (:class:`Tolerance`): relative improvement of the best loss below ``rtol`` over
``patience`` iterations, a step shorter than ``xtol`` (theta units) or a gradient norm below
``gtol`` - whichever the method can measure - or the budget.
"""

from __future__ import annotations

import abc
import dataclasses
import hashlib
import json
import math
import pathlib
import time
import zipfile
from typing import Any, Callable, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from ups3s_jax.control import strict_json
from ups3s_jax.io import atomic_savez, npz_damage

from .problem import TuningProblem

__all__ = ["Tolerance", "Method", "Adam", "LBFGS", "GaussNewton", "NelderMead", "CMAES",
           "AugmentedLagrangian", "METHODS", "DEFAULT_METHOD", "default_method",
           "BudgetExhausted", "Evaluator", "TuneResult", "tune"]

CHECKPOINT_FORMAT = "ups3s-tune-log-1"
FAILED_VALUE = 1e12        # what a gradient-free method is told about a failed rollout
# an evaluation counts as feasible when no constraint is violated by more than this, in the
# constraints' scaled units (tuning/constraints.py: 1e-3 = 0.1 % of F_max, 100 Pa, ...): an
# augmented Lagrangian approaches the boundary from outside
FEASIBILITY_TOL = 1e-3
# Gauss-Newton's Broyden updates (GaussNewton.broyden None): on from this many free parameters,
# where a forward-mode Jacobian costs ~n + 5 forward rollouts (docs/tuning.md)
BROYDEN_MIN_PARAMS = 16
BROYDEN_STEPS = 30


@dataclasses.dataclass(frozen=True)
class Tolerance:
    """When a method has converged (module docstring). rtol: relative improvement of the best
    loss over ``patience`` iterations; xtol: step norm in theta; gtol: gradient norm divided by
    max(1, |loss|)."""

    rtol: float = 1e-4
    patience: int = 5
    xtol: float = 1e-6
    gtol: float = 1e-6

    def __post_init__(self):
        for name, need in (("rtol", ">= 0"), ("xtol", ">= 0"), ("gtol", ">= 0")):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"tol.{name} = {v!r} is not allowed: must be a finite number "
                                 f"{need}")
        if not (isinstance(self.patience, int) and self.patience >= 1):
            raise ValueError(f"tol.patience = {self.patience!r} is not allowed: must be an "
                             "integer >= 1")


class BudgetExhausted(Exception):
    """Raised by the Evaluator when the time or evaluation budget is spent."""


class Converged(Exception):
    """Raised by a method's callback to stop a library optimiser that converged by our test."""


# ----------------------------------------------------------------------------------- evaluator


def _digest(kind: str, arrays) -> str:
    h = hashlib.sha1(kind.encode())
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a))
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


class Evaluator:
    """The one door between a method and the problem (module docstring).

    Args:
      problem: TuningProblem; seed: int (keys and the methods' own randomness);
      max_time_s, max_evals: budget (None: none of that kind); progress: callable
      ``progress(done, total, info)``; checkpoint: path or None; checkpoint_every_s: s;
      checkpoint_every_calls: also save after this many new calls (0: by time only);
      replay: the log of a checkpoint to answer calls from (resume); programs: a dict of
      compiled programs shared with other Evaluators of the *same* problem.
    """

    def __init__(self, problem: TuningProblem, seed: int = 0, max_time_s: float | None = None,
                 max_evals: int | None = None, progress: Callable | None = None,
                 checkpoint=None, checkpoint_every_s: float = 30.0, replay=None,
                 fingerprint: dict | None = None, programs: dict | None = None,
                 checkpoint_every_calls: int = 0):
        self.problem = problem
        self.seed = int(seed)
        self._wall0 = time.perf_counter()
        self.max_time_s = max_time_s
        self.max_evals = max_evals
        self.progress = progress
        self.checkpoint = None if checkpoint is None else pathlib.Path(checkpoint)
        self.checkpoint_every_s = checkpoint_every_s
        self.checkpoint_every_calls = int(checkpoint_every_calls or 0)
        self._saved_calls = 0
        self.fingerprint = fingerprint or {}
        dtype = problem.reference.t.dtype
        self.dtype = dtype
        self.k = problem.constraints.size
        self.lam = np.zeros(self.k, dtype)
        self.mu = np.asarray(1.0, dtype)
        self.base_key = jax.random.PRNGKey(self.seed)
        self.history = {k: [] for k in ("elapsed_s", "loss", "best_loss", "objective", "failed",
                                        "kind", "max_violation", "wall_s")}
        self.compile_s: dict[str, float] = {}
        self.n_evals = 0
        self.n_failed = 0
        self.best_loss = math.inf
        self.best_theta = None
        self.best_info: dict = {}
        self.first_theta = None
        # other points a method offers besides its result ({label: theta}; Adam on a
        # stochastic problem: its final theta and tail averages), scored by the benchmark
        self.alternatives: dict = {}
        self.sub_best = (math.inf, None)       # best objective of the current subproblem
        # compiled programs by name; a dict shared between tune() calls on the same problem
        # reuses them (the compile time is then counted by the first call only)
        self._programs: dict[str, Any] = {} if programs is None else programs
        self._trees: dict = {}
        self.last_raw = None                 # the unreduced outputs of the last computed call
        self._log: list[tuple] = []
        self._replay = list(replay or [])
        self.n_replayed = 0
        self._elapsed_base = 0.0
        self.clock = time.perf_counter
        self._t_mark = self.clock()
        self._compile_since_mark = 0.0
        self._last_ckpt = time.perf_counter()

    # -------------------------------------------------------------- time and budget

    def elapsed(self) -> float:
        if self._replay:
            return self._elapsed_base
        return (self._elapsed_base + self.clock() - self._t_mark
                - self._compile_since_mark)

    def fraction_spent(self, default_evals: int | None = None) -> float:
        """Fraction of the budget spent (the larger of time and evaluations)."""
        f = 0.0
        if self.max_time_s:
            f = max(f, self.elapsed() / self.max_time_s)
        evals = self.max_evals or default_evals
        if evals:
            f = max(f, self.n_evals / evals)
        return min(f, 1.0)

    def _check_budget(self, n: int):
        if self.max_time_s is not None and self.elapsed() >= self.max_time_s:
            raise BudgetExhausted("time")
        if self.max_evals is not None and self.n_evals + n > self.max_evals:
            raise BudgetExhausted("evaluations")

    def key(self, index: int):
        return jax.random.fold_in(self.base_key, int(index))

    # -------------------------------------------------------------- programs

    def program(self, name: str, fn, *example):
        """AOT-compile ``fn`` for the example arguments once; the compile time is recorded."""
        if name not in self._programs:
            t0, c0 = time.perf_counter(), self.clock()
            lowered = jax.jit(fn).lower(*example)
            compiled = lowered.compile()
            dt = time.perf_counter() - t0
            self._compile_since_mark += self.clock() - c0
            self.compile_s[name] = self.compile_s.get(name, 0.0) + dt
            self._programs[name] = (compiled, lowered.out_tree, dt, lowered.out_info)
        return self._programs[name][:2]

    def _reduced_tree(self, kind, fn, inputs, reduce):
        """The pytree structure of ``reduce``'s result for program ``kind`` (from the
        program's output shapes: no computation)."""
        key = ("reduced-tree", kind, reduce.__qualname__)
        if key not in self._trees:
            shapes = self._programs[kind][3]
            example = jax.tree.map(lambda a: np.zeros(a.shape, a.dtype), shapes)
            self._trees[key] = jax.tree.structure(reduce(example, structure_only=True))
        return self._trees[key]

    def raw(self, kind: str, fn, inputs: tuple):
        """Program ``kind``'s outputs (numpy leaves), computed, not logged, not counted and
        with its time left out of ``elapsed`` (like a compile): a method that resumes from a
        checkpoint rebuilds a large output that the log keeps only in reduced form (the
        programs are deterministic, so the rebuilt output is bit-identical)."""
        compiled, _ = self.program(kind, fn, *inputs)
        t0, c0 = time.perf_counter(), self.clock()
        out = jax.tree.map(np.asarray, jax.device_get(compiled(*inputs)))
        self._compile_since_mark += self.clock() - c0
        self.compile_s["rebuild on resume"] = (self.compile_s.get("rebuild on resume", 0.0)
                                               + time.perf_counter() - t0)
        return out

    def _theta(self, theta):
        return np.asarray(theta, self.dtype)

    def _lm(self):
        return np.asarray(self.lam, self.dtype), np.asarray(self.mu, self.dtype)

    # -------------------------------------------------------------- the one call

    def call(self, kind: str, fn, inputs: tuple, n_evals: int, rows: Callable,
             reduce: Callable | None = None, digest_extra=()):
        """Run program ``kind`` (compiled from ``fn`` on ``inputs``) or answer it from the
        replay log; record the evaluations ``rows(outputs)`` gives: a list of (theta, LossTerms,
        objective, g, g_true) tuples. Returns the outputs pytree (numpy leaves).

        reduce: a function of the program's outputs (numpy leaves) giving what is logged and
        returned instead (a large output, such as a Jacobian, reduced to what the method needs;
        it runs only when the call is computed, never on replay, and the structure of what it
        returns must not depend on the values); digest_extra: arrays that the answer also
        depends on (the reduction's data), digested with the inputs."""
        leaves_in = jax.tree.leaves(inputs) + [np.asarray(a) for a in digest_extra]
        digest = _digest(kind, leaves_in)
        compiled, out_tree = self.program(kind, fn, *inputs)
        if reduce is not None:
            out_tree = self._reduced_tree(kind, fn, inputs, reduce)
        outputs = None
        if self._replay:
            entry = self._replay[0]
            if entry[0] == kind and entry[1] == digest:
                self._replay.pop(0)
                outputs = jax.tree.unflatten(out_tree, [np.array(x) for x in entry[4]])
                self._elapsed_base = entry[2]
                self.n_replayed += 1
                if not self._replay:
                    self._t_mark = self.clock()
                    self._compile_since_mark = 0.0
            else:   # the run left the log (should not happen): compute from here on
                self._replay = []
                self._t_mark = self.clock()
                self._compile_since_mark = 0.0
        if outputs is None:
            self._check_budget(n_evals)
            outputs = jax.device_get(compiled(*inputs))
            outputs = jax.tree.map(np.asarray, outputs)
            if reduce is not None:
                outputs = jax.tree.map(np.asarray, reduce(outputs))
            elapsed = self.elapsed()
            self._log.append((kind, digest, elapsed, n_evals, jax.tree.leaves(outputs)))
        else:
            elapsed = self._elapsed_base
            self._log.append((kind, digest, elapsed, n_evals, jax.tree.leaves(outputs)))
        for row in rows(outputs):
            self._record(kind, elapsed, *row)
        if self.progress is not None:
            self._report()
        if (self.checkpoint is not None and not self._replay
                and (time.perf_counter() - self._last_ckpt >= self.checkpoint_every_s
                     or (self.checkpoint_every_calls and len(self._log) - self._saved_calls
                         >= self.checkpoint_every_calls))):
            self.save()
        return outputs

    def _violation(self, g_true) -> float:
        """Largest violation of the constraints by their true values, in their scaled units
        (0: feasible)."""
        from .constraints import scaled_excess

        c = self.problem.constraints
        worst = 0.0
        for i, name in enumerate(c.active):
            worst = max(worst, scaled_excess(name, float(g_true[i]), float(getattr(c, name))))
        return worst

    def _record(self, kind, elapsed, theta, terms, objective, g, g_true, bad_grad=False):
        loss = float(terms.loss)
        objective = float(objective)
        failed = (bool(terms.diverged) or bool(terms.unresolved) or not math.isfinite(loss)
                  or not math.isfinite(objective) or bool(bad_grad))
        viol = self._violation(g_true) if self.k else 0.0
        self.n_evals += 1
        self.n_failed += int(failed)
        if self.n_evals == 1:
            self.first_theta = np.array(theta, float)
        if not failed and viol <= FEASIBILITY_TOL and loss < self.best_loss:
            self.best_loss = loss
            self.best_theta = np.array(theta, float)
            self.best_info = {"terms": terms, "g": np.asarray(g), "g_true": np.asarray(g_true)}
        if not failed and objective < self.sub_best[0]:
            self.sub_best = (objective, np.array(theta, float))
        h = self.history
        h["elapsed_s"].append(elapsed)
        h["loss"].append(loss if not failed else math.nan)
        h["best_loss"].append(self.best_loss)
        h["objective"].append(objective if not failed else math.nan)
        h["failed"].append(failed)
        h["kind"].append(kind)
        h["max_violation"].append(viol)
        h["wall_s"].append(time.perf_counter() - self._wall0)

    def _report(self):
        if self.max_time_s:
            done, total = self.elapsed(), self.max_time_s
        elif self.max_evals:
            done, total = self.n_evals, self.max_evals
        else:
            done, total = self.n_evals, max(self.n_evals, 1)
        self.progress(min(done, total) if total else done, total,
                      {"loss": self.history["loss"][-1], "best_loss": self.best_loss,
                       "skipped": self.n_failed, "elapsed": self.elapsed(),
                       "evals": self.n_evals})

    # -------------------------------------------------------------- objective programs

    def _rows_single(self, theta):
        def rows(out):
            val, (terms, g, g_true) = out[0], out[-1]
            # a gradient / Jacobian that is not finite makes the evaluation a failure too
            bad = any(not np.all(np.isfinite(x)) for x in jax.tree.leaves(out[1:-1]))
            return [(theta, terms, val, g, g_true, bad)]
        return rows

    def f(self, theta, key_index: int = 0) -> float:
        """The objective (augmented Lagrangian; the loss without constraints) at theta."""
        th = self._theta(theta)
        lam, mu = self._lm()
        out = self.call("f", self.problem.al_objective, (th, self.key(key_index), lam, mu), 1,
                        self._rows_single(th))
        return float(out[0])

    def fg(self, theta, key_index: int = 0):
        """(objective, gradient (n,)) at theta. With forward-mode gradients and a residual
        form (risk "mean") the gradient is 2 J^T r from the Gauss-Newton program, so L-BFGS,
        Gauss-Newton and the report share one compiled program (same derivative: L = sum r^2 -
        const)."""
        if (getattr(self.problem, "effective_grad_mode", "reverse") == "forward"
                and getattr(self.problem, "risk", "mean") == "mean"):
            val, _, b = self.gn(theta, key_index)
            return val, 2.0 * b
        th = self._theta(theta)
        lam, mu = self._lm()
        out = self.call("fg", self.problem.al_value_and_grad,
                        (th, self.key(key_index), lam, mu), 1, self._rows_single(th))
        return float(out[0]), np.asarray(out[1], float)

    def gn_inputs(self, theta, key_index: int = 0):
        th = self._theta(theta)
        lam, mu = self._lm()
        return th, self.key(key_index), lam, mu

    def gn(self, theta, key_index: int = 0):
        """(objective, J^T J (n, n), J^T r (n,)) at theta (residual form), from the Jacobian
        program (``TuningProblem.residual_jacobian``); the log keeps the reduced pieces, and
        ``last_raw`` the Jacobian and residuals (J (m, n), r (m,)) when the call was computed
        (None when it was answered from a checkpoint)."""
        inputs = self.gn_inputs(theta, key_index)
        holder = {}

        def reduce(out, structure_only=False):
            val, jac, r, aux = out
            if not structure_only:
                holder["raw"] = (jac, r)
            return val, jac.T @ jac, jac.T @ r, aux

        out = self.call("gn", self.problem.residual_jacobian, inputs, 1,
                        self._rows_single(inputs[0]), reduce=reduce)
        self.last_raw = holder.get("raw")
        return float(out[0]), np.asarray(out[1], float), np.asarray(out[2], float)

    def residuals(self, theta, key_index: int, reduce, digest_extra=()):
        """Objective and ``reduce(r)`` of the residual vector r (M + k,) at theta (one
        forward rollout, program "r"): the log keeps only the reduction (e.g. the inner
        products a Broyden update needs). ``reduce(r, structure_only)`` -> tuple of arrays.
        Returns (objective, reduction)."""
        th = self._theta(theta)
        lam, mu = self._lm()
        const = float(np.sum(np.asarray(lam, float) ** 2) / (2.0 * float(mu)))
        fn = self.problem.al_residuals

        def red(out, structure_only=False):
            r, aux = out
            return float(np.sum(np.asarray(r, float) ** 2)) - const, \
                reduce(r, structure_only), aux

        # the logged structure is cached by the reduction's name: one per caller's reduction
        red.__qualname__ = f"{red.__qualname__}/{reduce.__qualname__}"

        out = self.call("r", fn, (th, self.key(key_index), lam, mu), 1,
                        self._rows_single(th), reduce=red, digest_extra=digest_extra)
        return float(out[0]), tuple(np.asarray(a, float) for a in out[1])

    def f_batch(self, thetas, key_index: int = 0) -> np.ndarray:
        """Objective of P thetas (P, n) at once (vmapped; P evaluations)."""
        th = np.asarray(thetas, self.dtype)
        lam, mu = self._lm()
        fn = jax.vmap(self.problem.al_objective, in_axes=(0, None, None, None))

        def rows(out):
            val, (terms, g, g_true) = out
            return [(th[i], jax.tree.map(lambda a: a[i], terms), val[i], g[i], g_true[i])
                    for i in range(th.shape[0])]

        out = self.call(f"f_batch{th.shape[0]}", fn, (th, self.key(key_index), lam, mu),
                        th.shape[0], rows)
        return np.asarray(out[0], float)

    def evaluate_terms(self, theta, key_index: int = 0):
        """(LossTerms, g, g_true) at theta through the "f" program, not counted and not
        recorded (the augmented Lagrangian's multiplier update)."""
        th = self._theta(theta)
        lam, mu = self._lm()
        inputs = (th, self.key(key_index), lam, mu)
        compiled, _ = self.program("f", self.problem.al_objective, *inputs)
        _, aux = jax.tree.map(np.asarray, jax.device_get(compiled(*inputs)))
        return aux

    # -------------------------------------------------------------- checkpoints

    def save(self):
        """Write the log to the checkpoint (atomic: temporary file, then rename)."""
        if self.checkpoint is None:
            return None
        path = self.checkpoint
        path.parent.mkdir(parents=True, exist_ok=True)
        entries, blobs = [], []
        for kind, digest, elapsed, n, leaves in self._log:
            shapes = [[list(np.shape(x)), str(np.asarray(x).dtype)] for x in leaves]
            entries.append([kind, digest, elapsed, n, shapes])
            blobs.append(b"".join(np.ascontiguousarray(np.asarray(x)).tobytes()
                                  for x in leaves))
        sizes = [len(b) for b in blobs]
        meta = {"format": CHECKPOINT_FORMAT, "fingerprint": self.fingerprint,
                "entries": entries, "sizes": sizes}
        data = np.frombuffer(b"".join(blobs), np.uint8) if blobs else np.zeros(0, np.uint8)
        # atomic, and no temporary file left by a failed write or a second Ctrl-C
        atomic_savez(path, {"meta": np.asarray(strict_json(meta)), "data": data})
        self._last_ckpt = time.perf_counter()
        self._saved_calls = len(self._log)
        return path


def load_log(path, fingerprint: dict) -> list:
    """The log of a checkpoint (for :class:`Evaluator`'s replay); ValueError naming the file and
    what differs when it belongs to another run or cannot be read."""
    path = pathlib.Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            data = z["data"].tobytes()
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        raise ValueError(f"checkpoint {path}: damaged or not a tuning checkpoint "
                         f"({npz_damage(err)}); delete it to start fresh") from None
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint {path}: unknown format {meta.get('format')!r}")
    mine = json.loads(strict_json(fingerprint))
    theirs = meta.get("fingerprint", {})
    diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
    if diff:
        detail = []
        for k in diff:
            if isinstance(mine.get(k), dict) and isinstance(theirs.get(k), dict):
                sub = sorted(j for j in set(mine[k]) | set(theirs[k])
                             if mine[k].get(j) != theirs[k].get(j))
                detail.append(f"{k} ({', '.join(sub)})")
            else:
                detail.append(f"{k} (checkpoint {theirs.get(k)!r}, this run {mine.get(k)!r})")
        raise ValueError(f"checkpoint {path} belongs to another tuning run: it differs in "
                         f"{'; '.join(detail)}")
    log, pos = [], 0
    for (kind, digest, elapsed, n, shapes), size in zip(meta["entries"], meta["sizes"]):
        blob = data[pos:pos + size]
        pos += size
        leaves, off = [], 0
        for shape, dtype in shapes:
            dt = np.dtype(dtype)
            count = int(np.prod(shape)) if shape else 1
            nbytes = count * dt.itemsize
            leaves.append(np.frombuffer(blob[off:off + nbytes], dt).reshape(shape))
            off += nbytes
        log.append((kind, digest, elapsed, n, leaves))
    return log


# ----------------------------------------------------------------------------------- methods


class Method(abc.ABC):
    """A tuning method: a frozen dataclass (hash and equality by its configuration) with
    ``run(ev, theta0, tol) -> (theta or None, stop_reason)``; None: the evaluator's best."""

    name: ClassVar[str] = ""
    gradient: ClassVar[bool] = False
    stochastic: ClassVar[bool] = False       # uses the seed beyond the problem's keys

    @abc.abstractmethod
    def run(self, ev: Evaluator, theta0: np.ndarray, tol: Tolerance):
        ...


class _Stall:
    """Relative improvement of a best value over a window of iterations."""

    def __init__(self, tol: Tolerance):
        self.tol = tol
        self.values: list[float] = []

    def __call__(self, best: float) -> bool:
        self.values.append(best)
        p = self.tol.patience
        if len(self.values) <= p or not math.isfinite(best):
            return False
        old = self.values[-1 - p]
        if not math.isfinite(old):
            return False
        return (old - best) <= self.tol.rtol * max(abs(old), 1e-12)


@dataclasses.dataclass(frozen=True)
class Adam(Method):
    """The Tuner's Adam (tuning/optimize.py): global-norm clipping, Adam with warm-up and a cosine
    decay over the *budget* (fraction of max_time_s or max_evals spent; ``steps`` when neither is
    given), multi-start (``n_starts`` vmapped, ``start_sigma`` spread, start 0 the hand-set
    gains), skip / backtrack of failed steps. Stochastic problems: a fresh key every step and the
    final theta (Tuner's ``select="final"``), or with ``average`` = f > 0 the mean of the
    resolved iterates of the last fraction f of the budget (Polyak-Ruppert tail averaging:
    each iterate moves by ~lr around the optimum of the expected loss, their mean sits closer
    to it).

    on_failure (stochastic problems; a failed step is a batch with an unresolved or diverged
    sample, which gives no loss and no gradient): "skip" keeps theta and draws a fresh batch
    there (the Tuner's "skip"); "retreat" rejects the point as a trust region rejects a step:
    theta goes back to the last point whose batch resolved (after consecutive failures, one
    resolved point further back along the path each time, the point that failed twice being
    dropped) and the step-size multiplier is halved (``retreat_shrink``), recovering by a
    factor 1 / shrink every ``recover_steps`` resolved steps (up to 1). The failed rollouts
    never become loss values and are never dropped from a batch: a point where a batch fails
    is only a point the run does not stay at.

    refine_substeps (stochastic problems; 0: off): a failed batch is computed again, same
    plants and noise (the same key), with this many RK4 substeps per tick, and the step is taken
    from that batch when all its rollouts are resolved (trusted at their own, finer step: the
    held-out scoring's refinement, tuning/report.py); if it fails too, ``on_failure`` applies.
    Both evaluations count. Why: skipping a failed batch keeps only the batches whose plants all
    resolved, so in a region where the hard (soft-oil) plants stop resolving at the default step
    the gradient comes from the easy plants alone - the batch-level form of dropping a failed
    sample from the mean, which steers away from the plants that set a 95th percentile."""

    learning_rate: float = 0.1
    warmup_steps: int = 3
    final_fraction: float = 0.1
    clip_norm: float = 1.0
    b1: float = 0.9
    b2: float = 0.999
    n_starts: int = 1
    start_sigma: float = 0.3
    steps: int = 100
    average: float = 0.0
    on_failure: str = "skip"
    retreat_shrink: float = 0.5
    recover_steps: int = 4
    refine_substeps: int = 0
    name: ClassVar[str] = "adam"
    gradient: ClassVar[bool] = True

    def __post_init__(self):
        if not (isinstance(self.average, (int, float)) and 0.0 <= self.average <= 1.0):
            raise ValueError(f"Adam.average = {self.average!r} is not allowed: must be a "
                             "fraction of the budget in [0, 1] (0: the final theta)")
        if self.on_failure not in ("skip", "retreat"):
            raise ValueError(f"Adam.on_failure = {self.on_failure!r} is not allowed: must be "
                             "'skip' or 'retreat'")
        if not (isinstance(self.retreat_shrink, (int, float))
                and 0.0 < self.retreat_shrink <= 1.0):
            raise ValueError(f"Adam.retreat_shrink = {self.retreat_shrink!r} is not allowed: "
                             "must be in (0, 1]")
        if not (isinstance(self.refine_substeps, int) and self.refine_substeps >= 0):
            raise ValueError(f"Adam.refine_substeps = {self.refine_substeps!r} is not allowed: "
                             "must be an integer >= 0 (0: off)")
        if not (isinstance(self.recover_steps, int) and self.recover_steps >= 1):
            raise ValueError(f"Adam.recover_steps = {self.recover_steps!r} is not allowed: "
                             "must be an integer >= 1")

    def _step_key(self) -> int:
        """What the compiled step depends on (the learning rate is injected per step; the
        averaging and the failure rule run on the host): one program for every Adam that
        differs only in those."""
        return hash((self.clip_norm, self.b1, self.b2, self.n_starts, self.start_sigma))

    def run(self, ev: Evaluator, theta0, tol: Tolerance):
        import optax

        from .optimize import Tuner

        opt = optax.chain(optax.clip_by_global_norm(self.clip_norm),
                          optax.inject_hyperparams(optax.adam)(learning_rate=self.learning_rate,
                                                               b1=self.b1, b2=self.b2))
        problem = ev.problem
        tuner = Tuner(problem, max(self.steps, 1), opt, n_starts=self.n_starts,
                      start_sigma=self.start_sigma, seed=ev.seed)
        state = tuner.init_state()
        stochastic = _is_stochastic(problem)
        fine = None
        if (stochastic and self.refine_substeps
                and self.refine_substeps > problem.config.substeps):
            fine = Tuner(problem.with_config(problem.config._replace(
                substeps=self.refine_substeps)), max(self.steps, 1), opt,
                n_starts=self.n_starts, start_sigma=self.start_sigma, seed=ev.seed)
        # Adam's best loss moves in bursts (its steps are ~lr per coordinate whatever the
        # gradient's size): it is judged over 4x the patience, and only after the warm-up
        stall = _Stall(dataclasses.replace(tol, patience=4 * tol.patience))
        losses = []
        m = tuner.n_starts

        def rows(out):
            _, info = out
            return [(info.theta[i], jax.tree.map(lambda a: a[i], info.terms), info.loss[i],
                     info.g[i], info.g_true[i], not bool(info.finite[i])) for i in range(m)]

        step = 0
        reason = "budget"
        budgeted = ev.max_time_s is not None or ev.max_evals is not None
        iterates = [[] for _ in range(m)]       # (fraction spent, theta) of resolved points
        paths = [[] for _ in range(m)]          # the resolved points a retreat goes back along
        good = np.zeros(m, int)                 # resolved steps since the last halving
        try:
            while True:
                if not budgeted and step >= self.steps:
                    reason = f"steps ({self.steps})"
                    break
                frac = ev.fraction_spent(None if budgeted else self.steps * m)
                lr = _warmup_cosine(step, frac, self.learning_rate, self.warmup_steps,
                                    self.final_fraction)
                state = state._replace(opt_state=_set_lr(state.opt_state, lr, m, ev.dtype))
                lam, mu = ev._lm()
                prev = state
                state, info = ev.call(f"adam-{m}-{self._step_key() % 10**8}", tuner._step,
                                      (state, lam, mu), m, rows)
                state = jax.tree.map(jnp.asarray, state)
                if fine is not None and not np.all(np.asarray(info.finite)):
                    state, info = self._refined(ev, fine, prev, state, info, lam, mu, rows)
                losses.append(np.asarray(info.loss))
                step += 1
                if stochastic:
                    fin = np.asarray(info.finite, bool)
                    th_eval = np.asarray(info.theta, float)
                    for i in range(m):
                        if fin[i]:
                            iterates[i].append((frac, th_eval[i]))
                    if self.on_failure == "retreat":
                        state = self._retreat(state, fin, th_eval, paths, good)
                # a failed step (no finite loss / gradient: its grad_norm is not a measurement)
                # never counts as converged (measured: on the robust problem a first batch that
                # failed stopped Adam after 1 evaluation, "converged (gradient norm)")
                if np.all(np.asarray(info.finite)) and np.all(
                        np.asarray(info.grad_norm) <= tol.gtol
                        * np.maximum(1.0, np.abs(np.nan_to_num(info.loss, nan=1.0)))):
                    reason = "converged (gradient norm)"
                    break
                if (not stochastic and step > self.warmup_steps
                        and stall(float(np.min(np.asarray(state.best_loss))))):
                    reason = f"converged (relative improvement < {tol.rtol:g} over " \
                             f"{4 * tol.patience} steps)"
                    break
        except BudgetExhausted as e:
            reason = f"budget ({e})"
        if stochastic and losses:
            res = tuner._result(state, {"loss": losses}, 0.0)
            final = np.asarray(res.best_theta, float)
            alts = {"final": final}
            for f in sorted({0.25, 0.5, float(self.average)} - {0.0}):
                avg = _tail_average(iterates[res.best_start], f)
                if avg is not None:
                    alts[f"tail-average {f:g}"] = avg
            ev.alternatives = alts
            if self.average > 0:
                return alts.get(f"tail-average {float(self.average):g}", final), reason
            return final, reason
        return None, reason

    def _refined(self, ev, fine, prev, state, info, lam, mu, rows):
        """The step from ``prev`` again with the finer-step Tuner ``fine`` (same key: same
        plants); for each start whose coarse batch failed, its state and info from there."""
        m = np.asarray(info.finite).shape[0]
        state_f, info_f = ev.call(f"adam-fine{self.refine_substeps}-{m}-"
                                  f"{self._step_key() % 10**8}", fine._step, (prev, lam, mu),
                                  m, rows)
        take = ~np.asarray(info.finite, bool)

        def pick(a, b):
            a, b = np.asarray(a), np.asarray(b)
            if a.ndim and a.shape[0] == m:
                return np.where(take.reshape((m,) + (1,) * (a.ndim - 1)), b, a)
            return b                    # step count and key: the same from the same state
        state = jax.tree.map(lambda a, b: jnp.asarray(pick(a, b)), state, state_f)
        info = jax.tree.map(pick, info, info_f)
        return state, info

    def _retreat(self, state, fin, th_eval, paths, good):
        """The "retreat" rule (class docstring) after one step, per start."""
        theta = np.array(state.theta)
        scale = np.array(state.lr_scale)
        for i in range(theta.shape[0]):
            path = paths[i]
            if fin[i]:
                if not path or not np.array_equal(path[-1], th_eval[i]):
                    path.append(th_eval[i])
                good[i] += 1
                if good[i] >= self.recover_steps:
                    scale[i] = min(1.0, scale[i] / self.retreat_shrink)
                    good[i] = 0
            else:
                while len(path) > 1 and np.array_equal(path[-1], th_eval[i]):
                    path.pop()          # a resolved point that failed on a later batch
                if path:
                    theta[i] = path[-1]
                scale[i] *= self.retreat_shrink
                good[i] = 0
        return state._replace(theta=jnp.asarray(theta, state.theta.dtype),
                              lr_scale=jnp.asarray(scale, state.lr_scale.dtype))


def _tail_average(iterates, fraction: float):
    """Mean theta of the (fraction spent, theta) iterates of the last ``fraction`` of the
    budget (None if there are none)."""
    # fractions of the budget; a run that stopped early averages the tail of what it spent
    cut = (1.0 - fraction) * min(1.0, iterates[-1][0]) if iterates else 0.0
    tail = [th for f, th in iterates if f >= cut]
    return np.mean(tail, axis=0) if tail else None


def _warmup_cosine(step, frac, peak, warmup, final_fraction):
    if step < warmup:
        return peak * (0.1 + 0.9 * step / max(warmup, 1))
    return peak * (final_fraction + (1 - final_fraction) * 0.5 * (1 + math.cos(math.pi * frac)))


def _set_lr(opt_state, lr, m, dtype):
    def fix(s):
        if hasattr(s, "hyperparams") and "learning_rate" in s.hyperparams:
            hp = dict(s.hyperparams)
            old = hp["learning_rate"]
            hp["learning_rate"] = jnp.full(jnp.shape(old), lr, jnp.asarray(old).dtype)
            return s._replace(hyperparams=hp)
        return s
    return jax.tree.map(fix, opt_state, is_leaf=lambda s: hasattr(s, "hyperparams"))


def _is_stochastic(problem) -> bool:
    """Fresh plant samples per evaluation (sensor noise alone is treated as deterministic: its
    effect on the loss is small, and the nominal Tuner keeps the best point for it too)."""
    return problem.n_plant_samples > 0


@dataclasses.dataclass(frozen=True)
class LBFGS(Method):
    """scipy's L-BFGS-B fed the exact value and gradient (``memory`` correction pairs, its
    More-Thuente line search), key index 0. A failed rollout is returned as a huge value with a
    zero gradient, so the line search backtracks. When scipy stops abnormally (a line search
    that failed near a failure region) with budget left, it restarts from the best point, at most
    ``max_restarts`` times."""

    memory: int = 10
    max_restarts: int = 50
    name: ClassVar[str] = "lbfgs"
    gradient: ClassVar[bool] = True

    def run(self, ev: Evaluator, theta0, tol: Tolerance):
        from scipy.optimize import minimize

        def fun(x):
            val, g = ev.fg(x)
            if not (math.isfinite(val) and np.all(np.isfinite(g))):
                return FAILED_VALUE, np.zeros_like(x)
            return val, g

        x = np.asarray(theta0, float)
        reason = "budget"
        prev_best = math.inf
        try:
            for restart in range(self.max_restarts + 1):
                res = minimize(fun, x, jac=True, method="L-BFGS-B",
                               options={"maxcor": self.memory, "ftol": tol.rtol * 1e-2,
                                        "gtol": tol.gtol, "maxiter": 100000,
                                        "maxfun": 100000})
                best_val, best = ev.sub_best
                # scipy's FACTR test looks at one iteration's relative reduction: a short
                # line-search step on a curved valley stops it while the loss still falls
                # (measured: 3.76 on the 7-gain problem where Gauss-Newton reaches 3.00). A
                # restart from the best point (a fresh curvature memory) continues; the run
                # has converged when a whole restart improved the best by less than rtol.
                if res.success and "FACTR" not in str(res.message):
                    reason = f"converged (scipy: {res.message})"
                    break
                if (prev_best - best_val) <= tol.rtol * max(abs(best_val), 1e-12):
                    reason = (f"converged (scipy: {res.message}; a restart improved by < "
                              f"{tol.rtol:g})")
                    break
                prev_best = best_val
                x = np.asarray(best if best is not None else res.x, float)
                reason = f"stopped (scipy: {res.message}; {restart} restarts)"
        except BudgetExhausted as e:
            reason = f"budget ({e})"
        return None, reason


@dataclasses.dataclass(frozen=True)
class GaussNewton(Method):
    """Levenberg-Marquardt on the loss's residual vector (tuning/loss.py
    ``trajectory_residuals``; the loss is their sum of squares). Per accepted step one Jacobian
    by forward mode (``jax.jacfwd``: one tangent per free parameter, batched; the log keeps
    only J^T J and J^T r), then trial steps (forward evaluations) solving
    (J^T J + lambda diag(J^T J)) d = -J^T r. A trial that lowers the loss is accepted and lambda
    shrinks by the gain ratio (Nielsen's rule, at most x ``down``); a worse or failed one is
    rejected and lambda grows x ``up``. Key index 0 (on a stochastic problem: one fixed batch of
    plant samples, a sample-average approximation).

    ``resample`` (stochastic problems): a fresh batch of plant samples (key index) for every
    Jacobian, the trial steps compared on that same batch (common random numbers), so that the
    iterates see many plants instead of fitting one batch; the result is then the final point
    (the best value of changing batches would pick the luckiest batch), the convergence tests
    are off and only the budget stops it.

    ``trials`` > 1: per Jacobian, the steps for ``trials`` damping values (lambda x 10^k,
    k = -1, 0, 1, ...) are evaluated as one vmapped batch and the best is taken (when a Jacobian
    costs many forward rollouts - 65 tangents - a batch of trial rollouts is cheap beside it and
    saves the Jacobians that rejected steps would cost).

    ``broyden`` (steps per full Jacobian; None: ``BROYDEN_STEPS`` = 30 from
    ``BROYDEN_MIN_PARAMS`` = 16 free parameters on, 0 below): between full Jacobians the
    Jacobian is carried by Broyden's rank-1 secant update J <- J + (r(x + h) - r(x) - J h) h^T /
    h^T h from each trial step h (the secant Levenberg-Marquardt of Madsen, Nielsen & Tingleff,
    "Methods for non-linear least squares problems", 2004, section 3.4), so that a step costs one
    forward rollout instead of a Jacobian (~n + 5 rollouts: 70 for 65 parameters). A full
    Jacobian is taken after ``broyden`` accepted steps, or at once when a step of the updated
    model is rejected or gains less than ``refresh_below`` of what the model predicted: the
    model, not the damping, failed, so the damping is kept (measured on the 65-parameter
    problem: letting such steps raise the damping by Nielsen's rule drove it from ~20 to 400
    within 10 steps of small gains). A fresh Jacobian's steps adapt the damping as without
    updates. The log keeps only inner products (:class:`_Secant`), so checkpoints stay small
    and a resumed run stays bit-identical. Not with ``resample`` or ``trials`` > 1.

    ``aggregate`` in (0, 1) (stochastic problems, with ``resample``): sample averaging across
    iterations. Every Jacobian, on its own fresh batch k at its own point x_k, is kept as a
    linear model of that batch's residuals (as the reduced pieces A_k = J_k^T J_k,
    b_k = J_k^T r_k, x_k: nothing large is stored), and the step at x minimises the weighted
    sum of all kept models, each recentred at x (A = sum w_k A_k, b = sum w_k (b_k +
    A_k (x - x_k)), w_k = aggregate^(age)), i.e. a sample average over the ~1 / (1 - aggregate)
    latest batches instead of one. The trial x + d is judged on a batch that took no part in
    proposing it: batch j is drawn fresh, the current point's and the trial's losses on it (two
    forward batches); the trial is accepted when it is lower there (common random numbers; an
    unbiased comparison, where judging on the batch that proposed the step rewards fitting that
    batch), and the accepted point's Jacobian on batch j becomes the newest model. Trust rule
    (tuning/problem.py): a trial on which any sample of its batch is unresolved or diverged is
    rejected (damping up), so no step is ever taken because a sample stopped counting; a
    trial resolved on a batch on which the *current* point fails is accepted (the move is to
    where every sample is resolved; skipping such batches would let the iterate settle where
    hard samples fail, the very artefact the rule is for). Result: the mean of the points accepted in
    the second half of the budget (Polyak averaging: a noisy acceptance test makes the accepted
    points wander about the optimum), or the final accepted point when there are none.
    ``max_step`` (theta units, None: none) scales a longer step down to that largest
    coordinate, and sigmoid-bounded entries stay within |theta| <= ``SIGMOID_THETA_MAX``
    (Marquardt's diag(J^T J) scaling gives a flat coordinate a huge step, which saturates the
    sigmoid where its gradient vanishes). Measured on the robust benchmark problem:
    docs/tuning.md."""

    damping: float = 1e-3
    up: float = 4.0
    down: float = 1 / 3
    max_damping: float = 1e10
    resample: bool = False
    trials: int = 1
    broyden: int | None = None
    refresh_below: float = 0.25
    aggregate: float = 0.0
    max_step: float | None = None
    name: ClassVar[str] = "gauss-newton"
    gradient: ClassVar[bool] = True

    def __post_init__(self):
        if not (isinstance(self.aggregate, (int, float)) and not isinstance(self.aggregate, bool)
                and 0.0 <= self.aggregate < 1.0):
            raise ValueError(f"GaussNewton.aggregate = {self.aggregate!r} is not allowed: must "
                             "be a number in [0, 1) (0: no sample averaging across batches)")
        if self.max_step is not None and not (isinstance(self.max_step, (int, float))
                                              and math.isfinite(self.max_step)
                                              and self.max_step > 0):
            raise ValueError(f"GaussNewton.max_step = {self.max_step!r} is not allowed: must be "
                             "a finite number > 0 (theta units) or None")
        if self.aggregate and not self.resample:
            raise ValueError(f"GaussNewton.aggregate = {self.aggregate!r} needs resample=True "
                             "(it averages the models of fresh batches)")
        if self.broyden is not None and not (isinstance(self.broyden, int)
                                             and not isinstance(self.broyden, bool)
                                             and self.broyden >= 0):
            raise ValueError(f"GaussNewton.broyden = {self.broyden!r} is not allowed: must be "
                             "an integer >= 0 (0: no Broyden updates) or None (automatic)")

    def broyden_steps(self, n: int) -> int:
        """Broyden steps per full Jacobian on ``n`` free parameters (``broyden``; None:
        BROYDEN_STEPS from BROYDEN_MIN_PARAMS parameters on, 0 below)."""
        if self.broyden is not None:
            return int(self.broyden)
        return BROYDEN_STEPS if n >= BROYDEN_MIN_PARAMS else 0

    def run(self, ev: Evaluator, theta0, tol: Tolerance):
        if self.aggregate and _is_stochastic(ev.problem):
            return self._run_aggregated(ev, theta0, tol)
        if (self.broyden_steps(np.size(theta0)) > 0 and self.trials == 1
                and not (self.resample and _is_stochastic(ev.problem))):
            return self._run_secant(ev, theta0, tol)
        x = np.asarray(theta0, float)
        lam = self.damping
        stall = _Stall(tol)
        reason = "budget"
        stochastic = _is_stochastic(ev.problem)
        resample = self.resample and stochastic
        batch = 0
        try:
            val, a, b = ev.gn(x, batch)
            # a batch of plant samples on which the start fails (a diverged or unresolved
            # sample fails the batch) cannot be descended from: draw the next batch
            while stochastic and not (math.isfinite(val) and np.all(np.isfinite(a))) \
                    and batch < 9:
                batch += 1
                val, a, b = ev.gn(x, batch)
            if not (math.isfinite(val) and np.all(np.isfinite(a))):
                return None, "failed (the start's rollout failed)"
            while True:
                d_diag = np.maximum(np.diag(a), 1e-12 * max(np.max(np.diag(a)), 1e-300))
                try:
                    step = np.linalg.solve(a + lam * np.diag(d_diag), -b)
                except np.linalg.LinAlgError:
                    lam *= self.up
                    continue
                if self.trials > 1:
                    lams = lam * 10.0 ** np.arange(-1, self.trials - 1)
                    steps = []
                    for lk in lams:
                        try:
                            steps.append(np.linalg.solve(a + lk * np.diag(d_diag), -b))
                        except np.linalg.LinAlgError:
                            steps.append(step)
                    vals = ev.f_batch(x + np.asarray(steps), batch)
                    vals = np.where(np.isfinite(vals), vals, np.inf)
                    k = int(np.argmin(vals))
                    step, lam = steps[k], float(lams[k])
                    trial = float(vals[k]) if math.isfinite(vals[k]) else math.nan
                    if not trial < val:
                        lam = float(lams[-1])      # all worse: grow beyond the largest tried
                else:
                    trial = None
                pred = -(2 * step @ b + step @ a @ step)
                if trial is None:
                    trial = ev.f(x + step, batch)
                if math.isfinite(trial) and trial < val:
                    rho = (val - trial) / max(pred, 1e-300)
                    x = x + step
                    lam *= max(self.down, 1 - (2 * rho - 1) ** 3)
                    if resample:
                        batch += 1
                        nxt = ev.gn(x, batch)
                        if math.isfinite(nxt[0]) and np.all(np.isfinite(nxt[1])):
                            val, a, b = nxt
                        else:           # a batch the new point fails on: back to the last one
                            batch -= 1
                            val, a, b = ev.gn(x, batch)
                        continue
                    reason = _step_converged(step, trial, stall, tol)
                    if reason:
                        break
                    val, a, b = ev.gn(x, batch)
                    if np.linalg.norm(2 * b) <= tol.gtol * max(1.0, abs(val)):
                        reason = "converged (gradient norm)"
                        break
                else:
                    lam *= self.up
                    if lam > self.max_damping:
                        if resample:        # stuck on this batch: try the next one
                            batch += 1
                            nxt = ev.gn(x, batch)
                            if math.isfinite(nxt[0]) and np.all(np.isfinite(nxt[1])):
                                val, a, b = nxt
                            lam = self.damping
                            continue
                        reason = "converged (damping limit: no descent left)"
                        break
        except BudgetExhausted as e:
            reason = f"budget ({e})"
        if resample:
            return x, reason
        return None, reason

    def _run_aggregated(self, ev: Evaluator, theta0, tol: Tolerance):
        """Levenberg-Marquardt on the aggregated models of fresh batches, trials judged on a
        batch of their own (class docstring, ``aggregate``)."""
        x = np.asarray(theta0, float)
        lam = self.damping
        gamma = float(self.aggregate)
        models = []                     # (A_k, b_k, x_k), oldest first
        tail = []                       # accepted points in the second half of the budget
        keep = max(1, math.ceil(math.log(1e-3) / math.log(gamma)))   # weights >= 1e-3
        cap = _sigmoid_theta_cap(ev.problem, x.size)
        counts = {"accepted": 0, "rejected": 0, "trial_failed": 0, "current_failed": 0}
        reason = "budget"
        batch = 0

        def usable(val, a):
            return math.isfinite(val) and np.all(np.isfinite(a))

        try:
            val, a, b = ev.gn(x, batch)
            while not usable(val, a) and batch < 9:
                batch += 1
                val, a, b = ev.gn(x, batch)
            if not usable(val, a):
                return None, "failed (the start's rollout failed)"
            models.append((a, b, x.copy()))
            while True:
                n_k = len(models)
                w = gamma ** np.arange(n_k - 1, -1, -1, dtype=float)
                A = sum(wk * ak for wk, (ak, _, _) in zip(w, models)) / w.sum()
                B = sum(wk * (bk + ak @ (x - xk)) for wk, (ak, bk, xk) in zip(w, models)) \
                    / w.sum()
                d_diag = np.maximum(np.diag(A), 1e-12 * max(np.max(np.diag(A)), 1e-300))
                try:
                    step = np.linalg.solve(A + lam * np.diag(d_diag), -B)
                except np.linalg.LinAlgError:
                    lam = min(lam * self.up, self.max_damping)
                    continue
                if self.max_step is not None and np.max(np.abs(step)) > self.max_step:
                    step = step * (self.max_step / np.max(np.abs(step)))
                step = np.clip(x + step, -cap, cap) - x
                batch += 1
                cur = ev.f(x, batch)
                trial = ev.f(x + step, batch)
                if not math.isfinite(trial):
                    counts["trial_failed"] += 1
                    lam = min(lam * self.up, self.max_damping)
                    continue
                if not math.isfinite(cur):
                    # the current point fails on this batch and the trial does not: the trial
                    # is taken (a move to where every sample is resolved; judging only on the
                    # batches the current point survives would let it settle where hard
                    # samples fail, measured: 70 of 115 batches redrawn)
                    counts["current_failed"] += 1
                elif not trial < cur:
                    # x sqrt(up), not x up: near the optimum about half of the good steps lose
                    # the noisy comparison, and x up against / 3 would freeze the iterate
                    lam = min(lam * math.sqrt(self.up), self.max_damping)
                    counts["rejected"] += 1
                    continue
                x = x + step
                lam = max(lam * self.down, 1e-12)
                counts["accepted"] += 1
                if ev.fraction_spent() >= 0.5:
                    tail.append(x.copy())
                # the accepted point's model, on the batch it was judged on
                val_t, a_t, b_t = ev.gn(x, batch)
                if usable(val_t, a_t):
                    models = (models + [(a_t, b_t, x.copy())])[-keep:]
        except BudgetExhausted as e:
            reason = f"budget ({e})"
        reason += ("; accepted {accepted} (of which the current point failed on the batch "
                   "{current_failed}), rejected {rejected}, trial failed {trial_failed}"
                   ).format(**counts)
        if tail:          # Polyak averaging of the accepted points of the budget's second half
            return np.mean(tail, axis=0), reason + f"; mean of the last {len(tail)} accepted"
        return x, reason

    def _run_secant(self, ev: Evaluator, theta0, tol: Tolerance):
        """Levenberg-Marquardt with Broyden updates of the Jacobian between full ones (class
        docstring)."""
        x = np.asarray(theta0, float)
        n = x.size
        k_max = self.broyden_steps(n)
        lam = self.damping
        stall = _Stall(tol)
        reason = "budget"
        batch = 0
        try:
            val, a, b = ev.gn(x, batch)
            while _is_stochastic(ev.problem) and not (math.isfinite(val)
                                                      and np.all(np.isfinite(a))) and batch < 9:
                batch += 1
                val, a, b = ev.gn(x, batch)
            if not (math.isfinite(val) and np.all(np.isfinite(a))):
                return None, "failed (the start's rollout failed)"
            sec = _Secant(ev, x, batch, val, a, b)
            fresh, since = True, 0
            while True:
                a, b = sec.model()
                d_diag = np.maximum(np.diag(a), 1e-12 * max(np.max(np.diag(a)), 1e-300))
                try:
                    step = np.linalg.solve(a + lam * np.diag(d_diag), -b)
                except np.linalg.LinAlgError:
                    lam *= self.up
                    if lam > self.max_damping:
                        reason = "converged (damping limit: no descent left)"
                        break
                    continue
                pred = -(2 * step @ b + step @ a @ step)
                trial, idx = sec.trial(x + step)
                if idx is not None:
                    sec.update(step, idx)
                if math.isfinite(trial) and trial < val:
                    rho = (val - trial) / max(pred, 1e-300)
                    x = x + step
                    val = trial
                    sec.base = idx
                    poor = not fresh and rho < self.refresh_below
                    if not poor:
                        lam *= max(self.down, 1 - (2 * rho - 1) ** 3)
                    reason = _step_converged(step, trial, stall, tol)
                    if reason:
                        break
                    since += 1
                    if since >= k_max or poor:
                        val, a, b = ev.gn(x, batch)
                        sec = _Secant(ev, x, batch, val, a, b)
                        fresh, since = True, 0
                        if np.linalg.norm(2 * b) <= tol.gtol * max(1.0, abs(val)):
                            reason = "converged (gradient norm)"
                            break
                    else:
                        fresh = False
                elif not fresh:
                    # the updated model failed: a new Jacobian at x, same damping
                    val, a, b = ev.gn(x, batch)
                    sec = _Secant(ev, x, batch, val, a, b)
                    fresh, since = True, 0
                else:
                    lam *= self.up
                    if lam > self.max_damping:
                        reason = "converged (damping limit: no descent left)"
                        break
        except BudgetExhausted as e:
            reason = f"budget ({e})"
        return None, reason


# |theta| limit of a sigmoid-bounded entry in the aggregated Gauss-Newton: sigmoid(4.6) = 0.99,
# a gain within 1 % of its box's (log) width from the edge, where the sigmoid's slope is still
# 0.01 (measured: the fixed-batch runs left K2 and C at theta = -20.7 / +20.7, slope 1e-9, from
# where no gradient brings them back)
SIGMOID_THETA_MAX = 4.6


def _sigmoid_theta_cap(problem, n: int) -> np.ndarray:
    """Per entry |theta| limit: SIGMOID_THETA_MAX for sigmoid-bounded entries, inf else."""
    space = getattr(problem, "space", None)
    entries = getattr(space, "entries", None)
    if not entries or getattr(space, "bound_mode", None) != "sigmoid":
        return np.full(n, np.inf)
    return np.array([SIGMOID_THETA_MAX if e.lo is not None else np.inf for e in entries])


def _step_converged(step, value, stall: "_Stall", tol: Tolerance) -> str:
    """The reason an accepted step of a Levenberg-Marquardt loop ends the run ("" if none):
    a step shorter than xtol, or no relative improvement over the stall window."""
    if np.linalg.norm(step) <= tol.xtol:
        return f"converged (step < {tol.xtol:g})"
    if stall(value):
        return f"converged (relative improvement < {tol.rtol:g} over {tol.patience} steps)"
    return ""


class _Secant:
    """The Jacobian of one Levenberg-Marquardt phase: the full one J0 at theta0 plus Broyden
    rank-1 updates J <- J + (r_trial - r - J h) h^T / h^T h from every trial step h since
    (accepted or not). Held in the basis B = [J0's n columns, the residual vectors seen in the
    phase] as J = B C, so that J^T J = C^T G C and J^T r = C^T G e_r need only the Gram matrix
    G = B^T B: the log keeps, per trial rollout, its residual's inner products with the basis
    (n + m numbers), never a residual vector or a Jacobian. The vectors themselves (J0, the
    residuals) are held while the run computes; after a resume from a checkpoint they are
    rebuilt by rerunning their (deterministic) programs the first time a new trial needs them
    (``Evaluator.raw``)."""

    def __init__(self, ev: Evaluator, theta0, batch: int, val, a, b):
        self.ev, self.batch = ev, batch
        self.n = n = np.size(theta0)
        self.inputs = ev.gn_inputs(theta0, batch)
        raw = ev.last_raw                  # (J0, r0) if computed, None if replayed
        self.J0 = None if raw is None else np.asarray(raw[0], float)
        self.vectors = [None if raw is None else np.asarray(raw[1], float)]
        self.thetas = [np.asarray(theta0, float)]
        rr = val + float(np.sum(np.asarray(ev.lam, float) ** 2) / (2.0 * float(ev.mu)))
        g = np.zeros((n + 1, n + 1))
        g[:n, :n], g[:n, n], g[n, :n], g[n, n] = a, b, b, rr
        self.G = g
        self.C = np.vstack([np.eye(n), np.zeros((1, n))])
        self.base = n
        self.token = _digest("secant", [self.inputs[0], np.asarray(batch)])

    def model(self):
        gc = self.G @ self.C
        return self.C.T @ gc, gc[self.base]

    def _rebuild(self):
        ev = self.ev
        if self.J0 is None:
            _, jac, r, _ = ev.raw("gn", ev.problem.residual_jacobian, self.inputs)
            self.J0 = np.asarray(jac, float)
            self.vectors[0] = np.asarray(r, float)
        for i, v in enumerate(self.vectors):
            if v is None:
                th = ev._theta(self.thetas[i])
                lam, mu = ev._lm()
                r, _ = ev.raw("r", ev.problem.al_residuals, (th, ev.key(self.batch), lam, mu))
                self.vectors[i] = np.asarray(r, float)

    def trial(self, theta):
        """(objective at theta, its index in the basis or None when the rollout failed)."""
        pending = {}
        m = len(self.vectors)

        def reduce(r, structure_only=False):
            if structure_only:
                return np.zeros(self.n), np.zeros(m)
            r = np.asarray(r, float)
            self._rebuild()
            pending["r"] = r
            return self.J0.T @ r, np.array([v @ r for v in self.vectors])

        val, (c, d) = self.ev.residuals(theta, self.batch, reduce,
                                        digest_extra=(np.frombuffer(self.token.encode(), np.uint8),
                                                      np.asarray(m)))
        rr = float(val) + float(np.sum(np.asarray(self.ev.lam, float) ** 2)
                                / (2.0 * float(self.ev.mu)))
        if not (math.isfinite(val) and np.all(np.isfinite(c)) and np.all(np.isfinite(d))):
            return math.nan, None
        n, k = self.n, self.G.shape[0]
        g = np.zeros((k + 1, k + 1))
        g[:k, :k] = self.G
        col = np.concatenate([c, d])
        g[:k, k], g[k, :k], g[k, k] = col, col, rr
        self.G = g
        self.C = np.vstack([self.C, np.zeros((1, n))])
        self.vectors.append(pending.get("r"))
        self.thetas.append(np.asarray(theta, float))
        return val, k

    def update(self, h, idx: int):
        coef = -(self.C @ h)
        coef[idx] += 1.0
        coef[self.base] -= 1.0
        self.C = self.C + np.outer(coef, h) / (h @ h)


@dataclasses.dataclass(frozen=True)
class NelderMead(Method):
    """scipy's Nelder-Mead from theta0 with an initial simplex of ``initial_step`` (theta units:
    0.3 = a factor 1.35 on a log-space gain) along each coordinate; ``adaptive`` (Gao-Han
    dimension-dependent coefficients, better above ~10 parameters) None = n >= 10. A failed
    rollout is a huge value (ranked last). Key index 0."""

    initial_step: float = 0.3
    adaptive: bool | None = None
    name: ClassVar[str] = "nelder-mead"

    def run(self, ev: Evaluator, theta0, tol: Tolerance):
        from scipy.optimize import minimize

        x0 = np.asarray(theta0, float)
        adaptive = x0.size >= 10 if self.adaptive is None else self.adaptive

        def fun(x):
            v = ev.f(x)
            return v if math.isfinite(v) else FAILED_VALUE

        simplex = np.vstack([x0] + [x0 + self.initial_step * e for e in np.eye(x0.size)])
        try:
            res = minimize(fun, x0, method="Nelder-Mead",
                           options={"initial_simplex": simplex, "xatol": tol.xtol,
                                    "fatol": tol.rtol * 1e-2, "adaptive": adaptive,
                                    "maxfev": 10**9, "maxiter": 10**9})
            reason = f"converged (scipy: {res.message})"
        except BudgetExhausted as e:
            reason = f"budget ({e})"
        return None, reason


@dataclasses.dataclass(frozen=True)
class CMAES(Method):
    """CMA-ES (the ``cma`` package) from theta0 with step ``sigma0`` (theta units), population
    ``popsize`` (None: cma's default 4 + 3 ln n), seeded by the run's seed. Each generation is
    one vmapped batch of rollouts (``popsize`` evaluations); stochastic problems draw a fresh
    key per generation (common random numbers within it). A failed rollout is a huge value.
    Result: the best evaluated point (nominal) or the distribution's mean (stochastic)."""

    sigma0: float = 0.3
    popsize: int | None = None
    name: ClassVar[str] = "cma-es"
    stochastic: ClassVar[bool] = True

    def run(self, ev: Evaluator, theta0, tol: Tolerance):
        import cma

        x0 = np.asarray(theta0, float)
        opts = {"seed": ev.seed + 1, "verbose": -9, "tolfun": 1e-12, "tolx": tol.xtol,
                "tolflatfitness": 10**6, "tolfunhist": 0.0}
        if self.popsize:
            opts["popsize"] = self.popsize
        es = cma.CMAEvolutionStrategy(x0, self.sigma0, opts)
        ev.f(x0)                          # the start's loss (cma never evaluates its mean)
        stochastic = _is_stochastic(ev.problem)
        # an evolution strategy's best can sit still for many generations while its
        # distribution adapts (measured: 2 of 3 seeds stopped by a 20-generation test at 4.00
        # and 3.63 on the 7-gain problem where the third, run to the budget, reached 3.03), and
        # longer in many dimensions: at least 100 generations, 20 per 7 parameters
        patience = max(100, tol.patience * 4 * math.ceil(x0.size / 7))
        stall = _Stall(dataclasses.replace(tol, patience=patience))
        gen = 0
        reason = "budget"
        try:
            while not es.stop():
                xs = es.ask()
                vals = ev.f_batch(np.asarray(xs), key_index=gen if stochastic else 0)
                vals = np.where(np.isfinite(vals), vals, FAILED_VALUE)
                es.tell(xs, vals.tolist())
                gen += 1
                if not stochastic and stall(ev.sub_best[0]):
                    reason = (f"converged (relative improvement < {tol.rtol:g} over "
                              f"{patience} generations)")
                    break
            else:
                reason = f"converged (cma: {dict(es.stop())})"
        except BudgetExhausted as e:
            reason = f"budget ({e})"
        if stochastic:
            return np.asarray(es.result.xfavorite, float), reason
        return None, reason


@dataclasses.dataclass(frozen=True)
class AugmentedLagrangian(Method):
    """Hard constraints (tuning/constraints.py) by the augmented Lagrangian: ``inner`` minimises
    L(theta; lambda, mu) for at most ``inner_evals`` evaluations (or to its own convergence),
    then lambda <- max(0, lambda + mu g), and mu grows x ``mu_growth`` when the worst violation
    did not fall below ``decrease`` x the previous one; ``outer_iterations`` at most. Each inner
    solve starts from the previous one's best point. Used automatically when the problem has
    constraints. The penalty starts at mu0 x max(1, |loss at the start|), so that a clear
    violation (g = 1) costs about mu0 / 2 times the loss whatever the loss's scale (measured:
    with mu0 = 10 unscaled, a 0.2 s compound problem of loss ~50 spent its first inner solve
    ignoring the constraint)."""

    inner: Method = dataclasses.field(default_factory=lambda: LBFGS())
    mu0: float = 10.0
    mu_growth: float = 10.0
    decrease: float = 0.25
    outer_iterations: int = 8
    inner_evals: int = 60
    feasibility_tol: float = 1e-3
    name: ClassVar[str] = "augmented-lagrangian"

    @property
    def gradient(self):        # type: ignore[override]
        return self.inner.gradient

    def run(self, ev: Evaluator, theta0, tol: Tolerance):
        x = np.asarray(theta0, float)
        ev.lam = np.zeros(ev.k, ev.dtype)
        ev.mu = np.asarray(self.mu0, ev.dtype)
        loss0 = float(ev.evaluate_terms(x)[0].loss)
        ev.mu = np.asarray(self.mu0 * max(1.0, abs(loss0) if math.isfinite(loss0) else 1.0),
                           ev.dtype)
        prev_viol = math.inf
        prev_loss = math.inf
        reason = "outer iterations"
        outer_max_time, outer_max_evals = ev.max_time_s, ev.max_evals
        try:
            for it in range(self.outer_iterations):
                ev.sub_best = (math.inf, None)
                cap = ev.n_evals + self.inner_evals
                ev.max_evals = cap if outer_max_evals is None else min(cap, outer_max_evals)
                try:
                    theta, _ = self.inner.run(ev, x, tol)
                finally:
                    ev.max_evals = outer_max_evals
                x = np.asarray(theta if theta is not None else
                               (ev.sub_best[1] if ev.sub_best[1] is not None else x), float)
                terms, g, g_true = ev.evaluate_terms(x)
                g = np.asarray(g, float)
                if not np.all(np.isfinite(g)):
                    reason = "failed (constraint values not finite at the inner solution)"
                    break
                viol = float(np.max(np.maximum(g, 0.0))) if g.size else 0.0
                loss = float(terms.loss)
                ev.lam = np.maximum(0.0, ev.lam + ev.mu * g).astype(ev.dtype)
                if viol <= self.feasibility_tol and abs(prev_loss - loss) <= tol.rtol * max(
                        abs(loss), 1e-12) * 100:
                    reason = f"converged (feasible, loss settled after {it + 1} outer iterations)"
                    break
                if viol > self.decrease * prev_viol:
                    ev.mu = np.asarray(ev.mu * self.mu_growth, ev.dtype)
                prev_viol, prev_loss = viol, loss
                if outer_max_time is not None and ev.elapsed() >= outer_max_time:
                    raise BudgetExhausted("time")
                if outer_max_evals is not None and ev.n_evals >= outer_max_evals:
                    raise BudgetExhausted("evaluations")
        except BudgetExhausted as e:
            reason = f"budget ({e})"
        return None, reason


METHODS = {m.name: m for m in (Adam, LBFGS, GaussNewton, NelderMead, CMAES)}

# The measured best default (docs/tuning.md, "Which method"): Gauss-Newton on the deterministic
# problems (7 and 65 gains, bounded). Robust problems (fresh plant samples every evaluation)
# measured otherwise on the held-out 95th percentile (16 plants, 10 s; 3 seeds, 120 s each):
# Gauss-Newton was the worst method there (8.77e-3 on the 2 s batch mean, with or without
# sample averaging), and over a 4 s horizon, the horizon ``ups3s tune`` tunes over, Adam on the
# batch mean had the lowest median (5.06e-3 against CMA-ES's 5.91e-3; over 3 s Adam at learning
# rate 0.2 4.36e-3 against CMA-ES's 4.48e-3 and, on the CVaR, 5.60e-3), so the batch mean gets
# Adam; a risk (CVaR, geometric mean) gets CMA-ES, which had the lower median on the
# 2 s CVaR (5.00e-3 against Adam's 6.35e-3) and ranks candidates, so needs no gradient of it.
DEFAULT_METHOD = GaussNewton()


def default_method(problem: TuningProblem) -> Method:
    """:data:`DEFAULT_METHOD` (Gauss-Newton) on a deterministic problem, L-BFGS where it has no
    sum-of-squares form (risk other than "mean"); on a robust problem (``n_plant_samples`` > 0)
    ``Adam()`` for risk "mean" and ``CMAES()`` for another risk (the measurements above)."""
    mean = getattr(problem, "risk", "mean") == "mean"
    if getattr(problem, "n_plant_samples", 0) > 0:
        return Adam() if mean else CMAES()
    return DEFAULT_METHOD if mean else LBFGS()


# ----------------------------------------------------------------------------------- result


@dataclasses.dataclass(frozen=True, eq=False)
class TuneResult:
    """Outcome of :func:`tune`.

    method: the Method run; status: "ok" or "failed" (no evaluation was a trusted, finite,
    feasible rollout: best_theta is then the start and must not be used as tuned gains);
    message: a sentence saying so; stop_reason; best_loss (inf when failed); best_theta (n,);
    best_gains: gains pytree of best_theta; start_loss: loss at the start (hand-set gains);
    history: {elapsed_s, loss, best_loss, objective, failed, kind, max_violation} arrays, one
    entry per objective evaluation; compile_s: {program: s} (total: ``compile_total_s``);
    wall_s: the whole call (compile included); n_evals, n_failed; n_replayed (answered from a
    checkpoint); feasibility: constraint report at best_theta (tuning/constraints.py) or None;
    terms: the LossTerms figures at best_theta as floats (zc_mean, zc_peak, ...);
    alternatives: {label: theta} other points the method offers (Adam on a stochastic
    problem: "final" and "tail-average F"), for a benchmark to score beside best_theta.
    """

    method: Method
    status: str
    message: str
    stop_reason: str
    best_loss: float
    best_theta: np.ndarray
    best_gains: Any
    start_loss: float
    history: dict
    compile_s: dict
    wall_s: float
    n_evals: int
    n_failed: int
    n_replayed: int
    feasibility: dict | None
    terms: dict
    alternatives: dict = dataclasses.field(default_factory=dict)

    @property
    def compile_total_s(self) -> float:
        return float(sum(self.compile_s.values()))

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def summary(self) -> dict:
        """A JSON-able summary (write it with ``ups3s_jax.control.strict_json``: non-finite
        numbers become null)."""
        e = self.history.get("elapsed_s")
        return {"method": repr(self.method), "status": self.status, "message": self.message,
                "stop_reason": self.stop_reason, "best_loss": self.best_loss,
                "start_loss": self.start_loss, "n_evals": self.n_evals,
                "n_failed": self.n_failed, "n_replayed": self.n_replayed,
                "compile_s": self.compile_s, "wall_s": self.wall_s,
                "feasibility": self.feasibility, "terms": self.terms,
                "tuning_s": float(e[-1]) if e is not None and len(e) else 0.0}


# ----------------------------------------------------------------------------------- tune


def tune(problem: TuningProblem, method: Method | None = None, max_time_s: float | None = None,
         max_evals: int | None = None, tol: Tolerance = Tolerance(),
         progress: Callable | None = None, seed: int = 0, checkpoint=None,
         resume: bool = False, checkpoint_every_s: float = 30.0, theta0=None,
         log: Callable | None = None, programs: dict | None = None,
         checkpoint_every_calls: int = 0) -> TuneResult:
    """Tune ``problem`` with ``method`` (None: :func:`default_method`) until it converges
    (``tol``) or the budget is spent (``max_time_s`` wall seconds, compile excluded;
    ``max_evals`` objective evaluations; neither: 200 evaluations). With constraints on the
    problem the method runs inside :class:`AugmentedLagrangian` (unless it is one).

    checkpoint: path of the log (module docstring), written every ``checkpoint_every_s`` s,
    every ``checkpoint_every_calls`` calls (0: by time only), at the end and on Ctrl-C;
    resume: continue from it if it exists (a message through ``log`` says whether it did). theta0: the start (default the problem's,
    the hand-set gains). progress(done, total, info). programs: a dict to share compiled
    programs between calls on the same problem (benchmarks). ``history["wall_s"]`` is wall
    seconds since the call began, compile included. Returns :class:`TuneResult`.
    """
    t_wall = time.perf_counter()
    method = default_method(problem) if method is None else method
    if not isinstance(method, Method):
        raise ValueError(f"method = {method!r} is not allowed: must be a tuning method value "
                         f"such as {', '.join(f'{c.__name__}()' for c in METHODS.values())}")
    if problem.constraints.size and not isinstance(method, AugmentedLagrangian):
        method = AugmentedLagrangian(inner=method)
    for name, v, kind in (("max_time_s", max_time_s, float), ("max_evals", max_evals, int)):
        if v is not None and not (isinstance(v, (int, float)) and not isinstance(v, bool)
                                  and math.isfinite(v) and v > 0
                                  and (kind is float or isinstance(v, int))):
            raise ValueError(f"{name} = {v!r} is not allowed: must be "
                             f"{'a number of seconds' if kind is float else 'an integer'} > 0 "
                             "(or None)")
    if max_time_s is None and max_evals is None:
        max_evals = 200
    fingerprint = {"problem": problem.fingerprint(), "method": repr(method), "seed": int(seed)}
    replay = None
    if resume and checkpoint is not None:
        if pathlib.Path(checkpoint).exists():
            replay = load_log(checkpoint, fingerprint)
            if log:
                log(f"resuming from {checkpoint} ({len(replay)} logged calls)")
        elif log:
            log(f"no checkpoint at {checkpoint}: starting fresh")
    ev = Evaluator(problem, seed, max_time_s, max_evals, progress, checkpoint,
                   checkpoint_every_s, replay, fingerprint, programs, checkpoint_every_calls)
    x0 = np.asarray(problem.space.theta0 if theta0 is None else theta0, float)
    try:
        theta, reason = method.run(ev, x0, tol)
    except BudgetExhausted as e:
        theta, reason = None, f"budget ({e})"
    except KeyboardInterrupt:
        # Ctrl-C: keep every finished evaluation, so that a rerun with resume continues from
        # here (not from the last periodic save, up to checkpoint_every_s earlier)
        if ev.checkpoint is not None and not ev._replay:
            ev.save()
        raise
    start_loss = math.nan
    if ev.first_theta is not None and np.array_equal(ev.first_theta, x0.astype(ev.dtype)):
        start_loss = ev.history["loss"][0]
    stochastic = _is_stochastic(problem)
    selected = theta is not None
    if theta is None:
        theta = ev.best_theta
    status, message = "ok", ""
    if theta is None or not np.all(np.isfinite(theta)):
        status = "failed"
        feasible_note = " feasible," if problem.constraints.size else ""
        message = (f"tuning failed: none of the {ev.n_evals} evaluations was a trusted,"
                   f"{feasible_note} finite rollout ({ev.n_failed} diverged or unresolved); "
                   "the gains were not tuned")
        theta = x0
    terms_out, feas = {}, None
    if status == "ok" and not selected:
        best = ev.best_loss
        info = ev.best_info
        terms_out = {k: float(getattr(info["terms"], k)) for k in TERM_NAMES}
        if problem.constraints.size:
            from .constraints import constraint_report
            feas = constraint_report(problem.constraints, info["g"], info["g_true"],
                                     FEASIBILITY_TOL)
    elif status == "ok":
        # a stochastic method's final point (not itself evaluated): the mean loss of the last
        # evaluations estimates it; the held-out evaluation is the real score
        recent = np.asarray(ev.history["loss"][-5:], float)
        best = float(np.nanmean(recent)) if np.any(np.isfinite(recent)) else math.nan
    else:
        best = math.inf
    if problem.constraints.size and feas is None and status == "ok":
        message = "constraints not checked at the selected (final) point"
    elif feas is not None and not feas["feasible"]:
        message = "constraints not satisfied at the result (see feasibility)"
    if ev.checkpoint is not None:
        ev.save()
    hist = {k: np.asarray(v) for k, v in ev.history.items()}
    return TuneResult(method, status, message, reason, float(best), np.asarray(theta, float),
                      problem.space.to_gains(jnp.asarray(theta)), float(start_loss), hist,
                      dict(ev.compile_s), time.perf_counter() - t_wall, ev.n_evals,
                      ev.n_failed, ev.n_replayed, feas, terms_out,
                      {k: np.asarray(v, float) for k, v in ev.alternatives.items()})


TERM_NAMES = ("zc_mean", "zc_peak", "yaw_peak", "yaw_rate_rms", "force_peak", "min_pressure")
