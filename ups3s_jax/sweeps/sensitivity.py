"""Local sensitivity of the tracking error to every plant parameter, in one reverse pass.

The loss is the mean of the differentiable comprehensive error
(``metrics.smooth_comprehensive_error``, eps = 1e-4 rad) over the window t >= t_start of one
closed-loop rollout at the nominal point. ``jax.grad`` w.r.t. the whole :class:`Params` pytree
gives dz/dp for every leaf (every component of a (3,) leaf) at once. The table reports the
normalised sensitivity (elasticity) d log z / d log p = (p / z) dz/dp, ranked by magnitude; a
leaf (component) whose nominal value is 0 has no elasticity and is listed separately with its
raw derivative dz/dp (rad per unit of p).

As in the sweeps, the controller is built from the nominal parameters and the reference is planned
with them, so the gradient is that of a plant mismatch: the controller does not "know" the
perturbation. The default sensors are ideal (``SensorConfig.ideal()``): noise and quantisation
make the loss a random, piecewise-constant function of p whose finite differences are useless.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..catalog import PARAM_FIELDS, groups
from ..control import Controller, get_controller
from ..metrics import smooth_comprehensive_error, window_mask, window_stats
from ..params import Params, default_params, validate_params
from ..references import Reference, check_reference, paper_motion
from ..rollout import RolloutConfig, reference_samples, run_from_rest
from ..sensors import SensorConfig
from ..simulation import control_times

__all__ = ["SensitivityResult", "sensitivity", "smooth_loss", "finite_difference",
           "REGULARISATION_LEAVES", "GROUPS"]

# groups for the table, from the field descriptions (ups3s_jax.catalog). "geometry" leaves act as
# calibration errors here: the controller and the reference planning keep the nominal geometry, so
# a perturbed plant geometry shifts the measured displacement against the planned one (e.g. L_min =
# l_home - S/2 moves with the stroke S). The "regularisation" leaves set the smoothing of the
# model, not a physical property (docs/model.md, section 4).
GROUPS = groups()
REGULARISATION_LEAVES = GROUPS["regularisation"]
GROUP_OF = {leaf: g for g, leaves in GROUPS.items() for leaf in leaves}


def smooth_loss(p: Params, controller: Controller, gains, refs, key, sensors: SensorConfig,
                config: RolloutConfig, t_start, eps=1e-4):
    """Mean smooth z_c (rad) over t >= t_start of one rollout of plant ``p`` (refs planned with the
    nominal parameters; the plant starts at rest in its own equilibrium)."""
    traj = run_from_rest(p, controller, gains, refs, key, sensors, config)
    z = smooth_comprehensive_error(traj, eps)
    return window_stats(z, window_mask(traj.t, t_start), empty=0.0).mean


@functools.partial(jax.jit, static_argnames=("controller", "config"))
def _value_and_grad(p, controller, gains, refs, key, sensors, config, t_start, eps):
    return jax.value_and_grad(smooth_loss)(p, controller, gains, refs, key, sensors, config,
                                           t_start, eps)


@dataclasses.dataclass
class SensitivityResult:
    """loss: mean smooth z_c (rad) at the nominal point; grad: dz/dp as a Params pytree;
    rows: ranked list of {name, field, index, value, derivative, normalized, rank, kind};
    zero_rows: leaves (components) with nominal value 0 (raw derivative only);
    setup: what :meth:`loss_at` needs to re-evaluate the same loss."""

    loss: float
    grad: Params
    nominal: Params
    rows: list
    zero_rows: list
    setup: dict
    timing: dict

    def loss_at(self, p: Params) -> float:
        """The same loss at another plant ``p`` (reuses the compiled program)."""
        s = self.setup
        v, _ = _value_and_grad(p, s["controller"], s["gains"], s["refs"], s["key"],
                               s["sensors"], s["config"], s["t_start"], s["eps"])
        return float(v)

    def table(self, top: int | None = None) -> str:
        """Markdown table of the ranked elasticities (and the zero-valued leaves)."""
        lines = ["| rank | parameter | group | nominal | dz/dp | d log z / d log p |",
                 "|---:|---|---|---:|---:|---:|"]
        for r in self.rows[:top]:
            lines.append(f"| {r['rank']} | `{r['name']}` | {r['group']} | {r['value']:.4g} | "
                         f"{r['derivative']:.3e} | {r['normalized']:+.3e} |")
        if self.zero_rows:
            lines += ["", "Leaves with nominal value 0 (no elasticity; raw derivative, rad per "
                          "unit of the parameter):", "",
                      "| parameter | group | dz/dp |", "|---|---|---:|"]
            for r in self.zero_rows:
                lines.append(f"| `{r['name']}` | {r['group']} | {r['derivative']:.3e} |")
        return "\n".join(lines)

    def as_dict(self) -> dict:
        """Plain Python (JSON-serialisable) copy: arrays become floats / lists."""
        return _plain({"loss": self.loss, "rows": self.rows, "zero_rows": self.zero_rows,
                       "timing": self.timing,
                       "setup": {k: v for k, v in self.setup.items()
                                 if k in ("controller_name", "t_start", "eps", "duration_s",
                                          "sensors_dict")}})


def _plain(x):
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if hasattr(x, "shape") and hasattr(x, "dtype"):        # numpy or jax array / scalar
        a = np.asarray(x)
        return a.item() if a.ndim == 0 else a.tolist()
    return x


def _component(p: Params, field: str, index):
    v = np.asarray(getattr(p, field), np.float64)
    return v if index is None else v[index]


def finite_difference(result: SensitivityResult, field: str, index: int | None = None,
                      rel_step: float = 1e-4) -> float:
    """Central finite difference (z(p + h) - z(p - h)) / 2h of the loss for one leaf (component),
    h = rel_step |p| (or rel_step when p = 0)."""
    p0 = result.nominal
    v = float(_component(p0, field, index))
    h = rel_step * abs(v) if v != 0 else rel_step

    def shifted(delta):
        leaf = jnp.asarray(getattr(p0, field))
        leaf = leaf + delta if index is None else leaf.at[index].add(delta)
        return p0.replace(**{field: leaf})

    return (result.loss_at(shifted(h)) - result.loss_at(shifted(-h))) / (2 * h)


def sensitivity(controller: str | Controller = "pid", gains=None, *, duration: float = 10.0,
                reference: Reference | None = None, t_start: float = 1.0,
                nominal: Params | None = None, sensors: SensorConfig | None = None,
                config: RolloutConfig = RolloutConfig(), key=None,
                eps: float = 1e-4) -> SensitivityResult:
    """Gradient of the mean smooth z_c w.r.t. every Params leaf at ``nominal`` (one reverse pass),
    ranked by |d log z / d log p|. Arguments as :func:`ups3s_jax.sweeps.run_sweep`; ``sensors``
    default ideal; ``key`` the sensor-noise key (only matters with noisy sensors)."""
    import time

    nominal = default_params() if nominal is None else nominal
    validate_params(nominal)
    sensors = SensorConfig.ideal() if sensors is None else sensors
    if isinstance(controller, str):
        controller = get_controller(controller, config.dt)
    gains = controller.default_gains() if gains is None else gains
    dtype = np.asarray(nominal.stroke).dtype
    if reference is None:
        reference = paper_motion(control_times(duration, config.dt, dtype))
    check_reference(reference, nominal, dt=config.dt)
    refs = reference_samples(reference, nominal)
    key = jax.random.PRNGKey(0) if key is None else key
    strong = lambda tree: jax.tree.map(lambda a: jnp.asarray(a, dtype), tree)  # noqa: E731
    sens = SensorConfig(*[jnp.asarray(x, dtype) for x in sensors])
    setup = {"controller": controller, "gains": strong(gains), "refs": refs, "key": key,
             "sensors": sens, "config": config, "t_start": jnp.asarray(t_start, dtype),
             "eps": jnp.asarray(eps, dtype), "controller_name": controller.name,
             "duration_s": float(np.asarray(reference.t)[-1]) + config.dt,
             "sensors_dict": {k: float(v) for k, v in sensors._asdict().items()}}
    p = strong(nominal)
    t0 = time.perf_counter()
    value, grad = _value_and_grad(p, controller, setup["gains"], refs, key, sens, config,
                                  setup["t_start"], setup["eps"])
    value = float(value)
    wall = time.perf_counter() - t0
    rows, zero_rows = [], []
    for field in PARAM_FIELDS:
        v = np.asarray(getattr(nominal, field), np.float64)
        g = np.asarray(getattr(grad, field), np.float64)
        comps = [None] if v.ndim == 0 else list(range(v.shape[0]))
        for i in comps:
            vi = float(v if i is None else v[i])
            gi = float(g if i is None else g[i])
            name = field if i is None else f"{field}[{i}]"
            kind = "regularisation" if field in REGULARISATION_LEAVES else "physical"
            row = {"name": name, "field": field, "index": i, "value": vi, "derivative": gi,
                   "kind": kind, "group": GROUP_OF.get(field, "other")}
            if vi == 0:
                zero_rows.append(row)
            else:
                row["normalized"] = vi * gi / value
                rows.append(row)
    rows.sort(key=lambda r: -abs(r["normalized"]))
    for k, r in enumerate(rows, 1):
        r["rank"] = k
    zero_rows.sort(key=lambda r: -abs(r["derivative"]))
    return SensitivityResult(value, grad, nominal, rows, zero_rows, setup,
                             {"value_and_grad_s_first_call": wall})

