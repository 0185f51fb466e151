"""Calibrate tuning.HARD_SPHERE_FACTOR: RMS far-field velocity of hard-sphere suspensions divided by
the uncorrelated estimate tuning.velocity_scale, for each kernel a Scene can switch on.

Hard-sphere correlations suppress the long-wavelength density fluctuations that dominate the
velocity (S(k) << 1 at small k), so the uncorrelated estimate overstates the velocity scale by up to
~10x near random close packing. The tuner divides its absolute error estimates by the corrected
scale, so the predicted *relative* error holds for the configurations users actually simulate.

Writes benchmarks/results/velocity_scale.json. Run: python benchmarks/velocity_scale.py
"""
import jax

jax.config.update("jax_enable_x64", True)  # float64, the default Scene dtype

import json
import math
import os

import jax.numpy as jnp
import numpy as np

from dipjax import ewald, packing, tuning

KERNELS = {"icep+dep": (-9 / 8, -11 / 24 + 1 / 12), "icep": (-9 / 8, -11 / 24), "dep": (0.0, 1 / 12),
           "S": (1.0, 0.0), "T": (0.0, 1.0)}
PHIS = (0.01, 0.05, 0.15, 0.3, 0.45, 0.55, 0.64)


def rms_velocity(x, L, c_s, c_t):
    choice = tuning.choose_ewald(x.shape[0], (L, L, L), 1e-6, c_s, c_t)
    from jax_md import partition, space
    disp, _ = space.periodic(np.array([L, L, L]))
    idx = partition.neighbor_list(disp, np.array([L, L, L]), choice.r_cut, format=partition.Dense).allocate(
        jnp.asarray(x)).idx
    u = ewald.ewald_sum(jnp.asarray(x), idx, jnp.asarray([L, L, L]), choice.xi, jnp.asarray([0.0, 0.0, 1.0]),
                        choice.r_cut, choice.grid, choice.order, c_s, c_t)
    return float(np.sqrt(np.mean(np.sum(np.asarray(u) ** 2, axis=1))))


def main():
    out = {}
    for name, (c_s, c_t) in KERNELS.items():
        rows = []
        for phi in PHIS:
            n = 600
            L = (n * 4 / 3 * math.pi / phi) ** (1 / 3)
            ratios = [rms_velocity(packing.random_packing(n, (L, L, L), seed=s), L, c_s, c_t)
                      / tuning.velocity_scale(n / L**3, c_s, c_t) for s in (0, 1, 2)]
            rows.append(dict(phi=phi, ratio_min=min(ratios), ratio_mean=float(np.mean(ratios))))
            print(name, phi, rows[-1], flush=True)
        out[name] = rows
    os.makedirs(os.path.join(os.path.dirname(__file__), "results"), exist_ok=True)
    with open(os.path.join(os.path.dirname(__file__), "results", "velocity_scale.json"), "w") as f:
        json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
