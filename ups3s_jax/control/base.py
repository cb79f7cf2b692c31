"""The controller interface of the rollout, the description of gains, and gains files.

A controller is a *value*: a frozen dataclass subclassing :class:`Controller`, whose fields are
its configuration (control period, filter cut-offs, nominal model, ...; hashable only: floats,
ints, strings, tuples, :class:`FrozenTree`). It hashes and compares by that configuration, so two
equal controllers are the same static argument of ``jax.jit`` and share one compiled program.
Its methods are pure:

  default_gains() -> gains (the hand-set values, a pytree of the family's gains type)
  init(measurement, reference_sample, gains) -> ctrl_state (pytree)
  step(ctrl_state, measurement, reference_sample, gains) -> (ctrl_state, valve_input (3,))

called once per control sample (1 kHz by default) with a zero-order hold on the valve input.
The controller sees only :class:`Measurement` (what the sensors give) and the reference; the true
plant parameters of a sweep sample never reach it: whatever it knows of the plant (nominal
pressures, areas, ...) is fixed in its configuration.

Gains
  Each controller family has one gains type (a NamedTuple pytree) whose fields are described
  once, in its ``fields_info`` ({field: :func:`gain_info`}: unit, allowed shapes, allowed range,
  description). :func:`validate_gains`, :func:`gains_from_dict`, the gains files
  (:func:`save_gains`, :func:`load_gains`) and :func:`gains_table` all derive from it.

Gains files (JSON)
  {"format": "ups3s-gains-1", "controller": name, "gains": {field: value}, "provenance": {...}}
  and optionally "candidates": {label: {field: value}} (several sets, e.g. a tuning comparison;
  ``load_gains("file.json#label", ...)`` picks one). Files written by older versions of ``ups3s
  tune`` ({"controller", "gains", ...}) load too. Every problem raises ``ValueError`` naming the
  file, the key, the value and what is allowed; a key missing from the file is filled with the
  controller's hand-set value and said aloud (a :class:`FilledGainsWarning`).
"""

from __future__ import annotations

import abc
import dataclasses
import json
import math
import pathlib
import warnings
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..fields import FieldInfo, Range

__all__ = ["Measurement", "ReferenceSample", "Controller", "gain_info", "gain_allowed",
           "check_gain", "FrozenTree",
           "FilledGainsWarning", "GAINS_FORMAT", "validate_gains", "gains_to_dict",
           "gains_from_dict", "save_gains", "load_gains", "read_gains_file", "gains_table",
           "strict_json"]

GAINS_FORMAT = "ups3s-gains-1"


class Measurement(NamedTuple):
    """Sensor readings at one control sample.

    t: () s; displacement: (3,) m, measured actuator displacements x1 (quantised, noisy);
    attitude: (3,) rad, inclinometer reading (the paper's controllers do not use it).
    """

    t: jax.Array
    displacement: jax.Array
    attitude: jax.Array


class ReferenceSample(NamedTuple):
    """The reference at one control sample: attitude q (3,) rad and rate qdot (3,) rad/s, and the
    actuator displacement reference r = l(q_ref) - L_min (3,) m with its rate rdot (3,) m/s."""

    t: jax.Array
    q: jax.Array
    qdot: jax.Array
    displacement: jax.Array
    velocity: jax.Array


# ---------------------------------------------------------------------------------------------
# description of gains


def gain_info(unit: str, shapes: tuple = ((), (3,)), low: float | None = None,
              high: float | None = None, low_open: bool = False,
              description: str = "") -> FieldInfo:
    """The description of one gain: a :class:`~ups3s_jax.fields.FieldInfo` (the one field
    description of the project, as for every ``Params`` leaf) of group "gains".

    unit: SI unit (text); shapes: the allowed array shapes (``()`` a scalar, ``(3,)`` one value
    per actuator or per roll/pitch/yaw axis); low / high: bounds (None: unbounded);
    low_open: the lower bound is excluded (``> low`` rather than ``>= low``); description.
    """
    return FieldInfo(unit, "gains", description, shape=tuple(shapes)[0], shapes=tuple(shapes),
                     allowed=Range(-math.inf if low is None else float(low),
                                   math.inf if high is None else float(high),
                                   low_open=low_open))


