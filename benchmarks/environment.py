"""What every benchmark records with its figures: device, dtype, jax version and machine load."""
import json
import os
import platform


def describe(dtype):
    """dict(device, platform, dtype, jax_version, cpus, load_average, note) for a results JSON."""
    import jax

    device = jax.devices()[0]
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return dict(device=str(device), device_kind=getattr(device, "device_kind", device.platform),
                platform=device.platform, dtype=dtype, jax_version=jax.__version__,
                python=platform.python_version(), cpus=os.cpu_count(), load_average=load,
                note=("2-core CPU shared with other engineers' jobs: absolute times vary by 25% or more "
                      "(see load_average); compare only figures from one run") if device.platform == "cpu" else "")


def fft_round_trip_seconds(dtype="float64", size=64, repeat=20):
    """Best time of a jitted size^3 rfftn + irfftn round trip: the machine yardstick."""
    import time

    import jax
    import jax.numpy as jnp
    import numpy as np

    mesh = jnp.asarray(np.random.default_rng(0).random((size,) * 3), dtype)
    round_trip = jax.jit(lambda m: jnp.fft.irfftn(jnp.fft.rfftn(m), s=m.shape))
    jax.block_until_ready(round_trip(mesh))
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(round_trip(mesh))
        best = min(best, time.perf_counter() - t)
    return best


def write_json(path, result, indent=1):
    """Write a benchmark's results to `path` (its folder made if missing)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(result, f, indent=indent)
