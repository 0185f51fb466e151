"""Predicted against achieved relative RMS error of SPME on ordered and unusual configurations.

Cases: a perturbed fcc lattice (N = 864, L = 20, displacements 0.05 a), flat boxes between walls
(chi = 0.25 and 0.5, N = 200, phi = 0.1), a dilute suspension (phi = 0.01) and a box of aspect
ratio 4, each at tol 1e-4 and 1e-6, with the tuner's parameters and after ewald.retune_for (the a
posteriori check of the velocity scale, the mesh error and the real-space error). The reference is tests/ewald_reference.py (structure factors).
Writes benchmarks/results/accuracy_unusual.json.
"""
import json
import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from ewald_reference import UNUSUAL_CASES as CASES, ewald_reference  # noqa: E402

from dipjax import Scene, ewald, neighbors, tuning  # noqa: E402

sys.path.insert(0, str(ROOT / "benchmarks"))
from environment import describe, relative_rms  # noqa: E402

ICEP_DEP = (-9 / 8, -11 / 24 + 1 / 12)


def evaluate(name, tol):
    x, box, walls = CASES[name]()
    ref = ewald_reference(x, box, c_s=ICEP_DEP[0], c_t=ICEP_DEP[1], s=6.5)
    rows = []
    scene = Scene.create(x.shape[0], box, tol=tol, walls=walls)
    for stage, s in (("tuned", scene), ("retuned", ewald.retune_for(x, scene))):
        xj = jnp.asarray(x)
        u = jax.jit(ewald.velocity)(xj, neighbors.neighbor_fn(s).allocate(xj).idx, s)
        rows.append(dict(case=name, tol=tol, stage=stage, n=int(x.shape[0]), box=list(box), walls=walls,
                         xi=float(s.xi), r_cut=s.r_cut, grid=list(s.grid), order=s.order,
                         predicted=s.predicted_error, achieved=relative_rms(u, ref),
                         rms_over_assumed=float(np.sqrt(np.mean(np.sum(ref**2, 1)))
                                                / tuning.assumed_velocity_rms(x.shape[0], box, *ICEP_DEP))))
        print(rows[-1], flush=True)
    return rows


def main():
    rows = [r for name in CASES for tol in (1e-4, 1e-6) for r in evaluate(name, tol)]
    out = dict(environment=describe("float64"), rows=rows)
    path = ROOT / "benchmarks" / "results" / "accuracy_unusual.json"
    path.write_text(json.dumps(out, indent=1))
    print("wrote", path)


if __name__ == "__main__":
    main()
