"""Scene construction, validation messages, and pytree behaviour."""
import dataclasses
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dipjax import Scene


def test_from_phi_and_from_box_agree():
    s = Scene.from_phi(400, 0.3)
    L = (400 * 4 / 3 * math.pi / 0.3) ** (1 / 3)
    np.testing.assert_allclose(s.box, [L, L, L], rtol=1e-12)
    assert abs(float(s.phi) - 0.3) < 1e-12
    t = Scene.from_box((L, L, L), 0.3)
    assert t.n == 400


def test_static_and_traced_split():
    s = Scene.from_phi(200, 0.2)
    leaves = jax.tree_util.tree_leaves(s)
    assert len(leaves) == 4  # box, field, dt, xi are traced
    # Scenes with equal static fields share one compiled program: a vmap over boxes works.
    boxes = jnp.stack([s.box, s.box * 1.1])
    f = jax.vmap(lambda b: s.replace(box=b).volume)
    np.testing.assert_allclose(f(boxes), jnp.prod(boxes, axis=1))


@pytest.mark.parametrize(
    "kwargs, fragment",
    [
        (dict(n=1, box=(10, 10, 10)), "n=1"),
        (dict(n=10, box=(10, -1, 10)), "box="),
        (dict(n=10, box=(10, float("nan"), 10)), "box="),
        (dict(n=10, box=(10, 10, 10), tol=1e-14), "tol="),
        (dict(n=10, box=(10, 10, 10), tol=0.5), "tol="),
        (dict(n=10, box=(10, 10, 10), dt=-0.1), "dt="),
        (dict(n=10, box=(10, 10, 10), dt=float("nan")), "dt="),
        (dict(n=10, box=(10, 10, 10), dtype="float16"), "dtype="),
        (dict(n=10, box=(10, 10, 10), field=(0, 0, 0)), "field="),
        (dict(n=10, box=(10, 10, 10), dtype="float32", tol=1e-8), "tol="),
        (dict(n=10, box=(10, 10, 10), mesh_dtype="float16"), "mesh_dtype="),
        (dict(n=10, box=(10, 10, 10), mesh_dtype="float32", tol=1e-6), "tol="),
        (dict(n=10, box=(10, 10, 10), dtype="float32", mesh_dtype="float64"), "mesh_dtype="),
        (dict(n=1000, box=(10, 10, 10)), "phi="),
        (dict(n=100, box=(20, 20, 20), xi=1.0, r_cut=3.0, grid=(8, 8, 8)), "grid="),
    ],
)
def test_bad_input_names_argument(kwargs, fragment):
    with pytest.raises(ValueError, match=fragment.replace("(", r"\(")) as info:
        Scene.create(**kwargs)
    assert "allowed" in str(info.value) or "must" in str(info.value)


def test_phi_limits_in_from_phi():
    with pytest.raises(ValueError, match="phi="):
        Scene.from_phi(100, 0.0)
    with pytest.raises(ValueError, match="phi="):
        Scene.from_phi(100, 0.8)
    with pytest.warns(UserWarning, match="random close packing"):
        Scene.from_phi(1000, 0.66)


def test_switches_set_kernel_and_cutoffs():
    s = Scene.from_phi(300, 0.3, dep=False)
    assert s.kernel_coefficients == (-9 / 8, -11 / 24)
    assert s.list_cutoff >= max(s.r_cut, 2.0) + s.skin - 1e-12
    off = Scene.from_phi(300, 0.3, dep=False, icep=False)
    assert not off.far_field and off.list_cutoff == pytest.approx(2.0 + off.skin)


def test_predicted_error_within_tolerance_and_choice_exposed():
    s = Scene.from_phi(500, 0.3, tol=1e-5)
    assert s.predicted_error <= 1e-5
    assert s.order in (4, 5, 6, 7, 8) and all(isinstance(k, int) for k in s.grid)
    assert dataclasses.asdict(s)["r_cut"] == s.r_cut


def test_import_leaves_x64_alone_and_float64_asks_for_it():
    """`import dipjax` changes no process-wide JAX setting; a float64 Scene without x64 mode is refused
    with one line naming the switch, and float32 runs without it (fresh process: conftest enables x64)."""
    import subprocess
    import sys

    code = ("import jax, dipjax\n"
            "assert not jax.config.jax_enable_x64\n"
            "try:\n"
            "    dipjax.Scene.from_phi(50, 0.1)\n"
            "except ValueError as e:\n"
            "    print('ERR', e)\n"
            "s = dipjax.Scene.from_phi(50, 0.1, dtype='float32', tol=1e-3)\n"
            "print('OK', s.box.dtype)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "ERR dtype='float64' needs JAX's x64 mode" in out.stdout and "jax_enable_x64" in out.stdout
    assert "OK float32" in out.stdout


def test_box_too_small_for_the_near_field_names_the_cause_and_the_smallest_n():
    # near field 4 + skin 0.5 needs L >= 9: at phi = 0.3 that is n >= 0.3 * 9^3 / (4 pi / 3) = 52.2
    with pytest.raises(ValueError, match=r"too small for the near field.*no tolerance changes that.*n >= 53"):
        Scene.from_phi(52, 0.3, tol=1e-2)
    assert float(Scene.from_phi(53, 0.3, tol=1e-2).box[0]) >= 9.0  # the n it names does fit
    # between walls only Lx, Ly bound the list: n grows with the area at fixed Lz
    with pytest.raises(ValueError, match=r"n >= 20\b"):  # 5 (9 / 4.5)^2
        Scene.create(5, (4.5, 4.5, 4.0), walls=True, tol=1e-2)


@pytest.mark.parametrize("call, fragment", [
    (lambda: Scene.from_phi(60, [0.3]), "phi=[0.3] is not allowed: a number is required"),
    (lambda: Scene.from_phi(60, 0.3, dt="abc"), "dt='abc' is not allowed: a number is required"),
    (lambda: Scene.from_phi("abc", 0.3), "n='abc' is not allowed"),
    (lambda: Scene.create(60, "abc"), "box='abc' is not allowed"),
    (lambda: Scene.from_box((10, 10, 10), None), "phi=None is not allowed"),
])
def test_wrong_types_name_the_parameter(call, fragment):
    with pytest.raises(ValueError, match=re.escape(fragment)):
        call()
