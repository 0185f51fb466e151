"""Measure the cost-model constants of dipjax.tuning on this machine (ns per listed pair, per B-spline
stencil row and per mesh point, the last two with their growth with the mesh size), float64, hard spheres at
phi = 0.3 (memory.py's cached packings), N = 1e3 and 1e4, over the tuner's candidates near its
choice at tol 1e-4 and 1e-6 (orders 6 and 8).

Every part (real space, spreading + interpolation, mesh) of every candidate is its own jitted
program, all called in turn over interleaved rounds (environment.interleaved_times), so the machine's
slow minutes hit all alike; the constants are medians of per-unit costs (pairs, stencil points) and
power laws in the mesh size fitted to the per-row and per-point costs. Then the tuner's choice under the
new constants, and each candidate's total measured time beside its model, so that the ranking can
be checked. Writes benchmarks/results/cost_constants.json.

    python benchmarks/calibrate_costs.py [--n 1000 10000] [--rounds 5]

On an accelerator N defaults to 1e4 and 1e5.
"""
import argparse
import functools
import math
import pathlib
import statistics
import sys

import jax

jax.config.update("jax_enable_x64", True)  # float64, the default Scene dtype
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from dipjax import Scene, ewald, hostmemory, integrate, neighbors, tensors, tuning  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import memory  # noqa: E402
from environment import describe, interleaved_times, write_json  # noqa: E402

TOLS = (1e-4, 1e-6)
ORDERS = (6, 8)
#: Candidates per side of the tuner's xi (on its geometric grid of xi).
SPAN = 2


def candidates(n, box, tol, c_s, c_t):
    """(xi, r_cut, grid, order) around the tuner's choice, each meeting tol by the estimates."""
    n_density = n / math.prod(box)
    budget = tol * tuning.assumed_velocity_rms(n, box, c_s, c_t) / (tuning.SAFETY * math.sqrt(2.0))
    xis = tuning.XI_CANDIDATES
    chosen = tuning.choose_ewald(n, box, tol, c_s, c_t, 0.0, memory_skin())
    i = int(np.argmin(np.abs(xis - chosen.xi)))
    out = []
    for xi in xis[max(i - SPAN, 0): i + SPAN + 1]:
        r_cut = tuning._smallest_r_cut(xi, budget, n_density, c_s, c_t)
        if 2 * (r_cut + memory_skin()) > min(box):
            continue
        for p in ORDERS:
            grid = tuning._coarsest_grid(xi, box, p, budget, n_density, c_s, c_t)
            if grid is not None:
                out.append((float(xi), r_cut, grid, p))
    return out


@functools.lru_cache(maxsize=None)
def memory_skin():
    """The list skin of memory.py's scenes (built once: a Scene runs the tuner)."""
    return Scene.from_phi(100, memory.PHI).skin


def parts(n, x, box, candidate, c_s, c_t):
    """The three parts of one candidate as (name, program, args, units) rows."""
    xi, r_cut, grid, p = candidate
    scene = Scene.create(n, box, tol=1e-1, xi=xi, r_cut=r_cut, grid=grid, order=p, skin=memory_skin())
    x = integrate.wrap(x, scene)
    idx = neighbors.neighbor_fn(scene).allocate(x, box=scene.box).idx
    b, e = scene.box, scene.field
    n_density = n / math.prod(box)
    pairs = n * n_density * 4.0 / 3.0 * math.pi * scene.list_cutoff**3
    real = jax.jit(lambda x, i: ewald.real_space_velocity(x, i, b, xi, e, r_cut, c_s, c_t))
    total = jax.jit(lambda x, i: ewald.ewald_sum(x, i, b, xi, e, r_cut, grid, p, c_s, c_t))
    charge = jnp.asarray(np.random.default_rng(0).random(grid))
    rows = ewald.interpolates_by_rows(n)
    mesh = jax.jit(lambda c: ewald._mesh_fields(c, b, xi, e, grid, p, c_s, c_t, rows))
    fields = mesh(charge)
    stencil = jax.jit(lambda x, f: stencil_part(x, f, b, grid, p, rows))
    name = f"n {n} xi {xi:.3f} grid {grid[0]} p {p}"
    return [(name + " real", real, (x, idx), dict(pairs=pairs, slots=int(idx.size))),
            (name + " stencil", stencil, (x, fields), dict(stencil_points=n * p**3)),
            (name + " mesh", mesh, (charge,), dict(points=math.prod(grid))),
            (name + " total", total, (x, idx), dict(pairs=pairs, stencil_points=n * p**3, points=math.prod(grid)))]


