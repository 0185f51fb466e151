"""dipjax.hostmemory: the opt-in malloc setting that keeps XLA's CPU temporaries for reuse. Each check
runs in a fresh interpreter, because the setting is process-wide. glibc's own adaptive threshold
never exceeds 32 MiB, so a 64 MiB block is mapped afresh unless the setting is in force."""
import os
import subprocess
import sys

import pytest

from dipjax import hostmemory

pytestmark = pytest.mark.skipif(hostmemory.reuses_blocks_of(1) is None, reason="the C library is not glibc")
BIG = 64 << 20


def _python(code, **env):
    clean = {k: v for k, v in os.environ.items() if k not in hostmemory.USER_SETTINGS + ("GLIBC_TUNABLES",)}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          env={**clean, **env})
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout.split()


def test_opt_in_keeps_blocks_up_to_its_limit_in_the_heap():
    out = _python(f"""
from dipjax import hostmemory as h
print(h.reuses_blocks_of({BIG}), h.reuse_large_blocks(), h.reuses_blocks_of({BIG}),
      h.reuses_blocks_of(2 * h.REUSE_UP_TO))""")
    assert out == ["False", "True", "True", "False"]


def test_the_users_own_threshold_wins():
    # the user asked for 1 MiB: the 64 MiB block stays mapped and dipjax does not override it
    out = _python(f"""
from dipjax import hostmemory as h
print(h.reuse_large_blocks(), h.reuses_blocks_of({BIG}), h.reuses_blocks_of(4 << 20))""",
                  MALLOC_MMAP_THRESHOLD_=str(1 << 20))
    assert out == ["False", "False", "False"]


def test_tunables_for_other_things_do_not_block_it_and_the_users_own_do():
    code = "from dipjax import hostmemory as h; print(h.reuse_large_blocks())"
    assert _python(code, GLIBC_TUNABLES="glibc.malloc.tcache_count=7") == ["True"]
    assert _python(code, GLIBC_TUNABLES="glibc.malloc.mmap_threshold=1048576") == ["False"]


def test_the_command_applies_it_and_a_library_import_does_not():
    out = _python(f"""
import sys
from dipjax import cli, hostmemory as h
import dipjax.driver, dipjax.scene
before = h.reuses_blocks_of({BIG})
sys.argv = ["dipjax", "analyze", "/nonexistent/run.h5"]
code = cli.main()
print(before, code, h.reuses_blocks_of({BIG}))""")
    assert out == ["False", "2", "True"]


def test_give_back_free_memory_returns_pages():
    out = _python("""
from dipjax import hostmemory as h
h.reuse_large_blocks()
import ctypes
libc = h._glibc()
blocks = [libc.malloc(8 << 20) for _ in range(8)]
for b in blocks:
    ctypes.memset(b, 1, 8 << 20)
for b in blocks:
    libc.free(b)
print(h.give_back_free_memory())""")
    assert out == ["True"]
