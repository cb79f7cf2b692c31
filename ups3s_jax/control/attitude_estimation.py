"""Neural-network attitude estimator: leg lengths -> attitude (the paper's FK by network, Sec. 4.4).

The paper obtained the platform attitude for the outer loop from the measured leg lengths with a
neural network instead of a numerical forward kinematics. This module reproduces that as a
feature (Newton FK is the default, docs/model.md 2) and compares the two.

Network (pure JAX; parameters a pytree):
    x = (l - l_home) / l_scale                          (l_scale = 0.1 m)
    y = W_s x + b_s + MLP(x)                            (linear skip + tanh MLP, default 32-32)
    q = q_center + q_scale * y                          (q_center = (0, 0, home_yaw),
                                                         q_scale = (0.25, 0.25, 0.1) rad)
The skip layer carries the (nearly linear) bulk of the map; it is initialised by least squares on
the training set (closed form, so training starts from the best linear estimator: ~1e-2 rad of
error, the FK's curvature over the workspace), and then trained together with the MLP, which
learns the nonlinear remainder. Training: optax Adam with cosine-decayed learning rate, full batch,
mean squared error of the scaled output y, on inverse-kinematics samples of the workspace
|roll|, |pitch| <= 0.25 rad, yaw = home_yaw +- 0.1 rad, drawn uniformly with an explicit PRNG key.
The held-out test set of :func:`compare_estimators` is a regular grid (not drawn from the training
distribution's samples).

Full training: ``python -m ups3s_jax.control.attitude_estimation [steps]`` (32-32, 4096 samples,
20000 Adam steps by default, ~4 min on a 2-core CPU, then prints :func:`compare_estimators`).
Measured (float64): held-out grid max error 8.2e-4 rad, RMS 9.5e-5 rad after 20000 steps; a 64-64
net was no better at the same step count (max 1.3e-3, RMS 1.1e-4): Adam's slow final convergence,
not capacity, limits the accuracy. Newton FK is exact to ~1e-15 rad.
"""

from __future__ import annotations

import functools
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..kinematics import forward_kinematics, leg_lengths
from ..params import Params, default_params, home_attitude

__all__ = [
    "AttitudeMLP",
    "init_attitude_mlp",
    "mlp_forward_kinematics",
    "workspace_samples",
    "train_attitude_mlp",
    "default_attitude_mlp",
    "compare_estimators",
    "WORKSPACE",
]

# workspace of the estimator: |roll|, |pitch| <= 0.25 rad, yaw = home_yaw +- 0.1 rad
WORKSPACE = dict(roll=0.25, pitch=0.25, yaw=0.1)
_L_SCALE = 0.1


_ik_batch = jax.jit(jax.vmap(leg_lengths, in_axes=(0, None)))   # (n, 3) rad -> (n, 3) m


class AttitudeMLP(NamedTuple):
    """Parameters of the estimator (a pytree).

    weights: dict with "skip": (W (3, 3), b (3,)) and "layers": tuple of (W (n_in, n_out),
      b (n_out,)), the last layer mapping to 3 outputs; these are the trained leaves.
    l_center (3,) m, l_scale () m, q_center (3,) rad, q_scale (3,) rad: fixed normalisation.
    """

    weights: Any
    l_center: Any
    l_scale: Any
    q_center: Any
    q_scale: Any


def _mlp_out(weights, x):
    ws, bs = weights["skip"]
    lin = x @ ws + bs                 # the linear estimate, ~uniform in [-1, 1]^3
    h = lin
    layers = weights["layers"]
    for w, b in layers[:-1]:
        h = jnp.tanh(h @ w + b)
    w, b = layers[-1]
    return lin + h @ w + b


def mlp_forward_kinematics(mlp_params: AttitudeMLP, lengths):
    """Attitude (..., 3) rad from leg lengths (..., 3) m by the network."""
    lengths = jnp.asarray(lengths)
    x = (lengths - mlp_params.l_center) / mlp_params.l_scale
    return mlp_params.q_center + mlp_params.q_scale * _mlp_out(mlp_params.weights, x)


