"""Running a sweep: fixed-size chunks of one compiled program, sharded over the local devices,
split over processes, written chunk by chunk so that an interrupted sweep resumes.

Execution
  The n samples are cut into ``ceil(n / chunk_size)`` chunks of ``chunk_size`` consecutive
  sample indices. One program, compiled once per (controller, rollout config, horizon, batch
  size, devices), runs a chunk: it vmaps the closed-loop rollout over a batch of plants (every
  Params leaf and every SensorConfig leaf batched, so which leaves a sweep varies does not matter
  to the compiled program) and returns only the per-sample metrics (:mod:`.metrics`), so memory
  is bounded by one chunk whatever n is. The last chunk is padded with nominal plants and the
  padding is dropped (masked) on the host.

  Sharding: the chunk's batch axis is laid out over a ``Mesh`` of the local devices
  (``NamedSharding(mesh, P("samples"))``) and the program is a ``shard_map`` of the vmapped
  rollout over that axis, so each device runs its slice with no communication. The batch is
  padded to a multiple of the device count, so the chunk layout (and the files) do not depend
  on the device count.

  Processes: after ``jax.distributed.initialize`` (see :func:`initialize_distributed`), process r
  of P runs the chunks c with c % P == r on its own local devices; the per-process results are
  gathered with ``multihost_utils.process_allgather`` and process 0 writes the final files.

Controllers are built from the NOMINAL parameters (``get_controller``), and the reference is
planned (leg lengths r = l(q_ref) - L_min) with the nominal parameters too: a sweep varies only
the plant. (``simulate`` plans the reference with the plant's own parameters; the two agree
whenever the geometry leaves are nominal.) Each plant starts at rest in its own static
equilibrium at the reference's first attitude.

Files (``out_dir``)
  config.json        everything that defines the sweep (spec, controller, gains, nominal
                     parameters, sensors, reference, window, chunk size, dtype) + fingerprint,
                     code version and git commit
  chunks/chunk_NNNNNN.npz   one per finished chunk, carrying the sweep's fingerprint, its
                     sample indices and a digest of its arrays
  refined.npz        the samples rerun with ``refine_substeps`` (see :func:`run_sweep`), with
                     the fingerprint
  results.npz        all samples (when the sweep is complete), with the definition and
                     provenance as JSON (entry ``config_json``)
  samples.csv        the same per-sample table as CSV
  summary.json       config + the summary statistics + timing
  Every file is written atomically (``ups3s_jax.io``). On a rerun with the same definition the
  finished chunks are loaded and only the missing ones run; a chunk that is not this sweep's
  (another fingerprint, edited, damaged) is recomputed with a message naming it; a different
  definition in config.json raises ``ValueError`` (use a new folder or ``resume=False`` to
  start over).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import pathlib
import shutil
import time
import zipfile
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from ..control import (Controller, gains_from_dict, gains_to_dict, get_controller,
                       validate_gains)
from ..params import Params, default_params, validate_params
from ..conditioning import ConditioningCheck, relative_spread, twin_window_means
from ..io import atomic_open, atomic_savez, atomic_write_text, npz_damage
from ..provenance import code_version
from ..references import Reference, check_reference, paper_motion
from ..rollout import (UNRESOLVED_PRESSURE_PA, RolloutConfig, reference_samples,
                       run_from_rest)
from ..runtime import result_settings
from ..sensors import SensorConfig
from ..simulation import check_rollout_memory, control_times
from .metrics import BOOL_METRICS, METRICS, sample_metrics
from .spec import (PARAM_FIELDS, SweepSpec, apply_values, parse_target, sample_points,
                   validate_points)

__all__ = ["SweepResult", "run_sweep", "load_sweep", "initialize_distributed", "code_version",
           "SweepInterrupted", "SweepInputs", "SweepPlan", "SweepStore", "LoopState",
           "resolve_inputs", "plan_sweep", "open_store", "execute_chunks", "gather_results",
           "refine_results",
           "summarize", "chunk_program"]

CHUNK_DIR = "chunks"
_VALIDATION_BLOCK = 16384  # samples generated and checked at a time before the run


# ---------------------------------------------------------------------------------------------
# distributed


def initialize_distributed(coordinator_address: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None, **kwargs) -> tuple[int, int]:
    """``jax.distributed.initialize`` (call before any JAX computation); returns
    (process_index, process_count).

    With no arguments JAX detects the cluster (SLURM: ``srun`` sets SLURM_* variables, one
    process per task; also Open MPI, Kubernetes, Cloud TPU). On one machine or without a
    scheduler give the coordinator "host:port", the number of processes and this process's id.
    """
    if coordinator_address is None and num_processes is None and process_id is None:
        jax.distributed.initialize(**kwargs)
    else:
        jax.distributed.initialize(coordinator_address=coordinator_address,
                                   num_processes=num_processes, process_id=process_id, **kwargs)
    return jax.process_index(), jax.process_count()


# ---------------------------------------------------------------------------------------------
# the compiled chunk program

def _one_sample(p, s, k, t_start, gains, refs, controller, config, conditioning=None):
    """The METRICS of one sample; with a :class:`ConditioningCheck` its twins run beside it
    (``conditioning.twin_window_means``) and ``zc_mean_spread`` / ``well_conditioned`` say
    whether its mean z_c is determined (NaN / True without the check)."""
    traj = run_from_rest(p, controller, gains, refs, k, s, config)
    out = sample_metrics(traj, p.stroke, t_start, config.dt)
    if conditioning is None:
        return out
    twins = twin_window_means(p, controller, gains, refs, k, s, t_start, config, conditioning)
    spread = relative_spread(out["zc_mean"], twins)
    out["zc_mean_spread"] = spread
    out["well_conditioned"] = ~(spread > conditioning.tolerance)  # NaN (diverged): no verdict
    return out


@functools.partial(jax.jit, static_argnames=("controller", "config", "mesh", "conditioning"))
def _chunk(params_b, sensors_b, keys_b, t_start, gains, refs, *, controller: Controller,
           config: RolloutConfig, mesh: Mesh, conditioning: ConditioningCheck | None = None):
    """One chunk: the vmapped rollout of a batch, shard_mapped over ``mesh``'s sample axis.
    Compiled once per (controller, config, mesh, conditioning check, shapes): controllers,
    configs and checks are hashable values, so equal ones reuse jit's cache."""
    def sweep_chunk(params_b, sensors_b, keys_b, t_start, gains, refs):
        one = functools.partial(_one_sample, controller=controller, config=config,
                                conditioning=conditioning)
        return jax.vmap(one, in_axes=(0, 0, 0, None, None, None))(
            params_b, sensors_b, keys_b, t_start, gains, refs)

    batched, repl = P("samples"), P()
    return jax.shard_map(sweep_chunk, mesh=mesh,
                         in_specs=(batched, batched, batched, repl, repl, repl),
                         out_specs=batched, check_vma=False)(params_b, sensors_b, keys_b,
                                                             t_start, gains, refs)