def gain_allowed(info: FieldInfo) -> str:
    """A gain's allowed values as text, e.g. "finite, > 0 (1/m), shape () or (3,)"."""
    r = info.allowed
    parts = []
    if r.low != -math.inf:
        parts.append(f"{'>' if r.low_open else '>='} {r.low:g}")
    if r.high != math.inf:
        parts.append(f"<= {r.high:g}")
    rng = " and ".join(parts) if parts else "any sign"
    shapes = " or ".join(str(s) for s in info.shapes)
    return f"finite, {rng} ({info.unit}), shape {shapes}"


def check_gain(info: FieldInfo, name: str, value, where: str = "gains") -> None:
    """Raise ``ValueError`` naming ``where``, ``name``, the value and the allowed range unless
    ``value`` (a concrete array-like) is a real, finite array of an allowed shape in range."""
    try:
        a = np.asarray(jax.device_get(value))
    except Exception as err:  # noqa: BLE001 - any unreadable value is a bad gain
        raise ValueError(f"{where}: gain {name} = {value!r} is not allowed: must be "
                         f"{gain_allowed(info)} ({err})") from None
    bad = (f"{where}: gain {name} = {_show(a)} is not allowed: must be {gain_allowed(info)}")
    if a.dtype == object or a.dtype.kind not in "iuf" or a.dtype == bool:
        raise ValueError(bad + f" (got {a.dtype} values)")
    if a.shape not in info.shapes:
        raise ValueError(bad + f" (got shape {a.shape})")
    if not np.all(info.allowed.contains(a.astype(float))):
        raise ValueError(bad)


def _show(a: np.ndarray) -> str:
    if a.dtype.kind in "iuf" and a.dtype != bool:
        return np.array2string(a.astype(float), precision=6, separator=", ") if a.ndim \
            else f"{float(a):.6g}"
    return repr(a.tolist())


def _info(gains_type) -> dict:
    info = getattr(gains_type, "fields_info", None)
    if info is None or set(info) != set(gains_type._fields):
        raise TypeError(f"{gains_type.__name__} needs fields_info describing each of its fields "
                        f"{list(gains_type._fields)}")
    return info


def validate_gains(gains, where: str = "gains", controller=None):
    """Check concrete gains against their type's ``fields_info`` (finite, real, allowed shape and
    range); ``ValueError`` naming ``where``, the field, its value and the allowed range.
    ``controller``: the gains must also be its ``gains_type`` (another family's gains are
    refused by name). Returns ``gains``. (Traced values are not checked: validate before
    ``jit``.)"""
    if controller is not None and not isinstance(gains, controller.gains_type):
        raise ValueError(f"gains of type {type(gains).__name__} given to controller "
                         f"{controller.name!r}: must be {controller.gains_type.__name__}")
    info = _info(type(gains))
    for name in gains._fields:
        value = getattr(gains, name)
        if isinstance(value, jax.core.Tracer):
            continue
        check_gain(info[name], name, value, where)
    return gains


def gains_table(gains_type, values=None) -> str:
    """A text table of a gains type: field, unit, allowed range, description (and ``values``)."""
    info = _info(gains_type)
    rows = []
    for name in gains_type._fields:
        i = info[name]
        v = "" if values is None else _show(np.asarray(getattr(values, name)))
        rows.append((name, i.unit, gain_allowed(i), v, i.doc))
    w = [max(len(r[j]) for r in rows + [("field", "unit", "allowed", "value", "")])
         for j in range(4)]
    head = ("field", "unit", "allowed", "value")[:4 if values is not None else 3]
    lines = ["  ".join(h.ljust(w[j]) for j, h in enumerate(head)) + "  description"]
    for r in rows:
        cells = r[:4] if values is not None else r[:3]
        lines.append("  ".join(c.ljust(w[j]) for j, c in enumerate(cells)) + "  " + r[4])
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# hashable configuration helpers


