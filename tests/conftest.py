"""Tests run in float64, as a user of dipjax does after switching on JAX's x64 mode."""
import os
import signal

import jax
import pytest

jax.config.update("jax_enable_x64", True)


def pytest_configure(config):
    """The fast suite (-m 'not slow', the default) is compile-bound: small systems, hundreds of
    distinct programs. LLVM's optimisation of the generated CPU code is about a quarter of its time
    (measured: test_contact 45 -> 33 s, test_analysis 90 -> 69 s) and changes no XLA pass (fusion,
    layout, algebraic rewrites), only how fast the machine code runs, so it is switched off there.
    The slow tier (long runs, accuracy matrices) and benchmarks run at XLA's default level, as users
    do; an XLA_FLAGS of your own wins. Runs before any backend starts; subprocesses (the CLI, notebook
    kernels) inherit it."""
    if "not slow" in (config.option.markexpr or ""):
        os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0")


@pytest.fixture(autouse=True)
def signal_handlers_are_left_as_found(request):
    """A test that leaves its own SIGINT/SIGTERM handler behind changes what later tests (and the
    driver's stop-after-the-last-chunk path) see: fail the test that did it."""
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    after = {s: signal.getsignal(s) for s in before}
    changed = {signal.Signals(s).name: (before[s], after[s]) for s in before if after[s] != before[s]}
    assert not changed, f"{request.node.nodeid} left signal handlers changed: {changed}"
