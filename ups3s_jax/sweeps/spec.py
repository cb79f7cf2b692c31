"""What a sweep varies: grid axes and Monte-Carlo distributions over Params / SensorConfig leaves.

Targets
  Any field of :class:`~ups3s_jax.params.Params` by its name (``"bulk_modulus"``,
  ``"platform_com"``), any field of :class:`~ups3s_jax.sensors.SensorConfig` as
  ``"sensors.<field>"`` (the bare field name is accepted too: the two sets of names do not
  overlap), and one component of a (3,) leaf as ``"name[i]"`` (``"platform_com[2]"`` is the
  centre-of-mass height, ``"external_torque[0]"`` the roll torque).

Grid axes (:class:`GridAxis`): an explicit list of values, ``linspace`` or ``logspace``; with
``relative=True`` the values are factors on the nominal value (``linspace(0.5, 2, 7,
relative=True)`` on ``platform_mass`` is the payload scale 0.5x .. 2x). The grid is the Cartesian
product of the axes in the order given (C order: the last axis varies fastest).

Distributions (:class:`Distribution`): ``fixed``, ``uniform``, ``log_uniform``, ``normal``,
``truncated_normal``, ``log_normal``, ``choice``; arguments are scalars or, for a (3,) leaf,
(3,) per-component values; ``relative=True`` makes the draw a factor on the nominal value.

Samples
  n = (number of grid points) x ``n_samples``; sample i is grid point ``i // n_samples`` and
  Monte-Carlo replicate ``m = i % n_samples``. Every random number is a pure function of
  (seed, m, target): the draw of target T for replicate m uses the key
  ``fold_in(fold_in(PRNGKey(seed), m), crc32(T))`` and the sensor-noise key of the rollout is
  ``fold_in(fold_in(PRNGKey(seed), m), crc32("sensor_noise"))``. So a sample does not depend on
  how the sweep is chunked, sharded, interrupted or how many samples there are, adding a
  distribution does not change the draws of the others, and every grid point sees the same
  replicates (common random numbers: differences between grid cells are not noise).

A bad specification raises ``ValueError`` naming the field at construction (unknown target, unknown
kind, missing / unknown argument, low > high, std < 0, non-positive bounds of a log distribution,
wrong shape for the leaf, relative on a leaf whose nominal value is 0, ...).
"""

from __future__ import annotations

import dataclasses
import warnings
import zlib
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from ..catalog import PARAM_FIELDS, SENSOR_FIELDS, Target, parse_target
from ..fields import ImplausibleValueWarning
from ..params import Params, validate_params
from ..sensors import SensorConfig, validate_sensors

__all__ = [
    "Distribution", "GridAxis", "SweepSpec",
    "fixed", "uniform", "log_uniform", "normal", "truncated_normal", "log_normal", "choice",
    "linspace", "logspace", "values",
    "parse_target", "target_nominal", "sample_points", "apply_values", "validate_points",
    "PARAM_FIELDS", "SENSOR_FIELDS",
]

# names, shapes and ranges of the leaves come from their field descriptions (ups3s_jax.catalog)


def target_nominal(target: Target, nominal: Params, sensors: SensorConfig) -> np.ndarray:
    """Nominal value of a target (float64 numpy array of ``target.shape``)."""
    src = nominal if target.group == "params" else sensors
    v = np.asarray(getattr(src, target.field), dtype=np.float64)
    return v if target.index is None else v[target.index]


# ---------------------------------------------------------------------------------------------
# distributions

# kind -> required argument names
_KINDS = {
    "fixed": ("value",),
    "uniform": ("low", "high"),
    "log_uniform": ("low", "high"),
    "normal": ("mean", "std"),
    "truncated_normal": ("mean", "std", "low", "high"),
    "log_normal": ("median", "sigma"),
    "choice": ("values",),
}
_ALIASES = {"loguniform": "log_uniform", "lognormal": "log_normal",
            "truncnormal": "truncated_normal", "gaussian": "normal", "constant": "fixed"}


def _floats(x):
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    return a


