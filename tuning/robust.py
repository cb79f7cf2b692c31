"""Plant samples for robust tuning and the held-out comparison (docs/model.md, section 1).

Only the *plant* varies; the controller is built from the nominal parameters (the controllers
fix what they know of the plant when built, and ``Controller.step`` never sees the plant).

A sample draws the "load" rows of the project's plant-uncertainty table
(``ups3s_jax.sweeps.uncertainty``, the table the standard sweep draws too), independently:
bulk modulus log-uniform in [2e8, 1.4e9] Pa, the payload scale log-uniform in [0.5, 2] on the
platform mass (the platform's inertia scaled by the same factor, ``scale_inertia``: the payload
grows as a whole), the centre of mass uniform in a box (x, y in [-0.05, 0.05] m, z in [0.05,
0.15] m, in {A}) and a constant external torque uniform in [-50, 50] N m per axis (in {N}). For
scale: at home 1 N m of yaw torque needs 4.1 N per leg, 1 N m of roll 1.8 N, so 50 N m is up to
~200 N per leg, the order of the legs' motion forces. :class:`PlantSampler` holds the ranges
(its defaults are the table's), so a TOML ``[robust]`` table can narrow or widen them.

The plant starts in static equilibrium against gravity (``plant.initial_state``) but not against
the external torque, which therefore acts as a step at t = 0 (inside the start transient).

``sample_plants`` returns a :class:`~ups3s_jax.Params` whose leaves all have a leading axis n
(the unvaried leaves broadcast), ready for ``jax.vmap``. ``validation_plants`` is the same draw
from a fixed key that the training draws never use (training keys come from the tuner's key
stream; the validation key is a separate constant), so the held-out set is fixed.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ups3s_jax.params import Params
from ups3s_jax.sweeps import uncertainty as table
from ups3s_jax.sweeps.spec import log_uniform, uniform

__all__ = ["PlantSampler", "sample_plants", "validation_plants", "VALIDATION_SEED",
           "check_sampler", "take_plant"]

VALIDATION_SEED = 20240607


class PlantSampler(NamedTuple):
    """Ranges of the plant samples (see module docstring); hashable.

    bulk_modulus (lo, hi) Pa, log-uniform; mass_scale (lo, hi), log-uniform; com_lateral m
    (half-width, per x and y); com_height (lo, hi) m; torque N m (half-width per axis);
    scale_inertia: scale platform_inertia with the mass.
    """

    bulk_modulus: tuple = table.BULK_MODULUS_RANGE
    mass_scale: tuple = table.MASS_SCALE_RANGE
    com_lateral: float = table.COM_LATERAL
    com_height: tuple = table.COM_HEIGHT_RANGE
    torque: float = table.TORQUE_HALF_WIDTH
    scale_inertia: bool = True

    def distributions(self) -> dict:
        """{target: Distribution} of these ranges, of the kinds of the uncertainty table."""
        lat, (h0, h1), t = self.com_lateral, self.com_height, self.torque
        return {"bulk_modulus": log_uniform(*self.bulk_modulus),
                "platform_mass": log_uniform(*self.mass_scale, relative=True),
                "platform_com": uniform([-lat, -lat, h0], [lat, lat, h1]),
                "external_torque": uniform([-t] * 3, [t] * 3)}


def check_sampler(s: PlantSampler, where: str = "robust") -> PlantSampler:
    """ValueError naming the key, the value and what is allowed."""
    for name in ("bulk_modulus", "mass_scale", "com_height"):
        v = getattr(s, name)
        try:
            lo, hi = (float(x) for x in v)
            ok = math.isfinite(lo) and math.isfinite(hi) and lo <= hi
            ok = ok and (lo > 0 if name != "com_height" else abs(lo) <= 1 and abs(hi) <= 1)
        except (TypeError, ValueError):
            ok = False
        if not ok:
            need = ("a pair [lo, hi] with 0 < lo <= hi" if name != "com_height"
                    else "a pair [lo, hi] with lo <= hi, within 1 m of the joint")
            raise ValueError(f"{where}.{name} = {v!r} is not allowed: must be {need}")
    for name, top in (("com_lateral", 1.0), ("torque", math.inf)):
        v = getattr(s, name)
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= top
                and math.isfinite(v)):
            raise ValueError(f"{where}.{name} = {v!r} is not allowed: must be a finite number "
                             f">= 0" + (f" and <= {top} m" if math.isfinite(top) else ""))
    return s


def sample_plants(key, n: int, nominal: Params, sampler: PlantSampler = PlantSampler()) -> Params:
    """n plant samples around ``nominal`` (a Params with every leaf batched, leading axis n)."""
    dtype = nominal.bulk_modulus.dtype
    dists = sampler.distributions()
    assert set(dists) == set(table.LOAD_TARGETS), "PlantSampler and the table disagree"
    draws = {}
    for target, k in zip(table.LOAD_TARGETS, jax.random.split(key, len(table.LOAD_TARGETS))):
        shape = jnp.shape(getattr(nominal, target))
        draws[target] = dists[target].draw(jax.random.split(k, n), shape, dtype)
    scale = draws.pop("platform_mass")           # a factor (relative) on the nominal mass
    batched = jax.tree.map(lambda a: jnp.broadcast_to(a, (n,) + jnp.shape(a)), nominal)
    inertia = batched.platform_inertia * (scale[:, None] if sampler.scale_inertia else 1.0)
    return batched.replace(platform_mass=nominal.platform_mass * scale,
                           platform_inertia=inertia, **draws)


def validation_plants(n: int, nominal: Params, sampler: PlantSampler = PlantSampler(),
                      seed: int = VALIDATION_SEED) -> Params:
    """The fixed held-out set: ``sample_plants`` from PRNGKey(seed)."""
    return sample_plants(jax.random.PRNGKey(seed), n, nominal, sampler)


def take_plant(plants: Params, i: int) -> Params:
    """Sample i of a batched Params."""
    return jax.tree.map(lambda a: a[i], plants)
