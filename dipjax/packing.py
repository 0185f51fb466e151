"""Random hard-sphere configurations from dilute up to random close packing (host-side NumPy/SciPy).

Spheres have radius 1 (lengths in sphere radii), so the contact distance is 2. The box is periodic
in x, y and z, or, with ``walls=True``, periodic in x and y with flat walls normal to z at z = 0 and
z = Lz, so that centres lie in [1, Lz - 1].

Method
------
1. *Quench.* Uniformly random centres are pushed apart by minimising the harmonic overlap energy
   sum (d - r)^2 / 2 with FIRE at a diameter d slightly above the target (2 (1 + 1e-3)), until no
   pair is closer than the target diameter. Below jamming the minimiser reaches zero overlap.
2. *Equilibrate.* Hard-sphere Monte Carlo (single-sphere displacements, checkerboard cells so that
   many spheres move at once without interacting, exact detailed balance; see `_mc`) turns the
   quenched state into an equilibrium hard-sphere fluid: its pair structure matches the
   Carnahan-Starling equation of state (tested at phi = 0.3).
3. *Dense packings* (phi > `PHI_FLUID` = 0.55) come from a force-biased decompression
   (`_decompress`): uniformly random centres at a nominal volume fraction of 0.75 are pushed apart
   while the nominal diameter shrinks slowly to the target, which packs denser than a direct
   quench (about 0.637); measured to reach 0.64 for N = 1200 in a few seconds. A short Monte Carlo
   run then agitates the packing. Between the freezing (0.494) and melting (0.545) densities the
   equilibrium state is fluid-crystal coexistence; the packings stay fluid-like (metastable,
   amorphous) there and above, as initial conditions for suspensions should.

Limits: phi <= `PHI_RCP` = 0.64 in a periodic box. Walls lower the reachable volume fraction
phi = N (4/3 pi) / (Lx Ly Lz) because the spheres cannot fill the layers next to the walls as
densely; `max_phi` gives the allowed value, 0.64 (1 - 0.6 / (Lz - 1)) (0.384 at Lz = 2.5, 0.512
at Lz = 4, 0.597 at Lz = 10, 0.620 at Lz = 20; measured to pack, N = 1200: the method reached
0.63 at Lz = 10 and 20 and 0.55 at Lz = 5, and failed at 0.64, 0.60 and 0.49 at Lz = 10, 5, 3).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.sparse import coo_matrix
from scipy.spatial import cKDTree

# PHI_RCP: the densest volume fraction `random_packing` accepts in a periodic box.
from dipjax.constants import PHI_RCP, SPHERE_VOLUME
#: With walls the accepted volume fraction is PHI_RCP (1 - WALL_DEFICIT / (Lz - 1)) (lengths in
#: radii), a conservative fit to what the decompression reaches between walls (module docstring).
WALL_DEFICIT = 0.6
#: The fluid quench minimises overlaps at this diameter so that the result clears the diameter 2.
_INFLATE = 1.0 + 1e-3
#: Up to this volume fraction a FIRE quench plus Monte Carlo gives an equilibrium fluid; denser
#: packings use the force-biased decompression from _PHI_START.
PHI_FLUID = 0.55
_PHI_START = 0.75
_FIRE_ITERS = 20_000
_DECOMPRESS_ITERS = 3000
_ATTEMPTS = 3
#: Monte Carlo sweeps (attempted moves per sphere) that equilibrate the fluid / agitate a packing.
_SWEEPS_FLUID = 150
_SWEEPS_DENSE = 30


def max_phi(box, walls: bool = False) -> float:
    """Largest volume fraction `random_packing` accepts in `box` (Lx, Ly, Lz), lengths in radii:
    PHI_RCP periodic, PHI_RCP (1 - WALL_DEFICIT / (Lz - 1)) between walls."""
    if not walls:
        return PHI_RCP
    lz = float(np.asarray(box, dtype=float).reshape(-1)[2])
    return PHI_RCP * max(0.0, 1.0 - WALL_DEFICIT / (lz - 1.0))


def _check(n, box, walls: bool) -> tuple[int, np.ndarray]:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
        raise ValueError(f"n={n!r} is not allowed: the number of spheres must be an integer >= 2")
    box_np = np.asarray(box, dtype=float).reshape(-1)
    if box_np.shape != (3,) or not np.all(np.isfinite(box_np)) or np.any(box_np <= 0):
        raise ValueError(f"box={box!r} is not allowed: three finite positive box lengths (Lx, Ly, Lz) "
                         "are required")
    if np.any(box_np[:2] < 2.0) or (not walls and box_np[2] < 2.0):
        raise ValueError(f"box={box!r} is not allowed: every periodic box length must be at least one "
                         "sphere diameter (2), or a sphere overlaps its own image")
    if walls and box_np[2] <= 2.0:
        raise ValueError(f"box={box!r} is not allowed: with walls, Lz must exceed one sphere diameter (2)")
    phi = int(n) * SPHERE_VOLUME / float(np.prod(box_np))
    limit = max_phi(box_np, walls)
    if phi > limit * (1.0 + 1e-9):  # round-off in a box computed from phi must not fail
        where = (f"between walls at Lz={box_np[2]:g} ({PHI_RCP} (1 - {WALL_DEFICIT:g}/(Lz - 1)))" if walls
                 else "in a periodic box (random close packing)")
        raise ValueError(f"n={n} in box={[round(float(b), 6) for b in box_np]} gives phi={phi:.4f}, above the largest volume "
                         f"fraction this method reaches {where}: phi <= {limit:.4f}; use fewer spheres "
                         "or a larger box")
    return int(n), box_np


class _Geometry:
    """Box lengths, which directions are periodic, and a KD-tree box that respects both."""

    def __init__(self, box: np.ndarray, walls: bool):
        self.box = box
        self.walls = walls
        self.periodic = np.array([True, True, not walls])
        # cKDTree wraps every direction; make the z "period" long enough that nothing meets across it.
        self.image_box = np.where(self.periodic, box, 0.0)
        self.inv_image_box = np.where(self.periodic, 1.0 / box, 0.0)
        self.tree_box = box.copy()
        if walls:
            self.tree_box[2] = box[2] + 10.0

    def wrap(self, x: np.ndarray) -> np.ndarray:
        y = x.copy()
        for k in range(3):
            if self.periodic[k]:
                y[:, k] = np.mod(y[:, k], self.box[k])
                y[:, k][y[:, k] >= self.box[k]] = 0.0  # mod can round up to L
        return y

    def tree(self, x: np.ndarray) -> cKDTree:
        y = self.wrap(x)
        if self.walls:
            y[:, 2] = np.clip(y[:, 2], 0.0, np.nextafter(self.tree_box[2], 0.0))
        return cKDTree(y, boxsize=self.tree_box)

    def separation(self, x: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Minimum-image x_j - x_i, shape (len(i), 3)."""
        dr = x[j] - x[i]
        dr -= self.image_box * np.round(dr * self.inv_image_box)
        return dr

    def pairs(self, x: np.ndarray, r: float) -> np.ndarray:
        return self.tree(x).query_pairs(r, output_type="ndarray")