@dataclasses.dataclass(frozen=True)
class Distribution:
    """A distribution of one target's value: ``kind`` (see the module docstring), ``args``
    ({name: float or (3,) list}) and ``relative`` (draws are factors on the nominal value).

    Build with :func:`uniform`, :func:`normal`, ... or :meth:`from_dict`; check against a target
    with :meth:`check` (done by :class:`SweepSpec`)."""

    kind: str
    args: tuple  # ((name, value), ...) -- a tuple so the dataclass stays hashable
    relative: bool = False

    @property
    def arg_dict(self) -> dict:
        return dict(self.args)

    def to_dict(self) -> dict:
        d = {"kind": self.kind}
        for k, v in self.args:
            d[k] = np.asarray(v).tolist()
        if self.relative:
            d["relative"] = True
        return d

    @classmethod
    def from_dict(cls, d: Mapping, field: str = "?") -> "Distribution":
        if isinstance(d, Distribution):
            return d
        if not isinstance(d, Mapping):
            raise ValueError(f"distribution of {field!r}: expected a mapping like "
                             f"{{'kind': 'uniform', 'low': ..., 'high': ...}}, got {d!r}")
        d = dict(d)
        kind = d.pop("kind", d.pop("dist", None))
        relative = d.pop("relative", False)
        if not isinstance(relative, bool):
            raise ValueError(f"distribution of {field!r}: relative = {relative!r} must be "
                             "true or false")
        return _make(kind, relative, field, **d)

    def check(self, target: Target, nominal_value: np.ndarray) -> None:
        """Raise ``ValueError`` naming the target if this distribution cannot be drawn for it."""
        name = target.name
        kind, a = self.kind, self.arg_dict
        for k, v in a.items():
            arr = _floats(v)
            if arr is None:
                raise ValueError(f"distribution of {name!r}: argument {k} = {v!r} is not a number")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"distribution of {name!r}: argument {k} = {v!r} must be finite")
            if kind == "choice":
                want = f"(k,) or (k, 3)" if target.shape else "(k,)"
                ok = arr.ndim >= 1 and arr.shape[0] >= 1 and (
                    arr.shape[1:] == () or (target.shape == (3,) and arr.shape[1:] == (3,)))
                if not ok:
                    raise ValueError(f"distribution of {name!r}: choice values must have shape "
                                     f"{want}, got {arr.shape}")
            elif arr.shape not in ((), target.shape):
                raise ValueError(f"distribution of {name!r}: argument {k} has shape {arr.shape}; "
                                 f"the leaf takes a scalar or shape {target.shape or '()'}")
        f = {k: np.asarray(v, dtype=np.float64) for k, v in a.items()}
        if kind in ("uniform", "log_uniform", "truncated_normal") and np.any(f["low"] > f["high"]):
            raise ValueError(f"distribution of {name!r}: low = {a['low']} > high = {a['high']}")
        if kind == "log_uniform" and np.any(f["low"] <= 0):
            raise ValueError(f"distribution of {name!r}: log_uniform needs low > 0, got "
                             f"{a['low']}")
        if kind in ("normal", "truncated_normal") and np.any(f["std"] < 0):
            raise ValueError(f"distribution of {name!r}: std = {a['std']} must be >= 0")
        if kind == "truncated_normal" and np.any((f["std"] == 0) & ((f["mean"] < f["low"])
                                                                  | (f["mean"] > f["high"]))):
            raise ValueError(f"distribution of {name!r}: std = 0 with the mean outside "
                             "[low, high]")
        if kind == "log_normal":
            if np.any(f["median"] <= 0):
                raise ValueError(f"distribution of {name!r}: log_normal needs median > 0, got "
                                 f"{a['median']}")
            if np.any(f["sigma"] < 0):
                raise ValueError(f"distribution of {name!r}: sigma = {a['sigma']} must be >= 0")
        if self.relative and np.any(np.asarray(nominal_value) == 0):
            raise ValueError(f"distribution of {name!r}: relative=True on a leaf whose nominal "
                             f"value is {np.asarray(nominal_value).tolist()} (a factor on 0 "
                             "stays 0); give absolute values")

    def draw(self, keys, shape, dtype):
        """Draws for a batch of keys (m, 2) -> (m, *shape) (jnp; one key per sample)."""
        a = {k: jnp.asarray(v, dtype) for k, v in self.args}
        kind = self.kind

        def one(key):
            if kind == "fixed":
                return jnp.broadcast_to(a["value"], shape)
            if kind == "uniform":
                u = jax.random.uniform(key, shape, dtype)
                return a["low"] + (a["high"] - a["low"]) * u
            if kind == "log_uniform":
                u = jax.random.uniform(key, shape, dtype)
                lo, hi = jnp.log(a["low"]), jnp.log(a["high"])
                return jnp.exp(lo + (hi - lo) * u)
            if kind == "normal":
                return a["mean"] + a["std"] * jax.random.normal(key, shape, dtype)
            if kind == "truncated_normal":
                std = jnp.where(a["std"] > 0, a["std"], 1.0)
                lo, hi = (a["low"] - a["mean"]) / std, (a["high"] - a["mean"]) / std
                z = jax.random.truncated_normal(key, lo, hi, shape, dtype)
                return jnp.where(a["std"] > 0, a["mean"] + a["std"] * z,
                                 jnp.broadcast_to(a["mean"], shape))
            if kind == "log_normal":
                return a["median"] * jnp.exp(a["sigma"] * jax.random.normal(key, shape, dtype))
            if kind == "choice":
                vals = a["values"]
                i = jax.random.randint(key, (), 0, vals.shape[0])
                return jnp.broadcast_to(vals[i], shape)
            raise AssertionError(kind)

        return jax.vmap(one)(keys)


