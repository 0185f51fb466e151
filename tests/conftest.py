"""Tests run in float64, as a user of dipjax does after switching on JAX's x64 mode."""
import signal

import jax
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture(autouse=True)
def signal_handlers_are_left_as_found(request):
    """A test that leaves its own SIGINT/SIGTERM handler behind changes what later tests (and the
    driver's stop-after-the-last-chunk path) see: fail the test that did it."""
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    after = {s: signal.getsignal(s) for s in before}
    changed = {signal.Signals(s).name: (before[s], after[s]) for s in before if after[s] != before[s]}
    assert not changed, f"{request.node.nodeid} left signal handlers changed: {changed}"
