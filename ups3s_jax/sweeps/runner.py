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
  chunks/chunk_NNNNNN.npz   one per finished chunk (written atomically: temp file + rename)
  refined.npz        the samples rerun with ``refine_substeps`` (see :func:`run_sweep`)
  results.npz        all samples (when the sweep is complete)
  summary.json       config + the summary statistics + timing
  On a rerun with the same definition the finished chunks are loaded and only the missing ones
  run; a different definition in the same folder raises ``ValueError`` (use a new folder or
  ``resume=False`` to start over).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import pathlib
import shutil
import time
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from ..control import (Controller, gains_from_dict, gains_to_dict, get_controller,
                       validate_gains)
from ..params import Params, default_params, validate_params
from ..provenance import code_version
from ..plant import initial_state
from ..references import Reference, check_reference, paper_motion
from ..rollout import (UNRESOLVED_PRESSURE_PA, RolloutConfig, reference_samples,
                       run_closed_loop)
from ..sensors import SensorConfig
from ..simulation import control_times
from .metrics import BOOL_METRICS, METRICS, sample_metrics
from .spec import (PARAM_FIELDS, SweepSpec, apply_values, parse_target, sample_points,
                   validate_points)

__all__ = ["SweepResult", "run_sweep", "load_sweep", "initialize_distributed", "code_version",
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

def _one_sample(p, s, k, t_start, gains, refs, controller, config):
    state0 = initial_state(refs.q[0], p, config.plant)
    traj = run_closed_loop(p, controller, gains, refs, state0, k, s, config)
    return sample_metrics(traj, p.stroke, t_start, config.dt)


@functools.partial(jax.jit, static_argnames=("controller", "config", "mesh"))
def _chunk(params_b, sensors_b, keys_b, t_start, gains, refs, *, controller: Controller,
           config: RolloutConfig, mesh: Mesh):
    """One chunk: the vmapped rollout of a batch, shard_mapped over ``mesh``'s sample axis.
    Compiled once per (controller, config, mesh, shapes): controllers and configs are hashable
    values, so equal ones reuse jit's cache."""
    def sweep_chunk(params_b, sensors_b, keys_b, t_start, gains, refs):
        one = functools.partial(_one_sample, controller=controller, config=config)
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

    def __call__(self, params_b, sensors_b, keys_b, t_start, gains, refs):
        return _chunk(params_b, sensors_b, keys_b, t_start, gains, refs,
                      controller=self.controller, config=self.config, mesh=self.mesh)


def chunk_program(controller: Controller, config: RolloutConfig, devices) -> ChunkProgram:
    """The chunk program of ``controller`` and ``config`` sharded over ``devices``; every chunk
    (and every sweep with an equal controller, config and horizon) reuses one compiled
    program (jit's own cache: no global cache here)."""
    return ChunkProgram(controller, config, Mesh(np.array(tuple(devices)), ("samples",)))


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
        """Done and not diverged: the samples the statistics average over."""
        return self.done & ~self.metrics["diverged"].astype(bool)

    def summary(self) -> dict:
        return summarize(self)

    def grid_stat(self, metric: str = "zc_mean", stat: str = "mean") -> np.ndarray:
        """``stat`` (mean, median, max, p95, std, or "diverged_fraction", "end_stop_fraction",
        "saturated_fraction", "failed_fraction") of a metric over the replicates of each grid
        point, diverged samples excluded from the numeric statistics; grid shape (NaN where a
        cell has no valid sample)."""
        shape = self.spec.grid_shape or ()
        nrep = self.spec.n_samples
        done = self.done.reshape(shape + (nrep,))
        flags = {
            "diverged_fraction": self.metrics["diverged"],
            "end_stop_fraction": self.metrics["end_stop"],
            "saturated_fraction": self.metrics["saturation_time"] > 0,
            "failed_fraction": self.failed,
        }
        if metric in flags:  # grid_stat("diverged_fraction") reads as the stat
            stat = metric
        if stat in flags:
            f = np.asarray(flags[stat], float).reshape(shape + (nrep,))
            with np.errstate(invalid="ignore"):
                return np.where(done.sum(-1) > 0,
                                np.sum(np.where(done, f, 0), -1) / np.maximum(done.sum(-1), 1),
                                np.nan)
        x = np.where(self.ok(), self.metrics[metric], np.nan).reshape(shape + (nrep,))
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

    def save(self, out_dir) -> list[pathlib.Path]:
        """Write results.npz and summary.json into ``out_dir``."""
        out = pathlib.Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        arrays = {f"metric/{k}": v for k, v in self.metrics.items()}
        arrays.update({f"value/{k}": v for k, v in self.values.items()})
        arrays.update(sample_index=np.arange(self.n), grid_index=self.grid_index,
                      mc_index=self.mc_index, process_index=self.process_index, done=self.done)
        npz = out / "results.npz"
        _atomic_savez(npz, arrays)
        summ = out / "summary.json"
        _atomic_write(summ, json.dumps({**self.config, "summary": self.summary(),
                                        "timing": self.timing}, indent=2, default=_json))
        return [npz, summ]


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
    """Statistics over the done, non-diverged samples (diverged ones are failures, counted and
    listed, never averaged), failure counts and the worst samples."""
    m, done, ok = result.metrics, result.done, result.ok()
    div = result.diverged
    end = done & m["end_stop"].astype(bool)
    sat = done & (m["saturation_time"] > 0)
    unresolved = ok & _cavitation_unresolved(m)
    refined = done & (np.asarray(m.get("refined_substeps", np.zeros(result.n))) > 0)
    out = {
        "n_samples": result.n,
        "n_done": int(done.sum()),
        "complete": result.complete,
        "n_diverged": int(div.sum()),
        "n_end_stop": int(end.sum()),
        "n_saturated": int(sat.sum()),
        "n_failed": int(result.failed.sum()),
        "n_cavitation_unresolved": int(unresolved.sum()),
        "n_refined": int(refined.sum()),
        "refined_samples": np.flatnonzero(refined)[:list_limit].tolist(),
        "refine_substeps": int(np.max(m["refined_substeps"])) if refined.any() else 0,
        "cavitation_unresolved_samples": np.flatnonzero(unresolved)[:list_limit].tolist(),
        "failure_definition": "diverged or end-stop contact (displacement outside [0, S])",
        "statistics_exclude": "diverged samples (and samples not yet done)",
        "diverged_samples": np.flatnonzero(div)[:list_limit].tolist(),
        "end_stop_samples": np.flatnonzero(end)[:list_limit].tolist(),
        "metrics": {k: _stats(np.where(ok, np.asarray(m[k], float), np.nan))
                    for k in METRICS if k not in BOOL_METRICS + ("first_bad_time",)},
    }
    if div.any():
        out["first_bad_time_of_diverged"] = _stats(np.where(div, m["first_bad_time"], np.nan))
        out["diverged_values"] = {k: v[div][:20].tolist() for k, v in result.values.items()}
    zc = np.where(ok, m["zc_mean"], -np.inf)
    worst = np.argsort(-zc)[:5]
    out["worst_zc_mean"] = [{"sample": int(i), "zc_mean": float(m["zc_mean"][i]),
                             **{k: np.asarray(v[i]).tolist() for k, v in result.values.items()}}
                            for i in worst if np.isfinite(zc[i])]
    return out


# ---------------------------------------------------------------------------------------------
# files


def _atomic_write(path: pathlib.Path, text: str):
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _atomic_savez(path: pathlib.Path, arrays: dict):
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, path)


