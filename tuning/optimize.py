"""Gradient-based gain tuning with optax: one jit-compiled step, multi-start, skip of non-finite
steps, checkpoints and bit-identical resume.

The step (``Tuner.step``, compiled once per Tuner) does, for all M starts at once (vmapped):

  key, sub = split(state.key)
  loss, grad = value_and_grad(objective)(theta_m, sub)        (same sub-key for every start:
                                                               same plant samples and noise)
  updates, opt_state = optimizer.update(grad, opt_state, theta)
  theta' = project(theta + lr_scale * updates)
  finite = isfinite(loss) & all(isfinite(grad)) & all(isfinite(theta', opt_state'))
  jump = finite & (loss > max_increase * best_loss)
  ok = finite & ~jump
  theta, opt_state = where(ok, (theta', opt_state'), (theta, opt_state))   per start
  on_nonfinite = "backtrack": where(~ok) theta = best_theta, lr_scale *= backtrack_shrink
  n_skipped += ~finite;  n_backtracked += backtracked
  best_theta, best_loss updated where ok & loss < best_loss

so a non-finite loss (a diverged rollout) or gradient is never applied: that start's optimiser
state stays exactly as it was (its Adam moments and step count too) and the step is counted in
``n_skipped``. With ``on_nonfinite="skip"`` theta stays too (right when the failure comes from a
random draw - sensor noise, plant samples - that the next step replaces). With the default
``"backtrack"`` theta also returns to the best evaluated point and that start's step-size
multiplier ``lr_scale`` is halved, so a start that stepped into an unstable region (the yaw
oscillation of too high a gain, model.md 8) does not stay there re-evaluating the same diverging
gains; a finite loss more than ``max_increase`` (default 3) times the best so far is treated the
same way (backtracked, not counted as skipped). The loss of a step is the loss *at theta before
the update*; ``best_theta`` is the best *evaluated* point (the final theta of a run is not
evaluated unless another step runs), and it is what the results use.

Robust problems (fresh plant samples every step) are different: the loss of a step depends on
the draw as much as on theta (measured: 42 to 2236 for the same hand-set gains, depending on
whether a batch holds a soft-oil sample), so "best evaluated" picks the luckiest batch, and a
loss jump says nothing about the step. Their defaults are therefore ``on_nonfinite="skip"``,
no jump test (``max_increase`` = inf) and ``select="final"``: the result is the start's final
theta (the start with the lowest mean loss over its last 5 steps). ``select="best"`` is the
default for the nominal plant.

The default optimiser (``OptimizerConfig``): global-norm gradient clipping, then Adam with a linear
warm-up from 10 % of the peak learning rate over ``warmup_steps`` and a cosine (or exponential)
decay to ``final_fraction`` of it at ``total_steps``. theta is in log units for the positive gains
(tuning/params.py), so a learning rate of 0.1 moves a gain by about 10 % per step. Any
``optax.GradientTransformation`` can be given instead.

Checkpoints (``save_checkpoint``, every ``checkpoint_every`` steps and at the end of ``run``): one
.npz holding every leaf of the TrainState (theta, the optimiser state, step, PRNG key, counters,
best point), the per-step history and a JSON description of the problem and optimiser; it is
written to a temporary file and renamed, so an interrupted write never leaves a broken
checkpoint. ``resume`` refuses a checkpoint of a different problem, optimiser or number of starts
(ValueError naming what differs), and continues to ``total_steps``: the result is bit-identical
to an uninterrupted run (the same compiled step applied to the same state; tested).
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import time
import zipfile
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ups3s_jax.io import atomic_savez

from .problem import TuningProblem

__all__ = ["OptimizerConfig", "make_optimizer", "check_optimizer_config", "TrainState",
           "StepInfo", "TunerResult", "Tuner", "HISTORY_FIELDS", "SCHEDULES"]

SCHEDULES = ("cosine", "exponential", "constant")


class OptimizerConfig(NamedTuple):
    """Default optimiser: clip_by_global_norm(clip_norm) then Adam(b1, b2) with a warm-up +
    ``schedule`` learning rate (peak ``learning_rate``, end ``final_fraction`` of it)."""

    learning_rate: float = 0.1
    warmup_steps: int = 3
    schedule: str = "cosine"
    final_fraction: float = 0.1
    clip_norm: float = 1.0
    b1: float = 0.9
    b2: float = 0.999


def check_optimizer_config(cfg: OptimizerConfig, where: str = "optimizer") -> OptimizerConfig:
    """ValueError naming the key, the value and what is allowed."""
    def fail(name, need):
        raise ValueError(f"{where}.{name} = {getattr(cfg, name)!r} is not allowed: must be {need}")

    def number(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    if not (number(cfg.learning_rate) and cfg.learning_rate > 0):
        fail("learning_rate", "a finite number > 0")
    if not (isinstance(cfg.warmup_steps, int) and not isinstance(cfg.warmup_steps, bool)
            and cfg.warmup_steps >= 0):
        fail("warmup_steps", "an integer >= 0")
    if cfg.schedule not in SCHEDULES:
        fail("schedule", f"one of {list(SCHEDULES)}")
    if not (number(cfg.final_fraction) and 0 < cfg.final_fraction <= 1):
        fail("final_fraction", "a number in (0, 1]")
    if not (number(cfg.clip_norm) and cfg.clip_norm > 0):
        fail("clip_norm", "a finite number > 0")
    for name in ("b1", "b2"):
        if not (number(getattr(cfg, name)) and 0 <= getattr(cfg, name) < 1):
            fail(name, "a number in [0, 1)")
    return cfg


def make_optimizer(cfg: OptimizerConfig, total_steps: int) -> optax.GradientTransformation:
    """The default optimiser of ``cfg`` for a run of ``total_steps`` steps."""
    check_optimizer_config(cfg)
    peak = cfg.learning_rate
    warm = min(cfg.warmup_steps, max(total_steps - 1, 0))
    decay_steps = max(total_steps - warm, 1)
    end = peak * cfg.final_fraction
    if cfg.schedule == "constant":
        sched = optax.constant_schedule(peak) if warm == 0 else optax.join_schedules(
            [optax.linear_schedule(0.1 * peak, peak, warm), optax.constant_schedule(peak)],
            [warm])
    elif cfg.schedule == "cosine":
        sched = optax.warmup_cosine_decay_schedule(0.1 * peak, peak, warm, warm + decay_steps,
                                                   end)
    else:
        sched = optax.warmup_exponential_decay_schedule(0.1 * peak, peak, warm, decay_steps,
                                                        cfg.final_fraction, end_value=end)
    return optax.chain(optax.clip_by_global_norm(cfg.clip_norm),
                       optax.adam(sched, b1=cfg.b1, b2=cfg.b2))


class TrainState(NamedTuple):
    """Everything a run needs to continue (a pytree; M starts, n free gains).

    theta (M, n); opt_state: the optimiser state, batched over M; step () int32 (steps done);
    key (2,) uint32 (PRNG key of the next step); n_skipped (M,) int32; best_theta (M, n);
    best_loss (M,) (inf before the first finite evaluation); lr_scale (M,) step-size multiplier
    (halved at each backtrack); n_backtracked (M,) int32.
    """

    theta: Any
    opt_state: Any
    step: Any
    key: Any
    n_skipped: Any
    best_theta: Any
    best_loss: Any
    lr_scale: Any
    n_backtracked: Any


class StepInfo(NamedTuple):
    """What one step saw, per start (M,): loss and terms at the theta it started from, the
    gradient's global norm, whether the update was applied (ok), whether the loss and gradient
    were finite, and whether the start was sent back to its best point (backtracked); g, g_true:
    the constraint values (M, k) (tuning/constraints.py). With constraints, loss is the
    augmented Lagrangian and terms.loss the loss itself."""

    theta: Any
    loss: Any
    grad: Any
    grad_norm: Any
    ok: Any
    finite: Any
    backtracked: Any
    terms: Any
    g: Any = None
    g_true: Any = None


HISTORY_FIELDS = ("loss", "grad_norm", "ok", "finite", "backtracked", "lr_scale", "zc_mean",
                  "zc_peak", "yaw_peak", "yaw_rate_rms", "force_peak", "track", "yaw", "yaw_rate",
                  "diverged", "best_loss", "theta")


class TunerResult(NamedTuple):
    """Outcome of :meth:`Tuner.run`.

    state: final TrainState; history: {field: np.ndarray (steps, M[, n])} (HISTORY_FIELDS);
    best_start: index of the start with the lowest best loss; best_loss; best_theta (n,);
    best_gains: the gains NamedTuple of best_theta; spread: {"best_loss": (min, median, max)
    over starts, "final_loss": ...}; n_skipped: (M,) non-finite steps; n_backtracked: (M,);
    steps: steps done; wall_s: wall time of
    this call (compile included); gradient_evaluations: value-and-grad calls x starts (x plant
    samples) spent so far.
    """

    state: TrainState
    history: dict
    best_start: int
    best_loss: float
    best_theta: np.ndarray
    best_gains: Any
    spread: dict
    n_skipped: np.ndarray
    n_backtracked: np.ndarray
    steps: int
    wall_s: float
    gradient_evaluations: int


def _finite_tree(tree):
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)
              if jnp.issubdtype(jnp.asarray(x).dtype, jnp.inexact)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def _nanmean0(x):
    """Mean over axis 0 ignoring NaN; +inf where a column is all NaN."""
    x = np.asarray(x, float)
    n = np.sum(~np.isnan(x), 0)
    total = np.nansum(x, 0)
    return np.where(n > 0, total / np.maximum(n, 1), np.inf)


class Tuner:
    """Multi-start gradient tuning of one :class:`TuningProblem`.

    Args:
      problem: the TuningProblem.
      total_steps: length of the run (the learning-rate schedule needs it).
      optimizer: an OptimizerConfig (default) or any ``optax.GradientTransformation``.
      n_starts: M, number of starts optimised together (one vmapped step).
      start_sigma: spread of the random starts around the hand-set gains in theta (log) space.
      starts: explicit (M, n) start thetas (overrides n_starts / start_sigma).
      seed: int or PRNG key: draws the starts and the key stream of the steps.
      include_hand_set: start 0 is the hand-set gains themselves.
      on_nonfinite: "backtrack" or "skip" (module docstring); None: "backtrack" for the
        nominal plant, "skip" for robust problems.
      max_increase: a finite loss above max_increase x the best so far is backtracked too
        (inf: never); None: 3 nominal, inf robust. backtrack_shrink: factor on lr_scale at each
        backtrack.
      select: "best" (best evaluated point) or "final" (final theta); None: "best" nominal,
        "final" robust (module docstring).
    """

    def __init__(self, problem: TuningProblem, total_steps: int, optimizer=None,
                 n_starts: int = 1, start_sigma: float = 0.3, starts=None, seed=0,
                 include_hand_set: bool = True, on_nonfinite: str | None = None,
                 max_increase: float | None = None, backtrack_shrink: float = 0.5,
                 select: str | None = None):
        stochastic = problem.n_plant_samples > 0
        if on_nonfinite is None:
            on_nonfinite = "skip" if stochastic else "backtrack"
        if max_increase is None:
            max_increase = math.inf if stochastic else 3.0
        if select is None:
            select = "final" if stochastic else "best"
        if select not in ("best", "final"):
            raise ValueError(f"select = {select!r} is not allowed: must be 'best' or 'final'")
        self.select = select
        if not (isinstance(total_steps, int) and total_steps >= 1):
            raise ValueError(f"total_steps = {total_steps!r} is not allowed: must be an integer "
                             ">= 1")
        if on_nonfinite not in ("backtrack", "skip"):
            raise ValueError(f"on_nonfinite = {on_nonfinite!r} is not allowed: must be "
                             "'backtrack' or 'skip'")
        if not (isinstance(max_increase, (int, float)) and max_increase > 1):
            raise ValueError(f"max_increase = {max_increase!r} is not allowed: must be a number "
                             "> 1 (inf: never)")
        if not (isinstance(backtrack_shrink, (int, float)) and 0 < backtrack_shrink <= 1):
            raise ValueError(f"backtrack_shrink = {backtrack_shrink!r} is not allowed: must be "
                             "in (0, 1]")
        self.on_nonfinite = on_nonfinite
        self.max_increase = float(max_increase)
        self.backtrack_shrink = float(backtrack_shrink)
        self.problem = problem
        self.total_steps = total_steps
        if optimizer is None:
            optimizer = OptimizerConfig()
        if isinstance(optimizer, OptimizerConfig):
            self.optimizer_config = optimizer
            self.optimizer = make_optimizer(optimizer, total_steps)
        elif isinstance(optimizer, optax.GradientTransformation):
            self.optimizer_config = None
            self.optimizer = optimizer
        else:
            raise ValueError(f"optimizer = {optimizer!r} is not allowed: must be an "
                             "OptimizerConfig or an optax.GradientTransformation")
        key = jax.random.PRNGKey(seed) if isinstance(seed, int) else jnp.asarray(seed)
        self._key_starts, self._key_steps = jax.random.split(key)
        space = problem.space
        if starts is not None:
            starts = jnp.asarray(starts, problem.reference.t.dtype)
            if starts.ndim != 2 or starts.shape[1] != space.size:
                raise ValueError(f"starts of shape {tuple(starts.shape)} is not allowed: must be "
                                 f"(M, {space.size}) for the free gains {space.names}")
        else:
            starts = space.perturb(self._key_starts, n_starts, start_sigma, include_hand_set)
            starts = starts.astype(problem.reference.t.dtype)
        self.starts = starts
        self.n_starts = int(starts.shape[0])
        self.step = jax.jit(self._step)

    # ------------------------------------------------------------------ state and step

    def init_state(self) -> TrainState:
        """The state before step 0."""
        theta = self.starts
        opt_state = jax.vmap(self.optimizer.init)(theta)
        m = self.n_starts
        return TrainState(theta, opt_state, jnp.asarray(0, jnp.int32), self._key_steps,
                          jnp.zeros((m,), jnp.int32), theta,
                          jnp.full((m,), jnp.inf, theta.dtype), jnp.ones((m,), theta.dtype),
                          jnp.zeros((m,), jnp.int32))

    def _step(self, state: TrainState, lam=None, mu=None):
        """One step; ``lam`` (k,) and ``mu`` () are the augmented Lagrangian's multipliers and
        penalty (tuning/constraints.py) when the problem has constraints (None: zeros and 1,
        and the step minimises the loss itself: L = loss + 0 exactly)."""
        key, sub = jax.random.split(state.key)
        dtype = state.theta.dtype
        if lam is None:
            lam = jnp.zeros((self.problem.constraints.size,), dtype)
        if mu is None:
            mu = jnp.asarray(1.0, dtype)
        vg = jax.vmap(self.problem.al_value_and_grad, in_axes=(0, None, None, None))
        loss, grad, (terms, g, g_true) = vg(state.theta, sub, lam, mu)
        updates, new_opt = jax.vmap(self.optimizer.update)(grad, state.opt_state, state.theta)
        updates = updates * state.lr_scale[:, None]
        new_theta = self.problem.space.project(optax.apply_updates(state.theta, updates))
        finite = (jnp.isfinite(loss) & jnp.all(jnp.isfinite(grad), -1)
                  & jnp.all(jnp.isfinite(new_theta), -1) & jax.vmap(_finite_tree)(new_opt))
        jump = finite & (loss > self.max_increase * state.best_loss)
        ok = finite & ~jump

        def pick(new, old):
            mask = ok.reshape(ok.shape + (1,) * (new.ndim - 1))
            return jnp.where(mask, new, old)

        theta = pick(new_theta, state.theta)
        opt_state = jax.tree.map(pick, new_opt, state.opt_state)
        if self.on_nonfinite == "backtrack":
            backtracked = ~ok
            theta = jnp.where(backtracked[:, None], state.best_theta, theta)
        else:
            backtracked = jump
            theta = jnp.where(jump[:, None], state.best_theta, theta)
        lr_scale = jnp.where(backtracked, state.lr_scale * self.backtrack_shrink, state.lr_scale)
        better = ok & (loss < state.best_loss)
        best_loss = jnp.where(better, loss, state.best_loss)
        best_theta = jnp.where(better[:, None], state.theta, state.best_theta)
        grad_norm = jnp.sqrt(jnp.sum(grad**2, -1))
        new_state = TrainState(theta, opt_state, state.step + 1, key,
                               state.n_skipped + (~finite).astype(jnp.int32), best_theta,
                               best_loss, lr_scale,
                               state.n_backtracked + backtracked.astype(jnp.int32))
        return new_state, StepInfo(state.theta, loss, grad, grad_norm, ok, finite, backtracked,
                                   terms, g, g_true)

    # ------------------------------------------------------------------ run

    def run(self, state: TrainState | None = None, steps: int | None = None,
            history: dict | None = None, checkpoint: str | os.PathLike | None = None,
            checkpoint_every: int = 0, progress: Callable | None = None) -> TunerResult:
        """Run ``steps`` more steps (default: up to ``total_steps``) from ``state`` (default:
        ``init_state()``), appending to ``history``; checkpoint every ``checkpoint_every`` steps
        and at the end when ``checkpoint`` is a path. ``progress(step, total, info_dict)`` is
        called after each step."""
        t0 = time.perf_counter()
        state = self.init_state() if state is None else state
        history = {k: list(v) for k, v in (history or {}).items()}
        for k in HISTORY_FIELDS:
            history.setdefault(k, [])
        done = int(state.step)
        todo = self.total_steps - done if steps is None else min(steps, self.total_steps - done)
        if checkpoint_every and not checkpoint:
            raise ValueError("checkpoint_every is given but checkpoint (a path) is not")
        for _ in range(max(todo, 0)):
            state, info = self.step(state)
            info = jax.device_get(info)
            state_best = np.asarray(jax.device_get(state.best_loss))
            row = dict(loss=info.loss, grad_norm=info.grad_norm, ok=info.ok,
                       finite=info.finite, backtracked=info.backtracked,
                       lr_scale=np.asarray(jax.device_get(state.lr_scale)),
                       zc_mean=info.terms.zc_mean, zc_peak=info.terms.zc_peak,
                       yaw_peak=info.terms.yaw_peak, yaw_rate_rms=info.terms.yaw_rate_rms,
                       force_peak=info.terms.force_peak, track=info.terms.track,
                       yaw=info.terms.yaw, yaw_rate=info.terms.yaw_rate,
                       diverged=info.terms.diverged, best_loss=state_best, theta=info.theta)
            for k, v in row.items():
                history[k].append(np.asarray(v))
            step = int(state.step)
            if progress is not None:
                progress(step, self.total_steps,
                         {"loss": info.loss, "best_loss": state_best,
                          "skipped": np.asarray(state.n_skipped),
                          "backtracked": np.asarray(state.n_backtracked),
                          "elapsed": time.perf_counter() - t0})
            if checkpoint and checkpoint_every and step % checkpoint_every == 0:
                self.save_checkpoint(checkpoint, state, history)
        if checkpoint:
            self.save_checkpoint(checkpoint, state, history)
        return self._result(state, history, time.perf_counter() - t0)

    def resume(self, path, steps: int | None = None, checkpoint=None, checkpoint_every: int = 0,
               progress: Callable | None = None) -> TunerResult:
        """Load ``path`` and continue (to ``total_steps`` unless ``steps`` is given); the
        checkpoint keeps being written to ``checkpoint`` (default: ``path``)."""
        state, history = self.load_checkpoint(path)
        return self.run(state, steps, history, checkpoint or path, checkpoint_every, progress)

    def _result(self, state: TrainState, history: dict, wall: float) -> TunerResult:
        best = np.asarray(jax.device_get(state.best_loss))
        finite = np.where(np.isfinite(best), best, np.inf)
        hist = {k: np.asarray(v) for k, v in history.items() if len(v)}
        if self.select == "final" and "loss" in hist:
            # the start with the lowest mean loss over its last 5 steps (non-finite ignored);
            # "best_loss" is then that mean, a fair estimate (not the luckiest batch)
            recent = hist["loss"][-5:]
            score = _nanmean0(np.where(np.isfinite(recent), recent, np.nan))
            i = int(np.argmin(score))
            best_theta = np.asarray(jax.device_get(state.theta))[i]
            best = np.where(np.isfinite(score), score, np.nan)
        else:
            i = int(np.argmin(finite))
            best_theta = np.asarray(jax.device_get(state.best_theta))[i]
        last = hist["loss"][-1] if "loss" in hist else np.full(self.n_starts, np.nan)

        def spread(x):
            x = np.asarray(x, float)
            return (float(np.nanmin(x)), float(np.nanmedian(x)), float(np.nanmax(x))) \
                if np.any(np.isfinite(x)) else (math.nan,) * 3

        steps = int(state.step)
        b = max(self.problem.n_plant_samples, 1)
        return TunerResult(state, hist, i, float(best[i]), best_theta,
                          self.problem.space.to_gains(jnp.asarray(best_theta)),
                          {"best_loss": spread(best), "final_loss": spread(last)},
                          np.asarray(jax.device_get(state.n_skipped)),
                          np.asarray(jax.device_get(state.n_backtracked)), steps, wall,
                          steps * self.n_starts * b)

    # ------------------------------------------------------------------ checkpoints

    def fingerprint(self) -> dict:
        opt = (self.optimizer_config._asdict() if self.optimizer_config is not None
               else "custom optax.GradientTransformation")
        return {"problem": self.problem.fingerprint(), "optimizer": opt,
                "on_nonfinite": [self.on_nonfinite, self.max_increase, self.backtrack_shrink],
                "select": self.select,
                "total_steps": self.total_steps, "n_starts": self.n_starts,
                "starts": np.asarray(self.starts).tolist()}

    def save_checkpoint(self, path, state: TrainState, history: dict) -> pathlib.Path:
        """Write state + history + description to ``path`` (.npz), atomically."""
        path = pathlib.Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        leaves = jax.tree.leaves(jax.device_get(state))
        arrays = {f"state_{i:04d}": np.asarray(x) for i, x in enumerate(leaves)}
        for k, v in history.items():
            if len(v):
                arrays[f"history__{k}"] = np.stack([np.asarray(x) for x in v])
        meta = {"format": "ups3s-tuning-checkpoint-1", "step": int(state.step),
                "n_leaves": len(leaves), "fingerprint": self.fingerprint()}
        arrays["meta"] = np.asarray(json.dumps(meta))
        return atomic_savez(path, arrays)

    def load_checkpoint(self, path) -> tuple[TrainState, dict]:
        """(state, history) from ``path``; ValueError if it belongs to another run."""
        path = pathlib.Path(path)
        if not path.exists():
            raise ValueError(f"checkpoint = {str(path)!r} is not allowed: no such file")
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
            meta = json.loads(str(data["meta"]))
            if not isinstance(meta, dict) or not isinstance(meta.get("fingerprint"), dict):
                raise ValueError("no run description")
        except (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile) as err:
            raise ValueError(f"checkpoint {path}: damaged or not a tuning checkpoint "
                             f"({type(err).__name__}: {err}); delete it, or rerun without "
                             "--resume to start fresh") from None
        mine = json.loads(json.dumps(self.fingerprint()))
        if meta.get("format") != "ups3s-tuning-checkpoint-1":
            raise ValueError(f"checkpoint {path}: unknown format {meta.get('format')!r}")
        theirs = meta["fingerprint"]
        diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
        if diff:
            detail = []
            for k in diff:
                if k == "problem":
                    sub = sorted(j for j in set(mine[k]) | set(theirs.get(k, {}))
                                 if mine[k].get(j) != theirs.get(k, {}).get(j))
                    detail.append(f"problem ({', '.join(sub)})")
                else:
                    detail.append(f"{k} (checkpoint {theirs.get(k)!r}, this run "
                                  f"{mine.get(k)!r})")
            raise ValueError(f"checkpoint {path} belongs to another tuning run: it differs "
                             f"in {'; '.join(detail)}")
        template = self.init_state()
        treedef = jax.tree.structure(template)
        leaves = [data[f"state_{i:04d}"] for i in range(meta["n_leaves"])]
        ref = jax.tree.leaves(template)
        if len(leaves) != len(ref):
            raise ValueError(f"checkpoint {path}: {len(leaves)} state leaves, expected "
                             f"{len(ref)}")
        leaves = [jnp.asarray(x, dtype=r.dtype) for x, r in zip(leaves, ref)]
        state = jax.tree.unflatten(treedef, leaves)
        history = {k[len("history__"):]: list(data[k]) for k in data
                   if k.startswith("history__")}
        return state, history
