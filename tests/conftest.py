"""Identity tests run in float64; tests that need float32 ask SimConfig for it."""

import jax

jax.config.update("jax_enable_x64", True)
