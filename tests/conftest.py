"""Tests validate in float64 (the float32 checks ask for float32 explicitly)."""

import jax

jax.config.update("jax_enable_x64", True)

import os

# the ups3s command turns on JAX's persistent compilation cache (ups3s_jax/runtime.py); tests
# that call the command in-process must not write to the user's cache folder, and a test that
# checks the cache sets the variable itself
os.environ.setdefault("UPS3S_COMPILATION_CACHE", "0")
