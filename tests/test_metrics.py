"""Tests of ups3s_jax.metrics: Eq. 52-53, windowed summaries, Fig. 14 binning, divergence."""

import jax

jax.config.update("jax_enable_x64", True)

import math
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np

from ups3s_jax.metrics import (as_tracking, attitude_error, binned_error_vs_speed, command_speed,
                               comprehensive_error, error_report, error_summary, is_diverged,
                               smooth_comprehensive_error)

YAW = math.pi / 6


def _traj(t, err, qdot_ref=None, diverged=False):
    """Trajectory-like object: q_ref along a slow arc, q = q_ref + err."""
    t = np.asarray(t, float)
    q_ref = np.stack([0.1 * np.sin(t), 0.05 * np.cos(t), np.full_like(t, YAW)], 1)
    if qdot_ref is None:
        qdot_ref = np.stack([0.1 * np.cos(t), -0.05 * np.sin(t), 0 * t], 1)
    return SimpleNamespace(t=t, q=q_ref + np.asarray(err, float), q_ref=q_ref,
                           qdot_ref=np.asarray(qdot_ref, float), diverged=diverged)


def test_pointwise_errors_by_hand():
    # a 3-4-5 triangle in roll/pitch; yaw error must not enter z_c
    tr = _traj([0.0, 1.0], [[3e-3, 4e-3, 7e-3], [-6e-3, 8e-3, -1.0]],
               qdot_ref=[[0.3, 0.4, 9.0], [0.0, -0.2, 0.0]])
    np.testing.assert_allclose(attitude_error(tr), [[3e-3, 4e-3, 7e-3], [-6e-3, 8e-3, -1.0]],
                               atol=1e-15)
    np.testing.assert_allclose(comprehensive_error(tr), [5e-3, 1e-2], rtol=1e-12)
    np.testing.assert_allclose(command_speed(tr), [0.5, 0.2], rtol=1e-15)
    # explicit-array forms
    np.testing.assert_allclose(comprehensive_error(tr.q, tr.q_ref), [5e-3, 1e-2], rtol=1e-12)
    np.testing.assert_allclose(command_speed(tr.qdot_ref), [0.5, 0.2], rtol=1e-15)


def test_smooth_comprehensive_error_bounds_and_gradient():
    eps = 1e-4
    e = np.array([[0.0, 0.0, 0.0], [1e-5, 0.0, 0.0], [3e-3, 4e-3, 0.0]])
    tr = _traj([0.0, 1.0, 2.0], e)
    z = np.asarray(comprehensive_error(tr))
    zs = np.asarray(smooth_comprehensive_error(tr, eps))
    assert np.all(zs <= z + 1e-15) and np.all(zs >= z - eps - 1e-15)
    # quadratic near 0: |E|^2 / (2 eps) = 5e-7 at |E| = 1e-5 (next term relative (E/eps)^2/4)
    np.testing.assert_allclose(zs[1], 1e-10 / (2 * eps), rtol=3e-3)
    # linear far from 0: z - eps + eps^2 / (2 z) = 5e-3 - 1e-4 + 1e-6
    np.testing.assert_allclose(zs[2], 5e-3 - eps + eps**2 / (2 * 5e-3), rtol=1e-6)

    def loss(f, q):
        return jnp.sum(f(q, jnp.asarray(tr.q_ref)))
    q0 = jnp.asarray(tr.q_ref)  # zero error everywhere
    g_smooth = jax.grad(lambda q: loss(lambda a, b: smooth_comprehensive_error(a, eps, b), q))(q0)
    assert np.all(np.isfinite(g_smooth)) and np.all(g_smooth == 0.0)
    # the raw z_c has an infinite slope at zero error: its gradient there is NaN
    g_raw = jax.grad(lambda q: loss(comprehensive_error, q))(q0)
    assert np.all(np.isnan(np.asarray(g_raw)[:, :2]))


def _pattern():
    """30 samples, t = 0.0 .. 2.9 s; a transient before 1 s, then a constant 3-4-5 error."""
    t = np.arange(30) / 10.0  # exact decimal multiples, t[10] == 1.0
    err = np.zeros((30, 3))
    err[:, 0] = 3e-3
    err[:, 1] = np.where(t < 1.0, 0.04, 4e-3)
    err[:, 2] = 2e-3 * (-1.0) ** np.arange(30)  # alternating yaw error, zero mean
    return _traj(t, err)


def test_error_summary_window_from_1s_by_hand():
    s = error_summary(_pattern())  # default window t >= 1 s
    assert int(s.n_samples) == 20
    np.testing.assert_allclose(s.window, [1.0, 2.9])
    np.testing.assert_allclose([s.zc_mean, s.zc_peak, s.zc_rms], 5e-3, rtol=1e-12)
    np.testing.assert_allclose(s.err_mean_abs, [3e-3, 4e-3, 2e-3], rtol=1e-12)
    np.testing.assert_allclose(s.err_peak, [3e-3, 4e-3, 2e-3], rtol=1e-12)
    np.testing.assert_allclose(s.err_rms, [3e-3, 4e-3, 2e-3], rtol=1e-12)
    np.testing.assert_allclose(s.err_bias, [3e-3, 4e-3, 0.0], rtol=1e-12, atol=1e-15)
    assert not bool(s.diverged)


