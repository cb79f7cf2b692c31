"""The sweep's stages and its folder's integrity (issue 17, classes 3 and 6): chunk files carry
the sweep's fingerprint, sample indices and a digest; foreign, edited and damaged chunks are
recomputed with a message naming them; a damaged refined.npz or config.json is recomputed or
rewritten; Ctrl-C says how many chunks are saved and leaves no temporary file; equal
controllers share one compiled chunk program."""

import json

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

import ups3s_jax.sweeps as sw  # noqa: E402
from ups3s_jax.sweeps import runner  # noqa: E402

DURATION, T_START, CHUNK = 0.2, 0.1, 2


def _run(out, seed=7, log=None, **kw):
    messages = [] if log is None else log
    res = sw.run_sweep(sw.SweepSpec(distributions={"bulk_modulus": sw.uniform(4e8, 9e8)},
                                    n_samples=4, seed=seed), "pid", duration=DURATION,
                       t_start=T_START, chunk_size=CHUNK, out_dir=out,
                       log=messages.append, refine_substeps=0, **kw)
    return res, messages


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref")
    res, msgs = _run(out)
    assert res.complete and msgs == []
    return out, res


def test_stages_resolve_plan_and_share_one_compiled_program(reference):
    spec = sw.SweepSpec(n_samples=3)
    inputs = runner.resolve_inputs(spec, "pid", None, duration=DURATION, reference=None,
                                   t_start=T_START, sensors=None, config=sw.runner.RolloutConfig(),
                                   nominal=None, chunk_size=CHUNK)
    plan = runner.plan_sweep(inputs)
    assert plan.n == 3 and plan.n_chunks == 2 and plan.mine == (0, 1)
    assert plan.chunk_indices(1, CHUNK).tolist() == [2]
    assert plan.fingerprint == runner.plan_sweep(inputs).fingerprint     # pure of the inputs
    with pytest.raises(ValueError, match="t_start"):
        runner.resolve_inputs(spec, "pid", None, duration=DURATION, reference=None, t_start=-3,
                              sensors=None, config=sw.runner.RolloutConfig(), nominal=None,
                              chunk_size=CHUNK)
    size = runner._chunk._cache_size()
    _run(None)                              # a new, equal controller: no new compilation
    assert runner._chunk._cache_size() == size


def test_foreign_chunks_are_recomputed_by_name(reference, tmp_path):
    # the failing case of the issue: config.json deleted, rerun with another seed
    out, _ = reference
    import shutil

    shutil.copytree(out, tmp_path / "s", dirs_exist_ok=True)
    (tmp_path / "s" / "config.json").unlink()
    (tmp_path / "s" / "results.npz").unlink()
    res, msgs = _run(tmp_path / "s", seed=8)
    fresh, _ = _run(tmp_path / "fresh", seed=8)
    assert res.timing["chunks_loaded"] == 0 and res.timing["chunks_computed"] == 2
    assert any("config.json is missing" in m for m in msgs)
    assert sum("belongs to another sweep" in m for m in msgs) == 2, msgs
    assert "chunks/chunk_000000.npz belongs to another sweep" in " ".join(msgs)
    for k in sw.METRICS:
        np.testing.assert_array_equal(res.metrics[k], fresh.metrics[k], err_msg=k)
    assert json.loads((tmp_path / "s" / "config.json").read_text())["seed"] == 8


def test_edited_and_damaged_chunks_are_recomputed(reference, tmp_path):
    out, ref = reference
    import shutil

    shutil.copytree(out, tmp_path / "e", dirs_exist_ok=True)
    (tmp_path / "e" / "results.npz").unlink()
    c0 = tmp_path / "e" / "chunks" / "chunk_000000.npz"
    with np.load(c0) as z:
        data = {k: z[k] for k in z.files}
    data["metric/zc_mean"] = data["metric/zc_mean"] * 0.5           # an edited result
    np.savez(c0, **data)
    (tmp_path / "e" / "chunks" / "chunk_000001.npz").write_bytes(b"PK\x03\x04 truncated")
    (tmp_path / "e" / "chunks" / ".chunk_000001.npz.123.tmp").write_bytes(b"left by a kill")
    res, msgs = _run(tmp_path / "e")
    assert res.timing["chunks_computed"] == 2, msgs
    assert any("chunk_000000.npz was edited" in m for m in msgs), msgs
    assert any("chunk_000001.npz is damaged" in m for m in msgs), msgs
    assert not list((tmp_path / "e").rglob("*.tmp"))
    for k in sw.METRICS:
        np.testing.assert_array_equal(res.metrics[k], ref.metrics[k], err_msg=k)


def test_damaged_refined_file_and_config_are_recomputed(reference, tmp_path):
    out, _ = reference
    inputs = runner.resolve_inputs(sw.SweepSpec(distributions={"bulk_modulus": sw.uniform(4e8, 9e8)},
                                                n_samples=4, seed=7), "pid", None,
                                   duration=DURATION, reference=None, t_start=T_START,
                                   sensors=None, config=sw.runner.RolloutConfig(), nominal=None,
                                   chunk_size=CHUNK)
    plan = runner.plan_sweep(inputs)
    msgs = []
    store = runner.SweepStore(tmp_path, plan, msgs.append)
    store.refined_path.write_bytes(b"\x00garbage")
    assert store.load_refined(8) == {} and "refined.npz is damaged" in msgs[-1]
    assert "(not an .npz file)" in msgs[-1] and "pickled" not in msgs[-1], msgs[-1]
    store.save_refined(8, {3: {k: 1.0 for k in sw.METRICS}})
    assert list(store.load_refined(8)) == [3] and store.load_refined(16) == {}
    # a damaged config.json: rewritten, the chunks checked against the fingerprint
    import shutil

    shutil.copytree(out, tmp_path / "c", dirs_exist_ok=True)
    (tmp_path / "c" / "config.json").write_text("{not json")
    res, log = _run(tmp_path / "c")
    assert res.timing["chunks_loaded"] == 2 and any("config.json is damaged" in m for m in log)
    assert json.loads((tmp_path / "c" / "config.json").read_text())["fingerprint"] == \
        plan.fingerprint
    (tmp_path / "c" / "results.npz").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="results.npz: damaged"):
        sw.load_sweep(tmp_path / "c")


def test_ctrl_c_says_what_is_saved_and_leaves_no_temporary_file(tmp_path, capsys, monkeypatch):
    def interrupt(info):
        raise KeyboardInterrupt

    with pytest.raises(runner.SweepInterrupted) as err:
        _run(tmp_path / "api", progress=interrupt)
    assert err.value.chunks_saved == 1
    assert "interrupted: 1 chunk(s) saved in" in err.value.summary
    assert "rerun the same command to resume" in err.value.summary
    assert not list((tmp_path / "api").rglob("*.tmp"))

    from ups3s.cli import main
    from ups3s_jax.sweeps import progress

    monkeypatch.setattr(progress.ProgressBar, "__call__", lambda self, info: interrupt(info))
    rc = main(["sweep", "--n-samples", "4", "--controller", "pid", "--duration", str(DURATION),
               "--t-start", str(T_START), "--chunk-size", str(CHUNK), "--refine-substeps", "0",
               "--out", str(tmp_path / "cli")])
    err_text = capsys.readouterr().err
    assert rc == 130
    assert "ups3s sweep: interrupted: 1 chunk(s) saved in" in err_text, err_text
    assert "Traceback" not in err_text
    assert not list((tmp_path / "cli").rglob("*.tmp"))