class ChunkProgram(NamedTuple):
    """``program(params_b, sensors_b, keys_b, t_start, gains, refs) -> {metric: (B,)}`` for a
    batch B (a multiple of the mesh's devices), sharded over ``mesh``."""

    controller: Controller
    config: RolloutConfig
    mesh: Mesh
    conditioning: ConditioningCheck | None = None

    def __call__(self, params_b, sensors_b, keys_b, t_start, gains, refs):
        return _chunk(params_b, sensors_b, keys_b, t_start, gains, refs,
                      controller=self.controller, config=self.config, mesh=self.mesh,
                      conditioning=self.conditioning)


def chunk_program(controller: Controller, config: RolloutConfig, devices,
                  conditioning: ConditioningCheck | None = None) -> ChunkProgram:
    """The chunk program of ``controller``, ``config`` (and the conditioning check, if any)
    sharded over ``devices``; every chunk (and every sweep with an equal controller, config,
    check and horizon) reuses one compiled program (jit's own cache: no global cache here)."""
    return ChunkProgram(controller, config, Mesh(np.array(tuple(devices)), ("samples",)),
                        conditioning)


def _place(tree, mesh, spec):
    sharding = NamedSharding(mesh, spec)
    return jax.tree.map(lambda a: jax.device_put(a, sharding), tree)


# ---------------------------------------------------------------------------------------------
# results


@dataclasses.dataclass
class SweepResult:
    """The samples of a sweep (all arrays (n, ...), in sample order).

    metrics:  {name: (n,)} (see :mod:`ups3s_jax.sweeps.metrics`; NaN where not done), plus
              "refined_substeps" (n,) when the sweep refined samples (0: the sweep's step)
    values:   {target: (n,) or (n, 3)} the varied values (absolute)
    grid_index, mc_index: (n,) ints; process_index: (n,) the process that computed each sample
    (-1 where not done); done: (n,) bool; config: the definition (as in config.json);
    timing: this invocation's wall time, samples computed, rate.
    """

    spec: SweepSpec
    metrics: dict
    values: dict
    grid_index: np.ndarray
    mc_index: np.ndarray
    process_index: np.ndarray
    done: np.ndarray
    config: dict
    timing: dict = dataclasses.field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(self.done.shape[0])

    @property
    def complete(self) -> bool:
        return bool(np.all(self.done))

    @property
    def diverged(self) -> np.ndarray:
        return self.done & self.metrics["diverged"].astype(bool)

    @property
    def failed(self) -> np.ndarray:
        """Diverged or touched an end stop."""
        return self.done & (self.metrics["diverged"].astype(bool)
                            | self.metrics["end_stop"].astype(bool))

    def ok(self) -> np.ndarray:
        """Done and not diverged."""
        return self.done & ~self.metrics["diverged"].astype(bool)

    def trusted(self) -> np.ndarray:
        """Done, not diverged and resolved by the step's accuracy diagnostic: the samples the
        statistics and the distribution plots average over."""
        return self.ok() & ~_unresolved(self.metrics)

    def summary(self) -> dict:
        return summarize(self)

    def grid_stat(self, metric: str = "zc_mean", stat: str = "mean") -> np.ndarray:
        """``stat`` (mean, median, max, p95, std, or "diverged_fraction", "end_stop_fraction",
        "saturated_fraction", "failed_fraction", "unresolved_fraction") of a metric over the
        replicates of each grid point, diverged and unresolved samples excluded from the numeric
        statistics (``trusted``); grid shape (NaN where a cell has no trusted sample)."""
        shape = self.spec.grid_shape or ()
        nrep = self.spec.n_samples
        done = self.done.reshape(shape + (nrep,))
        flags = {
            "diverged_fraction": self.metrics["diverged"],
            "end_stop_fraction": self.metrics["end_stop"],
            "saturated_fraction": self.metrics["saturation_time"] > 0,
            "failed_fraction": self.failed,
            "unresolved_fraction": self.ok() & ~self.trusted(),
        }
        if metric in flags:  # grid_stat("diverged_fraction") reads as the stat
            stat = metric
        if stat in flags:
            f = np.asarray(flags[stat], float).reshape(shape + (nrep,))
            with np.errstate(invalid="ignore"):
                return np.where(done.sum(-1) > 0,
                                np.sum(np.where(done, f, 0), -1) / np.maximum(done.sum(-1), 1),
                                np.nan)
        x = np.where(self.trusted(), self.metrics[metric], np.nan).reshape(shape + (nrep,))
        fn = {"mean": np.nanmean, "median": np.nanmedian, "max": np.nanmax, "std": np.nanstd,
              "p95": lambda a, axis: np.nanpercentile(a, 95, axis=axis)}
        if stat not in fn:
            raise ValueError(f"stat = {stat!r} is not allowed: must be one of "
                             f"{sorted(fn) + sorted(flags)}")
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return fn[stat](x, axis=-1)

    def grid_values(self, target: str) -> np.ndarray:
        """The grid axis values of ``target`` (absolute; component 0 for a whole vector leaf)."""
        for i, (name, _) in enumerate(self.spec.grid):
            if name == parse_target(target).name:
                shape = self.spec.grid_shape
                v = self.values[name].reshape(shape + (self.spec.n_samples,)
                                              + self.values[name].shape[1:])
                sl = [0] * len(shape)
                sl[i] = slice(None)
                out = v[tuple(sl) + (0,)]
                return out if out.ndim == 1 else out[:, 0]
        raise ValueError(f"{target!r} is not a grid axis of this sweep "
                         f"(axes: {[k for k, _ in self.spec.grid]})")

    def to_csv(self, path) -> pathlib.Path:
        """The per-sample table: sample, grid_index, mc_index, done, process_index, the varied
        values (a vector target as one column per component) and every metric; SI units, a
        header line first. Written atomically."""
        cols = {"sample": np.arange(self.n), "grid_index": self.grid_index,
                "mc_index": self.mc_index, "done": self.done.astype(int),
                "process_index": self.process_index}
        for k, v in self.values.items():
            v = np.asarray(v, float)
            if v.ndim == 1:
                cols[k] = v
            else:
                for i in range(v.shape[1]):
                    cols[f"{k}[{i}]"] = v[:, i]
        for k, v in self.metrics.items():
            cols[k] = np.asarray(v, float)
        with atomic_open(path, "w") as fh:
            fh.write(",".join(cols) + "\n")
            np.savetxt(fh, np.column_stack(list(cols.values())), delimiter=",", fmt="%.17g")
        return pathlib.Path(path)

    def save(self, out_dir) -> list[pathlib.Path]:
        """Write results.npz (with the sweep's definition and provenance as JSON, entry
        ``config_json``), samples.csv and summary.json into ``out_dir``."""
        out = pathlib.Path(out_dir)
        arrays = {f"metric/{k}": v for k, v in self.metrics.items()}
        arrays.update({f"value/{k}": v for k, v in self.values.items()})
        arrays.update(sample_index=np.arange(self.n), grid_index=self.grid_index,
                      mc_index=self.mc_index, process_index=self.process_index, done=self.done,
                      config_json=np.asarray(json.dumps(self.config, default=_json)))
        npz = out / "results.npz"
        atomic_savez(npz, arrays)
        csv = self.to_csv(out / "samples.csv")
        summ = out / "summary.json"
        atomic_write_text(summ, json.dumps({**self.config, "summary": self.summary(),
                                        "timing": self.timing}, indent=2, default=_json))
        return [npz, csv, summ]


