"""dipjax: differentiable simulation of dipolophoresis in suspensions of ideally conductive spheres.

Units: lengths in sphere radius a, velocities in eps a E0^2 / eta, times in eta / (eps E0^2),
stresses in eps E0^2. The package runs in float64 by default (x64 is enabled here, on import);
a Scene may select float32.
"""
import jax

jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"

from dipjax.scene import Scene  # noqa: E402
from dipjax.driver import Trajectory, simulate  # noqa: E402
from dipjax.analysis import analyze  # noqa: E402

__all__ = ["Scene", "Trajectory", "simulate", "analyze", "__version__"]