@functools.partial(jax.jit, static_argnames=("sizes", "dtype"))
def _init_weights(key, sizes, dtype):
    keys = jax.random.split(key, len(sizes) - 1)
    layers = []
    for k, n_in, n_out in zip(keys, sizes[:-1], sizes[1:]):
        lim = np.sqrt(6.0 / (n_in + n_out))
        layers.append((jax.random.uniform(k, (n_in, n_out), dtype, -lim, lim),
                       jnp.zeros((n_out,), dtype)))
    # the last layer starts small so the initial output is the skip path
    w_last, b_last = layers[-1]
    layers[-1] = (0.01 * w_last, b_last)
    return {"skip": (jnp.zeros((3, 3), dtype), jnp.zeros((3,), dtype)), "layers": tuple(layers)}


def init_attitude_mlp(key, hidden=(32, 32), p: Params | None = None, dtype=None) -> AttitudeMLP:
    """Random initialisation (Glorot-uniform weights, zero biases; skip layer zero).

    Args: key PRNG key; hidden widths of the tanh layers; p nominal Params (geometry, home).
    """
    p = default_params() if p is None else p
    dtype = jnp.dtype(dtype or (jnp.float64 if jax.config.jax_enable_x64 else jnp.float32))
    weights = _init_weights(key, tuple(int(h) for h in (3, *hidden, 3)), dtype)
    q_home = jnp.asarray(home_attitude(p), dtype)
    l_home = jnp.asarray(_ik_batch(q_home[None], p)[0], dtype)
    return AttitudeMLP(weights, l_home, jnp.asarray(_L_SCALE, dtype), q_home,
                       jnp.asarray([WORKSPACE["roll"], WORKSPACE["pitch"], WORKSPACE["yaw"]],
                                   dtype))