def _json(x):
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(type(x))


def _stats(x: np.ndarray) -> dict:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"n": 0}
    q = np.percentile(x, [5, 50, 95])
    return {"n": int(x.size), "mean": float(x.mean()), "std": float(x.std()),
            "min": float(x.min()), "p05": float(q[0]), "median": float(q[1]),
            "p95": float(q[2]), "max": float(x.max())}




def summarize(result: SweepResult, list_limit: int = 1000) -> dict:
    """Statistics over the trusted samples: done, not diverged and resolved by the step's
    accuracy diagnostic. Diverged samples are failures, unresolved ones are numbers the step
    cannot vouch for: both are counted and listed, never averaged in (``metrics_all`` gives the
    statistics with the unresolved samples included, for comparison). Also failure counts and
    the worst samples."""
    m, done, ok = result.metrics, result.done, result.ok()
    div = result.diverged
    end = done & m["end_stop"].astype(bool)
    sat = done & (m["saturation_time"] > 0)
    unresolved = ok & _unresolved(m)
    # results saved before the conditioning check have neither metric
    ill = ok & ~np.asarray(m.get("well_conditioned", np.ones(result.n, bool))).astype(bool)
    spread = np.asarray(m.get("zc_mean_spread", np.full(result.n, np.nan)), float)
    checked = bool(np.any(done & np.isfinite(spread)))
    trusted = result.trusted()
    refined = done & (np.asarray(m.get("refined_substeps", np.zeros(result.n))) > 0)
    out = {
        "n_samples": result.n,
        "n_done": int(done.sum()),
        "complete": result.complete,
        "n_diverged": int(div.sum()),
        "n_end_stop": int(end.sum()),
        "n_saturated": int(sat.sum()),
        "n_failed": int(result.failed.sum()),
        "n_unresolved": int(unresolved.sum()),
        "n_refined": int(refined.sum()),
        "refined_samples": np.flatnonzero(refined)[:list_limit].tolist(),
        "refine_substeps": int(np.max(m["refined_substeps"])) if refined.any() else 0,
        "unresolved_samples": np.flatnonzero(unresolved)[:list_limit].tolist(),
        "unresolved_definition": "the rollout's local error estimate above "
                                 "rollout.RESOLVED_ERROR at some tick (refined or not; "
                                 "docs/model.md section 6)",
        "conditioning_checked": checked,
        "n_ill_conditioned": int(ill.sum()) if checked else None,
        "ill_conditioned_samples": np.flatnonzero(ill)[:list_limit].tolist() if checked
        else None,
        "ill_conditioned_definition": "mean z_c moved by more than the conditioning check's "
                                      "tolerance by a twin whose start yaw is offset by a few "
                                      "1e-5 rad (ups3s_jax.conditioning; kept in the "
                                      "statistics as one draw of a sensitive loop)",
        "failure_definition": "diverged or end-stop contact (displacement outside [0, S])",
        "statistics_exclude": "diverged and unresolved samples (and samples not yet done)",
        "diverged_samples": np.flatnonzero(div)[:list_limit].tolist(),
        "end_stop_samples": np.flatnonzero(end)[:list_limit].tolist(),
        "metrics": {k: _stats(np.where(trusted, np.asarray(m[k], float), np.nan))
                    for k in METRICS if k not in BOOL_METRICS + ("first_bad_time",) and k in m},
    }
    if unresolved.any():
        out["metrics_all"] = {k: _stats(np.where(ok, np.asarray(m[k], float), np.nan))
                              for k in METRICS
                              if k not in BOOL_METRICS + ("first_bad_time",) and k in m}
    if div.any():
        out["first_bad_time_of_diverged"] = _stats(np.where(div, m["first_bad_time"], np.nan))
        out["diverged_values"] = {k: v[div][:20].tolist() for k, v in result.values.items()}
    zc = np.where(ok, m["zc_mean"], -np.inf)
    worst = np.argsort(-zc)[:5]
    out["worst_zc_mean"] = [{"sample": int(i), "zc_mean": float(m["zc_mean"][i]),
                             "resolved": bool(not unresolved[i]),
                             **{k: np.asarray(v[i]).tolist() for k, v in result.values.items()}}
                            for i in worst if np.isfinite(zc[i])]
    return out


# ---------------------------------------------------------------------------------------------
# definition and fingerprint


def _fingerprint(definition: dict) -> str:
    text = json.dumps(definition, sort_keys=True, default=_json)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _diff(a: dict, b: dict, prefix="") -> list[str]:
    keys = []
    for k in sorted(set(a) | set(b)):
        if isinstance(a.get(k), dict) and isinstance(b.get(k), dict):
            keys += _diff(a[k], b[k], f"{prefix}{k}.")
        elif json.dumps(a.get(k), default=_json) != json.dumps(b.get(k), default=_json):
            keys.append(prefix + k)
    return keys


def _resolve_gains(controller: Controller, gains):
    """(gains, source) validated: hand-set if None, a {name: value} dict or a gains-file dict,
    or the controller's gains type."""
    if gains is None:
        return controller.default_gains(), "hand-set"
    if isinstance(gains, dict):
        values = gains.get("gains", gains)
        named = gains.get("controller")
        if named is not None and named != controller.name:
            raise ValueError(f"gains for controller {named!r} given to controller "
                             f"{controller.name!r}")
        return gains_from_dict(controller, values), "given"
    return validate_gains(gains, controller=controller), "given"


def _params_dict(p: Params) -> dict:
    return {f: np.asarray(getattr(p, f)).tolist() for f in PARAM_FIELDS}


def _reference_id(reference: Reference, paper: bool) -> dict:
    arr = np.concatenate([np.asarray(reference.t, np.float64).ravel(),
                          np.asarray(reference.q, np.float64).ravel(),
                          np.asarray(reference.qdot, np.float64).ravel()])
    return {"kind": "paper_motion" if paper else "custom", "n": int(reference.t.shape[0]),
            "t_first_s": float(np.asarray(reference.t)[0]),
            "t_last_s": float(np.asarray(reference.t)[-1]),
            "sha256": hashlib.sha256(arr.tobytes()).hexdigest()[:16]}


# ---------------------------------------------------------------------------------------------
# stage 1: resolve and validate the inputs


class SweepInputs(NamedTuple):
    """Everything a sweep runs with, resolved and validated (:func:`resolve_inputs`)."""

    spec: SweepSpec
    controller: Controller
    gains: Any
    gains_source: str
    nominal: Params
    sensors: SensorConfig
    config: RolloutConfig
    reference: Reference
    paper: bool
    t_start: float
    chunk_size: int
    dtype: Any
    conditioning: ConditioningCheck | None = None


