"""Controllers are values: equal configurations share one compiled program, and the redesign
left the rollout unchanged to round-off (tests/data/rollout_reference.npz, computed with the
pre-redesign code; its ``provenance`` entry says how)."""

import pathlib

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

import ups3s_jax as ups  # noqa: E402
from ups3s_jax.control import (CONTROLLERS, CompoundImpedance, JointImpedance, PID,  # noqa: E402
                               get_controller)
from ups3s_jax.simulation import compiled_rollout  # noqa: E402

DATA = pathlib.Path(__file__).parent / "data" / "rollout_reference.npz"
BUILD = {"pid": lambda: PID(), "joint": lambda: JointImpedance(),
         "compound": lambda: CompoundImpedance(),
         "joint_tanh": lambda: JointImpedance(spring="tanh"),
         "compound_tanh": lambda: CompoundImpedance(spring="tanh")}


def test_equal_controllers_are_equal_values_and_share_one_compiled_program():
    a, b = PID(dt=1e-3), get_controller("pid")
    assert a == b and hash(a) == hash(b) and a is not b
    assert CompoundImpedance(nominal=ups.default_params()) == \
        CompoundImpedance(nominal=ups.default_params())
    assert PID(antiwindup_time=0.1) != PID()
    assert JointImpedance(spring="tanh").name == "joint_tanh"
    assert CONTROLLERS["compound"](dt=1e-3).name == "compound"
    p = ups.default_params()
    ups.simulate(p, PID(), duration=0.02)
    size = compiled_rollout._cache_size()
    ups.simulate(p, PID(), duration=0.02)            # a new, equal controller: no new trace
    ups.simulate(p, get_controller("pid"), duration=0.02)
    assert compiled_rollout._cache_size() == size
    ups.simulate(p, PID(antiwindup_time=0.1), duration=0.02)   # another configuration
    assert compiled_rollout._cache_size() == size + 1


@pytest.mark.parametrize("name", sorted(BUILD))
def test_rollout_unchanged_by_the_redesign(name):
    ref = np.load(DATA)
    traj = ups.simulate(ups.default_params(), BUILD[name](), duration=0.3)
    assert BUILD[name]().name == name
    for field in ("q", "pressure_a", "pressure_b", "valve_input", "displacement"):
        want = ref[f"{name}/{field}"]
        got = np.asarray(getattr(traj, field))
        scale = np.max(np.abs(want))
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * scale,
                                   err_msg=f"{name} {field}")
