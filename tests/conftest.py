"""Test configuration.

The suite runs in the configuration users get: JAX's default 32-bit mode (`jax_enable_x64`
off, float32 states). A test that compares against closed forms to float64 accuracy asks for
float64 explicitly with the ``float64`` marker (``pytestmark = pytest.mark.float64`` for a
whole module, whose module-scoped fixtures then run in float64 too); the marked code runs
inside ``with jax.enable_x64(True):``. The library itself never changes `jax_enable_x64`.

BLAS threads: the suite runs on as many workers as the machine has cores, so each worker's
NumPy/SciPy BLAS runs one thread (a pool per worker would oversubscribe the cores, and OpenBLAS
threads spin while they wait for work). Subprocesses started by tests inherit the setting.

Compiled programs: the suite's processes (its workers, the command lines and notebook kernels
that tests start) share one JAX compilation cache, a temporary directory made by the first
process and removed by it at the end. Many tests run the same program (same model structure,
estimator and tile) in different processes; a process that finds it in the cache loads it
instead of compiling it again. A loaded program is the compiled one, so results are the same
bits. A ``JAX_COMPILATION_CACHE_DIR`` set by the caller is used as it is and kept.

Devices: JAX's backend starts when this file is imported, with one CPU device (the API's
default), whatever test a worker runs first.
"""

import gc
import os
import shutil
import tempfile

# libraries loaded from now on (SciPy's own BLAS, subprocesses) read the variable; those
# already loaded (NumPy's, loaded by a plugin) are limited at run time
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# Set before JAX is imported here and inherited by every process the suite starts (xdist's
# workers are started after this file is imported by the controlling process). Programs that
# compile in well under a second are cached too: most of the suite's programs are small.
_OWN_CACHE = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _OWN_CACHE = tempfile.mkdtemp(prefix="jaxcons-tests-xla-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _OWN_CACHE
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import jax  # noqa: E402
import pytest  # noqa: E402
import threadpoolctl  # noqa: E402

# JAX may have been imported by a plugin before this file, its options read from the
# environment already
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update(
    "jax_persistent_cache_min_compile_time_secs",
    float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
)
jax.config.update(
    "jax_persistent_cache_min_entry_size_bytes",
    int(os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"]),
)

# Python's cyclic garbage collector: tracing and lowering create many short-lived objects, and
# with the default thresholds a full collection walks every live object (JAX's, SciPy's,
# pytest's) every few seconds of compiling. Collections are made rarer and the objects alive
# after the imports are kept out of them (`gc.freeze`); memory still comes back by reference
# counting, and cycles at the next, rarer collection.
gc.set_threshold(50_000, 20, 10)
gc.freeze()

threadpoolctl.threadpool_limits(int(os.environ["OPENBLAS_NUM_THREADS"]), user_api="blas")

# JAX's backend starts now, with the library's default for API users (one CPU device unless the
# environment says otherwise). Started later, its device count would depend on which test ran
# first in a worker: the command line, called in-process by a test before anything else started
# the backend, gives JAX one device per core for the rest of that worker's life.
jax.devices()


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


def pytest_unconfigure(config):
    # only the process that made the cache removes it (workers and subprocesses inherit it)
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)