def resolve_inputs(spec: SweepSpec, controller, gains, *, duration: float,
                   reference: Reference | None, t_start: float, sensors: SensorConfig | None,
                   config: RolloutConfig, nominal: Params | None, chunk_size,
                   max_chunks=None, conditioning: ConditioningCheck | None = None
                   ) -> SweepInputs:
    """Defaults filled in and every input checked, every sample included (block by block, so
    memory stays bounded): ``ValueError`` naming the field, value and sample."""
    nominal = default_params() if nominal is None else nominal
    validate_params(nominal)
    sensors = SensorConfig() if sensors is None else sensors
    spec.check(nominal, sensors)
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) \
            or chunk_size < 1:
        raise ValueError(f"chunk_size = {chunk_size!r} is not allowed: must be an integer >= 1")
    chunk_size = int(chunk_size)
    if max_chunks is not None and (not isinstance(max_chunks, (int, np.integer))
                                   or max_chunks < 0):
        raise ValueError(f"max_chunks = {max_chunks!r} is not allowed: must be an integer >= 0")
    config.plant.check()
    if conditioning is not None:
        if not isinstance(conditioning, ConditioningCheck):
            raise ValueError(f"conditioning = {conditioning!r} is not allowed: must be None or "
                             "a ups3s_jax.conditioning.ConditioningCheck")
        conditioning.check()
    if isinstance(controller, str):
        controller = get_controller(controller, config.dt)
    gains, gains_source = _resolve_gains(controller, gains)
    dtype = np.asarray(nominal.stroke).dtype
    paper = reference is None
    if paper:
        reference = paper_motion(control_times(duration, config.dt, dtype))
    check_reference(reference, nominal, dt=config.dt)
    t_first, t_last = float(np.asarray(reference.t)[0]), float(np.asarray(reference.t)[-1])
    if not np.isfinite(t_start) or not t_first <= t_start <= t_last:
        raise ValueError(f"t_start = {t_start!r} s is not allowed: the metric window must start "
                         f"within the run ({t_first:g} .. {t_last:g} s)")
    n = spec.size
    block = max(chunk_size, _VALIDATION_BLOCK)
    for start in range(0, n, block):
        idx = np.arange(start, min(n, start + block))
        pts = sample_points(spec, idx, nominal, sensors, dtype)
        validate_points(pts["values"], nominal, sensors, idx)
    return SweepInputs(spec, controller, gains, gains_source, nominal, sensors, config,
                       reference, paper, float(t_start), chunk_size, dtype, conditioning)


# ---------------------------------------------------------------------------------------------
# stage 2: plan (definition, fingerprint, chunks of this process)


class SweepPlan(NamedTuple):
    """definition (what config.json records) and its fingerprint; meta = definition +
    fingerprint + code version + seed; n samples in n_chunks chunks; ``mine`` the chunks this
    process runs (c % process_count == rank); devices and the batch per call (the chunk size
    rounded up to the devices)."""

    definition: dict
    fingerprint: str
    meta: dict
    n: int
    n_chunks: int
    mine: tuple
    rank: int
    n_proc: int
    devices: tuple
    batch: int

    def chunk_indices(self, c: int, chunk_size: int) -> np.ndarray:
        return np.arange(c * chunk_size, min(self.n, (c + 1) * chunk_size))


def plan_sweep(inputs: SweepInputs, devices=None) -> SweepPlan:
    spec, config = inputs.spec, inputs.config
    definition = {
        "spec": spec.to_dict(),
        "n_samples_total": spec.size,
        "controller": inputs.controller.name,
        "gains": gains_to_dict(inputs.gains),
        "gains_source": inputs.gains_source,
        "nominal_params": _params_dict(inputs.nominal),
        "sensors": {k: float(v) for k, v in inputs.sensors._asdict().items()},
        "reference": _reference_id(inputs.reference, inputs.paper),
        "metric_window_start_s": inputs.t_start,
        "rollout": {"dt": config.dt, "substeps": config.substeps,
                    "plant_model": config.plant.model, "ideal_valve": config.plant.ideal_valve},
        "chunk_size": inputs.chunk_size,
        "dtype": str(inputs.dtype),
        "reference_planned_with": "nominal parameters",
        "xla": result_settings(),     # changes results at ~1e-14 (ups3s_jax/runtime.py)
    }
    if inputs.conditioning is not None:   # absent without the check: earlier folders resume
        definition["conditioning"] = {"yaw_offsets_rad": list(inputs.conditioning.yaw_offsets),
                                      "tolerance": inputs.conditioning.tolerance}
    fingerprint = _fingerprint(definition)
    meta = {**definition, "fingerprint": fingerprint, "code_version": code_version(),
            "seed": spec.seed}
    n = spec.size
    n_chunks = math.ceil(n / inputs.chunk_size)
    n_proc, rank = jax.process_count(), jax.process_index()
    devices = tuple(jax.local_devices() if devices is None else devices)
    batch = math.ceil(inputs.chunk_size / len(devices)) * len(devices)
    # a chunk holds `batch` rollouts (each with its twins) at once: refuse one that cannot fit
    # before anything runs
    twins = 0 if inputs.conditioning is None else len(inputs.conditioning.yaw_offsets)
    check_rollout_memory(int(inputs.reference.t.shape[0]), config.dt, inputs.dtype,
                         batch * (1 + twins))
    mine = tuple(c for c in range(n_chunks) if c % n_proc == rank)
    return SweepPlan(definition, fingerprint, meta, n, n_chunks, mine, rank, n_proc, devices,
                     batch)


# ---------------------------------------------------------------------------------------------
# stage 3: the store (config.json, chunk files, refined.npz, results)


class SweepInterrupted(KeyboardInterrupt):
    """Ctrl-C during a sweep; ``summary`` says what was saved and how to go on."""

    def __init__(self, summary: str, chunks_saved: int):
        super().__init__(summary)
        self.summary = summary
        self.chunks_saved = chunks_saved


def _default_log(message: str) -> None:
    import sys

    print(f"sweep: {message}", file=sys.stderr, flush=True)


def _digest(data: dict) -> str:
    """sha256 of a chunk's arrays (names, dtypes, shapes, bytes), the fingerprint included."""
    h = hashlib.sha256()
    for k in sorted(data):
        if k == "digest":
            continue
        a = np.ascontiguousarray(np.asarray(data[k]))
        h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


