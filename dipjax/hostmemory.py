"""Host memory for XLA's CPU temporaries: keep large freed blocks for reuse (glibc malloc).

XLA on CPU takes each call's temporaries, and those of a lax.scan over steps, from malloc. glibc
serves a block above its mmap threshold (adaptive, at most 32 MiB) with fresh pages and unmaps it
on free, so every call faults its temporaries in again. Measured on this project's idle 2-core CPU,
both settings in one process: a jitted far-field velocity with its neighbour-list check (N = 1000,
L = 20, then 35 MB of temporaries) took 15.2 ms per call, and 6.5 ms with the blocks reused; in a
scan, 7.7 against 6.2 ms per evaluation (benchmarks/results/spme_levers.json). Since the list build
works in smaller blocks that program holds 14.7 MB, below the ceiling, and both settings give the
same time (3.47 / 3.53 ms); from N ~ 1e4 (hundreds of MB) the setting still decides. Rollouts of 20 steps at
N = 1000 did not change (187 against 183 steps/s, near_field_cost.json): their temporaries are
already reused under glibc's adaptive threshold. At N = 1e4 (211 MB) rollouts scattered between 5.1
and 6.9 steps/s with either setting.

`reuse_large_blocks()` raises glibc's mmap and trim thresholds (mallopt) so that such blocks stay
in the heap between calls. That is process-wide state, so importing dipjax never does it: the
`dipjax` command (the whole program) does, and a notebook or script opts in by calling it, or by
starting Python with MALLOC_MMAP_THRESHOLD_ and MALLOC_TRIM_THRESHOLD_ set (which it respects).
The price: memory freed by large computations stays with the process; the peak did not change
(N = 1e5 step: 1.59 GB either way, benchmarks/results/memory.json).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os

#: Blocks up to this size (bytes) come from the heap and are kept there after free (1 GiB).
REUSE_UP_TO = 1 << 30
#: The largest mmap threshold glibc's adaptive rule reaches on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX):
#: a program whose temporaries stay below it keeps them in the heap under malloc's defaults.
GLIBC_MMAP_THRESHOLD_MAX = 32 << 20
#: glibc's mallopt parameter numbers (malloc.h).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
#: Environment variables through which the user sets the thresholds before Python starts, and the
#: GLIBC_TUNABLES entries that do the same.
USER_SETTINGS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")
USER_TUNABLES = ("glibc.malloc.mmap_threshold", "glibc.malloc.trim_threshold")


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]


@functools.lru_cache(maxsize=1)
def _glibc():
    """The C library if it is glibc with mallopt and mallinfo2 (>= 2.33), else None."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        libc.mallinfo2.restype = _MallInfo2
        libc.malloc.restype = ctypes.c_void_p
        libc.malloc.argtypes = [ctypes.c_size_t]
        libc.free.argtypes = [ctypes.c_void_p]
        libc.malloc_trim.argtypes = [ctypes.c_size_t]
    except (OSError, AttributeError):
        return None
    return libc


def set_thresholds(nbytes: int) -> bool:
    """Set glibc's mmap and trim thresholds to nbytes (process-wide); True where applied."""
    libc = _glibc()
    if libc is None:
        return False
    value = int(min(max(nbytes, 0), 2**31 - 1))
    return bool(libc.mallopt(_M_MMAP_THRESHOLD, value)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, value))


def reuse_large_blocks(up_to: int = REUSE_UP_TO) -> bool:
    """Keep freed blocks up to `up_to` bytes in the heap for the next call (see the module notes).

    Returns True where applied; False where the C library is not glibc, or where the user set the
    thresholds in the environment (their setting wins)."""
    tunables = os.environ.get("GLIBC_TUNABLES", "")
    if any(name in os.environ for name in USER_SETTINGS) or any(t in tunables for t in USER_TUNABLES):
        return False
    return set_thresholds(up_to)


def give_back_free_memory() -> bool:
    """Return the heap's free pages to the system (malloc_trim), e.g. after a large analysis; True where
    glibc released any."""
    libc = _glibc()
    return bool(libc.malloc_trim(0)) if libc is not None else False


def reuses_blocks_of(nbytes: int) -> bool | None:
    """Whether malloc serves a block of nbytes from the heap (reused after free) rather than from a
    fresh mapping; None where that cannot be asked (not glibc). Probes one untouched malloc."""
    libc = _glibc()
    if libc is None:
        return None
    before = libc.mallinfo2().hblkhd
    block = libc.malloc(int(nbytes))
    mapped = libc.mallinfo2().hblkhd - before
    libc.free(block)
    return mapped < nbytes
