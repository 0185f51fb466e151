"""Scene: everything a simulation needs, as a frozen pytree.

Static fields change the compiled program (shapes, switches, dtype) and are hashed into jit
caches; traced fields (box lengths, field direction, dt, Ewald splitting parameter) are pytree
leaves that users vmap over or differentiate. Lengths are in sphere radii a, times in
eta / (eps E0^2).
"""
from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dipjax import tensors, tuning

from dipjax.constants import CONTACT as CONTACT_CUTOFF, NEAR_FIELD_CUTOFF, PHI_RCP, SPHERE_VOLUME

#: The densest packing of spheres.
PHI_MAX = math.pi / (3.0 * math.sqrt(2.0))
TOL_RANGE = (1e-12, 1e-1)
DTYPES = ("float64", "float32")
#: Tightest Ewald tolerance float32 can honour.
FLOAT32_TOL = 1e-5


def _fail(name: str, value: Any, allowed: str) -> None:
    raise ValueError(f"{name}={value!r} is not allowed: {allowed}")


def _real(name: str, value: Any) -> float:
    """float(value), or a one-line ValueError naming the parameter (e.g. phi=[0.3], dt="abc")."""
    if isinstance(value, (str, bytes)):
        _fail(name, value, "a number is required, not a string")
    try:
        return float(value)
    except (TypeError, ValueError):
        _fail(name, value, f"a number is required, not {type(value).__name__}")


def _reals(name: str, value: Any) -> np.ndarray:
    """np.asarray(value, float), or a one-line ValueError naming the parameter."""
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        _fail(name, value, "numbers are required")


def _check_n(n: Any) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
        _fail("n", n, "the number of spheres must be an integer >= 2")
    return int(n)


def _finite_positive(name: str, value: float) -> float:
    v = _real(name, value)
    if not math.isfinite(v) or v <= 0:
        _fail(name, value, "it must be a finite positive number")
    return v


def _check_short_range_fits(n: int, box: np.ndarray, walls: bool, short: float, skin: float) -> None:
    """The pair physics on the neighbour list (near field or contact, plus the skin) must fit within
    half of every periodic box length, whatever the Ewald tolerance: say so, with the smallest n
    that fits at this volume fraction (x and y grow with n at fixed Lz between walls, all three
    lengths without walls)."""
    periodic = box[:2] if walls else box
    need = 2.0 * (short + skin)
    if need <= float(periodic.min()):
        return
    n_min = math.ceil(n * (need / float(periodic.min())) ** (2 if walls else 3))
    what = "near field" if short == NEAR_FIELD_CUTOFF else "contact"
    raise ValueError(f"box={[round(float(b), 4) for b in box]} is too small for the {what}: its neighbour-list "
                     f"cutoff {short + skin:g} (pairs up to {short:g} plus skin {skin:g}) needs every periodic box "
                     f"length >= {need:g} (no tolerance changes that); at this volume fraction that takes "
                     f"n >= {n_min}" + (" (or near_field=False)" if what == "near field" else ""))