class SweepStore:
    """The sweep's folder: config.json, chunks/chunk_NNNNNN.npz, refined.npz, results.

    Every chunk file carries the sweep's fingerprint, its sample indices and a digest of its
    arrays. A chunk loaded on resume must match all three and its sample values; one that does
    not (another sweep's, edited, damaged) is recomputed and overwritten, and ``log`` says so by
    name. Every write is atomic (``ups3s_jax.io``)."""

    def __init__(self, out: pathlib.Path, plan: SweepPlan, log: Callable[[str], Any]):
        self.out, self.plan, self.log = out, plan, log

    # -- paths
    @property
    def chunk_dir(self) -> pathlib.Path:
        return self.out / CHUNK_DIR

    def chunk_path(self, c: int) -> pathlib.Path:
        return self.chunk_dir / f"chunk_{c:06d}.npz"

    # -- chunks
    def load_chunk(self, c: int, idx: np.ndarray, expected_values: Callable[[], dict]):
        """The chunk's data, or None (missing, or not this sweep's: recomputed, with a
        message)."""
        path = self.chunk_path(c)
        if not path.exists():
            return None
        name = f"{CHUNK_DIR}/{path.name}"
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except Exception as err:  # noqa: BLE001 - a damaged file of any kind is recomputed
            self.log(f"{name} is damaged ({npz_damage(err)}); recomputing it")
            return None
        found = str(data["fingerprint"]) if "fingerprint" in data else None
        if found != self.plan.fingerprint:
            why = "has no sweep fingerprint (written by an older version)" if found is None \
                else f"belongs to another sweep (fingerprint {found}, this sweep " \
                     f"{self.plan.fingerprint})"
            self.log(f"{name} {why}; recomputing it")
            return None
        if "digest" not in data or str(data["digest"]) != _digest(data) \
                or not np.array_equal(data.get("sample_index"), idx) \
                or any(f"metric/{k}" not in data for k in METRICS):
            self.log(f"{name} was edited or is incomplete (its contents do not match its "
                     "digest or sample indices); recomputing it")
            return None
        for k, v in expected_values().items():
            if not np.array_equal(np.asarray(data.get(f"value/{k}")), np.asarray(v)):
                self.log(f"{name}: its sample values of {k} are not this sweep's; "
                         "recomputing it")
                return None
        return data

    def save_chunk(self, c: int, data: dict) -> None:
        data = {**data, "fingerprint": np.asarray(self.plan.fingerprint)}
        data["digest"] = np.asarray(_digest(data))
        atomic_savez(self.chunk_path(c), data)

    def chunks_on_disk(self) -> int:
        return len(list(self.chunk_dir.glob("chunk_*.npz")))

    # -- refinement
    @property
    def refined_path(self) -> pathlib.Path:
        return self.out / "refined.npz"

    def load_refined(self, substeps: int) -> dict:
        """{sample: {metric: value}} saved by an earlier refinement of this sweep with the same
        substeps; {} if none (a damaged or foreign file is recomputed, with a message)."""
        path = self.refined_path
        if not path.exists():
            return {}
        try:
            with np.load(path, allow_pickle=False) as z:
                found = str(z["fingerprint"]) if "fingerprint" in z.files else None
                if found != self.plan.fingerprint:
                    self.log(f"{path.name} belongs to another sweep; recomputing the refinement")
                    return {}
                if int(z["substeps"]) != substeps:
                    return {}
                return {int(i): {k: z[f"metric/{k}"][j] for k in METRICS}
                        for j, i in enumerate(z["sample_index"])}
        except Exception as err:  # noqa: BLE001 - damaged: recompute
            self.log(f"{path.name} is damaged ({npz_damage(err)}); recomputing the "
                     "refinement")
            return {}

    def save_refined(self, substeps: int, have: dict) -> None:
        order = sorted(have)
        atomic_savez(self.refined_path, {
            "fingerprint": np.asarray(self.plan.fingerprint), "substeps": np.asarray(substeps),
            "sample_index": np.asarray(order, np.int64),
            **{f"metric/{k}": np.asarray([have[i][k] for i in order]) for k in METRICS}})


def _clear(out: pathlib.Path) -> None:
    shutil.rmtree(out / CHUNK_DIR, ignore_errors=True)
    for f in ("results.npz", "summary.json", "refined.npz", "samples.csv"):
        (out / f).unlink(missing_ok=True)


def open_store(out_dir, plan: SweepPlan, resume: bool,
               log: Callable[[str], Any]) -> SweepStore | None:
    """The folder of the sweep, checked and prepared (None for an in-memory sweep).

    With ``resume`` a config.json of another sweep raises ``ValueError`` naming what differs; a
    damaged config.json is rewritten (the chunks are checked against the fingerprint anyway);
    without a config.json but with chunk files, the chunks are checked one by one. Without
    ``resume`` the folder's results are cleared first. Temporary files left by a killed run are
    removed (single process only: other processes may be writing theirs)."""
    if out_dir is None:
        return None
    out = pathlib.Path(out_dir)
    store = SweepStore(out, plan, log)
    cfg_path = out / "config.json"
    write_config = plan.rank == 0
    if plan.rank == 0:
        store.chunk_dir.mkdir(parents=True, exist_ok=True)
        if plan.n_proc == 1:
            for tmp in list(out.glob(".*.tmp")) + list(store.chunk_dir.glob(".*.tmp")):
                tmp.unlink(missing_ok=True)
    if resume and cfg_path.exists():
        try:
            old = json.loads(cfg_path.read_text())
            if not isinstance(old, dict):
                raise ValueError("not a JSON object")
        except (ValueError, UnicodeDecodeError) as err:
            log(f"{cfg_path} is damaged ({err}); rewriting it, and checking every chunk "
                "against this sweep's fingerprint")
            old = None
        if old is not None and old.get("fingerprint") != plan.fingerprint:
            changed = _diff({k: old.get(k) for k in plan.definition}, plan.definition)
            raise ValueError(f"{out} holds a different sweep (fingerprint "
                             f"{old.get('fingerprint')} != {plan.fingerprint}; differs in "
                             f"{changed[:8]}); use another out_dir or resume=False")
        write_config = write_config and old is None
    elif resume:
        if plan.rank == 0 and store.chunks_on_disk():
            log(f"{cfg_path} is missing; checking the chunk files in {store.chunk_dir} against "
                "this sweep's fingerprint")
    elif plan.rank == 0:
        _clear(out)
        store.chunk_dir.mkdir(parents=True, exist_ok=True)
    if write_config or (plan.rank != 0 and not cfg_path.exists()):
        atomic_write_text(cfg_path, json.dumps(plan.meta, indent=2, default=_json))
    if plan.n_proc > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(f"ups3s-sweep-start-{plan.fingerprint}")
    return store


# ---------------------------------------------------------------------------------------------
# stage 4: execute the chunks


