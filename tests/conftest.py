"""Test configuration.

The suite runs with float64 enabled (many tests compare against closed forms to 1e-9). This is a
test-suite setting: the library itself never changes `jax_enable_x64`; the float32 paths are tested
by passing `dtype=jnp.float32` explicitly.
"""

import jax

jax.config.update("jax_enable_x64", True)