def workspace_samples(key, n: int, p: Params | None = None, dtype=None, margin: float = 1.0):
    """n attitudes drawn uniformly in the workspace (its half-widths times ``margin``) and their
    IK leg lengths: (q (n, 3) rad, lengths (n, 3) m)."""
    p = default_params() if p is None else p
    dtype = dtype or (jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    half = margin * jnp.asarray([WORKSPACE["roll"], WORKSPACE["pitch"], WORKSPACE["yaw"]], dtype)
    q = jnp.asarray(home_attitude(p), dtype) + half * _uniform(key, int(n), jnp.dtype(dtype))
    return q, _ik_batch(q, p)


@functools.partial(jax.jit, static_argnames=("n", "dtype"))
def _uniform(key, n, dtype):
    return jax.random.uniform(key, (n, 3), dtype, -1.0, 1.0)


def train_attitude_mlp(key, hidden=(32, 32), n_samples: int = 4096, steps: int = 3000,
                       learning_rate: float = 1e-2, p: Params | None = None,
                       margin: float = 1.1, return_history: bool = False):
    """Train the estimator with optax Adam on IK samples of the workspace.

    Args:
      key: PRNG key (split for the initialisation and the samples).
      hidden: tanh layer widths.
      n_samples: training attitudes (full batch).
      margin: the training box is the workspace enlarged by this factor (default 10 %), so the
        workspace's edges and corners are not extrapolation for the network.
      steps: Adam steps; learning rate cosine-decays from ``learning_rate`` to 1 % of it.
      p: nominal Params (geometry).
      return_history: also return the loss per step (numpy array).
    Returns: AttitudeMLP (and the loss history if asked).
    """
    p = default_params() if p is None else p
    k_init, k_data = jax.random.split(key)
    mlp = init_attitude_mlp(k_init, hidden, p)
    q, lengths = workspace_samples(k_data, n_samples, p, mlp.q_center.dtype, margin)
    x = (lengths - mlp.l_center) / mlp.l_scale
    y = (q - mlp.q_center) / mlp.q_scale
    weights, hist = _fit(mlp.weights, x, y, int(steps), float(learning_rate))
    out = mlp._replace(weights=weights)
    return (out, np.asarray(hist)) if return_history else out


@functools.partial(jax.jit, static_argnames=("steps", "learning_rate"))
def _fit(weights, x, y, steps, learning_rate):
    """Least-squares start of the skip layer, then ``steps`` full-batch Adam steps (one scan)."""
    xa = jnp.concatenate([x, jnp.ones((x.shape[0], 1), x.dtype)], axis=1)
    sol = jnp.linalg.lstsq(xa, y)[0]
    weights = dict(weights, skip=(sol[:3], sol[3]))

    def loss_fn(wts):
        return jnp.mean((_mlp_out(wts, x) - y) ** 2)

    opt = optax.adam(optax.cosine_decay_schedule(learning_rate, steps, alpha=0.01))

    def body(carry, _):
        w, s = carry
        loss, grad = jax.value_and_grad(loss_fn)(w)
        upd, s = opt.update(grad, s, w)
        return (optax.apply_updates(w, upd), s), loss

    (weights, _), hist = jax.lax.scan(body, (weights, opt.init(weights)), None, length=steps)
    return weights, hist


_DEFAULT_CACHE: dict = {}


def default_attitude_mlp(p: Params | None = None) -> AttitudeMLP:
    """The default network for ``make_compound_impedance(estimator="mlp")``: trained once per
    nominal geometry and cached for the session (key PRNGKey(0), 32-32, 2048 samples, 5000
    Adam steps: ~15-30 s on a 2-core CPU; held-out max error ~2e-3 rad, RMS ~3e-4 rad). For a
    better net train longer (module ``__main__``) and pass it as ``mlp_params``."""
    p = default_params() if p is None else p
    tag = tuple(float(np.asarray(getattr(p, f))) for f in
                ("upper_radius", "lower_radius", "joint_height", "home_yaw")) + \
        tuple(np.asarray(p.joint_angles, dtype=float).tolist())
    if tag not in _DEFAULT_CACHE:
        _DEFAULT_CACHE[tag] = train_attitude_mlp(jax.random.PRNGKey(0), n_samples=2048,
                                                 steps=5000, p=p)
    return _DEFAULT_CACHE[tag]


def _grid(p: Params, n_rp: int, n_yaw: int, dtype):
    r = np.linspace(-WORKSPACE["roll"], WORKSPACE["roll"], n_rp)
    pt = np.linspace(-WORKSPACE["pitch"], WORKSPACE["pitch"], n_rp)
    y = float(np.asarray(p.home_yaw)) + np.linspace(-WORKSPACE["yaw"], WORKSPACE["yaw"], n_yaw)
    q = np.stack(np.meshgrid(r, pt, y, indexing="ij"), -1).reshape(-1, 3)
    q = jnp.asarray(q, dtype)
    return q, _ik_batch(q, p)


def _median_time(fn, arg, repeats):
    jax.block_until_ready(fn(arg))            # compile + warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(arg))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def compare_estimators(mlp_params: AttitudeMLP | None = None, p: Params | None = None,
                       grid=(21, 7), repeats: int = 200, loop_length: int = 1000,
                       newton_iterations: int = 8, warm_iterations: int = 3) -> dict:
    """Accuracy and cost of the MLP against Newton FK on a held-out grid.

    Accuracy: on a regular grid of ``grid[0]`` x ``grid[0]`` roll/pitch values over +-0.25 rad and
    ``grid[1]`` yaw values over home_yaw +- 0.1 rad (an IK-exact test set), the error of each
    estimator against the true attitude: max |error| and RMS per axis and over all axes (rad).
    Newton is run cold (from home, ``newton_iterations`` steps, the project default).

    Cost (seconds per single-attitude call, median of ``repeats``):
      per_call_s: one jitted call on a (3,) input (includes dispatch overhead, ~the same for both);
      in_loop_s: inside one jitted ``lax.scan`` of ``loop_length`` sequential calls (the
        controller's situation: no dispatch), divided by ``loop_length``. For Newton both a cold
        start (``newton_iterations``) and the controller's warm start (``warm_iterations`` from the
        previous sample's estimate) are timed.
    Returns: dict with keys "mlp", "newton" (accuracy and cost), "newton_warm" (cost), "grid"
    (sizes), "mlp_hidden".
    """
    p = default_params() if p is None else p
    if mlp_params is None:
        mlp_params = default_attitude_mlp(p)
    dtype = mlp_params.q_center.dtype
    q_true, lengths = _grid(p, grid[0], grid[1], dtype)

    newton = jax.jit(lambda l: forward_kinematics(l, p, iterations=newton_iterations))
    newton_warm = jax.jit(lambda l, g: forward_kinematics(l, p, q_guess=g,
                                                          iterations=warm_iterations))
    mlp = jax.jit(lambda l: mlp_forward_kinematics(mlp_params, l))

    def accuracy(est):
        err = np.asarray(est) - np.asarray(q_true)
        return dict(max_error_rad=float(np.abs(err).max()),
                    rms_error_rad=float(np.sqrt(np.mean(err**2))),
                    max_error_per_axis_rad=np.abs(err).max(0).tolist(),
                    rms_error_per_axis_rad=np.sqrt(np.mean(err**2, 0)).tolist())

    out = {"grid": {"roll_pitch_points": grid[0], "yaw_points": grid[1],
                    "n": int(q_true.shape[0])},
           "mlp_hidden": [int(w.shape[1]) for w, _ in mlp_params.weights["layers"][:-1]]}
    out["newton"] = accuracy(jax.vmap(newton)(lengths))
    out["mlp"] = accuracy(jax.vmap(mlp)(lengths))

    l0 = lengths[len(lengths) // 3]
    q0 = q_true[len(lengths) // 3]
    guess = q0 + 1e-3

    def in_loop(step_fn):
        @jax.jit
        def loop(base):
            def body(c, i):
                li = base + 1e-6 * jnp.sin(i * 1e-2)   # a slowly varying input, as in a rollout
                return step_fn(li, c), None
            return jax.lax.scan(body, guess, jnp.arange(loop_length, dtype=base.dtype))[0]
        return _median_time(loop, l0, max(5, repeats // 20)) / loop_length

    out["newton"].update(per_call_s=_median_time(newton, l0, repeats),
                         in_loop_s=in_loop(lambda l, c: forward_kinematics(
                             l, p, iterations=newton_iterations)),
                         iterations=newton_iterations)
    out["newton_warm"] = dict(per_call_s=_median_time(lambda l: newton_warm(l, guess), l0,
                                                      repeats),
                              in_loop_s=in_loop(lambda l, c: forward_kinematics(
                                  l, p, q_guess=c, iterations=warm_iterations)),
                              iterations=warm_iterations)
    out["mlp"].update(per_call_s=_median_time(mlp, l0, repeats),
                      in_loop_s=in_loop(lambda l, c: mlp_forward_kinematics(mlp_params, l)))
    return out


if __name__ == "__main__":  # full training and the comparison
    import json
    import sys

    jax.config.update("jax_enable_x64", True)
    steps = int(sys.argv[1]) if len(sys.argv) > 1 else 20000
    t0 = time.perf_counter()
    net, history = train_attitude_mlp(jax.random.PRNGKey(0), hidden=(32, 32), n_samples=4096,
                                      steps=steps, return_history=True)
    print(f"trained 32-32 MLP, {steps} Adam steps in {time.perf_counter() - t0:.1f} s, "
          f"final loss {history[-1]:.3e}")
    print(json.dumps(compare_estimators(net), indent=2))