class ChunkRunner:
    """Runs the samples ``idx`` through a chunk program: builds the batch of plants (padded
    with nominal plants to the call size), places it on the mesh, returns the metrics."""

    def __init__(self, inputs: SweepInputs, plan: SweepPlan):
        self.inputs, self.plan = inputs, plan
        self.program = chunk_program(inputs.controller, inputs.config, plan.devices,
                                     inputs.conditioning)
        mesh = self.program.mesh
        self.mesh = mesh
        self.t_start = _place(jnp.asarray(inputs.t_start, inputs.dtype), mesh, P())
        self.gains = _place(jax.tree.map(lambda a: jnp.asarray(a, inputs.dtype), inputs.gains),
                            mesh, P())
        self.refs = _place(reference_samples(inputs.reference, inputs.nominal), mesh, P())
        self.nominal_pad = apply_values({}, inputs.nominal, inputs.sensors, plan.batch)

    def points(self, idx) -> dict:
        i = self.inputs
        return sample_points(i.spec, idx, i.nominal, i.sensors, i.dtype)

    def compute(self, idx, program=None, size: int | None = None, pts=None):
        """(sample points, {metric: (len(idx),)}) of the samples ``idx`` as one call of
        ``size`` rows (default: the plan's batch; a multiple of the devices)."""
        i = self.inputs
        program = self.program if program is None else program
        size = self.plan.batch if size is None else size
        pts = self.points(idx) if pts is None else pts
        m = len(idx)
        pad = size - m
        pb, sb = apply_values(pts["values"], i.nominal, i.sensors, m)
        if pad:  # padding rows: the nominal plant (valid), dropped below
            pb = jax.tree.map(lambda a, b: np.concatenate([a, b[:pad]]), pb, self.nominal_pad[0])
            sb = jax.tree.map(lambda a, b: np.concatenate([a, b[:pad]]), sb, self.nominal_pad[1])
        keys = np.concatenate([pts["noise_keys"],
                               np.zeros((pad, pts["noise_keys"].shape[1]), np.uint32)])
        mesh = self.mesh
        res = program(_place(pb, mesh, P("samples")), _place(sb, mesh, P("samples")),
                      _place(jnp.asarray(keys), mesh, P("samples")), self.t_start, self.gains,
                      self.refs)
        res = jax.device_get(res)
        return pts, {k: np.asarray(v)[:m] for k, v in res.items()}


class LoopState(NamedTuple):
    """The chunk loop's state, passed explicitly from one chunk to the next: rows {chunk: data},
    chunks computed / loaded, samples computed, diverged count, time of the first chunk."""

    rows: dict
    computed: int = 0
    loaded: int = 0
    computed_samples: int = 0
    n_diverged: int = 0
    first_chunk_s: float | None = None


def _progress_info(state: LoopState, plan: SweepPlan, inputs: SweepInputs, elapsed: float):
    samples_done = sum(len(r["sample_index"]) for r in state.rows.values())
    rate = (state.computed_samples / elapsed) if state.computed_samples and elapsed > 0 \
        else float("nan")
    total_mine = sum(len(plan.chunk_indices(c, inputs.chunk_size)) for c in plan.mine)
    eta = (total_mine - samples_done) / rate if rate == rate and rate > 0 else float("nan")
    return {"chunks_done": len(state.rows), "chunks_total": len(plan.mine),
            "samples_done": samples_done, "n_samples": total_mine, "elapsed_s": elapsed,
            "samples_per_s": rate, "eta_s": eta, "n_diverged": state.n_diverged,
            "process_index": plan.rank, "process_count": plan.n_proc}


def load_saved_chunk(state: LoopState, c: int, runner: ChunkRunner,
                     store: SweepStore) -> tuple[LoopState, dict | None]:
    """Chunk ``c`` from the store into the state if it is this sweep's: (new state, None);
    else (state unchanged, the chunk's sample points, computed while checking it)."""
    idx = runner.plan.chunk_indices(c, runner.inputs.chunk_size)
    cache = {}

    def expected():
        cache["pts"] = runner.points(idx)
        return cache["pts"]["values"]

    data = store.load_chunk(c, idx, expected)
    if data is None:
        return state, cache.get("pts", {})
    return state._replace(rows={**state.rows, c: data}, loaded=state.loaded + 1,
                          n_diverged=state.n_diverged
                          + int(np.sum(data["metric/diverged"]))), None


def compute_chunk(state: LoopState, c: int, runner: ChunkRunner, store: SweepStore | None,
                  pts: dict | None = None) -> LoopState:
    """Run chunk ``c``, save it (atomically) and add it to the state."""
    plan = runner.plan
    idx = plan.chunk_indices(c, runner.inputs.chunk_size)
    t_chunk = time.perf_counter()
    pts, res = runner.compute(idx, pts=pts or None)
    m = len(idx)
    data = {"sample_index": idx, "grid_index": pts["grid_index"], "mc_index": pts["mc_index"],
            "process_index": np.full(m, plan.rank, np.int32)}
    data.update({f"metric/{k}": res[k] for k in METRICS})
    data.update({f"value/{k}": v for k, v in pts["values"].items()})
    if store is not None:
        store.save_chunk(c, data)
    first = state.first_chunk_s if state.first_chunk_s is not None \
        else time.perf_counter() - t_chunk
    return state._replace(rows={**state.rows, c: data}, computed=state.computed + 1,
                          computed_samples=state.computed_samples + m,
                          n_diverged=state.n_diverged + int(np.sum(data["metric/diverged"])),
                          first_chunk_s=first)


def execute_chunks(runner: ChunkRunner, store: SweepStore | None, resume: bool,
                   max_chunks: int | None, progress) -> tuple[LoopState, float]:
    """Load (resume) or run this process's chunks in order, stopping at the first chunk to
    compute once ``max_chunks`` new ones are done; (final state, loop wall time). Ctrl-C
    raises :class:`SweepInterrupted` saying how many chunks are saved."""
    state = LoopState(rows={})
    t_loop = time.perf_counter()
    try:
        for c in runner.plan.mine:
            pts = None
            if store is not None and resume:
                state, pts = load_saved_chunk(state, c, runner, store)
                if pts is None:
                    continue
            if max_chunks is not None and state.computed >= max_chunks:
                break
            state = compute_chunk(state, c, runner, store, pts)
            if progress is not None:
                progress(_progress_info(state, runner.plan, runner.inputs,
                                        time.perf_counter() - t_loop))
    except KeyboardInterrupt:
        if store is None:
            raise SweepInterrupted("interrupted: nothing saved (a sweep without an output "
                                   "folder)", 0) from None
        n = store.chunks_on_disk()
        raise SweepInterrupted(f"interrupted: {n} chunk(s) saved in {store.chunk_dir}; rerun "
                               "the same command to resume", n) from None
    return state, time.perf_counter() - t_loop


# ---------------------------------------------------------------------------------------------
# stage 5: gather (over processes) into a SweepResult


