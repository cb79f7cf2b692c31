"""Settings of ``ups3s tune``: defaults, a TOML file, command-line overrides, all validated.

A TOML file holds any of these keys (all optional; the values shown are the defaults)::

    controller = "compound"       # pid, joint or compound
    horizon = 4.0                 # s of paper motion per tuning rollout
    method = "default"            # default (measured best: docs/tuning.md), adam, lbfgs,
                                  # gauss-newton, nelder-mead, cma-es
    max_time_s = 15.0             # wall seconds of tuning per controller, compile excluded
                                  # (0: no time budget)
    max_evals = 0                 # objective evaluations per controller (0: no such budget)
    steps = 30                    # Adam's steps when there is no budget at all
    starts = 1                    # Adam multi-start: starts optimised together (vmapped)
    start_sigma = 0.3             # spread of the random starts, log space
    seed = 0
    sensors = "prototype"         # prototype (noise + quantisation, fresh key per step) or ideal
    grad_mode = "forward"         # forward (jacfwd) or reverse (jax.grad)
    free = []                     # free gains; [] = the controller's default set
    bound_mode = "sigmoid"        # sigmoid or clip
    yaw = "auto"                  # how the yaw mode is kept from ringing: "constraint"
                                  # (yaw damping >= -0.04 as a hard limit, no yaw-rate loss
                                  # term, positive gains bounded to [x/10, x10] of hand-set),
                                  # "rate-term" (the loss's yaw-rate term), "auto" (constraint
                                  # for compound and compound_ff, rate-term otherwise;
                                  # docs/tuning.md, "Yaw-rate term or yaw-damping constraint")
    pid_baseline = false          # also tune PID the same way, for the table (doubles the
                                  # compile time: off by default, docs/tuning.md)
    eval_duration = 10.0          # s of the before/after evaluation rollouts
    out = "out/tune"
    checkpoint_every = 5          # evaluations between checkpoints (0: every 30 s only); also
                                  # written at the end and on Ctrl-C
    resume = false                # continue from the checkpoints in `out`

    [bounds]                      # name = [lo, hi] in gain units
    [init]                        # name = start value
    [pid]                         # the PID baseline's own free / bounds / init
    free = []
    [optimizer]                   # learning_rate, warmup_steps, schedule, final_fraction,
                                  # clip_norm, b1, b2 (tuning.optimize.OptimizerConfig)
    [loss]                        # tuning.loss.LossConfig fields
    [robust]                      # samples (0 = nominal plant), risk (mean | cvar |
                                  # geomean), cvar_alpha, validation_samples, and the
                                  # PlantSampler ranges
    [constraints]                 # hard limits (augmented Lagrangian, tuning/constraints.py);
                                  # absent = off: force_max (N), p_min (Pa absolute),
                                  # saturation_max (s), yaw_damping_min (damping ratio of
                                  # the yaw mode), gain_margin_min (ratio)

Anything else, or a value of the wrong type or range, is refused with a ``ValueError`` that names
the key, the value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import tomllib
from typing import Any

from .constraints import CONSTRAINT_NAMES, Constraints, check_constraints
from .loss import LossConfig, check_loss_config
from .optimize import SCHEDULES, OptimizerConfig, check_optimizer_config
from .params import BOUND_FACTOR, GainSpace, hand_set_bounds
from .problem import GRAD_MODES, RISKS
from .robust import PlantSampler, check_sampler

__all__ = ["TuneConfig", "RobustConfig", "load_config", "config_from_dict", "CONTROLLER_NAMES"]

CONTROLLER_NAMES = ("pid", "joint", "compound", "compound_ff")


@dataclasses.dataclass(frozen=True)
class RobustConfig:
    """samples: plant samples per step (0: nominal plant only); risk: "mean", "cvar" or
    "geomean" (tuning/problem.py ``aggregate_terms``); cvar_alpha; validation_samples: size of
    the fixed held-out set reported after a robust run; sampler: PlantSampler ranges."""

    samples: int = 0
    risk: str = "mean"
    cvar_alpha: float = 0.25
    validation_samples: int = 16
    sampler: PlantSampler = PlantSampler()


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """All settings of ``ups3s tune`` (see the module docstring)."""

    controller: str = "compound"
    horizon: float = 4.0
    method: str = "default"
    max_time_s: float = 15.0
    max_evals: int = 0
    steps: int = 30
    starts: int = 1
    start_sigma: float = 0.3
    seed: int = 0
    sensors: str = "prototype"
    grad_mode: str = "forward"
    free: tuple = ()
    bound_mode: str = "sigmoid"
    bounds: dict = dataclasses.field(default_factory=dict)
    init: dict = dataclasses.field(default_factory=dict)
    yaw: str = "auto"
    pid_baseline: bool = False
    pid: dict = dataclasses.field(default_factory=dict)
    eval_duration: float = 10.0
    out: str = "out/tune"
    checkpoint_every: int = 5
    resume: bool = False
    optimizer: OptimizerConfig = OptimizerConfig()
    loss: LossConfig = LossConfig()
    robust: RobustConfig = RobustConfig()
    constraints: Constraints = Constraints()


METHOD_NAMES = ("default", "adam", "lbfgs", "gauss-newton", "nelder-mead", "cma-es")

# yaw = "constraint" (docs/tuning.md, "Yaw-rate term or yaw-damping constraint", measured on the
# 7-gain compound problem: over 10 s the constrained gains had mean z_c 1.35e-3 rad and RMS
# yaw-rate error 6.2e-3 rad/s, the yaw-rate term's 2.96e-3 and 1.10 rad/s, ringing at 14 kN)
YAW_DAMPING_DEFAULT = -0.04          # the hand-set compound gains: -0.044
YAW_BOUND_FACTOR = BOUND_FACTOR      # bound of each positive free gain around its hand-set value
YAW_CONSTRAINT_CONTROLLERS = ("compound", "compound_ff")


def yaw_settings(cfg: "TuneConfig", controller: str, loss, constraints, bounds: dict,
                 hand_set: dict):
    """(loss, constraints, bounds) of one controller's tuning problem under ``cfg.yaw``
    (module docstring). With the constraint: yaw_damping_min = YAW_DAMPING_DEFAULT unless set,
    the loss's yaw-rate weight 0 unless set to something other than its default, and every
    positive free gain without explicit bounds bounded to [hand-set / 10, hand-set x 10]
    (unbounded, the constrained Gauss-Newton drove K2 to 0). ``hand_set``: {name: value} of the
    free gains at the hand-set start."""
    mode = cfg.yaw
    if mode == "auto":
        mode = "constraint" if controller in YAW_CONSTRAINT_CONTROLLERS else "rate-term"
    if mode != "constraint":
        return loss, constraints, bounds
    if constraints.yaw_damping_min is None:
        constraints = dataclasses.replace(constraints, yaw_damping_min=YAW_DAMPING_DEFAULT)
    if loss.w_yaw_rate == LossConfig().w_yaw_rate:
        loss = loss._replace(w_yaw_rate=0.0)
    return loss, constraints, hand_set_bounds(hand_set, YAW_BOUND_FACTOR, bounds)

_TOP_SCALARS = {
    # key: (kind, check, need)
    "controller": ("choice", CONTROLLER_NAMES),
    "horizon": ("float", lambda v: 0.3 < v <= 60, "a number of seconds in (0.3, 60]"),
    "method": ("choice", METHOD_NAMES),
    "max_time_s": ("float", lambda v: v >= 0, "a number of seconds >= 0 (0: no time budget)"),
    "max_evals": ("int", lambda v: v >= 0, "an integer >= 0 (0: no evaluation budget)"),
    "steps": ("int", lambda v: v >= 1, "an integer >= 1"),
    "starts": ("int", lambda v: v >= 1, "an integer >= 1"),
    "start_sigma": ("float", lambda v: v >= 0, "a number >= 0"),
    "seed": ("int", lambda v: v >= 0, "an integer >= 0"),
    "sensors": ("choice", ("prototype", "ideal")),
    "grad_mode": ("choice", GRAD_MODES),
    "bound_mode": ("choice", ("sigmoid", "clip")),
    "yaw": ("choice", ("auto", "constraint", "rate-term")),
    "pid_baseline": ("bool",),
    "eval_duration": ("float", lambda v: 1.0 < v <= 600, "a number of seconds in (1, 600]"),
    "out": ("str",),
    "checkpoint_every": ("int", lambda v: v >= 0, "an integer >= 0"),
    "resume": ("bool",),
}
_TABLES = ("free", "bounds", "init", "pid", "optimizer", "loss", "robust", "constraints")
_ROBUST_KEYS = ("samples", "risk", "cvar_alpha", "validation_samples") + PlantSampler._fields


def _fail(source, key, value, need):
    raise ValueError(f"{source}: key {key} = {value!r} is not allowed: must be {need}")


def _is_number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _scalar(source, key, value, spec):
    kind = spec[0]
    if kind == "choice":
        if value not in spec[1]:
            _fail(source, key, value, f"one of {list(spec[1])}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            _fail(source, key, value, "true or false")
        return value
    if kind == "str":
        if not isinstance(value, str) or not value:
            _fail(source, key, value, "a non-empty string")
        return value
    if kind == "int":
        if not (isinstance(value, int) and not isinstance(value, bool)) or not spec[1](value):
            _fail(source, key, value, spec[2])
        return value
    if not _is_number(value) or not spec[1](float(value)):
        _fail(source, key, value, spec[2])
    return float(value)


def _names(source, key, value):
    if not isinstance(value, (list, tuple)) or not all(isinstance(x, str) for x in value):
        _fail(source, key, value, "a list of gain names (strings)")
    return tuple(value)


def _table(source, key, value):
    if not isinstance(value, dict):
        _fail(source, key, value, "a table")
    return value


def _typed_namedtuple(source, prefix, cls, values, check, int_fields=(), base=None):
    base = cls() if base is None else base
    allowed = list(cls._fields)
    out = {}
    for k, v in values.items():
        if k not in allowed:
            raise ValueError(f"{source}: key {prefix}.{k} is not allowed: {prefix} takes "
                             f"{allowed}")
        default = getattr(base, k)
        if k in int_fields:
            if not (isinstance(v, int) and not isinstance(v, bool)):
                _fail(source, f"{prefix}.{k}", v, "an integer")
        elif isinstance(default, bool):
            if not isinstance(v, bool):
                _fail(source, f"{prefix}.{k}", v, "true or false")
        elif isinstance(default, tuple):
            if not (isinstance(v, (list, tuple)) and len(v) == 2 and all(map(_is_number, v))):
                _fail(source, f"{prefix}.{k}", v, "a pair [lo, hi] of numbers")
            v = tuple(float(x) for x in v)
        elif isinstance(default, float):
            if not _is_number(v):
                _fail(source, f"{prefix}.{k}", v, "a finite number")
            v = float(v)
        elif isinstance(default, str):
            if not isinstance(v, str):
                _fail(source, f"{prefix}.{k}", v, "a string")
        out[k] = v
    obj = base._replace(**out)
    try:
        check(obj, prefix)
    except ValueError as err:
        raise ValueError(f"{source}: key {err}") from None
    return obj


def config_from_dict(values: dict, source: str = "config",
                     base: TuneConfig | None = None) -> TuneConfig:
    """Apply ``values`` (a TOML-like dict) to ``base`` (default TuneConfig()) and validate.

    Raises ValueError naming ``source``, the key, the value and what is allowed."""
    cfg = base or TuneConfig()
    changes: dict[str, Any] = {}
    allowed = list(_TOP_SCALARS) + list(_TABLES)
    for key, value in values.items():
        if key in _TOP_SCALARS:
            changes[key] = _scalar(source, key, value, _TOP_SCALARS[key])
        elif key == "free":
            changes[key] = _names(source, key, value)
        elif key in ("bounds", "init"):
            changes[key] = dict(_table(source, key, value))
        elif key == "pid":
            t = _table(source, key, value)
            for k in t:
                if k not in ("free", "bounds", "init"):
                    raise ValueError(f"{source}: key pid.{k} is not allowed: pid takes "
                                     "['free', 'bounds', 'init']")
            pid = dict(t)
            if "free" in pid:
                pid["free"] = _names(source, "pid.free", pid["free"])
            for k in ("bounds", "init"):
                if k in pid:
                    pid[k] = dict(_table(source, f"pid.{k}", pid[k]))
            changes[key] = pid
        elif key == "optimizer":
            changes[key] = _typed_namedtuple(source, "optimizer", OptimizerConfig,
                                             _table(source, key, value), check_optimizer_config,
                                             int_fields=("warmup_steps",), base=cfg.optimizer)
        elif key == "loss":
            changes[key] = _typed_namedtuple(source, "loss", LossConfig,
                                             _table(source, key, value), check_loss_config,
                                             base=cfg.loss)
        elif key == "robust":
            t = _table(source, key, value)
            rc = cfg.robust
            sampler_values = {}
            rchanges = {}
            for k, v in t.items():
                if k not in _ROBUST_KEYS:
                    raise ValueError(f"{source}: key robust.{k} is not allowed: robust takes "
                                     f"{list(_ROBUST_KEYS)}")
                if k in PlantSampler._fields:
                    sampler_values[k] = v
                elif k in ("samples", "validation_samples"):
                    lo = 0 if k == "samples" else 1
                    rchanges[k] = _scalar(source, f"robust.{k}", v,
                                          ("int", lambda x, lo=lo: x >= lo,
                                           f"an integer >= {lo}"))
                elif k == "risk":
                    rchanges[k] = _scalar(source, "robust.risk", v, ("choice", RISKS))
                else:
                    rchanges[k] = _scalar(source, "robust.cvar_alpha", v,
                                          ("float", lambda x: 0 < x <= 1, "a number in (0, 1]"))
            sampler = _typed_namedtuple(source, "robust", PlantSampler, sampler_values,
                                        check_sampler, base=rc.sampler)
            changes[key] = dataclasses.replace(rc, sampler=sampler, **rchanges)
        elif key == "constraints":
            t = _table(source, key, value)
            vals = {}
            for k, v in t.items():
                if k not in CONSTRAINT_NAMES:
                    raise ValueError(f"{source}: key constraints.{k} is not allowed: "
                                     f"constraints takes {list(CONSTRAINT_NAMES)}")
                vals[k] = float(v) if _is_number(v) else v
            try:
                changes[key] = check_constraints(dataclasses.replace(cfg.constraints, **vals))
            except ValueError as err:
                raise ValueError(f"{source}: key {err}") from None
        else:
            raise ValueError(f"{source}: key {key} is not allowed: allowed keys are {allowed}")
    cfg = dataclasses.replace(cfg, **changes)
    check_gain_settings(cfg, source)
    return cfg


def check_gain_settings(cfg: TuneConfig, source: str = "config") -> TuneConfig:
    """Check free / bounds / init against the controllers' gains (builds the GainSpaces, which
    is cheap: no rollout). ValueError prefixed with the key."""
    from ups3s_jax.control import get_controller, validate_gains

    jobs = [(cfg.controller, "", dict(free=cfg.free, bounds=cfg.bounds, init=cfg.init))]
    if cfg.pid_baseline and cfg.controller != "pid":
        jobs.append(("pid", "pid.", cfg.pid))
    for name, prefix, spec in jobs:
        ctrl = get_controller(name)
        free = spec.get("free") or None
        try:
            space = GainSpace(ctrl.default_gains(), free, spec.get("bounds"), spec.get("init"),
                              None, cfg.bound_mode, ctrl.name)
            validate_gains(space.to_gains(space.theta0), "start gains")
        except ValueError as err:
            keys = ", ".join(f"{prefix}{k}" for k in ("free", "bounds", "init")
                             if spec.get(k))
            raise ValueError(f"{source}: key {keys or prefix + 'free'}: {err}") from None
    return cfg


def load_config(path, base: TuneConfig | None = None) -> TuneConfig:
    """Read a TOML file into a validated TuneConfig (ValueError for anything invalid)."""
    path = pathlib.Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ValueError(f"config file {path}: not found") from None
    except IsADirectoryError:
        raise ValueError(f"config file {path}: is a directory, not a TOML file") from None
    except OSError as err:
        raise ValueError(f"config file {path}: cannot be read ({err.strerror or err})") from None
    except UnicodeDecodeError:
        raise ValueError(f"config file {path}: is not a text (TOML) file") from None
    try:
        values = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML ({err})") from None
    return config_from_dict(values, str(path), base)
