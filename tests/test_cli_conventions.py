"""Command-line conventions (issue 13.8): --version, choices= for controller / sensors / model,
and a wrong option or value shows the subcommand's usage and suggests the nearest one. All of
these are refused while parsing, before anything is computed."""

import pytest

import ups3s_jax as ups
from ups3s.cli import main


def _refused(argv, capsys):
    with pytest.raises(SystemExit) as err:
        main(argv)
    assert err.value.code == 2
    return capsys.readouterr().err


def test_version(capsys):
    with pytest.raises(SystemExit) as err:
        main(["--version"])
    assert err.value.code == 0
    assert capsys.readouterr().out.startswith(f"ups3s {ups.__version__}")


@pytest.mark.parametrize("argv, usage, hint", [
    (["simulate", "--duraton", "1"], "usage: ups3s simulate", "did you mean --duration?"),
    (["simulate", "--controller", "pdi"], "usage: ups3s simulate", "did you mean pid?"),
    (["simulate", "--model", "ful"], "usage: ups3s simulate", "did you mean full?"),
    (["sweep", "--chunksize", "2"], "usage: ups3s sweep",
     "did you mean --chunk-size?"),
    (["simulte"], "usage: ups3s ", "did you mean simulate?"),
])
def test_a_wrong_option_shows_the_usage_and_the_nearest_option(argv, usage, hint, capsys):
    err = _refused(argv, capsys)
    assert err.startswith(usage) and hint in err, err