def min_distance(positions, box, walls: bool = False) -> float:
    """Smallest minimum-image centre distance of a configuration (inf if no pair is closer than 4)."""
    geo = _Geometry(np.asarray(box, float), walls)
    x = np.asarray(positions, float)
    p = geo.pairs(x, 4.0)
    if len(p) == 0:
        return math.inf
    return float(np.linalg.norm(geo.separation(x, p[:, 0], p[:, 1]), axis=1).min())


def _separations(x, geo, i, j, clear):
    """Pair separations dr (m, 3), distances r (m,), and whether every pair is at least `clear`
    apart and every centre at least clear / 2 from the walls (the relaxation is done)."""
    dr = geo.separation(x, i, j)
    r = np.sqrt(np.einsum("ij,ij->i", dr, dr))
    ok_pairs = r.size == 0 or r.min() >= clear
    lz = geo.box[2]
    ok_walls = (not geo.walls) or (x[:, 2].min() >= clear / 2.0 and x[:, 2].max() <= lz - clear / 2.0)
    return dr, r, ok_pairs and ok_walls


def _fire(x: np.ndarray, geo: _Geometry, d: float, clear: float, max_iter: int) -> tuple[np.ndarray, bool]:
    """FIRE minimisation of harmonic overlaps at diameter d until all pairs are >= clear apart.

    With walls, a centre closer than d/2 to a wall overlaps it by d/2 - z. Returns the positions
    (unwrapped in the periodic directions). Raises RuntimeError if the configuration jams first.

    Hand-written rather than jax-md's minimize.fire_descent: on the same quench (N = 400, phi = 0.3,
    same FIRE parameters) this NumPy/cKDTree loop took 0.13 s, jax-md 3.2 s plus 4.5 s of compilation
    (benchmarks/results/fire.json, CPU); the packing is host-side NumPy throughout (the Monte Carlo
    too), and walls need their own overlap term, which jax-md's energies lack.
    """
    n = len(x)
    x = x.copy()
    v = np.zeros_like(x)
    skin = 0.3
    lz = geo.box[2]
    # FIRE (Bitzek et al., PRL 97, 170201, 2006) with unit masses and unit stiffness.
    dt, dt_max, alpha0, f_inc, f_dec, n_min = 0.1, 0.5, 0.1, 1.1, 0.5, 5
    alpha, since_neg = alpha0, 0
    x_ref = None
    pairs = None
    for it in range(max_iter):
        if x_ref is None or np.max(np.abs(x - x_ref)) > skin / 2.0 / math.sqrt(3.0):
            pairs = geo.pairs(x, d + skin)
            x_ref = x.copy()
        i, j = pairs[:, 0], pairs[:, 1]
        dr, r, done = _separations(x, geo, i, j, clear)
        if done:
            return x, True
        ov = np.maximum(d - r, 0.0)
        fpair = (ov / np.where(r > 0, r, 1.0))[:, None] * dr  # force on j, along x_j - x_i
        f = np.zeros_like(x)
        for k in range(3):
            f[:, k] = np.bincount(j, fpair[:, k], minlength=n) - np.bincount(i, fpair[:, k], minlength=n)
        if geo.walls:
            f[:, 2] += np.maximum(d / 2.0 - x[:, 2], 0.0) - np.maximum(x[:, 2] - (lz - d / 2.0), 0.0)
        power = float(np.sum(f * v))
        if power > 0:
            fn = math.sqrt(float(np.sum(f * f)))
            vn = math.sqrt(float(np.sum(v * v)))
            v = (1.0 - alpha) * v + alpha * vn * f / max(fn, 1e-300)
            since_neg += 1
            if since_neg > n_min:
                dt = min(dt * f_inc, dt_max)
                alpha *= 0.99
        else:
            v[:] = 0.0
            dt *= f_dec
            alpha, since_neg = alpha0, 0
        v += dt * f  # semi-implicit Euler
        x += dt * v
    return x, False