def stencil_part(x, fields, box, grid, order, rows):
    """Spreading (folded) and interpolation of the given fields (padded for `rows`,
    ewald.interpolates_by_rows), as reciprocal_velocity runs them."""
    n, dtype = x.shape[0], x.dtype
    empty = jnp.zeros((grid[0], grid[1], grid[2] + order), dtype)
    blocks, real = neighbors.padded_blocks(x, ewald._stencil_block())

    def add_block(charge, block):
        xb, mask = block
        return ewald._spread(charge, xb, mask.astype(dtype), box, grid, order), None

    charge = ewald._fold(jax.lax.scan(add_block, empty, (blocks, real))[0], grid, order)
    gathered = jax.lax.map(lambda xb: ewald._interpolate(fields, xb, box, grid, order, rows), blocks)
    return gathered.reshape(-1, 3)[:n] + charge[0, 0, 0]


def fit(rows):
    """Constants of tuning.cost_model from the rows' median times: ns a pair (median); ns a stencil
    row and a mesh point at tuning.MESH_REFERENCE_POINTS and their size exponents (least squares in
    log time: every row counts alike)."""
    def power_law(part, units):
        chosen = [r for r in rows if r["part"] == part]
        size = np.log([math.prod(r["grid"]) / tuning.MESH_REFERENCE_POINTS for r in chosen])
        per_unit = np.log([r["median_seconds"] * 1e9 / units(r) for r in chosen])
        exponent, log_ns = np.polyfit(size, per_unit, 1)
        return float(np.exp(log_ns)), float(exponent)

    stencil_ns, stencil_exponent = power_law("stencil", lambda r: r["n"] * r["order"] ** 2)
    grid_ns, grid_exponent = power_law("mesh", lambda r: math.prod(r["grid"]))
    pair_ns = statistics.median(r["median_seconds"] * 1e9 / r["pairs"] for r in rows if r["part"] == "real")
    return dict(pair_ns=pair_ns, stencil_row_ns=stencil_ns, stencil_size_exponent=stencil_exponent,
                grid_ns=grid_ns, grid_size_exponent=grid_exponent)


def model_seconds(r, c):
    """tuning.cost_model's form with the constants c (fit's dict), for a 'total' row."""
    size = r["points"] / tuning.MESH_REFERENCE_POINTS
    return 1e-9 * (c["pair_ns"] * r["pairs"] + c["stencil_row_ns"] * r["n"] * r["order"] ** 2
                   * size ** c["stencil_size_exponent"] + c["grid_ns"] * r["points"] * size ** c["grid_size_exponent"])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=None,
                    help="default 1e3 and 1e4 on CPU, 1e4 and 1e5 on an accelerator (small N are dispatch-bound there)")
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    accelerator = jax.default_backend() != "cpu"
    args.n = args.n or ([10_000, 100_000] if accelerator else [1000, 10_000])
    if not accelerator:
        hostmemory.reuse_large_blocks()  # as the dipjax command does on CPU
    programs, units = {}, {}
    c_s, c_t = tensors.kernel_coefficients(dep=True, icep=True)  # memory.py's scenes: both mechanisms
    for n in args.n:
        box = (memory.box_length(n),) * 3
        x = jnp.asarray(np.load(memory.positions_file(n, lattice=False)))
        seen = set()
        for tol in TOLS:
            for cand in candidates(n, box, tol, c_s, c_t):
                if cand[:1] + cand[2:] in seen:
                    continue
                seen.add(cand[:1] + cand[2:])
                for name, f, fargs, u in parts(n, x, box, cand, c_s, c_t):
                    programs[name], units[name] = (f, fargs), dict(u, n=n, xi=cand[0], r_cut=cand[1],
                                                                   grid=list(cand[2]), order=cand[3])
    times = interleaved_times(programs, args.rounds)
    rows = [dict(units[k], part=k.rsplit(" ", 1)[1], name=k, median_seconds=statistics.median(v),
                 best_seconds=min(v), seconds=v) for k, v in times.items()]
    constants = fit(rows)
    in_use = dict(pair_ns=tuning.COST_PAIR_NS, stencil_row_ns=tuning.COST_STENCIL_ROW_NS,
                  stencil_size_exponent=tuning.STENCIL_SIZE_EXPONENT, grid_ns=tuning.COST_GRID_NS,
                  grid_size_exponent=tuning.GRID_SIZE_EXPONENT)
    for r in rows:
        if r["part"] == "total":
            r["model_seconds"], r["model_in_use_seconds"] = model_seconds(r, constants), model_seconds(r, in_use)
            print(f"{r['name']}: measured {1e3 * r['median_seconds']:.2f} ms, model {1e3 * r['model_seconds']:.2f} "
                  f"(in use {1e3 * r['model_in_use_seconds']:.2f})")
    print("fitted", constants)
    write_json(HERE / "results" / "cost_constants.json",
               dict(environment=describe("float64"), phi=memory.PHI, tols=TOLS, rounds=args.rounds,
                    malloc_reuses_large_blocks=True, in_use=in_use, fitted=constants, rows=rows))


if __name__ == "__main__":
    main()