class FrozenTree:
    """A pytree of arrays made hashable (by dtype, shape and bytes of its leaves), for controller
    configuration such as the nominal Params or a trained network. ``.value`` is the pytree
    (NumPy leaves)."""

    __slots__ = ("value", "_key", "_hash")

    def __init__(self, tree):
        if isinstance(tree, FrozenTree):
            tree = tree.value
        leaves, treedef = jax.tree.flatten(tree)
        leaves = [np.array(jax.device_get(a)) for a in leaves]
        for a in leaves:
            a.setflags(write=False)
        self.value = jax.tree.unflatten(treedef, leaves)
        self._key = (treedef, tuple((a.dtype.str, a.shape, a.tobytes()) for a in leaves))
        self._hash = hash(self._key)

    def __hash__(self):
        return self._hash

    def __eq__(self, other):
        return isinstance(other, FrozenTree) and self._key == other._key

    def __repr__(self):
        return f"FrozenTree({type(self.value).__name__})"


# ---------------------------------------------------------------------------------------------
# controllers


class Controller(abc.ABC):
    """Base of every controller: subclass it as a frozen dataclass (see module docstring).

    Class attributes: ``family`` (the name in ``ups3s_jax.control.CONTROLLERS``) and
    ``gains_type`` (the family's gains NamedTuple, with ``fields_info``). ``name`` is the
    controller's label in files and reports; by default the family, a subclass may add
    suffixes for its options (e.g. "compound_tanh").
    """

    family: ClassVar[str]
    gains_type: ClassVar[type]

    @property
    def name(self) -> str:
        return self.family

    @abc.abstractmethod
    def default_gains(self):
        """The hand-set gains (a ``gains_type``)."""

    @abc.abstractmethod
    def init(self, measurement: Measurement, reference: ReferenceSample, gains) -> Any:
        """The controller state at the first sample."""

    @abc.abstractmethod
    def step(self, state, measurement: Measurement, reference: ReferenceSample,
             gains) -> tuple[Any, jax.Array]:
        """(new state, valve input (3,)) for one control sample."""


# ---------------------------------------------------------------------------------------------
# gains <-> dict <-> file


class FilledGainsWarning(UserWarning):
    """Gains missing from a file or dict were filled with the controller's hand-set values."""


def gains_to_dict(gains) -> dict:
    """A gains NamedTuple -> {name: float or list} (for JSON files)."""
    return {k: np.asarray(jax.device_get(v)).tolist() for k, v in gains._asdict().items()}


def gains_from_dict(controller: Controller, values: dict, where: str = "gains"):
    """{name: value} -> the controller's gains, validated (:func:`validate_gains`).

    An unknown name raises ``ValueError`` naming it and the allowed names; a name not given is
    filled with its hand-set value, with a :class:`FilledGainsWarning` saying so."""
    if not isinstance(values, dict):
        raise ValueError(f"{where}: expected an object {{gain name: value}}, got "
                         f"{type(values).__name__}")
    default = controller.default_gains()
    fields = list(default._fields)
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown gain(s) {unknown} for controller "
                         f"{controller.name!r}; allowed: {fields}")
    info = _info(type(default))
    out = {}
    for k in fields:
        if k in values:
            v = values[k]
            if v is None or isinstance(v, (str, bool)):
                raise ValueError(f"{where}: gain {k} = {v!r} is not allowed: must be "
                                 f"{gain_allowed(info[k])}")
            check_gain(info[k], k, v, where)
            out[k] = jnp.asarray(np.asarray(v, dtype=float))
    missing = [k for k in fields if k not in values]
    if missing:
        shown = ", ".join(f"{k} = {_show(np.asarray(getattr(default, k)))} {info[k].unit}"
                          for k in missing)
        warnings.warn(FilledGainsWarning(
            f"{where}: gain(s) {missing} not given; using the hand-set values of "
            f"{controller.name!r}: {shown}"), stacklevel=2)
    return validate_gains(default._replace(**out), where)