@dataclasses.dataclass(frozen=True)
class Scene:
    """Simulation configuration. Build it with `Scene.from_phi`, `Scene.from_box` or `Scene.create`.

    Traced: box (3,) box lengths; field (3,) unit field direction; dt time step; xi Ewald splitting
    parameter (1/length). Static: n, order (B-spline order), grid (mesh shape), r_cut (Ewald
    real-space cutoff), skin (neighbour-list skin), switches dep / icep / near_field / walls, dtype,
    tol (the Ewald tolerance the parameters were chosen for), predicted_error, mesh_dtype (the
    dtype of the SPME mesh: dtype, or "float32" inside a float64 scene, see `Scene.create`).
    """

    box: jax.Array
    field: jax.Array
    dt: jax.Array
    xi: jax.Array
    n: int = dataclasses.field(metadata=dict(static=True))
    order: int = dataclasses.field(metadata=dict(static=True))
    grid: tuple = dataclasses.field(metadata=dict(static=True))
    r_cut: float = dataclasses.field(metadata=dict(static=True))
    skin: float = dataclasses.field(metadata=dict(static=True))
    dep: bool = dataclasses.field(metadata=dict(static=True))
    icep: bool = dataclasses.field(metadata=dict(static=True))
    near_field: bool = dataclasses.field(metadata=dict(static=True))
    walls: bool = dataclasses.field(metadata=dict(static=True))
    dtype: str = dataclasses.field(metadata=dict(static=True))
    tol: float = dataclasses.field(metadata=dict(static=True))
    predicted_error: float = dataclasses.field(metadata=dict(static=True))
    mesh_dtype: str = dataclasses.field(default="float64", metadata=dict(static=True))

    # ----- derived, static -----
    @property
    def kernel_coefficients(self) -> tuple[float, float]:
        """(c_S, c_T) of the far-field kernel c_S S + c_T T for the mechanisms switched on."""
        return tensors.kernel_coefficients(self.dep, self.icep)

    @property
    def far_field(self) -> bool:
        """Whether any far-field (Ewald) term is computed."""
        return self.dep or self.icep

    @property
    def short_range_cutoff(self) -> float:
        """Largest separation at which pair physics other than the Ewald real-space sum acts."""
        return NEAR_FIELD_CUTOFF if (self.near_field and self.far_field) else CONTACT_CUTOFF

    @property
    def near_list_cutoff(self) -> float | None:
        """Cutoff of the near list kept with the neighbour list (the near field's and contact's pairs),
        NEAR_FIELD_CUTOFF + skin; None without a near field."""
        return NEAR_FIELD_CUTOFF + self.skin if self.short_range_cutoff == NEAR_FIELD_CUTOFF else None

    @property
    def list_cutoff(self) -> float:
        """Cutoff of the one neighbour list shared by Ewald real space, near field and contact."""
        return max(self.r_cut if self.far_field else 0.0, self.short_range_cutoff) + self.skin

    @property
    def real_dtype(self):
        return jnp.float64 if self.dtype == "float64" else jnp.float32

    @property
    def chi(self):
        """Confinement factor 2a / Lz (meaningful with walls)."""
        return 2.0 / self.box[2]

    @property
    def volume(self):
        return self.box[0] * self.box[1] * self.box[2]

    @property
    def phi(self):
        """Volume fraction N (4/3 pi) / V."""
        return self.n * SPHERE_VOLUME / self.volume

    def replace(self, **changes) -> "Scene":
        """A copy with fields changed (no re-validation or re-tuning: use `create` for that)."""
        return dataclasses.replace(self, **changes)

    # ----- constructors -----
    @classmethod
    def create(cls, n: int, box, *, tol: float = 1e-4, dep: bool = True, icep: bool = True,
               near_field: bool = True, walls: bool = False, dt: float = 0.005, field=(0.0, 0.0, 1.0),
               dtype: str = "float64", order: int | None = None, grid=None, xi: float | None = None,
               r_cut: float | None = None, skin: float = 0.5, mesh_dtype: str | None = None) -> "Scene":
        """Validated Scene for n spheres in box (Lx, Ly, Lz), Ewald parameters chosen from `tol`.

        Pass `xi`, `r_cut`, `grid` and `order` together to fix the Ewald parameters by hand; the
        predicted error is then checked against `tol`. mesh_dtype: None (the scene's dtype) or
        "float32" in a float64 scene: the SPME mesh (spreading, FFTs, interpolation) then runs in
        float32 and the rest in float64, 1.3x faster per far-field evaluation on a CPU
        (benchmarks/spme_levers.py) for a relative round-off of ~4e-6, so it needs tol >= FLOAT32_TOL.
        Opt-in: it gives up float64's round-off identities (zero mean velocity to 1e-13, vmapped
        runs equal to single ones bit for bit) and makes finite-difference checks of gradients
        noisy at the 1e-6 level.
        """
        n = _check_n(n)
        box_np = _reals("box", box).reshape(-1)
        if box_np.shape != (3,) or not np.all(np.isfinite(box_np)) or np.any(box_np <= 0):
            _fail("box", box, "three finite positive box lengths (Lx, Ly, Lz) are required")
        tol = _real("tol", tol)
        if not (TOL_RANGE[0] <= tol <= TOL_RANGE[1]):
            _fail("tol", tol, f"the tolerance must lie in [{TOL_RANGE[0]:g}, {TOL_RANGE[1]:g}]")
        if dtype not in DTYPES:
            _fail("dtype", dtype, f"choose one of {DTYPES}")
        if dtype == "float64" and not jax.config.jax_enable_x64:
            raise ValueError("dtype='float64' needs JAX's x64 mode, which is off: call "
                             "jax.config.update('jax_enable_x64', True) at the start of the program, "
                             "or pass dtype='float32'")
        mesh_dtype = dtype if mesh_dtype is None else mesh_dtype
        if mesh_dtype not in (dtype, "float32"):
            _fail("mesh_dtype", mesh_dtype, f"choose None (the scene's dtype) or 'float32' (a float32 mesh in a "
                                            f"float64 scene); this scene's dtype is {dtype!r}")
        if mesh_dtype == "float32" and tol < FLOAT32_TOL:
            what, instead = ("float32", "float64") if dtype == "float32" else ("a float32 mesh", "mesh_dtype=None")
            _fail("tol", tol, f"{what} reaches relative errors of about {FLOAT32_TOL:g} (round-off of the mesh sums: "
                              f"3e-6 to 4e-6 measured); use tol >= {FLOAT32_TOL:g} or {instead}")
        dt = _finite_positive("dt", dt)
        skin = _real("skin", skin)
        if not math.isfinite(skin) or skin < 0:
            _fail("skin", skin, "the neighbour-list skin must be finite and >= 0")
        field_np = _reals("field", field).reshape(-1)
        norm = float(np.linalg.norm(field_np)) if field_np.shape == (3,) else float("nan")
        if not math.isfinite(norm) or norm == 0:
            _fail("field", field, "the field direction must be a finite non-zero 3-vector")
        field_np = field_np / norm
        volume = float(np.prod(box_np))
        phi = n * SPHERE_VOLUME / volume
        if not (0 < phi <= PHI_MAX):
            _fail("phi", round(phi, 6), f"the volume fraction must lie in (0, {PHI_MAX:.4f}] (densest packing)")
        if phi > PHI_RCP:
            warnings.warn(f"phi={phi:.4f} is above random close packing ({PHI_RCP}); random packings "
                          "cannot reach it", stacklevel=2)
        if walls and box_np[2] <= 2.0:
            _fail("box", box, "with walls, Lz must exceed one sphere diameter (2)")
        if order is not None and order not in tuning.SPLINE_ORDERS:
            _fail("order", order, f"the B-spline order must be one of {tuning.SPLINE_ORDERS}")
        c_s, c_t = tensors.kernel_coefficients(dep, icep)
        short = NEAR_FIELD_CUTOFF if (near_field and (dep or icep)) else CONTACT_CUTOFF
        _check_short_range_fits(n, box_np, walls, short, skin)
        if not (dep or icep):
            choice = tuning.EwaldChoice(xi=1.0, r_cut=0.0, grid=(8, 8, 8), order=4, real_error=0.0,
                                        mesh_error=0.0, predicted_error=0.0, cost=0.0)
        elif xi is None and r_cut is None and grid is None:
            choice = tuning.choose_ewald(n, tuple(box_np), tol, c_s, c_t, short, skin, order, bool(walls))
        else:
            if xi is None or r_cut is None or grid is None:
                _fail("xi/r_cut/grid", (xi, r_cut, grid), "give all three to fix the Ewald parameters by hand")
            grid = tuple(int(g) for g in grid)
            if len(grid) != 3 or min(grid) < 4:
                _fail("grid", grid, "three mesh sizes, each >= 4")
            order = 6 if order is None else order
            xi = _finite_positive("xi", xi)
            r_cut = _finite_positive("r_cut", r_cut)
            if 2 * r_cut > float(box_np.min()):
                _fail("r_cut", r_cut, f"the real-space cutoff must be at most half the smallest box length "
                                      f"({box_np.min() / 2:g})")
            if any(order > g for g in grid):
                _fail("grid", grid, f"every mesh size must be at least the spline order {order}")
            choice = tuning.evaluate_choice(n, tuple(box_np), xi, r_cut, grid, order, c_s, c_t)
            if choice.predicted_error > tol:
                _fail("grid", grid, f"these Ewald parameters predict a relative error "
                      f"{choice.predicted_error:.2e} > tol={tol:g} (real space {choice.real_error:.1e}, "
                      f"mesh {choice.mesh_error:.1e}); refine the grid, raise r_cut or leave them to the tuner")
        list_cut = max(choice.r_cut, short) + skin
        # with walls z is not periodic for the short-range physics on the list: only x and y bound it
        if 2 * list_cut > float(box_np[:2].min() if walls else box_np.min()):
            _fail("box", box, f"the neighbour-list cutoff {list_cut:g} exceeds half the smallest periodic box "
                              "length; use a larger box or a smaller skin")
        real = jnp.float64 if dtype == "float64" else jnp.float32
        return cls(box=jnp.asarray(box_np, real), field=jnp.asarray(field_np, real), dt=jnp.asarray(dt, real),
                   xi=jnp.asarray(choice.xi, real), n=n, order=choice.order, grid=choice.grid,
                   r_cut=choice.r_cut, skin=skin, dep=bool(dep), icep=bool(icep), near_field=bool(near_field),
                   walls=bool(walls), dtype=dtype, tol=tol, predicted_error=choice.predicted_error,
                   mesh_dtype=mesh_dtype)

    @classmethod
    def from_phi(cls, n: int, phi: float, *, aspect=(1.0, 1.0, 1.0), **kwargs) -> "Scene":
        """Scene of n spheres at volume fraction phi in a box of the given aspect ratios."""
        phi = _real("phi", phi)
        if not math.isfinite(phi) or not (0 < phi <= PHI_MAX):
            _fail("phi", phi, f"the volume fraction must lie in (0, {PHI_MAX:.4f}] (densest packing)")
        n = _check_n(n)
        aspect_np = _reals("aspect", aspect)
        if aspect_np.shape != (3,) or np.any(~np.isfinite(aspect_np)) or np.any(aspect_np <= 0):
            _fail("aspect", aspect, "three finite positive ratios are required")
        volume = n * SPHERE_VOLUME / phi
        scale = (volume / float(np.prod(aspect_np))) ** (1.0 / 3.0)
        return cls.create(n, aspect_np * scale, **kwargs)

    @classmethod
    def from_box(cls, box, phi: float, **kwargs) -> "Scene":
        """Scene at volume fraction phi in the given box; n = round(phi V / (4/3 pi))."""
        box_np = _reals("box", box).reshape(-1)
        if box_np.shape != (3,) or not np.all(np.isfinite(box_np)) or np.any(box_np <= 0):
            _fail("box", box, "three finite positive box lengths (Lx, Ly, Lz) are required")
        phi = _real("phi", phi)
        if not math.isfinite(phi) or not (0 < phi <= PHI_MAX):
            _fail("phi", phi, f"the volume fraction must lie in (0, {PHI_MAX:.4f}] (densest packing)")
        n = int(round(phi * float(np.prod(box_np)) / SPHERE_VOLUME))
        return cls.create(n, box_np, **kwargs)


jax.tree_util.register_dataclass(
    Scene,
    data_fields=["box", "field", "dt", "xi"],
    meta_fields=[f.name for f in dataclasses.fields(Scene) if f.metadata.get("static")],
)
