"""The one XLA setting ups3s applies when it is imported, and how to opt out.

XLA:CPU runs each fusion of a ``while`` loop body (the rollout's ``lax.scan`` over control ticks,
the RK4 substep and stage loops) as a separate kernel dispatched by its thunk runtime, unless the
loop's buffers are below ``xla_cpu_small_while_loop_byte_threshold`` (1 kB by default), in which
case the whole loop is compiled into one function. The plant carries a few hundred bytes per
rollout, but a batch or a trajectory record exceeds 1 kB, so by default every tick pays hundreds of
dispatches. Raising the threshold compiles the rollout loop as one function: measured on the
2-core development machine, a 10 s closed-loop rollout runs 3-5x faster and compiles faster, with
the same arithmetic (the test suite's round-off comparisons with the NumPy peer hold unchanged);
see docs/performance.md.

The setting must be in ``XLA_FLAGS`` before JAX starts its backend (the first computation), so
:func:`configure_xla` runs when ``ups3s_jax`` is imported. It never overrides a user's choice:

* ``UPS3S_XLA_DEFAULTS=0`` in the environment: nothing is changed;
* an ``XLA_FLAGS`` that already sets ``xla_backend_extra_options``: left as it is;
* otherwise the option is appended to ``XLA_FLAGS`` (other flags kept).

If the backend was already started (JAX computations ran before ``import ups3s_jax``), the setting
can no longer take effect; :func:`xla_status` says so, and ``ups3s info`` prints it.
"""

from __future__ import annotations

import os

__all__ = ["SMALL_WHILE_LOOP_OPTION", "configure_xla", "xla_status", "result_settings",
           "use_all_cpu_cores",
           "compilation_cache_dir", "enable_compilation_cache", "compilation_cache_status"]

SMALL_WHILE_LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold=1000000000"
_FLAG = f"--xla_backend_extra_options={SMALL_WHILE_LOOP_OPTION}"

_status = "not configured"


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge
    except ImportError:          # pragma: no cover - JAX internals moved; assume not started
        return False
    check = getattr(xla_bridge, "backends_are_initialized", None)
    return bool(check()) if check is not None else False


def configure_xla(environ=None) -> str:
    """Append the small-while-loop option to ``XLA_FLAGS`` unless the user opted out or chose
    backend options already. Returns what happened: "applied", "opted out (UPS3S_XLA_DEFAULTS=0)",
    "user XLA_FLAGS kept", or "too late (JAX backend already started)"."""
    global _status
    env = os.environ if environ is None else environ
    flags = env.get("XLA_FLAGS", "")
    if env.get("UPS3S_XLA_DEFAULTS", "1").strip() == "0":
        status = "opted out (UPS3S_XLA_DEFAULTS=0)"
    elif "xla_backend_extra_options" in flags:
        status = "user XLA_FLAGS kept" if _FLAG not in flags else "applied"
    elif _backend_started():
        status = "too late (JAX backend already started)"
    else:
        env["XLA_FLAGS"] = f"{flags} {_FLAG}".strip()
        status = "applied"
    if environ is None:
        _status = status
    return status


def xla_status() -> str:
    """What :func:`configure_xla` did at import, and the XLA_FLAGS now in effect."""
    return f"{_status}; XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}"


def result_settings(environ=None) -> dict:
    """The process-wide XLA settings that change results, for a sweep's fingerprint.

    The small-while-loop option compiles the rollout loop as one function: the same arithmetic in
    another order, so results move at round-off (about 1e-14 relative). A sweep records the
    backend options in effect, so resuming it under another setting is refused by name (its
    chunks would not be bit-identical) instead of mixing the two. The host device count is not
    recorded: the chunk layout and every sample's inputs do not depend on it (docs/sweeps.md)."""
    env = os.environ if environ is None else environ
    options = [f.split("=", 1)[1] for f in env.get("XLA_FLAGS", "").split()
               if f.startswith("--xla_backend_extra_options=")]
    return {"xla_backend_extra_options": options[-1] if options else None}