def strict_json(value) -> str:
    """``value`` as strict JSON (indented): NumPy / JAX values as numbers and lists, a
    non-finite float as null (JSON has no NaN or Infinity)."""
    return json.dumps(_finite(value), indent=2, allow_nan=False, default=_json_default)


def _finite(x):
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, (np.ndarray, np.generic, jax.Array)):
        return _finite(np.asarray(x).tolist())
    return x


def _json_default(x):
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, (np.ndarray, jax.Array)):
        return np.asarray(x).tolist()
    if isinstance(x, pathlib.Path):
        return str(x)
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


def save_gains(path, controller: Controller | str, gains, provenance: dict | None = None,
               candidates: dict | None = None, **extra) -> pathlib.Path:
    """Write a gains file (module docstring), atomically; gains validated first.

    controller: the controller (or its ``name``); provenance: e.g. ``ups3s_jax.provenance.provenance(...)``; candidates: {label: gains} other
    sets kept in the same file; extra: more top-level keys (JSON values, strict: no NaN)."""
    from ..io import atomic_write_text

    validate_gains(gains, f"gains to write to {path}")
    name = controller if isinstance(controller, str) else controller.name
    data = {"format": GAINS_FORMAT, "controller": name,
            "gains": gains_to_dict(gains)}
    if candidates:
        data["candidates"] = {k: gains_to_dict(g) for k, g in candidates.items()}
    data.update(extra)
    if provenance is not None:
        data["provenance"] = provenance
    return atomic_write_text(path, strict_json(data) + "\n")


class GainsFile(NamedTuple):
    """A gains file read by :func:`read_gains_file`: controller name (None if the file names
    none), gains dict, the label picked (or None), provenance dict, the whole JSON object."""

    controller: str | None
    gains: dict
    label: str | None
    provenance: dict
    data: dict


def read_gains_file(path) -> GainsFile:
    """Parse a gains file (``path`` or ``path#label``) without a controller: ``ValueError``
    naming the file for a missing, unreadable, non-JSON or malformed file."""
    text_path, _, label = str(path).partition("#")
    from ..io import read_json_object

    p = pathlib.Path(text_path)
    data = read_json_object(p, "gains file")
    named = data.get("controller")
    if named is not None and not isinstance(named, str):
        raise ValueError(f"gains file {p}: key 'controller' = {named!r} is not allowed: must be "
                         "a controller name")
    if label:
        cands = data.get("candidates")
        if not isinstance(cands, dict) or label not in cands:
            have = sorted(cands) if isinstance(cands, dict) else []
            raise ValueError(f"gains file {p}: no gains set {label!r} (candidates: {have})")
        values = cands[label]
    elif "gains" in data:
        values = data["gains"]
    elif named is None and "format" not in data:
        values = data          # a bare {gain: value} object
    else:
        raise ValueError(f"gains file {p}: no key 'gains'")
    prov = data.get("provenance") if isinstance(data.get("provenance"), dict) else {}
    return GainsFile(named, values, label or None, prov, data)


def load_gains(path, controller: Controller):
    """The gains of ``controller`` from a gains file (``path`` or ``path#label``; module
    docstring). ``ValueError`` naming the file for every problem: unreadable or malformed file,
    another controller, an unknown key, a value that is not finite or out of its allowed range or
    shape. Keys missing from the file take the hand-set values, with a FilledGainsWarning."""
    f = read_gains_file(path)
    if f.controller is not None and f.controller != controller.name:
        raise ValueError(f"gains file {path}: holds gains for controller {f.controller!r}, not "
                         f"{controller.name!r} (use that controller, e.g. --controller "
                         f"{f.controller.split('_')[0]})")
    where = f"gains file {path}" + (f", set {f.label!r}" if f.label else "")
    return gains_from_dict(controller, f.gains, where)
