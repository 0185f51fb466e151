"""The `dipjax` command as a user meets it: each case runs the command in a subprocess."""
import os
import subprocess
import sys

import pytest

ENV = dict(os.environ, PYTHONWARNINGS="ignore", JAX_PLATFORMS="cpu")


def _dipjax(*args, timeout=300, cwd=None):
    return subprocess.run([sys.executable, "-m", "dipjax.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=ENV, cwd=cwd)


@pytest.mark.parametrize("argv", [["--help"], ["run", "--help"], ["run", "--n", "abc"], ["run", "--phi", "0"],
                                  ["run", "--steps", "-3"], ["run", "--dt", "nan"], ["bogus"]])
def test_parsing_and_argument_errors_do_not_import_jax(argv):
    # --help and argument errors must answer before anything imports JAX (the slow part of startup)
    code = ("import sys\nfrom dipjax import cli\ntry:\n    cli.main(%r)\nexcept SystemExit:\n    pass\n"
            "print('JAX_IMPORTED' if 'jax' in sys.modules else 'NO_JAX')" % (argv,))
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV, timeout=60)
    assert res.stdout.strip().endswith("NO_JAX"), res.stdout + res.stderr
    assert "Traceback" not in res.stderr