def use_all_cpu_cores(environ=None) -> str:
    """Expose every CPU core as a JAX host device (``--xla_force_host_platform_device_count``),
    so that a sweep sharded over ``jax.local_devices()`` runs one shard per core. XLA:CPU runs a
    while loop (a rollout) on one thread, so on one device a batch uses one core; measured on the
    2-core development machine, a 256-sample 20 s PID sweep took 62.9 s on 1 device and 41.9 s on
    2 (compile included). The metrics of the 246 samples that stay stable agree to 3e-10
    (relative); the 10 soft-oil samples whose yaw runs away differ, as chaotic trajectories do
    between any two compilations of different batch shapes (docs/sweeps.md). Used by ``ups3s sweep``; like :func:`configure_xla` it never
    overrides a device count the user set, honours ``UPS3S_XLA_DEFAULTS=0``, and can only act
    before the backend starts. Returns what happened."""
    env = os.environ if environ is None else environ
    flags = env.get("XLA_FLAGS", "")
    if env.get("UPS3S_XLA_DEFAULTS", "1").strip() == "0":
        return "opted out (UPS3S_XLA_DEFAULTS=0)"
    if "xla_force_host_platform_device_count" in flags:
        return "user device count kept"
    if _backend_started():
        return "too late (JAX backend already started)"
    n = os.cpu_count() or 1
    if n <= 1:
        return "one core"
    env["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()
    return f"{n} host devices"


# ---------------------------------------------------------------------------------------------
# persistent compilation cache (the command line only)

_cache_status = "off (not enabled: the library does not write caches on import)"


def compilation_cache_dir(environ=None):
    """Where ``ups3s`` commands keep JAX's persistent compilation cache, or None for none.

    ``UPS3S_COMPILATION_CACHE``: "0" / "off" / "no" for none, otherwise a folder; unset:
    ``$XDG_CACHE_HOME/ups3s/xla`` (``~/.cache/ups3s/xla``). A cache the user configured for JAX
    (``JAX_COMPILATION_CACHE_DIR``) is left to JAX: None."""
    env = os.environ if environ is None else environ
    choice = env.get("UPS3S_COMPILATION_CACHE", "").strip()
    if choice.lower() in ("0", "off", "no", "false"):
        return None
    if env.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    if choice:
        return os.path.abspath(os.path.expanduser(choice))
    base = env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "ups3s", "xla")


def enable_compilation_cache(environ=None) -> str:
    """Turn on JAX's persistent compilation cache in :func:`compilation_cache_dir` (called by
    the ``ups3s`` command before it compiles anything; programs that take >= 1 s to compile are
    stored, keyed by JAX, XLA flags, backend and program, so a stale entry cannot be used).

    Why: a command's compiles are most of its start-up - the 10 s rollout 8 s, the reverse-mode
    tuning gradient ~70 s - and a second run of the same command loads them instead (measured in
    docs/performance.md). An entry is 1-2 MB; JAX does not cap the folder by default (a cap needs
    the ``filelock`` package), and deleting it at any time is safe. Returns what happened (also
    :func:`compilation_cache_status`)."""
    global _cache_status
    import jax

    env = os.environ if environ is None else environ
    path = compilation_cache_dir(env)
    if path is None:
        if env.get("JAX_COMPILATION_CACHE_DIR"):
            status = f"JAX's own ({env['JAX_COMPILATION_CACHE_DIR']})"
        else:
            status = "off (UPS3S_COMPILATION_CACHE)"
    elif jax.config.jax_compilation_cache_dir:
        status = f"already set ({jax.config.jax_compilation_cache_dir})"
    else:
        try:
            os.makedirs(path, exist_ok=True)
        except OSError as e:
            status = f"off (cannot create {path}: {e.strerror})"
        else:
            jax.config.update("jax_compilation_cache_dir", path)
            status = f"on ({path})"
    _cache_status = status
    return status


def compilation_cache_status() -> str:
    """What :func:`enable_compilation_cache` did in this process."""
    return _cache_status