def _make(kind, relative, field="?", **args) -> Distribution:
    kind = _ALIASES.get(kind, kind)
    if kind not in _KINDS:
        raise ValueError(f"distribution of {field!r}: kind = {kind!r} is not allowed: must be one "
                         f"of {sorted(_KINDS)}")
    need = _KINDS[kind]
    missing = [k for k in need if k not in args]
    extra = sorted(set(args) - set(need))
    if missing or extra:
        raise ValueError(f"distribution of {field!r}: kind {kind!r} takes arguments "
                         f"{list(need)} (and optionally relative); missing {missing}, "
                         f"unknown {extra}")
    return Distribution(kind, tuple((k, _freeze(args[k])) for k in need), bool(relative))


def _freeze(v):
    a = np.asarray(v, dtype=np.float64) if _floats(v) is not None else v
    if isinstance(a, np.ndarray):
        return float(a) if a.ndim == 0 else tuple(np.asarray(a).tolist())
    return a


def fixed(value, relative=False):
    """Always ``value``."""
    return _make("fixed", relative, value=value)


def uniform(low, high, relative=False):
    """Uniform on [low, high]."""
    return _make("uniform", relative, low=low, high=high)


def log_uniform(low, high, relative=False):
    """log-uniform on [low, high] (0 < low <= high)."""
    return _make("log_uniform", relative, low=low, high=high)


def normal(mean, std, relative=False):
    """Gaussian N(mean, std^2)."""
    return _make("normal", relative, mean=mean, std=std)


def truncated_normal(mean, std, low, high, relative=False):
    """Gaussian N(mean, std^2) conditioned on [low, high]."""
    return _make("truncated_normal", relative, mean=mean, std=std, low=low, high=high)


def log_normal(median, sigma, relative=False):
    """median * exp(sigma N(0, 1))."""
    return _make("log_normal", relative, median=median, sigma=sigma)


def choice(values, relative=False):
    """One of ``values`` (k,) (or (k, 3) for a vector leaf), equally likely."""
    return _make("choice", relative, values=values)


# ---------------------------------------------------------------------------------------------
# grid axes


