"""What every benchmark records with its figures: device, dtype, jax version and machine load."""
import contextlib
import functools
import importlib.util
import json
import os
import pathlib
import platform
import subprocess
import sys
import tempfile


def describe(dtype):
    """dict(device, platform, dtype, jax_version, cpus, load_average, malloc_reuses_large_blocks (whether
    dipjax.hostmemory's setting is in force: XLA's CPU temporaries reused between calls), note)."""
    import jax

    device = jax.devices()[0]
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return dict(device=str(device), device_kind=getattr(device, "device_kind", device.platform),
                platform=device.platform, dtype=dtype, jax_version=jax.__version__,
                python=platform.python_version(), cpus=os.cpu_count(), load_average=load,
                malloc_reuses_large_blocks=malloc_reuses_large_blocks(),
                note=("2-core CPU shared with other engineers' jobs: absolute times vary by 25% or more "
                      "(see load_average); compare only figures from one run") if device.platform == "cpu" else "")


#: Probe size of malloc_reuses_large_blocks: above glibc's adaptive mmap threshold (<= 32 MiB), so only
#: dipjax.hostmemory's setting keeps such a block in the heap.
MALLOC_PROBE_BYTES = 64 << 20


def malloc_reuses_large_blocks():
    """Whether dipjax.hostmemory's setting is in force (None where malloc is not glibc)."""
    from dipjax import hostmemory

    return hostmemory.reuses_blocks_of(MALLOC_PROBE_BYTES)


def under_both_malloc_settings(measure):
    """{"malloc default": measure(), "hostmemory.reuse_large_blocks": measure()}: the second after
    dipjax.hostmemory.reuse_large_blocks() (what the dipjax command sets). The setting cannot be undone
    in a process, hence two phases in this order rather than interleaving. Each phase's dict (measure's)
    gains malloc_reuses_large_blocks, and the second also `applied`."""
    from dipjax import hostmemory

    phases = {"malloc default": dict(measure(), malloc_reuses_large_blocks=malloc_reuses_large_blocks())}
    applied = hostmemory.reuse_large_blocks()
    phases["hostmemory.reuse_large_blocks"] = dict(measure(), malloc_reuses_large_blocks=malloc_reuses_large_blocks(),
                                                   applied=applied)
    return phases


@functools.lru_cache(maxsize=None)
def fft_round_trip_program(dtype="float64", size=64):
    """(jitted size^3 rfftn + irfftn round trip, its mesh), compiled once per (dtype, size): timing it
    again later in a process must not recompile it between the calls it is compared with."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    mesh = jnp.asarray(np.random.default_rng(0).random((size,) * 3), dtype)
    round_trip = jax.jit(lambda m: jnp.fft.irfftn(jnp.fft.rfftn(m), s=m.shape))
    jax.block_until_ready(round_trip(mesh))
    return round_trip, mesh


def fft_round_trip_seconds(dtype="float64", size=64, repeat=20):
    """Best time of a jitted size^3 rfftn + irfftn round trip: the machine yardstick."""
    import time

    import jax

    round_trip, mesh = fft_round_trip_program(dtype, size)
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(round_trip(mesh))
        best = min(best, time.perf_counter() - t)
    return best


def interleaved_times(programs, rounds):
    """Seconds of each call, name -> (rounds,) list, over `rounds` rounds that call every program,
    name -> (function, args tuple), once in turn (after one warm-up call each; the order reversed
    every other round), so slow minutes hit all alike."""
    import time

    import jax

    times = {k: [] for k in programs}
    for f, args in programs.values():
        jax.block_until_ready(f(*args))
    order = list(programs.items())
    for r in range(rounds):
        for k, (f, args) in (order if r % 2 == 0 else order[::-1]):
            t = time.perf_counter()
            jax.block_until_ready(f(*args))
            times[k].append(time.perf_counter() - t)
    return times


def interleaved_minimum(programs, rounds):
    """Best seconds of each program over interleaved_times' rounds."""
    return {k: min(v) for k, v in interleaved_times(programs, rounds).items()}


def paired_median(times, a, b):
    """Median over rounds of times[a] / times[b] (interleaved_times): a ratio each round's slow or
    fast minute cancels from, steadier here than the ratio of minima."""
    import statistics

    return statistics.median(x / y for x, y in zip(times[a], times[b]))


def write_json(path, result, indent=1):
    """Write a benchmark's results to `path` (its folder made if missing)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(result, f, indent=indent)


def relative_rms(u, reference):
    """sqrt(mean |u - reference|^2) / sqrt(mean |reference|^2) over the spheres; (N, 3) arrays: the
    relative RMS error the tolerances of dipjax's Ewald sums refer to."""
    import numpy as np

    u, reference = np.asarray(u, np.float64), np.asarray(reference, np.float64)
    return float(np.sqrt(np.mean(np.sum((u - reference) ** 2, 1)) / np.mean(np.sum(reference**2, 1))))


@contextlib.contextmanager
def patched(module, name, value):
    """module.name set to `value` inside the block, restored after it (also on an error): a program
    traced inside sees the replacement. jax caches traces by function object, not by the attributes
    a trace reads, so trace a new function object inside (e.g. `jax.jit(lambda *a: f(*a))`)."""
    original = getattr(module, name)
    setattr(module, name, value)
    try:
        yield
    finally:
        setattr(module, name, original)


def commit_available(commit):
    """Whether git can read `commit` in this checkout. The cases that time earlier code need the
    repository's history, which a copy of the working tree (a lent device machine) does not have."""
    root = pathlib.Path(__file__).resolve().parents[1]
    try:
        done = subprocess.run(["git", "cat-file", "-e", f"{commit}^{{commit}}"], cwd=root, capture_output=True)
    except OSError:  # no git on this machine
        return False
    return done.returncode == 0


def module_at_commit(relative_path, commit):
    """A dipjax source file as it was at a git commit (e.g. "dipjax/contact.py"), loaded as a separate
    module, so that a benchmark can time the previous code beside the current one in one process."""
    root = pathlib.Path(__file__).resolve().parents[1]
    source = subprocess.run(["git", "show", f"{commit}:{relative_path}"], cwd=root, check=True,
                            capture_output=True, text=True).stdout
    name = pathlib.Path(relative_path).stem + "_at_" + commit
    path = pathlib.Path(tempfile.mkdtemp()) / f"{name}.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module