def _chunk_path(out: pathlib.Path, c: int) -> pathlib.Path:
    return out / CHUNK_DIR / f"chunk_{c:06d}.npz"


def _load_chunk(path: pathlib.Path, expected_index: np.ndarray):
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
    except Exception:  # a damaged file is recomputed
        return None
    if not np.array_equal(data.get("sample_index"), expected_index):
        return None
    if any(f"metric/{k}" not in data for k in METRICS):
        return None
    return data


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


# ---------------------------------------------------------------------------------------------
# run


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
    if not isinstance(gains, controller.gains_type):
        raise ValueError(f"gains of type {type(gains).__name__} given to controller "
                         f"{controller.name!r}: must be {controller.gains_type.__name__}")
    return validate_gains(gains), "given"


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


def run_sweep(spec: SweepSpec, controller: str | Controller = "pid", gains=None, *,
              duration: float = 10.0, reference: Reference | None = None, t_start: float = 1.0,
              sensors: SensorConfig | None = None, config: RolloutConfig = RolloutConfig(),
              nominal: Params | None = None, chunk_size: int = 64, out_dir=None,
              resume: bool = True, max_chunks: int | None = None,
              progress: Callable[[dict], Any] | None = None, devices=None,
              gather: bool = True, refine_substeps: int | None = 8) -> SweepResult:
    """Run every sample of ``spec`` with ``controller`` and return a :class:`SweepResult`.

    Args:
      spec: the :class:`SweepSpec` (grid x Monte-Carlo replicates).
      controller: name ("pid", "joint", "compound") or a Controller (built from nominal params).
      gains: its gains (NamedTuple, or a dict / gains-JSON dict); hand-set if None.
      duration: s, of the paper motion (ignored when ``reference`` is given).
      reference: a Reference (default: the paper's motion over ``duration``).
      t_start: s, start of the metric window (default 1 s, SPEC 5; whole-run values are also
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
      refine_substeps: once every sample is done, rerun the samples the step may not resolve -
        diverged, or a chamber below ``UNRESOLVED_PRESSURE_PA`` - with this many RK4 substeps
        per tick (same plants and noise keys) and report those results instead, marked in the
        ``refined_substeps`` metric (0: not rerun). None or 0, or no more substeps than
        ``config``: no refinement. Single-process runs only (a multi-process run reports the
        samples and leaves them). Saved in ``out_dir/refined.npz``, loaded again on resume.
    Raises: ValueError for a bad spec, an invalid sample (naming field and sample) or a
      different sweep already in ``out_dir``.
    """
    t_wall = time.perf_counter()
    nominal = default_params() if nominal is None else nominal
    validate_params(nominal)
    sensors = SensorConfig() if sensors is None else sensors
    spec.check(nominal, sensors)
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) \
            or chunk_size < 1:
        raise ValueError(f"chunk_size = {chunk_size!r} is not allowed: must be an integer >= 1")
    chunk_size = int(chunk_size)
    if max_chunks is not None and (not isinstance(max_chunks, (int, np.integer)) or max_chunks < 0):
        raise ValueError(f"max_chunks = {max_chunks!r} is not allowed: must be an integer >= 0")
    config.plant.check()
    if isinstance(controller, str):
        controller = get_controller(controller, config.dt)
    gains, gains_source = _resolve_gains(controller, gains)
    dtype = np.asarray(nominal.stroke).dtype
    paper = reference is None
    if paper:
        reference = paper_motion(control_times(duration, config.dt, dtype))
    check_reference(reference, nominal)
    t_last = float(np.asarray(reference.t)[-1])
    if not np.isfinite(t_start) or t_start > t_last:
        raise ValueError(f"t_start = {t_start!r} s is not allowed: the metric window must start "
                         f"within the run (0 .. {t_last:g} s)")

    n = spec.size
    n_chunks = math.ceil(n / chunk_size)

    # validate every sample before running anything (bounded memory: block by block)
    block = max(chunk_size, _VALIDATION_BLOCK)
    for start in range(0, n, block):
        idx = np.arange(start, min(n, start + block))
        pts = sample_points(spec, idx, nominal, sensors, dtype)
        validate_points(pts["values"], nominal, sensors, idx)

    definition = {
        "spec": spec.to_dict(),
        "n_samples_total": n,
        "controller": controller.name,
        "gains": gains_to_dict(gains),
        "gains_source": gains_source,
        "nominal_params": _params_dict(nominal),
        "sensors": {k: float(v) for k, v in sensors._asdict().items()},
        "reference": _reference_id(reference, paper),
        "metric_window_start_s": float(t_start),
        "rollout": {"dt": config.dt, "substeps": config.substeps, "plant_model": config.plant.model,
                    "ideal_valve": config.plant.ideal_valve},
        "chunk_size": chunk_size,
        "dtype": str(dtype),
        "reference_planned_with": "nominal parameters",
    }
    fingerprint = _fingerprint(definition)
    meta = {**definition, "fingerprint": fingerprint, "code_version": code_version(),
            "seed": spec.seed}

    # processes and devices
    n_proc, rank = jax.process_count(), jax.process_index()
    devices = tuple(jax.local_devices() if devices is None else devices)
    program = chunk_program(controller, config, devices)
    mesh = program.mesh
    n_dev = len(devices)
    batch = math.ceil(chunk_size / n_dev) * n_dev
    mine = [c for c in range(n_chunks) if c % n_proc == rank]

    out = None if out_dir is None else pathlib.Path(out_dir)
    if out is not None:
        (out / CHUNK_DIR).mkdir(parents=True, exist_ok=True)
        cfg_path = out / "config.json"
        if cfg_path.exists() and resume:
            old = json.loads(cfg_path.read_text())
            if old.get("fingerprint") != fingerprint:
                changed = _diff({k: old.get(k) for k in definition}, definition)
                raise ValueError(f"{out} holds a different sweep (fingerprint "
                                 f"{old.get('fingerprint')} != {fingerprint}; differs in "
                                 f"{changed[:8]}); use another out_dir or resume=False")
        else:
            if not resume and rank == 0:
                shutil.rmtree(out / CHUNK_DIR, ignore_errors=True)
                for f in ("results.npz", "summary.json"):
                    (out / f).unlink(missing_ok=True)
                (out / CHUNK_DIR).mkdir(parents=True, exist_ok=True)
            if rank == 0 or not cfg_path.exists():
                _atomic_write(cfg_path, json.dumps(meta, indent=2, default=_json))
        if n_proc > 1:
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices(f"ups3s-sweep-start-{fingerprint}")

    # per-process buffers
    local_rows: dict[int, dict] = {}
    nominal_pad = None
    t_start_arr = _place(jnp.asarray(t_start, dtype), mesh, P())
    gains_dev = _place(jax.tree.map(lambda a: jnp.asarray(a, dtype), gains), mesh, P())
    refs_dev = _place(reference_samples(reference, nominal), mesh, P())
    computed = loaded = 0
    first_chunk_s = None
    t_loop = time.perf_counter()
    n_div = 0

    def report():
        if progress is None:
            return
        done_c = len(local_rows)
        samples_done = sum(len(r["sample_index"]) for r in local_rows.values())
        elapsed = time.perf_counter() - t_loop
        rate = (computed_samples / elapsed) if computed_samples and elapsed > 0 else float("nan")
        total_mine = sum(min(n, (c + 1) * chunk_size) - c * chunk_size for c in mine)
        eta = (total_mine - samples_done) / rate if rate == rate and rate > 0 else float("nan")
        progress({"chunks_done": done_c, "chunks_total": len(mine), "samples_done": samples_done,
                  "n_samples": total_mine, "elapsed_s": elapsed, "samples_per_s": rate,
                  "eta_s": eta, "n_diverged": n_div, "process_index": rank,
                  "process_count": n_proc})

    def compute(idx, prog, size=None):
        """(sample points, {metric: (len(idx),) array}) of the samples ``idx`` run by ``prog``
        as one call of ``size`` rows (default: the chunk batch; a multiple of the devices)."""
        nonlocal nominal_pad
        size = batch if size is None else size
        pts = sample_points(spec, idx, nominal, sensors, dtype)
        m = len(idx)
        pad = size - m
        pb, sb = apply_values(pts["values"], nominal, sensors, m)
        if pad:  # padding rows: the nominal plant (valid), dropped below
            if nominal_pad is None:
                nominal_pad = apply_values({}, nominal, sensors, batch)
            pb = jax.tree.map(lambda a, b: np.concatenate([a, b[:pad]]), pb, nominal_pad[0])
            sb = jax.tree.map(lambda a, b: np.concatenate([a, b[:pad]]), sb, nominal_pad[1])
        keys = np.concatenate([pts["noise_keys"],
                               np.zeros((pad, pts["noise_keys"].shape[1]), np.uint32)])
        res = prog(_place(pb, mesh, P("samples")), _place(sb, mesh, P("samples")),
                   _place(jnp.asarray(keys), mesh, P("samples")), t_start_arr, gains_dev,
                   refs_dev)
        res = jax.device_get(res)
        return pts, {k: np.asarray(v)[:m] for k, v in res.items()}

    computed_samples = 0
    for c in mine:
        idx = np.arange(c * chunk_size, min(n, (c + 1) * chunk_size))
        if out is not None and resume:
            data = _load_chunk(_chunk_path(out, c), idx)
            if data is not None:
                local_rows[c] = data
                loaded += 1
                n_div += int(np.sum(data["metric/diverged"]))
                continue
        if max_chunks is not None and computed >= max_chunks:
            break
        t_chunk = time.perf_counter()
        m = len(idx)
        pts, res = compute(idx, program)
        data = {"sample_index": idx, "grid_index": pts["grid_index"],
                "mc_index": pts["mc_index"], "process_index": np.full(m, rank, np.int32)}
        data.update({f"metric/{k}": res[k] for k in METRICS})
        data.update({f"value/{k}": v for k, v in pts["values"].items()})
        if out is not None:
            _atomic_savez(_chunk_path(out, c), data)
        local_rows[c] = data
        computed += 1
        computed_samples += m
        n_div += int(np.sum(data["metric/diverged"]))
        if first_chunk_s is None:
            first_chunk_s = time.perf_counter() - t_chunk
        report()
    loop_s = time.perf_counter() - t_loop

    # assemble (and gather over processes)
    fields = ["sample_index", "grid_index", "mc_index", "process_index"] + \
        [f"metric/{k}" for k in METRICS] + [f"value/{k}" for k in spec.targets]
    rows = [local_rows[c] for c in sorted(local_rows)]

    def stacked(name):
        if rows:
            return np.concatenate([np.asarray(r[name]) for r in rows])
        shape = () if not name.startswith("value/") else parse_target(name[6:]).shape
        dt = np.int64 if not name.startswith(("metric/", "value/")) else np.float64
        return np.zeros((0,) + shape, dt)

    local = {k: stacked(k) for k in fields}
    if n_proc > 1 and gather:
        from jax.experimental import multihost_utils

        width = math.ceil(n_chunks / n_proc) * chunk_size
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
        shape = parse_target(k).shape
        a = np.full((n,) + shape, np.nan)
        a[idx] = local[f"value/{k}"]
        values[k] = a
    if not done.all():  # fill in the (deterministic) values of the missing samples too
        missing = np.flatnonzero(~done)
        full_pts = sample_points(spec, missing, nominal, sensors, dtype)["values"]
        for k in spec.targets:
            values[k][missing] = full_pts[k]
    gi = np.arange(n) // spec.n_samples
    mi = np.arange(n) % spec.n_samples
    proc = np.full(n, -1, np.int32)
    proc[idx] = local["process_index"]
    wall = time.perf_counter() - t_wall
    timing = {"wall_s": wall, "loop_s": loop_s, "chunks_computed": computed,
              "chunks_loaded": loaded, "samples_computed": computed_samples,
              "samples_per_s": computed_samples / loop_s if loop_s > 0 and computed else None,
              "first_chunk_s": first_chunk_s, "devices": [str(d) for d in devices],
              "n_local_devices": n_dev, "process_count": n_proc, "batch_per_call": batch}
    result = SweepResult(spec, metrics, values, gi, mi, proc, done, meta, timing)
    if refine_substeps and refine_substeps > config.substeps and result.complete:
        suspect = np.flatnonzero(_needs_refinement(metrics))
        if n_proc > 1:
            timing["refinement"] = (f"skipped (multi-process run): {len(suspect)} sample(s) "
                                    f"to rerun with --substeps {refine_substeps}")
        else:
            t_ref = time.perf_counter()
            # one call shape: the suspects rounded up to the devices, at most a chunk batch
            size = min(batch, math.ceil(max(len(suspect), 1) / n_dev) * n_dev)
            refined = _refine(suspect, refine_substeps, out, resume, size,
                              lambda idx, prog: compute(idx, prog, size)[1],
                              lambda: chunk_program(controller,
                                                    config._replace(substeps=refine_substeps),
                                                    devices))
            metrics["refined_substeps"] = np.zeros(n)
            for k in METRICS:
                metrics[k][suspect] = refined[k]
            metrics["refined_substeps"][suspect] = refine_substeps
            timing["refinement"] = {"substeps": int(refine_substeps),
                                    "samples": int(len(suspect)),
                                    "wall_s": time.perf_counter() - t_ref}
            timing["wall_s"] = time.perf_counter() - t_wall
    if out is not None and rank == 0 and result.complete and (gather or n_proc == 1):
        result.save(out)
    return result