def gather_results(inputs: SweepInputs, plan: SweepPlan, state: LoopState,
                   gather: bool) -> tuple[np.ndarray, dict, dict, np.ndarray]:
    """(done (n,), metrics, values, process_index) of every sample, the other processes'
    samples included when ``gather`` (multihost ``process_allgather``)."""
    spec, n, chunk_size = inputs.spec, plan.n, inputs.chunk_size
    fields = ["sample_index", "grid_index", "mc_index", "process_index"] + \
        [f"metric/{k}" for k in METRICS] + [f"value/{k}" for k in spec.targets]
    rows = [state.rows[c] for c in sorted(state.rows)]

    def stacked(name):
        if rows:
            return np.concatenate([np.asarray(r[name]) for r in rows])
        shape = () if not name.startswith("value/") else parse_target(name[6:]).shape
        dt = np.int64 if not name.startswith(("metric/", "value/")) else np.float64
        return np.zeros((0,) + shape, dt)

    local = {k: stacked(k) for k in fields}
    if plan.n_proc > 1 and gather:
        from jax.experimental import multihost_utils

        width = math.ceil(plan.n_chunks / plan.n_proc) * chunk_size
        padded = {}
        for k, v in local.items():
            v = v.astype(np.float64) if v.dtype == bool else v
            fill = -1 if k == "sample_index" else 0
            padded[k] = np.concatenate([v, np.full((width - len(v),) + v.shape[1:], fill,
                                                   v.dtype)])
        allv = multihost_utils.process_allgather(padded, tiled=False)
        local = {k: np.asarray(v).reshape((-1,) + np.asarray(v).shape[2:]) for k, v in
                 allv.items()}
        keep = local["sample_index"] >= 0
        local = {k: v[keep] for k, v in local.items()}

    idx = local["sample_index"].astype(np.int64)
    if len(np.unique(idx)) != len(idx):
        raise RuntimeError("sweep: a sample was gathered twice (chunk assignment bug)")
    done = np.zeros(n, bool)
    done[idx] = True
    metrics = {}
    for k in METRICS:
        fill = False if k in BOOL_METRICS else np.nan
        a = np.full(n, fill, bool if k in BOOL_METRICS else np.float64)
        a[idx] = local[f"metric/{k}"]
        metrics[k] = a
    values = {}
    for k in spec.targets:
        a = np.full((n,) + parse_target(k).shape, np.nan)
        a[idx] = local[f"value/{k}"]
        values[k] = a
    if not done.all():  # fill in the (deterministic) values of the missing samples too
        missing = np.flatnonzero(~done)
        full_pts = sample_points(spec, missing, inputs.nominal, inputs.sensors,
                                 inputs.dtype)["values"]
        for k in spec.targets:
            values[k][missing] = full_pts[k]
    proc = np.full(n, -1, np.int32)
    proc[idx] = local["process_index"]
    return done, metrics, values, proc


# ---------------------------------------------------------------------------------------------
# stage 6: refine the samples the step may not resolve


def _unresolved(metrics) -> np.ndarray:
    """(n,) bool: the rollout's accuracy diagnostic flags the sample (metric ``resolved`` False:
    its local error estimate exceeded ``rollout.RESOLVED_ERROR`` even after the in-scan
    refinement); results saved before the diagnostic existed fall back to the former rule (a
    chamber below ``UNRESOLVED_PRESSURE_PA``). Diverged or not done: False (failures already)."""
    if "resolved" in metrics:
        done = np.isfinite(np.asarray(metrics["zc_mean_whole"], float))
        return done & ~np.asarray(metrics["resolved"]).astype(bool)
    low = np.nan_to_num(np.asarray(metrics["min_pressure"], float), nan=np.inf)
    return low < UNRESOLVED_PRESSURE_PA


def _needs_refinement(metrics) -> np.ndarray:
    """Samples to rerun with more substeps, the diagnostic's fallback: diverged, or flagged
    by :func:`_unresolved`."""
    return metrics["diverged"].astype(bool) | _unresolved(metrics)


def refine_results(metrics: dict, runner: ChunkRunner, store: SweepStore | None,
                   resume: bool, substeps: int) -> dict:
    """Rerun the samples :func:`_needs_refinement` selects with ``substeps`` RK4 substeps (same
    plants and noise keys) and put their metrics in place, with ``refined_substeps`` (n,)
    marking them; rows already in refined.npz (same sweep and substeps) are loaded, new ones
    saved after every batch. Returns the timing record. Single-process runs only."""
    t_ref = time.perf_counter()
    suspect = np.flatnonzero(_needs_refinement(metrics))
    n_dev = len(runner.plan.devices)
    size = min(runner.plan.batch, math.ceil(max(len(suspect), 1) / n_dev) * n_dev)
    have = store.load_refined(substeps) if (store is not None and resume) else {}
    todo = [int(i) for i in suspect if int(i) not in have]
    if todo:
        inputs = runner.inputs
        program = chunk_program(inputs.controller, inputs.config._replace(substeps=substeps),
                                runner.plan.devices, inputs.conditioning)
        for start in range(0, len(todo), size):
            idx = np.asarray(todo[start:start + size], np.int64)
            _, res = runner.compute(idx, program, size)
            for j, i in enumerate(idx):
                have[int(i)] = {k: res[k][j] for k in METRICS}
            if store is not None:
                store.save_refined(substeps, have)
    n = len(metrics["diverged"])
    metrics["refined_substeps"] = np.zeros(n)
    for k in METRICS:
        metrics[k][suspect] = np.asarray([have[int(i)][k] for i in suspect]).reshape(
            len(suspect))
    metrics["refined_substeps"][suspect] = substeps
    return {"substeps": int(substeps), "samples": int(len(suspect)),
            "wall_s": time.perf_counter() - t_ref}


# ---------------------------------------------------------------------------------------------
# run


