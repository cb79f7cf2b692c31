"""tuning/compare.py's held-out rescoring (``python -m tuning.compare rescore``)."""

import json

import numpy as np
import pytest


def _study(tmp_path, gains):
    study = {"horizon_s": 2.0, "problems": {"robust": {
        "n_plant_samples": 16, "held_out": {},
        "runs": [{"method": "adam", "seed": 0, "start": 0, "status": "ok", "best_loss": 1.0,
                  "gains": gains}]}}}
    path = tmp_path / "study.json"
    path.write_text(json.dumps(study))
    return path


def test_rescore_scores_stored_gains_and_resumes(tmp_path, monkeypatch):
    from tuning import compare, report
    from tuning.compare import method_problem, rescore_held_out

    space = method_problem("robust").space
    # a stored run at the hand-set gains, in the study's described form (gain units): its score
    # must be the hand-set row's, so the conversion back from the described gains is checked
    path = _study(tmp_path, space.describe(space.theta0))
    res = rescore_held_out(path, validation=2, eval_duration=1.2, out=tmp_path, log=lambda m: None)
    run, hand = res["scores"]["robust: adam seed 0"], res["scores"]["compound: hand-set"]
    assert run["n"] == 2 and run["n_diverged"] == 0
    assert np.isfinite(run["p95"]) and run["p95"] > 0
    np.testing.assert_allclose(run["p95"], hand["p95"], rtol=1e-12)
    assert "| robust | adam | 1 |" in res["table"]
    # resume: everything is stored, so nothing is scored again
    def refuse(*a, **k):
        raise AssertionError("rescored a stored label")
    monkeypatch.setattr(report, "robust_comparison", refuse)
    again = rescore_held_out(path, validation=2, eval_duration=1.2, out=tmp_path,
                             log=lambda m: None)
    assert again["scores"]["robust: adam seed 0"]["p95"] == run["p95"]
    # a run whose stored gains changed (a study's runs can be replaced) is scored again, alone
    study = json.loads(path.read_text())
    study["problems"]["robust"]["runs"][0]["gains"]["K1"] *= 1.5
    path.write_text(json.dumps(study))
    asked = []

    def record(problem, gains_by_label, plants, **kw):
        asked.extend(gains_by_label)
        return {}
    monkeypatch.setattr(report, "robust_comparison", record)
    rescore_held_out(path, validation=2, eval_duration=1.2, out=tmp_path, log=lambda m: None)
    assert asked == ["robust: adam seed 0"]
    # a stored rescore over another duration is not mixed in
    with pytest.raises(ValueError, match="eval_duration=2"):
        rescore_held_out(path, validation=2, eval_duration=2.0, out=tmp_path)
    # a problem that is not a stochastic problem of the study is named
    with pytest.raises(ValueError, match="compound"):
        compare.rescore_held_out(path, problems=["compound"], validation=2, eval_duration=1.2,
                                 out=tmp_path)