def test_error_report_gives_whole_run_and_window():
    rep = error_report(_pattern(), t_start=1.0)
    w, a = rep.whole_run, rep.after_transient
    z_tr = math.hypot(3e-3, 0.04)  # 10 samples before 1 s
    assert int(w.n_samples) == 30 and int(a.n_samples) == 20
    np.testing.assert_allclose(w.window, [0.0, 2.9])
    np.testing.assert_allclose(w.zc_mean, (10 * z_tr + 20 * 5e-3) / 30, rtol=1e-12)
    np.testing.assert_allclose(w.zc_peak, z_tr, rtol=1e-12)
    np.testing.assert_allclose(w.zc_rms, math.sqrt((10 * z_tr**2 + 20 * 5e-3**2) / 30),
                               rtol=1e-12)
    assert 0.0 <= float(w.t_zc_peak) < 1.0  # in the transient (equal there up to round-off)
    assert 1.0 <= float(a.t_zc_peak) <= 2.9

    np.testing.assert_allclose(w.err_peak, [3e-3, 0.04, 2e-3], rtol=1e-12)
    np.testing.assert_allclose(a.zc_mean, 5e-3, rtol=1e-12)
    # an explicit end of window and a JSON-ready dict
    s = error_summary(_pattern(), 0.0, 0.45)
    assert int(s.n_samples) == 5
    d = rep.as_dict()
    assert set(d) == {"whole_run", "after_transient"}
    assert isinstance(d["whole_run"]["zc_mean"], float) and d["whole_run"]["diverged"] is False


def test_binned_error_vs_speed_synthetic():
    v = np.array([0.05, 0.1, 0.3, 0.35, 0.6, 0.9, 1.0, 0.2, 0.8])
    z = np.array([1.0, 2.0, 3.0, 5.0, 4.0, 6.0, 8.0, 9.0, 7.0]) * 1e-3
    t = np.arange(9) / 10.0 + 1.0
    t[-2:] = [0.1, 0.2]  # the last two samples are in the transient: excluded
    tr = _traj(t, np.stack([z, 0 * z, 0 * z], 1), qdot_ref=np.stack([0 * v, v, 0 * v], 1))
    b = binned_error_vs_speed(tr, n_bins=4, t_start=1.0, v_range=(0.0, 1.0))
    np.testing.assert_allclose(b.edges, [0.0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(b.centers, [0.125, 0.375, 0.625, 0.875])
    np.testing.assert_array_equal(b.count, [2, 2, 1, 2])  # v = 1.0 is in the closed last bin
    np.testing.assert_allclose(b.zc_mean, [1.5e-3, 4e-3, 4e-3, 7e-3], rtol=1e-12)
    np.testing.assert_allclose(b.zc_max, [2e-3, 5e-3, 4e-3, 8e-3], rtol=1e-12)
    # default range = (min, max) of v_c in the window, = (0.05, 1.0); an empty bin gives NaN
    b = binned_error_vs_speed(tr, n_bins=5, t_start=1.0)
    np.testing.assert_allclose(np.asarray(b.edges)[[0, -1]], [0.05, 1.0], rtol=1e-12)
    # width 0.19: bins [.05,.24) {.05,.1}, [.24,.43) {.3,.35}, [.43,.62) {.6}, [.62,.81) {},
    # [.81,1] {.9,1.0}
    np.testing.assert_array_equal(b.count, [2, 2, 1, 0, 2])
    assert np.isnan(b.zc_mean[3]) and np.isnan(b.zc_max[3])
    np.testing.assert_allclose(np.asarray(b.zc_max)[[0, 1, 2, 4]], [2e-3, 5e-3, 4e-3, 8e-3],
                               rtol=1e-12)
    assert not bool(b.diverged)


def test_diverged_trajectory_gives_nan_and_flag():
    tr = _pattern()
    tr.diverged = True
    s = error_summary(tr)
    assert bool(s.diverged)
    for name in ("zc_mean", "zc_peak", "zc_rms", "t_zc_peak", "err_mean_abs", "err_bias",
                 "err_peak", "err_rms"):
        assert np.all(np.isnan(np.asarray(getattr(s, name)))), name
    rep = error_report(tr)
    assert bool(rep.whole_run.diverged) and np.isnan(rep.whole_run.zc_mean)
    b = binned_error_vs_speed(tr, n_bins=3)
    assert bool(b.diverged) and np.all(np.isnan(b.zc_mean)) and np.all(np.isnan(b.zc_max))
    # no flag, but a NaN in q anywhere in the run (here before the window) is divergence too
    tr = _pattern()
    tr.q = tr.q.copy()
    tr.q[3, 2] = np.nan
    s = error_summary(tr, t_start=1.0)
    assert bool(s.diverged) and np.isnan(s.zc_mean) and bool(is_diverged(tr))
    assert rep.as_dict()["whole_run"]["diverged"] is True


def test_explicit_arrays_jit_and_vmap():
    tr = _pattern()
    data = as_tracking(tr.t, tr.q, tr.q_ref, tr.qdot_ref)
    ref = error_summary(data)
    jitted = jax.jit(error_summary, static_argnames=("t_start", "t_end"))(data)
    np.testing.assert_allclose(jitted.zc_mean, ref.zc_mean, rtol=1e-12)
    # a batch of two runs (e.g. a gain sweep), the second diverged
    batch = jax.tree_util.tree_map(lambda x: jnp.stack([jnp.asarray(x)] * 2), data)
    batch = batch._replace(diverged=jnp.array([False, True]))
    out = jax.vmap(error_summary)(batch)
    np.testing.assert_allclose(out.zc_mean[0], 5e-3, rtol=1e-12)
    assert np.isnan(out.zc_mean[1]) and list(np.asarray(out.diverged)) == [False, True]
