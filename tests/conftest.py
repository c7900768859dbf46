import jax
import pytest


# Two CPU devices for the sharding tests; this must run before any JAX operation.
jax.config.update("jax_num_cpu_devices", 2)
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture
def float32():
    """Run a test body with x64 off (arrays made inside are float32)."""
    with jax.enable_x64(False):
        yield