@dataclasses.dataclass(frozen=True)
class GridAxis:
    """One grid axis: ``values`` ((k,) or (k, 3) for a whole vector leaf) and ``relative``
    (values are factors on the nominal value)."""

    values: tuple
    relative: bool = False

    @property
    def array(self) -> np.ndarray:
        return np.asarray(self.values, dtype=np.float64)

    def __len__(self):
        return len(self.values)

    def to_dict(self) -> dict:
        d = {"values": np.asarray(self.values).tolist()}
        if self.relative:
            d["relative"] = True
        return d

    @classmethod
    def from_dict(cls, d, field: str = "?") -> "GridAxis":
        if isinstance(d, GridAxis):
            return d
        if isinstance(d, (list, tuple)) or (isinstance(d, np.ndarray)):
            return values(d)
        if not isinstance(d, Mapping):
            raise ValueError(f"grid axis of {field!r}: expected a list of values or a mapping "
                             f"with 'values', 'linspace' or 'logspace', got {d!r}")
        d = dict(d)
        relative = d.pop("relative", False)
        keys = [k for k in ("values", "linspace", "logspace") if k in d]
        extra = sorted(set(d) - {"values", "linspace", "logspace"})
        if len(keys) != 1 or extra:
            raise ValueError(f"grid axis of {field!r}: give exactly one of 'values', 'linspace' "
                             f"[lo, hi, n] or 'logspace' [lo, hi, n] (and optionally "
                             f"relative); got keys {sorted(d)}")
        k = keys[0]
        if k == "values":
            return values(d[k], relative)
        spec = d[k]
        if not isinstance(spec, (list, tuple)) or len(spec) != 3:
            raise ValueError(f"grid axis of {field!r}: {k} must be [lo, hi, n], got {spec!r}")
        return (linspace if k == "linspace" else logspace)(*spec, relative=relative)

    def check(self, target: Target, nominal_value: np.ndarray) -> None:
        name = target.name
        a = _floats(self.values)
        if a is None or a.ndim < 1 or a.shape[0] < 1:
            raise ValueError(f"grid axis of {name!r}: values must be a non-empty list of numbers")
        if a.shape[1:] not in ((), target.shape):
            raise ValueError(f"grid axis of {name!r}: values have shape {a.shape}; the leaf takes "
                             f"(k,) or (k, {', '.join(map(str, target.shape))})"
                             if target.shape else
                             f"grid axis of {name!r}: values have shape {a.shape}; the leaf is a "
                             "scalar, expected (k,)")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"grid axis of {name!r}: values must be finite, got {a.tolist()}")
        if self.relative and np.any(np.asarray(nominal_value) == 0):
            raise ValueError(f"grid axis of {name!r}: relative=True on a leaf whose nominal value "
                             f"is {np.asarray(nominal_value).tolist()}; give absolute values")


def values(vals, relative=False) -> GridAxis:
    """A grid axis with explicit values."""
    a = _floats(vals)
    if a is None or a.ndim < 1 or a.shape[0] == 0:
        raise ValueError(f"grid values {vals!r}: expected a non-empty list of numbers")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"grid values {a.tolist()}: must be finite")
    return GridAxis(tuple(a.tolist()), bool(relative))


def linspace(lo, hi, n, relative=False) -> GridAxis:
    """n equally spaced values lo .. hi (both included)."""
    n = _count(n)
    return GridAxis(tuple(np.linspace(float(lo), float(hi), n).tolist()), bool(relative))


def logspace(lo, hi, n, relative=False) -> GridAxis:
    """n geometrically spaced values lo .. hi (both included, 0 < lo)."""
    n = _count(n)
    if float(lo) <= 0 or float(hi) <= 0:
        raise ValueError(f"logspace({lo}, {hi}, {n}): bounds must be > 0")
    return GridAxis(tuple(np.geomspace(float(lo), float(hi), n).tolist()), bool(relative))


def _count(n):
    if isinstance(n, float) and n.is_integer():
        n = int(n)
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
        raise ValueError(f"number of grid values n = {n!r} must be an integer >= 1")
    return int(n)