def _cavitation_unresolved(metrics) -> np.ndarray:
    """(n,) bool: a chamber went below UNRESOLVED_PRESSURE_PA (NaN, i.e. diverged or not done:
    False)."""
    low = np.nan_to_num(np.asarray(metrics["min_pressure"], float), nan=np.inf)
    return low < UNRESOLVED_PRESSURE_PA


def _needs_refinement(metrics) -> np.ndarray:
    """Samples the rollout's fixed step may not resolve: diverged, or a chamber pressure below
    UNRESOLVED_PRESSURE_PA (benchmarks/results/step_convergence.md)."""
    return metrics["diverged"].astype(bool) | _cavitation_unresolved(metrics)


def _refine(samples, substeps, out, resume, batch, compute, make_program) -> dict:
    """Metrics of ``samples`` rerun with ``substeps``; rows already in ``out/refined.npz``
    (same substeps) are loaded, new ones appended there after every batch."""
    path = None if out is None else out / "refined.npz"
    have: dict[int, dict] = {}
    if path is not None and resume and path.exists():
        with np.load(path) as z:
            if int(z["substeps"]) == substeps:
                for j, i in enumerate(z["sample_index"]):
                    have[int(i)] = {k: z[f"metric/{k}"][j] for k in METRICS}
    todo = [int(i) for i in samples if int(i) not in have]
    program = make_program() if todo else None
    for start in range(0, len(todo), batch):
        idx = np.asarray(todo[start:start + batch], np.int64)
        res = compute(idx, program)
        for j, i in enumerate(idx):
            have[int(i)] = {k: res[k][j] for k in METRICS}
        if path is not None:
            order = sorted(have)
            _atomic_savez(path, {"substeps": np.asarray(substeps),
                                 "sample_index": np.asarray(order, np.int64),
                                 **{f"metric/{k}": np.asarray([have[i][k] for i in order])
                                    for k in METRICS}})
    return {k: np.asarray([have[int(i)][k] for i in samples]).reshape(len(samples))
            for k in METRICS}


