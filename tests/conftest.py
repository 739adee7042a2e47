"""Test configuration.

The suite runs in the configuration users get: JAX's default 32-bit mode (`jax_enable_x64`
off, float32 states). A test that compares against closed forms to float64 accuracy asks for
float64 explicitly with the ``float64`` marker (``pytestmark = pytest.mark.float64`` for a
whole module, whose module-scoped fixtures then run in float64 too); the marked code runs
inside ``with jax.enable_x64(True):``. The library itself never changes `jax_enable_x64`.
"""

import jax
import pytest


@pytest.fixture(autouse=True, scope="module")
def _module_float64(request):
    # Autouse fixtures run first within their scope, so module fixtures see the same mode.
    if request.node.get_closest_marker("float64") is not None:
        with jax.enable_x64(True):
            yield
    else:
        yield


@pytest.fixture(autouse=True)
def _test_float64(request):
    if request.node.get_closest_marker("float64") is not None:
        with jax.enable_x64(True):
            yield
    else:
        yield
