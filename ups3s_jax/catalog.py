"""The model's named leaves, derived from their field descriptions (``ups3s_jax.fields``).

One place answers "which leaves are there, what are they called, what shape, unit and group":

- :data:`PARAM_FIELDS`, :data:`SENSOR_FIELDS`, :func:`field_info` and :func:`groups`;
- :func:`parse_target`: ``"bulk_modulus"``, ``"platform_com[2]"`` (one component of a (3,)
  leaf) or ``"sensors.inclinometer_noise_std"`` -> a :class:`Target` (the sweeps' targets and
  ``--set`` names);
- :func:`apply_assignments`: ``["platform_com[2]=0.15", "bulk_modulus=4e8",
  "external_torque=0,0,20", "sensors.displacement_noise_std=0"]`` -> new (Params, SensorConfig),
  validated (the command line's ``--set``);
- :func:`parameter_rows` / :func:`parameter_table`: every leaf with its value, unit, allowed and
  plausible range and description (``ups3s info``).
"""

from __future__ import annotations

import dataclasses
import difflib
import re
from typing import Iterable

import jax.numpy as jnp
import numpy as np

from .fields import FieldInfo, field_infos, format_value
from .params import Params, default_params, validate_params
from .sensors import SensorConfig, validate_sensors

__all__ = ["PARAM_FIELDS", "SENSOR_FIELDS", "Target", "parse_target", "field_info", "groups",
           "parse_assignment", "apply_assignments", "parameter_rows", "parameter_table"]

PARAM_INFO: dict[str, FieldInfo] = field_infos(Params)
SENSOR_INFO: dict[str, FieldInfo] = field_infos(SensorConfig)
PARAM_FIELDS = tuple(PARAM_INFO)
SENSOR_FIELDS = tuple(SENSOR_INFO)
assert not set(PARAM_FIELDS) & set(SENSOR_FIELDS), "bare sensor names must stay unambiguous"


def field_info(group: str, field: str) -> FieldInfo:
    """The FieldInfo of a Params ("params") or SensorConfig ("sensors") field."""
    return (PARAM_INFO if group == "params" else SENSOR_INFO)[field]


def groups(include_sensors: bool = False) -> dict[str, tuple[str, ...]]:
    """{group: (field, ...)} in declaration order (the sensitivity table's groups)."""
    out: dict[str, list[str]] = {}
    infos = dict(PARAM_INFO, **(SENSOR_INFO if include_sensors else {}))
    for name, info in infos.items():
        out.setdefault(info.group, []).append(name)
    return {g: tuple(v) for g, v in out.items()}


@dataclasses.dataclass(frozen=True)
class Target:
    """A resolved leaf name: ``group`` "params" or "sensors", ``field`` name, ``index``
    (component of a (3,) leaf, or None); ``shape`` of one value ((), or the leaf's shape)."""

    group: str
    field: str
    index: int | None

    @property
    def name(self) -> str:
        base = self.field if self.group == "params" else f"sensors.{self.field}"
        return base if self.index is None else f"{base}[{self.index}]"

    @property
    def info(self) -> FieldInfo:
        return field_info(self.group, self.field)

    @property
    def shape(self) -> tuple:
        return self.info.shape if self.index is None else ()


_TARGET_RE = re.compile(r"^(?:(sensors)\.)?([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?$")


def _nearest(field: str) -> str:
    close = difflib.get_close_matches(field, PARAM_FIELDS + SENSOR_FIELDS, n=3, cutoff=0.6)
    return f"; did you mean {' or '.join(close)}?" if close else ""


def parse_target(name: str, what: str = "sweep target") -> Target:
    """``"bulk_modulus"``, ``"platform_com[2]"``, ``"sensors.inclinometer_noise_std"`` -> Target.

    The bare sensor name is accepted too (the two sets of names do not overlap). Raises
    ``ValueError`` naming the target (``what`` begins the message) for anything that is not a
    Params / SensorConfig leaf or a component of a vector leaf, with the nearest names."""
    if not isinstance(name, str):
        raise ValueError(f"{what} {name!r} is not allowed: must be a field name (str)")
    m = _TARGET_RE.match(name.strip())
    if not m:
        raise ValueError(f"{what} {name!r} is not allowed: expected NAME, NAME[i] or "
                         "sensors.NAME")
    prefix, field, index = m.group(1), m.group(2), m.group(3)
    if prefix is None and field in PARAM_FIELDS:
        group = "params"
    elif field in SENSOR_FIELDS:
        group = "sensors"
    else:
        hint = _nearest(field) or (f" (Params fields: {', '.join(PARAM_FIELDS)}; SensorConfig "
                                   f"fields: sensors.{', sensors.'.join(SENSOR_FIELDS)})")
        raise ValueError(f"{what} {name!r} is not allowed: {field!r} is not a Params field "
                         f"nor a SensorConfig field{hint}")
    shape = field_info(group, field).shape
    if index is not None:
        index = int(index)
        if not shape:
            raise ValueError(f"{what} {name!r} is not allowed: {field} is a scalar leaf, "
                             "it has no components")
        if index >= shape[0]:
            raise ValueError(f"{what} {name!r} is not allowed: component index must be "
                             f"0 .. {shape[0] - 1}")
    return Target(group, field, index)


# ---------------------------------------------------------------------------------------------
# NAME=VALUE assignments (the command line's --set)


