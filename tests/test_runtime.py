"""The XLA settings applied by ups3s_jax/runtime.py never override the user and act only before
JAX's backend starts."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp

from ups3s_jax import runtime


def test_user_choices_and_opt_out_are_kept():
    opt_out = {"UPS3S_XLA_DEFAULTS": "0", "XLA_FLAGS": "--foo"}
    assert runtime.configure_xla(opt_out).startswith("opted out")
    assert runtime.use_all_cpu_cores(opt_out).startswith("opted out")
    assert opt_out["XLA_FLAGS"] == "--foo"
    user = {"XLA_FLAGS": "--xla_backend_extra_options=x=1 --xla_force_host_platform_device_count=3"}
    assert runtime.configure_xla(dict(user)) == "user XLA_FLAGS kept"
    assert runtime.use_all_cpu_cores(dict(user)) == "user device count kept"


def test_too_late_once_the_backend_runs():
    jnp.zeros(1).block_until_ready()          # the backend is started in this process now
    env = {"XLA_FLAGS": ""}
    assert runtime.configure_xla(env).startswith("too late")
    assert runtime.use_all_cpu_cores(env).startswith("too late")
    assert env["XLA_FLAGS"] == ""


def test_fresh_process_gets_the_loop_option_and_one_device_per_core():
    code = ("import ups3s_jax, ups3s_jax.runtime as r, jax, os; s = r.use_all_cpu_cores(); "
            "print(os.environ['XLA_FLAGS']); print(len(jax.local_devices()), os.cpu_count(), s)")
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "UPS3S_XLA_DEFAULTS")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120, check=True).stdout.splitlines()
    assert runtime.SMALL_WHILE_LOOP_OPTION in out[0]
    n_devices, n_cpu, _ = out[1].split(maxsplit=2)
    assert int(n_devices) == (int(n_cpu) if int(n_cpu) > 1 else 1)
    assert jax.devices()                       # this process is untouched


def test_compilation_cache_folder_choices():
    home = os.path.expanduser("~")
    assert runtime.compilation_cache_dir({}) == os.path.join(home, ".cache", "ups3s", "xla")
    assert runtime.compilation_cache_dir({"XDG_CACHE_HOME": "/c"}) == "/c/ups3s/xla"
    assert runtime.compilation_cache_dir({"UPS3S_COMPILATION_CACHE": "/tmp/x/"}) == "/tmp/x"
    for off in ("0", "off", "No", "false"):
        assert runtime.compilation_cache_dir({"UPS3S_COMPILATION_CACHE": off}) is None
    # a cache the user set up for JAX itself is left alone
    assert runtime.compilation_cache_dir({"JAX_COMPILATION_CACHE_DIR": "/j"}) is None
    assert runtime.enable_compilation_cache({"UPS3S_COMPILATION_CACHE": "0"}).startswith("off")
    assert runtime.enable_compilation_cache({"JAX_COMPILATION_CACHE_DIR": "/j"}) == "JAX's own (/j)"
    assert not jax.config.jax_compilation_cache_dir      # none of this touched this process


def test_command_stores_its_compiled_rollout_and_says_so(tmp_path):
    # a fresh `ups3s simulate` writes the rollout's compiled program to the cache folder, and
    # `ups3s info` reports the cache; the reuse itself is JAX's (timed in docs/performance.md)
    cache = tmp_path / "cache"
    env = {**os.environ, "UPS3S_COMPILATION_CACHE": str(cache)}
    subprocess.run([sys.executable, "-m", "ups3s", "simulate", "--controller", "pid",
                    "--duration", "1", "--out", str(tmp_path / "out")], env=env,
                   capture_output=True, text=True, timeout=600, check=True)
    entries = [p.name for p in cache.iterdir()]
    # with its progress bar, simulate runs the rollout in parts (simulation.rollout_in_parts):
    # the compiled tick loop is `_parts_ticks`; without progress it is `compiled_rollout`
    assert any(name.startswith(("jit__parts_ticks", "jit_compiled_rollout"))
               for name in entries), entries
    info = subprocess.run([sys.executable, "-m", "ups3s", "info"], env=env,
                          capture_output=True, text=True, timeout=300, check=True).stdout
    assert f"compilation cache            on ({cache})" in info
