"""Tests validate in float64 (the float32 checks ask for float32 explicitly)."""

import jax

jax.config.update("jax_enable_x64", True)
