"""Field descriptions, written once: unit, shape, allowed and plausible range, group, description.

Every leaf of :class:`~ups3s_jax.params.Params` (``dataclasses.field(metadata={"info": ...})``)
and of :class:`~ups3s_jax.sensors.SensorConfig` (its ``FIELD_INFO`` table) carries a
:class:`FieldInfo`. Validation, the ``ups3s info`` table, sweep targets, sensitivity groups and
``--set`` parsing are derived from it (``ups3s_jax.catalog``), so a new leaf is described in one
place.

Two ranges per leaf:

- ``allowed`` (a :class:`Range`): the hard physical limits. A value outside is impossible (a
  negative mass, a non-finite pressure) and :func:`check_fields` raises ``ValueError`` naming the
  field, the value, its unit and the range.
- ``plausible`` ((lo, hi), closed, or None): what an engineer would expect of a hydraulic
  manipulator of any size. A value outside is possible but almost surely a typo or a unit slip
  (``bulk_modulus = 1e-30`` Pa: the platform never moves), so it gives an
  :class:`ImplausibleValueWarning` naming the field, the value and the range (or an error with
  ``plausibility="error"``). The ranges are engineering judgement, written beside each leaf; they
  are deliberately wide (one to three decades around the defaults) so that robustness sweeps stay
  inside them.

Values must be real numbers (Python or NumPy / JAX ints and floats): a string, ``None``, a bool or
a complex value is refused by name before any arithmetic touches it. Traced values (inside
``jit`` / ``grad`` / ``vmap``) are not checked, so validation never gets in the way of a
transformation: validate the concrete values before transforming.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Any, Mapping

import jax
import numpy as np

__all__ = ["Range", "FieldInfo", "ImplausibleValueWarning", "leaf", "field_infos",
           "check_fields", "as_real_array", "format_value"]


def _num(x: float) -> str:
    """A bound as people write it: 0.05, 1e7, 3e9, -1e4."""
    text = f"{x:g}"
    if "e" in text:
        mant, exp = text.split("e")
        text = f"{mant}e{int(exp)}"
    return text


class ImplausibleValueWarning(UserWarning):
    """A value inside the physical limits but outside the plausible range of its field."""


@dataclasses.dataclass(frozen=True)
class Range:
    """An interval of allowed values: [low, high], either end open; ``allow_inf``: +inf is a
    legal value (e.g. an infinite filter cut-off meaning "no filter"). NaN is never allowed."""

    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False
    high_open: bool = False
    allow_inf: bool = False

    def contains(self, a: np.ndarray) -> np.ndarray:
        """Element-wise membership (bool array of a's shape)."""
        a = np.asarray(a, dtype=np.float64)
        finite = np.isfinite(a) | (self.allow_inf & (a == math.inf))
        lo = (a > self.low) if self.low_open else (a >= self.low)
        hi = (a < self.high) if self.high_open else (a <= self.high)
        return finite & lo & hi

    def describe(self, unit: str = "") -> str:
        """The range in words, e.g. "> 0 Pa", "in (0, 10]", "finite" (finiteness is checked and
        reported on its own, see :func:`check_fields`)."""
        u = f" {unit}" if unit and unit != "-" else ""
        if self.low == -math.inf and self.high == math.inf:
            return "finite" if not self.allow_inf else "a number (inf allowed)"
        inf_note = " (inf allowed)" if self.allow_inf else ""
        if self.high == math.inf:
            return f"{'>' if self.low_open else '>='} {_num(self.low)}{u}{inf_note}"
        if self.low == -math.inf:
            return f"{'<' if self.high_open else '<='} {_num(self.high)}{u}"
        return (f"in {'(' if self.low_open else '['}{_num(self.low)}, {_num(self.high)}"
                f"{')' if self.high_open else ']'}{u}")

    def __str__(self) -> str:
        return self.describe()


REAL = Range()
POSITIVE = Range(0.0, math.inf, low_open=True)
NON_NEGATIVE = Range(0.0, math.inf)


@dataclasses.dataclass(frozen=True)
class FieldInfo:
    """Description of one leaf.

    unit:      SI unit ("-" for dimensionless)
    group:     what the leaf belongs to (geometry, mass, load, hydraulics, friction, end stops,
               regularisation, sensors): the sensitivity table's groups and the info table's
    doc:       one-line description
    shape:     shape of one value (() scalar, (3,) a vector per axis or per leg)
    allowed:   :class:`Range`, hard limits (error)
    plausible: (lo, hi) closed, element-wise; outside gives a warning (None: no check)
    symbol:    the paper's symbol, if it has one
    source:    where the default comes from (the paper, docs/model.md, a choice)
    shapes:    None for a Params / SensorConfig leaf (``shape`` is its trailing shape); for a
               gain (``ups3s_jax.control.gain_info``) the exact shapes it may take, e.g.
               ((), (3,)): a scalar or one value per actuator / axis
    """

    unit: str
    group: str
    doc: str
    shape: tuple = ()
    allowed: Range = REAL
    plausible: tuple | None = None
    symbol: str = ""
    source: str = ""
    shapes: tuple | None = None

    @property
    def plausible_text(self) -> str:
        if self.plausible is None:
            return "-"
        lo, hi = self.plausible
        return f"[{_num(lo)}, {_num(hi)}]"


def leaf(unit: str, group: str, doc: str, **kw) -> Any:
    """A dataclass field carrying its :class:`FieldInfo` (``metadata["info"]``)."""
    return dataclasses.field(metadata={"info": FieldInfo(unit, group, doc, **kw)})


def field_infos(cls) -> dict[str, FieldInfo]:
    """{field name: FieldInfo} in declaration order, for a dataclass whose fields were declared
    with :func:`leaf` or a NamedTuple with a ``FIELD_INFO`` table."""
    if dataclasses.is_dataclass(cls):
        return {f.name: f.metadata["info"] for f in dataclasses.fields(cls)}
    table = getattr(cls, "FIELD_INFO", None)
    if table is None:
        raise TypeError(f"{getattr(cls, '__name__', cls)!r} has no field descriptions")
    return {name: table[name] for name in cls._fields}


def format_value(value, unit: str = "") -> str:
    """A value as the messages print it: 6 significant digits, arrays as lists, with the unit."""
    arr = np.asarray(value)
    if arr.dtype.kind in "fiuc" and arr.size <= 12:
        text = (np.array2string(arr, precision=6, separator=", ") if arr.ndim
                else f"{arr.item():.6g}")
    else:
        text = repr(value)
    return f"{text} {unit}" if unit and unit != "-" else text


def _is_traced(value) -> bool:
    return isinstance(value, jax.core.Tracer)


def as_real_array(owner: str, name: str, value, info: FieldInfo | None = None) -> np.ndarray:
    """``value`` as a float64 array, or a ``ValueError`` naming ``owner.name`` when it is not a
    real number (None, a string, a bool, a complex value, an object)."""
    where = f"{owner}.{name}"
    kind = None
    if value is None or isinstance(value, (str, bytes)):
        kind = type(value).__name__
    else:
        try:
            arr = np.asarray(value)
        except Exception:  # noqa: BLE001 -- anything numpy cannot read is the user's type error
            kind = type(value).__name__
        else:
            if arr.dtype.kind == "c":
                raise ValueError(f"{where} = {format_value(value)} is not allowed: must be a real "
                                 "number (got a complex value)")
            if arr.dtype.kind not in "fiu":
                kind = "bool" if arr.dtype.kind == "b" else (
                    type(value).__name__ if arr.dtype.kind == "O" else f"{arr.dtype} array")
    if kind is not None:
        unit = f" in {info.unit}" if info is not None and info.unit != "-" else ""
        raise ValueError(f"{where} = {value!r} is not allowed: must be a real number{unit} "
                         f"(got {kind})")
    return arr.astype(np.float64)


def check_fields(owner: str, obj, infos: Mapping[str, FieldInfo],
                 plausibility: str = "warn") -> dict[str, np.ndarray]:
    """Per-field checks of ``obj`` (type, trailing shape, allowed range, then plausibility).

    Args:
      owner: the class name used in messages ("Params", "SensorConfig").
      obj: the object whose attributes are checked; batched leaves (a leading sample axis) are
        checked element-wise.
      infos: {name: FieldInfo}.
      plausibility: "warn" (an :class:`ImplausibleValueWarning` per field), "error"
        (``ValueError``) or "ignore".
    Returns: {name: float64 array} of the concrete leaves (traced leaves are left out).
    Raises: ValueError naming the field, the value, the unit and the allowed range.
    """
    if plausibility not in ("warn", "error", "ignore"):
        raise ValueError(f"plausibility = {plausibility!r} is not allowed: must be 'warn', "
                         "'error' or 'ignore'")
    values: dict[str, np.ndarray] = {}
    for name, info in infos.items():
        raw = getattr(obj, name)
        if _is_traced(raw):
            continue
        arr = as_real_array(owner, name, raw, info)
        want = info.shape
        if arr.ndim < len(want) or arr.shape[arr.ndim - len(want):] != want:
            raise ValueError(f"{owner}.{name} = {format_value(arr, info.unit)} is not allowed: "
                             f"must be an array whose trailing shape is {want} (got shape "
                             f"{arr.shape})")
        finite = np.isfinite(arr) | (info.allowed.allow_inf & (arr == math.inf))
        if not np.all(finite):
            raise ValueError(f"{owner}.{name} = {format_value(arr, info.unit)} is not allowed: "
                             "must be finite" + (" or +inf" if info.allowed.allow_inf else ""))
        if not np.all(info.allowed.contains(arr)):
            raise ValueError(f"{owner}.{name} = {format_value(arr, info.unit)} is not allowed: "
                             f"must be {info.allowed.describe(info.unit)}")
        values[name] = arr
    if plausibility != "ignore":
        for msg in plausibility_messages(owner, values, infos):
            if plausibility == "error":
                raise ValueError(msg)
            warnings.warn(msg, ImplausibleValueWarning, stacklevel=3)
    return values


def plausibility_messages(owner: str, values: Mapping[str, np.ndarray],
                          infos: Mapping[str, FieldInfo]) -> list[str]:
    """One message per field whose (concrete) values leave its plausible range."""
    out = []
    for name, arr in values.items():
        info = infos[name]
        if info.plausible is None:
            continue
        lo, hi = info.plausible
        inside = (arr >= lo) & (arr <= hi) | (arr == math.inf) & info.allowed.allow_inf
        if np.all(inside):
            continue
        bad = arr[~inside]
        u = f" {info.unit}" if info.unit != "-" else ""
        if arr.size > 1 and arr.ndim > len(info.shape):
            what = f"{bad.size} of {arr.size} values, e.g. {bad.flat[0]:.6g}{u},"
        else:
            what = f"= {format_value(arr, info.unit)}"
        out.append(f"{owner}.{name} {what} is outside the plausible range "
                   f"{info.plausible_text}{u} ({info.doc}); check the value and its unit")
    return out