# ---------------------------------------------------------------------------------------------
# the sweep specification


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """Grid axes x Monte-Carlo replicates (see the module docstring).

    grid:          {target: GridAxis (or its dict / list form)}, Cartesian product in this order
    distributions: {target: Distribution (or its dict form)}, drawn per replicate
    n_samples:     Monte-Carlo replicates per grid point (>= 1)
    seed:          int, the PRNG seed of every draw and of the sensor noise
    """

    grid: tuple = ()            # ((target name, GridAxis), ...)
    distributions: tuple = ()   # ((target name, Distribution), ...)
    n_samples: int = 1
    seed: int = 0

    def __init__(self, grid=None, distributions=None, n_samples: int = 1, seed: int = 0):
        g = _items(grid, GridAxis.from_dict, "grid")
        d = _items(distributions, Distribution.from_dict, "distributions")
        if isinstance(n_samples, float) and n_samples.is_integer():
            n_samples = int(n_samples)
        if not isinstance(n_samples, (int, np.integer)) or isinstance(n_samples, bool) \
                or n_samples < 1:
            raise ValueError(f"n_samples = {n_samples!r} is not allowed: must be an integer >= 1")
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
            raise ValueError(f"seed = {seed!r} is not allowed: must be an integer >= 0")
        # a leaf may be set once: by the grid or a distribution, whole or per component
        seen: dict[tuple, str] = {}
        for name, _ in g + d:
            t = parse_target(name)
            clash = [seen[k] for k in seen if k[:2] == (t.group, t.field)
                     and (k[2] is None or t.index is None or k[2] == t.index)]
            if clash:
                raise ValueError(f"sweep target {t.name!r} is set twice (also as {clash[0]!r}); "
                                 "each leaf or component may be varied once")
            seen[(t.group, t.field, t.index)] = t.name
        object.__setattr__(self, "grid", tuple((parse_target(k).name, v) for k, v in g))
        object.__setattr__(self, "distributions",
                           tuple((parse_target(k).name, v) for k, v in d))
        object.__setattr__(self, "n_samples", int(n_samples))
        object.__setattr__(self, "seed", int(seed))

    # -- sizes
    @property
    def grid_shape(self) -> tuple:
        return tuple(len(ax) for _, ax in self.grid)

    @property
    def n_grid(self) -> int:
        return int(np.prod(self.grid_shape, dtype=np.int64)) if self.grid else 1

    @property
    def size(self) -> int:
        """Total number of samples, n_grid x n_samples."""
        return self.n_grid * self.n_samples

    @property
    def targets(self) -> tuple:
        return tuple(k for k, _ in self.grid) + tuple(k for k, _ in self.distributions)

    # -- (de)serialisation
    def to_dict(self) -> dict:
        return {"grid": {k: v.to_dict() for k, v in self.grid},
                "distributions": {k: v.to_dict() for k, v in self.distributions},
                "n_samples": self.n_samples, "seed": self.seed}

    @classmethod
    def from_dict(cls, d: Mapping) -> "SweepSpec":
        unknown = sorted(set(d) - {"grid", "distributions", "n_samples", "seed"})
        if unknown:
            raise ValueError(f"sweep spec: unknown key(s) {unknown}; allowed: grid, "
                             "distributions, n_samples, seed")
        return cls(d.get("grid"), d.get("distributions"), d.get("n_samples", 1),
                   d.get("seed", 0))

    def check(self, nominal: Params, sensors: SensorConfig) -> "SweepSpec":
        """Check every axis / distribution against its leaf (shape, relative on 0, ...)."""
        for name, item in self.grid + self.distributions:
            t = parse_target(name)
            item.check(t, target_nominal(t, nominal, sensors))
        return self


def _items(x, make, what):
    if x is None:
        return ()
    if isinstance(x, Mapping):
        pairs = list(x.items())
    else:
        try:
            pairs = [tuple(kv) for kv in x]
        except TypeError:
            raise ValueError(f"{what}: expected a mapping {{target: ...}}, got {x!r}") from None
    out = []
    for k, v in pairs:
        parse_target(k)  # names the field if it is not a leaf
        try:
            out.append((k, make(v, k)))
        except ValueError as err:
            text = str(err)
            raise ValueError(text if repr(k) in text else f"{what} of {k!r}: {text}") from None
    return tuple(out)


# ---------------------------------------------------------------------------------------------
# materialising samples


def _crc(name: str) -> int:
    return zlib.crc32(name.encode()) & 0x7FFFFFFF


@jax.jit
def _replicate_keys(seed, mc_index):
    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda m: jax.random.fold_in(base, m))(mc_index)


def _subkeys(rep_keys, name):
    c = _crc(name)
    return jax.vmap(lambda k: jax.random.fold_in(k, c))(rep_keys)


def sample_points(spec: SweepSpec, indices, nominal: Params, sensors: SensorConfig,
                  dtype=np.float64) -> dict:
    """Values of every target for the samples ``indices`` (global sample indices, (m,) ints).

    Returns {"values": {target: (m, *shape) float array (absolute values)},
             "grid_index": (m,) int, "mc_index": (m,) int, "noise_keys": (m, 2) uint32}.
    """
    idx = np.asarray(indices, dtype=np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= spec.size):
        raise ValueError(f"sample indices must be in [0, {spec.size})")
    g = idx // spec.n_samples
    m = idx % spec.n_samples
    out: dict[str, np.ndarray] = {}
    if spec.grid:
        sub = np.unravel_index(g, spec.grid_shape)
        for (name, ax), s in zip(spec.grid, sub):
            t = parse_target(name)
            v = ax.array[s]
            if v.ndim == 1 and t.shape == (3,):
                v = np.repeat(v[:, None], 3, axis=1)
            if ax.relative:
                v = v * target_nominal(t, nominal, sensors)
            out[name] = v.astype(dtype)
    rep = _replicate_keys(spec.seed, jnp.asarray(m, dtype=jnp.uint32))
    for name, dist in spec.distributions:
        t = parse_target(name)
        v = np.asarray(dist.draw(_subkeys(rep, name), t.shape, jnp.dtype(dtype)), dtype=np.float64)
        if dist.relative:
            v = v * target_nominal(t, nominal, sensors)
        out[name] = v.astype(dtype)
    noise = np.asarray(_subkeys(rep, "sensor_noise"))  # raw uint32 keys (m, 2)
    return {"values": out, "grid_index": g, "mc_index": m, "noise_keys": noise}