def load_sweep(out_dir) -> SweepResult:
    """A finished sweep from ``out_dir/results.npz`` (+ summary.json), or the chunks of an
    unfinished one (``done`` marks what is there)."""
    out = pathlib.Path(out_dir)
    cfg = json.loads((out / "config.json").read_text())
    spec = SweepSpec.from_dict(cfg["spec"])
    n = spec.size
    res_path = out / "results.npz"
    if res_path.exists():
        with np.load(res_path) as z:
            metrics = {k[7:]: z[k] for k in z.files if k.startswith("metric/")}
            values = {k[6:]: z[k] for k in z.files if k.startswith("value/")}
            timing = {}
            if (out / "summary.json").exists():
                timing = json.loads((out / "summary.json").read_text()).get("timing", {})
            return SweepResult(spec, metrics, values, z["grid_index"], z["mc_index"],
                               z["process_index"], z["done"].astype(bool), cfg, timing)
    done = np.zeros(n, bool)
    metrics = {k: np.full(n, False if k in BOOL_METRICS else np.nan,
                          bool if k in BOOL_METRICS else np.float64) for k in METRICS}
    values = {k: np.full((n,) + parse_target(k).shape, np.nan) for k in spec.targets}
    proc = np.full(n, -1, np.int32)
    for f in sorted((out / CHUNK_DIR).glob("chunk_*.npz")):
        with np.load(f) as z:
            idx = z["sample_index"]
            done[idx] = True
            proc[idx] = z["process_index"]
            for k in METRICS:
                metrics[k][idx] = z[f"metric/{k}"]
            for k in spec.targets:
                values[k][idx] = z[f"value/{k}"]
    return SweepResult(spec, metrics, values, np.arange(n) // spec.n_samples,
                       np.arange(n) % spec.n_samples, proc, done, cfg, {})
