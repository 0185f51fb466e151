"""A lever measured and not kept (issue 14): the near field over a list of its own.

Each step the near field finds the listed pairs closer than 4 and packs them (neighbors.compact)
before it evaluates them (mobility._near_field). Would a near list built with the main list (pairs
closer than 4 + skin, packed once, 1.25x its fullest row) make the step cheaper? For a 20-step
rollout from a fresh list the near list built at the start stays complete, so a rollout whose near
field reads it is an upper bound of what such a list saves. Rollouts at N = 1000, phi 0.3 and 0.6,
tol 1e-4, float64: far field + contact, with the near field as shipped, and with the near field
over the fixed near list; interleaved minimum. Writes benchmarks/results/near_list.json.
Run: python benchmarks/near_list.py
"""
import json
import math
import pathlib

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

from dipjax import Scene, hostmemory, integrate, mobility, nearfield, neighbors, packing  # noqa: E402
from dipjax.scene import NEAR_FIELD_CUTOFF  # noqa: E402
from environment import describe, interleaved_minimum, write_json  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
N, STEPS, ROUNDS = 1000, 20, 8


def _near_list(state, scene):
    """The pairs of the state's list closer than 4 + skin, packed into 1.25x its fullest row."""
    (rx, ry, rz), valid = neighbors.pair_components(state.positions, state.nbrs.idx, scene.box)
    within = valid & (rx * rx + ry * ry + rz * rz < (NEAR_FIELD_CUTOFF + scene.skin) ** 2)
    width = math.ceil(1.25 * int(within.sum(1).max()))
    return neighbors.compact(state.nbrs.idx, within, width)[0]


def _over_list(near_idx):
    """A stand-in for mobility._near_field that evaluates the pairs of near_idx (N, W)."""
    def near_field(positions, idx, scene):
        (x, y, z), ok = neighbors.pair_components(positions, near_idx, scene.box)
        u = nearfield.pair_correction_components(jnp.where(ok, x, 0.0), jnp.where(ok, y, 0.0), jnp.where(ok, z, 0.0),
                                                 scene.field, scene.dep, scene.icep, scene.tol)
        return jnp.stack([jnp.sum(c, axis=1) for c in u], axis=-1), mobility.NearPairs(near_idx, jnp.asarray(True))
    return near_field


def main():
    hostmemory.reuse_large_blocks()
    rows = []
    for phi in (0.3, 0.6):
        L = (N * 4 / 3 * math.pi / phi) ** (1 / 3)
        x = packing.random_packing(N, (L, L, L), seed=0)
        far = Scene.create(N, (L, L, L), tol=1e-4, near_field=False)
        near = Scene.create(N, (L, L, L), tol=1e-4, near_field=True)
        s_far, s_near = integrate.init_state(far, x), integrate.init_state(near, x)
        near_idx = _near_list(s_near, near)
        programs = {"far field + contact": (jax.jit(lambda s: integrate.rollout(s, far, STEPS)), s_far),
                    "near field as shipped": (jax.jit(lambda s: integrate.rollout(s, near, STEPS)), s_near)}
        shipped = mobility._near_field
        mobility._near_field = _over_list(near_idx)  # traced into the next program only
        try:
            over_list = jax.jit(lambda s: integrate.rollout(s, near, STEPS))
            jax.block_until_ready(over_list(s_near))  # traced now, while the stand-in is in place
            programs["near field over a near list"] = (over_list, s_near)
        finally:
            mobility._near_field = shipped
        best = interleaved_minimum({k: (f, (s,)) for k, (f, s) in programs.items()}, ROUNDS)
        base = best["far field + contact"]
        rows.append(dict(phi=phi, near_list_width=int(near_idx.shape[1]),
                         steps_per_s={k: STEPS / v for k, v in best.items()},
                         near_field_adds={k: v / base - 1 for k, v in best.items() if k != "far field + contact"}))
        print(json.dumps(rows[-1]))
    out = dict(environment=describe("float64"), n=N, steps=STEPS, rounds=ROUNDS, rows=rows)
    write_json(ROOT / "benchmarks" / "results" / "near_list.json", out)


if __name__ == "__main__":
    main()
