"""Controllers: the interface and gains machinery (:mod:`.base`) and the paper's controllers.

A controller is a frozen dataclass (hashing by its configuration, so equal controllers share one
compiled rollout); ``CONTROLLERS`` maps a family name to its class: ``CONTROLLERS["pid"](dt=1e-3)``
builds one, as does ``get_controller("pid")``. A new family subclasses :class:`Controller`,
describes its gains type's fields (``fields_info``) and registers here.
"""

from .base import (GAINS_FORMAT, Controller, FilledGainsWarning, FrozenTree, gain_info,
                   Measurement, ReferenceSample, gains_from_dict, gains_table, gains_to_dict,
                   load_gains, read_gains_file, save_gains, strict_json, validate_gains)
from .pid import PID, PIDGains, PIDState
from .impedance import (CompoundImpedance, CompoundImpedanceGains, JointImpedance,
                        JointImpedanceGains)
from .feedforward import FeedforwardCompound, FeedforwardCompoundGains

CONTROLLERS: dict[str, type[Controller]] = {"pid": PID, "joint": JointImpedance,
                                            "compound": CompoundImpedance,
                                            "compound_ff": FeedforwardCompound}

__all__ = ["Controller", "Measurement", "ReferenceSample", "gain_info", "FrozenTree", "PID",
           "PIDGains", "PIDState", "JointImpedance", "JointImpedanceGains", "CompoundImpedance",
           "CompoundImpedanceGains", "FeedforwardCompound", "FeedforwardCompoundGains",
           "CONTROLLERS", "get_controller", "gains_to_dict",
           "gains_from_dict", "validate_gains", "gains_table", "save_gains", "load_gains",
           "read_gains_file", "FilledGainsWarning", "GAINS_FORMAT", "strict_json"]


def get_controller(name: str, dt: float = 1e-3, **options) -> Controller:
    """``CONTROLLERS[name](dt=dt, **options)``; ``ValueError`` naming the allowed names for an
    unknown one. Equal arguments give equal (same-hash) controllers, so jit reuses its cache."""
    if name not in CONTROLLERS:
        raise ValueError(f"controller = {name!r} is not allowed: must be one of "
                         f"{sorted(CONTROLLERS)}")
    return CONTROLLERS[name](dt=dt, **options)
