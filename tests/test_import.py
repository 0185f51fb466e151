"""Importing dipjax changes no process-wide state and compiles nothing (fresh subprocesses)."""
import subprocess
import sys

MODULES = "dipjax, dipjax.scene, dipjax.ewald, dipjax.mobility, dipjax.neighbors, dipjax.integrate, dipjax.driver"

PROBE = f"""
import warnings, sys
import jax
import scipy.special  # installs its own SpecialFunctionWarning filter at import (not dipjax's)
before = list(warnings.filters)
jax.config.update("jax_log_compiles", True)
import {MODULES}
from dipjax import Scene, simulate
assert warnings.filters == before, "import changed warnings.filters"
assert "jax_md" not in sys.modules, "jax-md (which compiles at its own import) was imported"
assert not jax.config.jax_enable_x64, "import switched on x64"
from dipjax import hostmemory
# 64 MiB is above glibc's adaptive mmap threshold (<= 32 MiB): only dipjax's opt-in setting keeps it in the heap
assert hostmemory.reuses_blocks_of(64 << 20) in (False, None), "import changed malloc's thresholds"
print("ok")
"""


def test_import_leaves_global_state_alone_and_compiles_nothing():
    done = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "ok"
    # with jax_log_compiles on, every compilation logs "Compiling ..." to stderr
    assert "Compiling" not in done.stderr, done.stderr[-2000:]


def test_neighbour_lists_install_no_warning_filter():
    """Building and updating a list leaves the process's warning filters as they were."""
    probe = """
import warnings
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp, numpy as np
from dipjax import Scene, neighbors
scene = Scene.create(20, (12.0, 12.0, 12.0), tol=1e-3, near_field=False)
x = jnp.asarray(np.random.default_rng(0).random((20, 3)) * 12.0)
before = list(warnings.filters)
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    nbrs = neighbors.neighbor_fn(scene).allocate(x)
    nbrs = jax.jit(lambda x, n: n.update(x))(x, nbrs)
assert warnings.filters == before
assert not [w for w in caught if "scatter inputs" in str(w.message)], [str(w.message) for w in caught]
print("ok")
"""
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "ok"
