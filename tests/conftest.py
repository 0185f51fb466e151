"""Tests run in float64, as a user of dipjax does after switching on JAX's x64 mode."""
import jax

jax.config.update("jax_enable_x64", True)
