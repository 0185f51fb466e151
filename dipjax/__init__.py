"""dipjax: differentiable simulation of dipolophoresis in suspensions of ideally conductive spheres.

Units: lengths in sphere radius a, velocities in eps a E0^2 / eta, times in eta / (eps E0^2),
stresses in eps E0^2.

Precision: a Scene is float64 by default, which needs JAX's x64 mode. As for any JAX program, the
user switches it on once, at the start: ``jax.config.update("jax_enable_x64", True)``. dipjax does
not change that process-wide setting behind the user's back (it would silently change the dtype of
every other JAX computation in the process); a float64 Scene without it is refused with a one-line
message saying so, and ``dtype="float32"`` runs without it. The ``dipjax`` command, being the whole
program, switches x64 on itself.
"""
__version__ = "0.1.0"

# The public names are imported on first use (PEP 562), so that `import dipjax.cli` (the `dipjax`
# command) parses its arguments and answers --help or a typo before anything imports JAX.
_LAZY = {"Scene": "dipjax.scene", "Trajectory": "dipjax.driver", "simulate": "dipjax.driver",
         "analyze": "dipjax.analysis"}

__all__ = ["Scene", "Trajectory", "simulate", "analyze", "__version__"]


def __getattr__(name):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'dipjax' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
