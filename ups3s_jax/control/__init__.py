"""Controllers: a pluggable interface (:mod:`.base`) and the paper's controllers.

``CONTROLLERS`` maps a name to a factory ``make(dt) -> Controller``.
"""

from .base import Controller, Measurement, ReferenceSample, gains_from_dict, gains_to_dict
from .pid import PIDGains, PIDState, make_pid
from .impedance import (CompoundImpedanceGains, JointImpedanceGains, TanhCompoundImpedanceGains,
                        TanhJointImpedanceGains, make_compound_impedance, make_joint_impedance)

CONTROLLERS = {"pid": make_pid, "joint": make_joint_impedance,
               "compound": make_compound_impedance}

__all__ = ["Controller", "Measurement", "ReferenceSample", "PIDGains", "PIDState", "make_pid",
           "JointImpedanceGains", "TanhJointImpedanceGains", "CompoundImpedanceGains",
           "TanhCompoundImpedanceGains", "make_joint_impedance", "make_compound_impedance",
           "CONTROLLERS", "get_controller", "gains_to_dict", "gains_from_dict"]

_BUILT: dict = {}


def get_controller(name: str, dt: float = 1e-3) -> Controller:
    """The controller ``name`` for control period dt, built once and reused, so that jit caches
    the compiled rollout across calls (a Controller is a static argument)."""
    if name not in CONTROLLERS:
        raise ValueError(f"controller = {name!r} is not allowed: must be one of "
                         f"{sorted(CONTROLLERS)}")
    key = (name, float(dt))
    if key not in _BUILT:
        _BUILT[key] = CONTROLLERS[name](dt=dt)
    return _BUILT[key]