def _decompress(x: np.ndarray, geo: _Geometry, d_start: float, d_end: float, clear: float,
                iters: int) -> tuple[np.ndarray, bool]:
    """Force-biased overlap removal while the nominal diameter shrinks from d_start to d_end.

    Every iteration moves each sphere by half the overlap with each neighbour (steepest descent
    on the harmonic overlap energy at the current nominal diameter d), and d follows
    d_end + (d_start - d_end) (1 - k / iters)^2, then stays at d_end. Starting strongly
    over-compressed and shrinking slowly packs denser than a direct quench (as in the
    force-biased algorithm of Mościński, Bargieł et al., Mol. Simul. 3, 201, 1989). Stops as soon
    as every pair is >= clear apart (and, with walls, every centre >= clear / 2 from a wall).
    Returns (positions, success) after at most 2 iters iterations.
    """
    n = len(x)
    x = x.copy()
    skin = 1.0
    lz = geo.box[2]
    x_ref = pairs = d_list = None
    for it in range(2 * iters):
        d = d_end + (d_start - d_end) * max(0.0, 1.0 - it / iters) ** 2
        # The list holds pairs within d_list; it stays complete while no sphere has moved more
        # than half the margin d_list - d (which grows as d shrinks).
        if x_ref is None or 2.0 * math.sqrt(float(np.max(np.einsum("ij,ij->i", x - x_ref, x - x_ref)))) > d_list - d:
            d_list = d + skin
            pairs = geo.pairs(x, d_list)
            x_ref = x.copy()
            i, j = pairs[:, 0], pairs[:, 1]
            m = len(pairs)
            # incidence matrix: sphere j gets +push of pair (i, j), sphere i gets -push
            incidence = coo_matrix((np.r_[np.ones(m), -np.ones(m)], (np.r_[j, i], np.r_[np.arange(m), np.arange(m)])),
                                   shape=(n, m)).tocsr()
        dr, r, done = _separations(x, geo, i, j, clear)
        if done:
            return x, True
        push = (0.5 * np.maximum(d - r, 0.0) / np.where(r > 0, r, 1.0))[:, None] * dr
        x += incidence @ push
        if geo.walls:
            x[:, 2] += np.maximum(d / 2.0 - x[:, 2], 0.0) - np.maximum(x[:, 2] - (lz - d / 2.0), 0.0)
    return x, False