def apply_values(values: Mapping, nominal: Params, sensors: SensorConfig, m: int):
    """Batched (Params, SensorConfig) of m samples: every leaf (m, *leaf shape), the nominal
    value where a target does not vary it. Numpy arrays of the nominal leaves' dtypes."""
    p_leaves = {f: np.broadcast_to(np.asarray(getattr(nominal, f)),
                                   (m,) + np.shape(getattr(nominal, f))).copy()
                for f in PARAM_FIELDS}
    s_dtype = np.asarray(nominal.stroke).dtype
    s_leaves = {f: np.full((m,), float(getattr(sensors, f)), dtype=s_dtype)
                for f in SENSOR_FIELDS}
    for name, v in values.items():
        t = parse_target(name)
        leaves = p_leaves if t.group == "params" else s_leaves
        if t.index is None:
            leaves[t.field][...] = v
        else:
            leaves[t.field][:, t.index] = v
    return Params(**p_leaves), SensorConfig(**s_leaves)


def validate_points(values: Mapping, nominal: Params, sensors: SensorConfig,
                    indices=None) -> None:
    """``validate_params`` / ``validate_sensors`` on the batch of samples (the field
    descriptions' allowed ranges and the rules between fields). On failure the ``ValueError``
    names the first bad sample's index, the field and its value. Samples outside a field's
    plausible range give one :class:`~ups3s_jax.fields.ImplausibleValueWarning` per field,
    counting them."""
    m = len(next(iter(values.values()))) if values else 0
    if m == 0:
        return
    idx = np.arange(m) if indices is None else np.asarray(indices)
    groups = {"params": {}, "sensors": {}}
    for k, v in values.items():
        groups[parse_target(k).group][k] = v
    p_batch, s_batch = apply_values(values, nominal, sensors, m)
    varied = {parse_target(k).field for k in groups["params"]}
    leaves = {f: (getattr(p_batch, f) if f in varied else np.asarray(getattr(nominal, f)))
              for f in PARAM_FIELDS}
    checks = []
    if groups["sensors"]:
        checks.append((validate_sensors, lambda i: SensorConfig(
            *[np.asarray(x)[i] for x in s_batch]), s_batch))
    if groups["params"]:
        checks.append((validate_params, lambda i: Params(
            **{f: (np.asarray(leaves[f])[i] if f in varied else leaves[f])
               for f in PARAM_FIELDS}), Params(**leaves)))
    for validate, one, batch in checks:
        try:
            validate(batch)      # the whole batch at once, plausibility warnings counted
            continue
        except ValueError:
            pass                 # find the first bad sample, for a message that names it
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ImplausibleValueWarning)
            for i in range(m):
                try:
                    validate(one(i))
                except ValueError as err:
                    raise ValueError(f"sweep sample {int(idx[i])}: {err}") from None


def describe(spec: SweepSpec) -> str:
    """One line per axis / distribution (for the CLI)."""
    lines = []
    for name, ax in spec.grid:
        a = ax.array
        rel = " x nominal" if ax.relative else ""
        lines.append(f"  grid {name}: {len(ax)} values {a.min():.4g} .. {a.max():.4g}{rel}")
    for name, d in spec.distributions:
        args = ", ".join(f"{k}={np.asarray(v).tolist()}" for k, v in d.args)
        rel = " x nominal" if d.relative else ""
        lines.append(f"  {name} ~ {d.kind}({args}){rel}")
    lines.append(f"  {spec.n_grid} grid point(s) x {spec.n_samples} replicate(s) = "
                 f"{spec.size} samples, seed {spec.seed}")
    return "\n".join(lines)

