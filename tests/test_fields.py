"""Field descriptions (ups3s_jax.fields / catalog): one description per leaf, and everything
derived from it (validation, plausibility, --set, the info table, sweep targets, groups)."""

import dataclasses
import math
import pathlib
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ups3s_jax as ups
from ups3s_jax import catalog
from ups3s_jax.fields import ImplausibleValueWarning, field_infos
from ups3s_jax.sweeps.sensitivity import GROUPS

P = ups.default_params()


def test_every_leaf_is_described_and_its_default_is_allowed_and_plausible():
    for cls, obj in ((ups.Params, P), (ups.SensorConfig, ups.SensorConfig())):
        infos = field_infos(cls)
        names = [f.name for f in dataclasses.fields(cls)] if cls is ups.Params else cls._fields
        assert list(infos) == list(names)
        for name, info in infos.items():
            assert info.unit and info.group and info.doc, name
            v = np.asarray(getattr(obj, name), np.float64)
            assert v.shape == info.shape, name
            assert np.all(info.allowed.contains(v)), name
            lo, hi = info.plausible
            assert np.all((v >= lo) & (v <= hi)), name
    # every Params leaf is in exactly one sensitivity group
    grouped = [f for leaves in GROUPS.values() for f in leaves]
    assert sorted(grouped) == sorted(catalog.PARAM_FIELDS)


@pytest.mark.parametrize("value, message", [
    ("7e8", r"Params.bulk_modulus = '7e8' is not allowed: must be a real number in Pa \(got str\)"),
    (None, r"Params.bulk_modulus = None is not allowed: must be a real number in Pa \(got NoneType\)"),
    (7e8 + 1j, r"Params.bulk_modulus = .* must be a real number \(got a complex value\)"),
    (True, r"Params.bulk_modulus = True .* \(got bool\)"),
    (math.inf, r"Params.bulk_modulus = inf Pa is not allowed: must be finite"),
    ([7e8, 7e8], r"Params.bulk_modulus"),   # a batch of two is allowed: this must pass
])
def test_wrong_types_are_named_before_any_arithmetic(value, message):
    p = P.replace(bulk_modulus=value)
    if isinstance(value, list):
        assert ups.validate_params(p) is p
        return
    with pytest.raises(ValueError, match=message):
        ups.validate_params(p)


def test_implausible_value_warns_or_errors_by_choice():
    p = P.replace(bulk_modulus=jnp.asarray(1e-30))
    with pytest.warns(ImplausibleValueWarning, match=r"bulk_modulus = 1e-30 Pa is outside the "
                                                     r"plausible range \[1e7, 3e9\] Pa"):
        ups.validate_params(p)
    with pytest.raises(ValueError, match="plausible range"):
        ups.validate_params(p, plausibility="error")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ups.validate_params(p, plausibility="ignore")
        ups.validate_params(P)                    # the defaults are plausible: no warning
    # a batch counts its implausible samples in one warning
    batch = P.replace(bulk_modulus=jnp.asarray([7e8, 1e-30, 1e12]))
    with pytest.warns(ImplausibleValueWarning, match="2 of 3 values"):
        ups.validate_params(batch)


def test_batched_geometry_validates_elementwise():
    # batched scalars broadcast against the (3,) joint angles (a sweep over the geometry)
    ups.validate_params(P.replace(upper_radius=jnp.asarray([0.3, 0.38, 0.45, 0.5, 0.2])))
    with pytest.raises(ValueError, match=r"stroke = .* < 2 \* home leg length"):
        ups.validate_params(P.replace(stroke=jnp.asarray([0.45, 3.0])))


def test_validation_skips_traced_leaves_so_grad_and_vmap_still_work():
    def f(bulk):
        p = ups.validate_params(P.replace(bulk_modulus=bulk))
        return ups.forward_dynamics(ups.home_attitude(p), jnp.zeros(3), jnp.ones(3), p).sum() * bulk
    assert np.isfinite(float(jax.grad(f)(7e8)))
    assert jax.vmap(f)(jnp.asarray([2e8, 7e8])).shape == (2,)


def test_set_assignments_scalars_components_vectors_and_sensors():
    p, s = catalog.apply_assignments(["platform_com[2]=0.15", "bulk_modulus=4e8",
                                      "external_torque=0,0,20", "joint_angles=[3.14159, 1.0472, -1.0472]",
                                      "sensors.displacement_noise_std=0"], P)
    np.testing.assert_allclose(np.asarray(p.platform_com), [0.0, 0.0, 0.15])
    assert float(p.bulk_modulus) == 4e8 and p.bulk_modulus.dtype == P.bulk_modulus.dtype
    np.testing.assert_allclose(np.asarray(p.external_torque), [0.0, 0.0, 20.0])
    assert s.displacement_noise_std == 0.0
    assert s.displacement_resolution == ups.SensorConfig().displacement_resolution
    for text, message in [
        ("bulk_modulu=3", r"did you mean bulk_modulus"),
        ("platform_com[3]=1", r"component index must be 0 .. 2"),
        ("stroke[0]=1", r"stroke is a scalar leaf"),
        ("bulk_modulus=abc", r"'abc' is not a number"),
        ("platform_com=1,2", r"takes 3 numbers"),
        ("bulk_modulus", r"expected NAME=VALUE"),
        ("platform_mass=-5", r"Params.platform_mass = -5 kg is not allowed: must be > 0 kg"),
        ("sensors.velocity_filter_cutoff_hz=0", r"SensorConfig.velocity_filter_cutoff_hz = 0 Hz"),
    ]:
        with pytest.raises(ValueError, match=message):
            catalog.apply_assignments([text], P)


def test_info_table_has_a_unit_on_every_row():
    text = catalog.parameter_table(P, ups.SensorConfig())
    rows = {r["name"]: r for r in catalog.parameter_rows(P, ups.SensorConfig())}
    assert len(rows) == len(catalog.PARAM_FIELDS) + len(catalog.SENSOR_FIELDS)
    for line in text.splitlines():
        if line.startswith("  "):
            name = line.split()[0]
            assert f" {rows[name]['unit']} " in line, line
    table = catalog.parameter_table(markdown=True)
    assert "| `bulk_modulus` | E' | 7e+08 | Pa | > 0 | [1e7, 3e9] |" in table
    # docs/model.md section 1 holds this very table: the docs and the code cannot drift apart
    model_md = (pathlib.Path(__file__).resolve().parents[1] / "docs" / "model.md").read_text()
    assert table in model_md, "regenerate it: catalog.parameter_table(markdown=True)"


def test_sweep_targets_come_from_the_descriptions():
    assert ups.sweeps.parse_target("platform_com[2]").shape == ()
    assert ups.sweeps.parse_target("platform_com").shape == (3,)
    assert ups.sweeps.parse_target("inclinometer_noise_std").name == "sensors.inclinometer_noise_std"
    with pytest.raises(ValueError, match="did you mean bulk_modulus"):
        ups.sweeps.parse_target("bulk_modulos")