def run_sweep(spec: SweepSpec, controller: str | Controller = "pid", gains=None, *,
              duration: float = 10.0, reference: Reference | None = None, t_start: float = 1.0,
              sensors: SensorConfig | None = None, config: RolloutConfig = RolloutConfig(),
              nominal: Params | None = None, chunk_size: int = 64, out_dir=None,
              resume: bool = True, max_chunks: int | None = None,
              progress: Callable[[dict], Any] | None = None, devices=None,
              gather: bool = True, refine_substeps: int | None = 8,
              log: Callable[[str], Any] | None = None,
              on_ready: Callable[[], Any] | None = None,
              conditioning: ConditioningCheck | None = None) -> SweepResult:
    """Run every sample of ``spec`` with ``controller`` and return a :class:`SweepResult`.

    Args:
      spec: the :class:`SweepSpec` (grid x Monte-Carlo replicates).
      controller: name ("pid", "joint", "compound") or a Controller (built from nominal params).
      gains: its gains (NamedTuple, or a dict / gains-JSON dict); hand-set if None.
      duration: s, of the paper motion (ignored when ``reference`` is given).
      reference: a Reference (default: the paper's motion over ``duration``).
      t_start: s, start of the metric window (default 1 s, model.md 8; whole-run values are also
        reported).
      sensors: nominal SensorConfig (default: the prototype); sensors.* targets vary it.
      config: RolloutConfig (static: dt, substeps, plant model).
      nominal: nominal Params (default ``default_params()``); targets vary it per sample.
      chunk_size: samples per compiled call (fixed; memory is bounded by one chunk).
      out_dir: folder for config.json, chunk files, results.npz, summary.json (None: in memory).
      resume: load finished chunks of the same sweep from ``out_dir`` (False: start over).
      max_chunks: stop after computing this many new chunks (per process): the result is
        partial (``complete`` False) and a rerun continues where it stopped.
      progress: called after every chunk with a dict (chunks_done, chunks_total, samples_done,
        n_samples, elapsed_s, samples_per_s, eta_s, n_diverged, process_index).
      devices: the local devices to shard a chunk over (default ``jax.local_devices()``).
      gather: with several processes, gather every process's samples (process_allgather) so
        the result (and the files written by process 0) hold all of them.
      log: called with a one-line message when the folder needs attention (a foreign, edited
        or damaged chunk recomputed, a damaged config.json or refined.npz); default: stderr.
      on_ready: called once every input is checked and the folder opened, before anything
        compiles (the command line announces its compiling there, after any refusal).
      refine_substeps: once every sample is done, rerun the samples the step may not resolve -
        diverged, or flagged by the rollout's accuracy diagnostic (metric ``resolved``) - with
        this many RK4 substeps
        per tick (same plants and noise keys) and report those results instead, marked in the
        ``refined_substeps`` metric (0: not rerun). None or 0, or no more substeps than
        ``config``: no refinement. Single-process runs only (a multi-process run reports the
        samples and leaves them). Saved in ``out_dir/refined.npz``, loaded again on resume.
      conditioning: a :class:`ups3s_jax.conditioning.ConditioningCheck` runs every sample with
        its twins (the start's yaw offset by a few 1e-5 rad; M extra rollouts per sample, in the
        same program) and fills the metrics ``zc_mean_spread`` and ``well_conditioned``: an
        ill-conditioned sample's mean z_c is not determined to the check's tolerance by any
        step (counted and listed in the summary, kept in the statistics as one draw of its
        loop). None (default): not checked (spread NaN, well_conditioned True).
    Raises: ValueError for a bad spec, an invalid sample (naming field and sample) or a
      different sweep already in ``out_dir``; :class:`SweepInterrupted` (a KeyboardInterrupt)
      on Ctrl-C, saying how many chunks are saved.

    The stages, each a small function: :func:`resolve_inputs` -> :func:`plan_sweep` ->
    :func:`open_store` -> :func:`execute_chunks` -> :func:`gather_results` ->
    :func:`refine_results`.
    """
    t_wall = time.perf_counter()
    log = _default_log if log is None else log
    inputs = resolve_inputs(spec, controller, gains, duration=duration, reference=reference,
                            t_start=t_start, sensors=sensors, config=config, nominal=nominal,
                            chunk_size=chunk_size, max_chunks=max_chunks,
                            conditioning=conditioning)
    plan = plan_sweep(inputs, devices)
    store = open_store(out_dir, plan, resume, log)
    if on_ready is not None:
        on_ready()
    runner = ChunkRunner(inputs, plan)
    state, loop_s = execute_chunks(runner, store, resume, max_chunks, progress)
    done, metrics, values, proc = gather_results(inputs, plan, state, gather)
    n = plan.n
    timing = {"wall_s": time.perf_counter() - t_wall, "loop_s": loop_s,
              "chunks_computed": state.computed, "chunks_loaded": state.loaded,
              "samples_computed": state.computed_samples,
              "samples_per_s": state.computed_samples / loop_s
              if loop_s > 0 and state.computed else None,
              "first_chunk_s": state.first_chunk_s, "devices": [str(d) for d in plan.devices],
              "n_local_devices": len(plan.devices), "process_count": plan.n_proc,
              "batch_per_call": plan.batch}
    result = SweepResult(inputs.spec, metrics, values, np.arange(n) // inputs.spec.n_samples,
                         np.arange(n) % inputs.spec.n_samples, proc, done, plan.meta, timing)
    if refine_substeps and refine_substeps > inputs.config.substeps and result.complete:
        if plan.n_proc > 1:
            n_suspect = int(np.sum(_needs_refinement(metrics)))
            timing["refinement"] = (f"skipped (multi-process run): {n_suspect} sample(s) "
                                    f"to rerun with --substeps {refine_substeps}")
        else:
            timing["refinement"] = refine_results(metrics, runner, store, resume,
                                                  int(refine_substeps))
            timing["wall_s"] = time.perf_counter() - t_wall
    if store is not None and plan.rank == 0 and result.complete and (gather or plan.n_proc == 1):
        result.save(store.out)
    return result


def load_sweep(out_dir) -> SweepResult:
    """A finished sweep from ``out_dir/results.npz`` (+ summary.json), or the chunks of an
    unfinished one (``done`` marks what is there)."""
    out = pathlib.Path(out_dir)
    cfg_path = out / "config.json"
    try:
        cfg = json.loads(cfg_path.read_text())
        spec = SweepSpec.from_dict(cfg["spec"])
    except FileNotFoundError:
        raise ValueError(f"{out}: no sweep there ({cfg_path.name} not found)") from None
    except (ValueError, UnicodeDecodeError, KeyError, TypeError) as err:
        raise ValueError(f"{cfg_path}: damaged ({type(err).__name__}: {err})") from None
    n = spec.size
    res_path = out / "results.npz"
    if res_path.exists():
        try:
            return _load_results(res_path, out, spec, cfg)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
            raise ValueError(f"{res_path}: damaged ({npz_damage(err)}); rerun the "
                             "sweep to rewrite it") from None
    done = np.zeros(n, bool)
    metrics = {k: np.full(n, False if k in BOOL_METRICS else np.nan,
                          bool if k in BOOL_METRICS else np.float64) for k in METRICS}
    values = {k: np.full((n,) + parse_target(k).shape, np.nan) for k in spec.targets}
    proc = np.full(n, -1, np.int32)
    for f in sorted((out / CHUNK_DIR).glob("chunk_*.npz")):
        with np.load(f, allow_pickle=False) as z:
            if "fingerprint" in z.files and str(z["fingerprint"]) != cfg.get("fingerprint"):
                continue            # another sweep's chunk: a resumed run recomputes it
            idx = z["sample_index"]
            done[idx] = True
            proc[idx] = z["process_index"]
            for k in METRICS:
                if f"metric/{k}" in z.files:   # chunks written before a metric existed
                    metrics[k][idx] = z[f"metric/{k}"]
            for k in spec.targets:
                values[k][idx] = z[f"value/{k}"]
    return SweepResult(spec, metrics, values, np.arange(n) // spec.n_samples,
                       np.arange(n) % spec.n_samples, proc, done, cfg, {})


def _load_results(res_path, out, spec, cfg) -> SweepResult:
    with np.load(res_path, allow_pickle=False) as z:
        metrics = {k[7:]: z[k] for k in z.files if k.startswith("metric/")}
        values = {k[6:]: z[k] for k in z.files if k.startswith("value/")}
        timing = {}
        if (out / "summary.json").exists():
            timing = json.loads((out / "summary.json").read_text()).get("timing", {})
        return SweepResult(spec, metrics, values, z["grid_index"], z["mc_index"],
                           z["process_index"], z["done"].astype(bool), cfg, timing)
