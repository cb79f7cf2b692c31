"""Gains are validated wherever they enter (API, gains files, sweeps, tuning TOML init), and
gains files are read and written with errors that name the file, key, value and allowed range
(issue 17, class 1; file errors of class 2)."""

import json
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

import ups3s_jax as ups  # noqa: E402
from ups3s_jax.control import (FilledGainsWarning, PIDGains, gains_table,  # noqa: E402
                               get_controller, load_gains, save_gains, validate_gains)
from ups3s_jax.sweeps import SweepSpec, run_sweep  # noqa: E402

PID = get_controller("pid")
COMP = get_controller("compound")


def _write(tmp_path, data, name="g.json"):
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


def test_round_trip_with_provenance(tmp_path):
    g = COMP.default_gains()._replace(K1=jnp.asarray(1.25e5))
    path = save_gains(tmp_path / "g.json", COMP, g, provenance={"seed": 3})
    data = json.loads(path.read_text())
    assert data["format"] == "ups3s-gains-1" and data["controller"] == "compound"
    assert data["provenance"] == {"seed": 3}
    back = load_gains(path, COMP)
    for f in g._fields:
        np.testing.assert_array_equal(np.asarray(back[g._fields.index(f)]),
                                      np.asarray(getattr(g, f)))


@pytest.mark.parametrize("gains, key, allowed", [
    ({"kp": "NaN"}, "kp", ">= 0"),
    ({"kp": -30.0}, "kp", ">= 0"),
    ({"kp": [1.0, 2.0]}, "kp", "shape"),
    ({"kp": "thirty"}, "kp", ">= 0"),
    ({"kp": None}, "kp", ">= 0"),
])
def test_bad_values_are_refused_naming_file_key_value_and_range(tmp_path, gains, key, allowed):
    text = json.dumps({"controller": "pid", "gains": {"ki": 400.0, "kd": 0.0, **gains}})
    path = _write(tmp_path, text.replace('"NaN"', "NaN"))
    with pytest.raises(ValueError) as err:
        load_gains(path, PID)
    msg = str(err.value)
    assert str(path) in msg and (key in msg) and allowed in msg, msg


def test_file_problems_are_one_line_errors_naming_the_file(tmp_path):
    cases = {
        "missing": (tmp_path / "nope.json", "not found"),
        "directory": (tmp_path, "is a directory"),
        "empty": (_write(tmp_path, "", "empty.json"), "is empty"),
        "corrupt": (_write(tmp_path, '{"controller": "pid", "gains": {', "bad.json"),
                    "not valid JSON"),
        "binary": (tmp_path / "bin.json", "not a text"),
        "list": (_write(tmp_path, "[1, 2]", "list.json"), "expected a JSON object"),
        "infinity": (_write(tmp_path, '{"gains": {"kp": Infinity}}', "inf.json"),
                     "gain kp = inf is not allowed: must be finite, >= 0 (1/m)"),
    }
    (tmp_path / "bin.json").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    for what, (path, text) in cases.items():
        with pytest.raises(ValueError) as err:
            load_gains(path, PID)
        assert str(path) in str(err.value) and text in str(err.value), (what, str(err.value))
        assert "\n" not in str(err.value)


def test_wrong_controller_and_extra_keys_are_refused(tmp_path):
    path = save_gains(tmp_path / "c.json", COMP, COMP.default_gains())
    with pytest.raises(ValueError, match="holds gains for controller 'compound', not 'pid'"):
        load_gains(path, PID)
    extra = _write(tmp_path, {"controller": "pid", "gains": {"kp": 1.0, "ki": 1.0, "kd": 0.0,
                                                             "K1": 3e5}})
    with pytest.raises(ValueError, match=r"unknown gain\(s\) \['K1'\]"):
        load_gains(extra, PID)


def test_missing_keys_are_filled_and_said_aloud(tmp_path):
    path = _write(tmp_path, {"controller": "pid", "gains": {"kp": 12.0}})
    with pytest.warns(FilledGainsWarning, match=r"\['ki', 'kd'\] not given; using the hand-set"):
        g = load_gains(path, PID)
    assert float(g.kp) == 12.0 and float(g.ki) == 400.0


def test_committed_comparison_files_load_with_a_label(tmp_path):
    import pathlib

    root = pathlib.Path(__file__).parent.parent / "benchmarks" / "results"
    with warnings.catch_warnings():
        warnings.simplefilter("error")        # complete files: nothing filled in
        g = load_gains(root / "tuning_nominal_vs_robust_compound_gains.json", COMP)
        g2 = load_gains(root / "tuning_nominal_vs_robust_pid_gains.json#nominal-tuned", PID)
    assert float(g.K1) == pytest.approx(248121.94474050598)
    assert float(g2.kp) == pytest.approx(31.30008663603997)
    with pytest.raises(ValueError, match="no gains set 'best'"):
        load_gains(str(root / "tuning_nominal_vs_robust_pid_gains.json") + "#best", PID)


def test_api_and_sweep_refuse_invalid_gains():
    p = ups.default_params()
    with pytest.raises(ValueError, match=r"gain kp = -30 is not allowed: must be finite, >= 0"):
        ups.simulate(p, PID, gains=PIDGains(-30.0, 400.0, 0.0), duration=0.01)
    # another family's gains: refused by name, not an AttributeError inside the rollout
    with pytest.raises(ValueError, match=r"gains of type CompoundImpedanceGains given to "
                                         r"controller 'pid': must be PIDGains"):
        ups.simulate(p, "pid", gains=COMP.default_gains(), duration=0.01)
    with pytest.raises(ValueError, match="gain K = .* not allowed"):
        validate_gains(COMP.default_gains()._replace(K=jnp.asarray([1.0, -1.0, 0.0])))
    with pytest.raises(ValueError, match="gain kp = nan"):
        run_sweep(SweepSpec(n_samples=2), "pid", {"controller": "pid",
                                                   "gains": {"kp": math.nan}}, duration=0.05)
    with pytest.raises(ValueError, match="must be PIDGains"):
        run_sweep(SweepSpec(n_samples=2), "pid", COMP.default_gains(), duration=0.05)


def test_tuning_init_is_validated():
    from tuning.config import config_from_dict

    with pytest.raises(ValueError, match=r"init.*gain kp = -5"):
        config_from_dict({"controller": "pid", "init": {"kp": -5.0}}, "test.toml")


def test_gains_table_lists_units_and_ranges():
    table = gains_table(type(COMP.default_gains()), COMP.default_gains())
    assert "N m/rad" in table and "> 0" in table and "K1" in table
