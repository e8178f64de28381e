import jax

# float64 throughout the tests (the library itself never flips global config)
jax.config.update("jax_enable_x64", True)