def _parse_number(text: str, where: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{where}: {text.strip()!r} is not a number") from None
    return value


def parse_assignment(text: str) -> tuple[Target, np.ndarray]:
    """``"NAME=VALUE"`` -> (Target, float64 value array of the target's shape).

    VALUE is a number for a scalar leaf or a component (``platform_com[2]=0.15``), and three
    numbers for a whole vector leaf (``external_torque=0,0,20`` or ``=[0, 0, 20]``; one number
    is repeated on every component). Raises ``ValueError`` naming the assignment."""
    where = f"--set {text!r}"
    if not isinstance(text, str) or "=" not in text:
        raise ValueError(f"{where}: expected NAME=VALUE, NAME[i]=VALUE or NAME=V1,V2,V3 with "
                         "NAME one of the parameters listed by 'ups3s info'")
    name, _, value = text.partition("=")
    target = parse_target(name.strip(), what="--set name")
    items = [x for x in value.strip().strip("[]()").split(",")]
    if any(not x.strip() for x in items):
        raise ValueError(f"{where}: VALUE is empty or has an empty entry")
    numbers = np.asarray([_parse_number(x, where) for x in items], dtype=np.float64)
    shape = target.shape
    if shape == () and numbers.size != 1:
        raise ValueError(f"{where}: {target.name} takes one number, got {numbers.size}")
    if shape != ():
        if numbers.size == 1:
            numbers = np.full(shape, numbers[0])
        elif numbers.shape != shape:
            raise ValueError(f"{where}: {target.name} takes {shape[0]} numbers (or one for all "
                             f"components), got {numbers.size}")
        return target, numbers
    return target, numbers.reshape(())


def apply_assignments(assignments: Iterable[str], params: Params,
                      sensors: SensorConfig | None = None, plausibility: str = "warn"):
    """Apply ``NAME=VALUE`` strings (see :func:`parse_assignment`) to ``params`` / ``sensors``
    (default ``SensorConfig()``), in order, and validate the result.

    Returns (Params, SensorConfig): leaves keep the dtype of ``params``' leaves. Raises
    ``ValueError`` for a bad assignment or a value outside its allowed range (naming field,
    value, unit and range); an implausible value warns (``plausibility``)."""
    sensors = SensorConfig() if sensors is None else sensors
    p_changes: dict = {}
    s_changes: dict = {}
    for text in assignments or ():
        target, value = parse_assignment(text)
        src, changes = (params, p_changes) if target.group == "params" else (sensors, s_changes)
        current = changes.get(target.field, getattr(src, target.field))
        if target.group == "params":
            dtype = jnp.asarray(getattr(params, target.field)).dtype
            if target.index is None:
                new = jnp.asarray(value, dtype)
            else:
                new = jnp.asarray(current, dtype).at[target.index].set(value)
        else:
            new = float(value)
        changes[target.field] = new
    params = params.replace(**p_changes) if p_changes else params
    sensors = sensors._replace(**s_changes) if s_changes else sensors
    validate_params(params, plausibility)
    validate_sensors(sensors, plausibility)
    return params, sensors


# ---------------------------------------------------------------------------------------------
# the table of every leaf


def parameter_rows(params: Params | None = None, sensors: SensorConfig | None = None) -> list:
    """One dict per leaf: name, group, value (float or list), unit, allowed, plausible,
    description, symbol, source. ``params`` / ``sensors`` default to the defaults."""
    params = default_params() if params is None else params
    sensors = SensorConfig() if sensors is None else sensors
    rows = []
    for prefix, obj, infos in (("", params, PARAM_INFO), ("sensors.", sensors, SENSOR_INFO)):
        for name, info in infos.items():
            v = np.asarray(getattr(obj, name), dtype=np.float64)
            rows.append({"name": prefix + name, "group": info.group,
                         "value": v.item() if v.ndim == 0 else v.tolist(), "unit": info.unit,
                         "allowed": info.allowed.describe(), "plausible": info.plausible_text,
                         "description": info.doc, "symbol": info.symbol, "source": info.source})
    return rows


def parameter_table(params: Params | None = None, sensors: SensorConfig | None = None,
                    markdown: bool = False) -> str:
    """The rows of :func:`parameter_rows` as text (grouped, aligned) or a markdown table."""
    rows = parameter_rows(params, sensors)

    def value_text(r):
        return format_value(np.asarray(r["value"]))

    if markdown:   # the defaults table of docs/model.md, section 1 (a test keeps them equal)
        lines = ["| leaf | symbol | default | unit | allowed | plausible | description | source |",
                 "|---|---|---:|---|---|---|---|---|"]
        for r in rows:
            lines.append(f"| `{r['name']}` | {r['symbol']} | {value_text(r)} | {r['unit']} | "
                         f"{r['allowed']} | {r['plausible']} | {r['description']} | "
                         f"{r['source']} |")
        return "\n".join(lines)
    order = {g: k for k, g in enumerate(dict.fromkeys(r["group"] for r in rows))}
    wn, wv, wu = (max(len(f(r)) for r in rows)
                  for f in (lambda r: r["name"], value_text, lambda r: r["unit"]))
    lines = []
    group = None
    for r in sorted(rows, key=lambda r: order[r["group"]]):   # stable: declaration order within
        if r["group"] != group:
            group = r["group"]
            lines.append(f"{group}")
        lines.append(f"  {r['name']:<{wn}s} {value_text(r):>{wv}s} {r['unit']:<{wu}s} "
                     f"{r['description']}")
    return "\n".join(lines)