def _mc(x: np.ndarray, geo: _Geometry, d: float, sweeps: float, rng: np.random.Generator,
        delta: float = 0.3) -> np.ndarray:
    """Hard-sphere Monte Carlo at diameter d: about `sweeps` attempted displacements per sphere.

    Checkerboard scheme: a randomly shifted grid of cells with side >= d (an even number of cells
    per periodic direction) is coloured by the parities of the cell indices; each step picks one
    colour and one random sphere in every cell of that colour and proposes a uniform displacement
    in a cube of half-width delta. A move that leaves its cell is rejected, so spheres moved together
    stay a whole cell (>= d) apart and never interact, and the cell occupancies (hence the
    selection probabilities) are unchanged by a move: each step is a product of independent
    Metropolis moves, and satisfies detailed balance. delta adapts towards 40 % acceptance during
    the first half of the run only. Returns wrapped positions.
    """
    n = len(x)
    x = geo.wrap(x)
    box = geo.box
    m = np.empty(3, dtype=np.int64)
    for k in range(3):
        c = int(box[k] // d)
        m[k] = (c - c % 2 if c >= 2 else 1) if geo.periodic[k] else max(c, 1)
    side = box / m
    stride = m + 2
    # A periodic direction with a single cell needs no colouring (the cell is its own neighbour and
    # spheres moved together differ in another direction); a walled one with m cells has m + 1
    # shifted cells, coloured like the others.
    single = geo.periodic & (m == 1)
    lo, hi = d / 2.0, box[2] - d / 2.0
    target = sweeps * n
    attempts = accepted = 0
    window_acc = window_att = 0
    delta = min(delta, 0.5 * float(side.min()))
    while attempts < target:
        shift = rng.uniform(0.0, 1.0, 3) * side
        xs = x + shift                                   # in [0, L + side) per direction
        cell = np.floor(xs / side).astype(np.int64)      # unwrapped cell index
        colour = rng.integers(0, 2, 3)
        parity = np.where(single, 0, cell % 2)
        want = np.where(single, 0, colour)
        cand = np.flatnonzero(np.all(parity == want, axis=1))
        if cand.size == 0:
            continue
        c = np.where(geo.periodic & (m > 1), cell % m, cell)[cand]
        cid = (c[:, 0] * stride[1] + c[:, 1]) * stride[2] + c[:, 2]
        perm = rng.permutation(cand.size)
        _, first = np.unique(cid[perm], return_index=True)
        sel = cand[perm[first]]
        new = x[sel] + rng.uniform(-delta, delta, (sel.size, 3))
        same_cell = np.floor((new + shift) / side).astype(np.int64) == cell[sel]
        ok = np.all(same_cell | single, axis=1)
        if geo.walls:
            ok &= (new[:, 2] >= lo) & (new[:, 2] <= hi)
        idx = np.flatnonzero(ok)
        n_acc = 0
        if idx.size:
            q = geo.wrap(new[idx])
            dist, nb = geo.tree(x).query(q, k=2, distance_upper_bound=d)
            me = sel[idx][:, None]
            hit = np.any((nb != n) & (nb != me) & (dist < d), axis=1)
            acc = idx[~hit]
            x[sel[acc]] = q[~hit]
            n_acc = acc.size
        attempts += sel.size
        accepted += n_acc
        window_att += sel.size
        window_acc += n_acc
        if attempts < target / 2 and window_att >= n:
            rate = window_acc / window_att
            delta = float(np.clip(delta * (0.5 + 0.5 * rate / 0.4), 1e-4, 0.5 * float(side.min())))
            window_acc = window_att = 0
    return x


def random_packing(n: int, box, *, walls: bool = False, seed: int = 0) -> np.ndarray:
    """Random hard-sphere configuration of n spheres of radius 1 in box (Lx, Ly, Lz).

    Returns centres, shape (n, 3), float64, in [0, L) per direction; every minimum-image pair
    distance is >= 2, and with walls 1 <= z <= Lz - 1. Up to phi = `PHI_FLUID` the configuration
    is an equilibrium (above freezing, 0.494, a metastable-fluid) hard-sphere state; denser ones
    are random packings agitated by a short Monte Carlo run. Deterministic for a given seed.
    Raises ValueError for phi above `max_phi` or a box too small for the spheres.
    """
    n, box_np = _check(n, box, walls)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed={seed!r} is not allowed: the packing seed must be a non-negative integer")
    rng = np.random.default_rng(seed)
    geo = _Geometry(box_np, walls)
    phi = n * SPHERE_VOLUME / float(np.prod(box_np))

    def uniform() -> np.ndarray:
        x = rng.uniform(0.0, 1.0, (n, 3)) * box_np
        if walls:
            x[:, 2] = 1.0 + rng.uniform(0.0, 1.0, n) * (box_np[2] - 2.0)
        return x

    if phi <= PHI_FLUID:
        x, ok = _fire(uniform(), geo, 2.0 * _INFLATE, 2.0, _FIRE_ITERS)
        sweeps = _SWEEPS_FLUID
    else:
        d_start = 2.0 * (_PHI_START / phi) ** (1.0 / 3.0)
        for attempt in range(_ATTEMPTS):  # a slower schedule from a fresh start if one jams
            x, ok = _decompress(uniform(), geo, d_start, 2.0 * (1.0 + 1e-4), 2.0, _DECOMPRESS_ITERS << attempt)
            if ok:
                break
        sweeps = _SWEEPS_DENSE
    if not ok:
        raise RuntimeError(f"could not pack n={n} spheres at phi={phi:.4f} (walls={walls}) without overlap; "
                           f"try a slightly lower volume fraction or another seed")
    x = _mc(x, geo, 2.0, sweeps, rng)
    x = geo.wrap(x)
    if walls:  # exact bounds despite round-off (the Monte Carlo keeps 1 <= z <= Lz - 1)
        x[:, 2] = np.clip(x[:, 2], 1.0, box_np[2] - 1.0)
    gap = min_distance(x, box_np, walls)
    if gap < 2.0 - 1e-10:  # a guard: the steps above guarantee it
        raise RuntimeError(f"internal error: packing has a pair at distance {gap!r} < 2")
    return x


def pack(scene, seed: int = 0) -> np.ndarray:
    """`random_packing` for a Scene: scene.n spheres in scene.box, with walls if scene.walls."""
    return random_packing(int(scene.n), np.asarray(scene.box, dtype=float), walls=bool(scene.walls), seed=seed)
