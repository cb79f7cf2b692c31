"""Studies built on ups3s_jax and tuning: each subpackage reproduces or extends one study."""
