"""Plant samples for robust tuning and the held-out comparison (SPEC 2-3 "load uncertainty").

Only the *plant* varies; the controller is built from the nominal parameters (the controllers
fix what they know of the plant when built, and ``Controller.step`` never sees the plant).

A sample draws, independently:

- bulk_modulus     log-uniform in [2e8, 1.4e9] Pa (the SPEC 3 sweep);
- platform mass    nominal x a scale log-uniform in [0.5, 2] (payload); the platform's inertia
                   is scaled by the same factor (``scale_inertia``: the payload grows as a whole);
- platform_com     lateral (x, y in {A}) uniform in [-0.05, 0.05] m each, height (z) uniform in
                   [0.05, 0.15] m (nominal 0.10 m);
- external_torque  uniform in [-50, 50] N m per axis (in {N}), constant over the run. For scale:
                   at home 1 N m of yaw torque needs 4.1 N per leg, 1 N m of roll 1.8 N, so
                   50 N m is up to ~200 N per leg, the order of the legs' motion forces.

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

__all__ = ["PlantSampler", "sample_plants", "validation_plants", "VALIDATION_SEED",
           "check_sampler", "take_plant"]

VALIDATION_SEED = 20240607


class PlantSampler(NamedTuple):
    """Ranges of the plant samples (see module docstring); hashable.

    bulk_modulus (lo, hi) Pa, log-uniform; mass_scale (lo, hi), log-uniform; com_lateral m
    (half-width, per x and y); com_height (lo, hi) m; torque N m (half-width per axis);
    scale_inertia: scale platform_inertia with the mass.
    """

    bulk_modulus: tuple = (2.0e8, 1.4e9)
    mass_scale: tuple = (0.5, 2.0)
    com_lateral: float = 0.05
    com_height: tuple = (0.05, 0.15)
    torque: float = 50.0
    scale_inertia: bool = True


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


def _log_uniform(key, n, lo, hi, dtype):
    u = jax.random.uniform(key, (n,), dtype)
    return jnp.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * u)


def sample_plants(key, n: int, nominal: Params, sampler: PlantSampler = PlantSampler()) -> Params:
    """n plant samples around ``nominal`` (a Params with every leaf batched, leading axis n)."""
    dtype = nominal.bulk_modulus.dtype
    kb, km, kl, kh, kt = jax.random.split(key, 5)
    bulk = _log_uniform(kb, n, *sampler.bulk_modulus, dtype)
    scale = _log_uniform(km, n, *sampler.mass_scale, dtype)
    lateral = sampler.com_lateral * jax.random.uniform(kl, (n, 2), dtype, -1.0, 1.0)
    height = jax.random.uniform(kh, (n, 1), dtype, *sampler.com_height)
    torque = sampler.torque * jax.random.uniform(kt, (n, 3), dtype, -1.0, 1.0)
    batched = jax.tree.map(lambda a: jnp.broadcast_to(a, (n,) + jnp.shape(a)), nominal)
    inertia = batched.platform_inertia * (scale[:, None] if sampler.scale_inertia else 1.0)
    return batched.replace(bulk_modulus=bulk, platform_mass=nominal.platform_mass * scale,
                           platform_inertia=inertia,
                           platform_com=jnp.concatenate([lateral, height], axis=1),
                           external_torque=torque)


def validation_plants(n: int, nominal: Params, sampler: PlantSampler = PlantSampler(),
                      seed: int = VALIDATION_SEED) -> Params:
    """The fixed held-out set: ``sample_plants`` from PRNGKey(seed)."""
    return sample_plants(jax.random.PRNGKey(seed), n, nominal, sampler)


def take_plant(plants: Params, i: int) -> Params:
    """Sample i of a batched Params."""
    return jax.tree.map(lambda a: a[i], plants)
