"""Tests of dipjax.observables against hand values, independent direct sums and synthetic data."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import lfilter

import dipjax  # noqa: F401  (enables float64)
from dipjax import observables as ob
from dipjax.observables.structure import _bin_volumes_and_valid, _edges

Z = np.array([0.0, 0.0, 1.0])


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
def rsa(n, phi, rng, aspect=(1.0, 1.0, 1.0), contact=2.0):
    """Random sequential addition of n non-overlapping spheres (radius 1) at volume fraction phi."""
    vol = n * 4.0 / 3.0 * np.pi / phi
    box = np.asarray(aspect, float) * (vol / np.prod(aspect)) ** (1 / 3)
    pts = np.empty((n, 3))
    k = 0
    for _ in range(2000 * n + 10000):
        p = rng.uniform(0, box)
        if k:
            d = pts[:k] - p
            d -= box * np.round(d / box)
            if np.min(np.einsum("ij,ij->i", d, d)) < contact**2:
                continue
        pts[k] = p
        k += 1
        if k == n:
            return pts, box
    raise RuntimeError("random sequential addition stalled")


def dimers(n_pairs, phi, rng, axis, gap=0.05):
    """n_pairs parallel dimers at contact (separation 2 + gap) along `axis`, centres placed by random
    sequential addition at distance >= 4 + gap + 0.5 (enough for parallel dimers not to overlap)."""
    excl = 4.0 + gap + 0.5
    centres, box = rsa(n_pairs, phi / 2 * excl**3 / 8.0, rng)
    box = box * (excl / 2.0)                    # rsa sized the box for spheres of diameter 2
    centres = centres * (excl / 2.0)
    half = 0.5 * (2 + gap) * np.asarray(axis, float)
    return np.concatenate([centres - half, centres + half]) % box, box


def direct_stresslets(pos, box, e, cutoff, periodic=(True, True, True)):
    """Paper eqs. (11) and (12) written out with full tensors, one pair at a time (numpy); the
    minimum image only along the `periodic` axes."""
    n = len(pos)
    wrap = np.asarray(periodic, float)
    e = e / np.linalg.norm(e)
    s_icep = np.zeros((n, 3, 3))
    s_h = np.zeros((n, 3, 3))
    for a in range(n):
        for b in range(n):
            if a == b:
                continue
            R = pos[b] - pos[a]
            R -= wrap * box * np.round(R / box)
            r = np.linalg.norm(R)
            if r >= cutoff:
                continue
            icep, hyd = _pair_stresslets_by_formula(R[None], e)
            s_icep[a] += icep
            s_h[a] += hyd
    return s_icep, s_h


def _pair_stresslets_by_formula(R, e):
    """sum over rows of R (K, 3) of S^ICEP and S^H written out from eqs. (11)-(12) in NumPy."""
    r = np.linalg.norm(R, axis=-1)
    h = R / r[:, None]
    c = h @ e
    a = e[None, :] - 3 * h * c[:, None]
    icep = 9 / 16 * r[:, None, None] ** -3 * (a[:, :, None] * e[None, None, :] + e[None, :, None] * a[:, None, :])
    eye, hh = np.eye(3)[None], h[:, :, None] * h[:, None, :]
    eh = e[None, :, None] * h[:, None, :] + h[:, :, None] * e[None, None, :]
    hyd = 45 / 32 * r[:, None, None] ** -3 * ((eye - 3 * hh) - 3 * c[:, None, None] * eh
                                               - 3 * (c ** 2)[:, None, None] * (eye - 5 * hh))
    return icep.sum(0), hyd.sum(0)


# ----------------------------------------------------------------------------------------------
# stress
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("axis", ["z", "x"])
def test_pair_hand_values_and_pressure_sign(axis):
    """A pair at separation d along the field (z) and side by side (x), in a large box."""
    d, L = 3.0, 40.0
    box = np.full(3, L)
    sep = np.array([0, 0, d]) if axis == "z" else np.array([d, 0, 0])
    pos = np.array([[5.0, 5.0, 5.0], [5.0, 5.0, 5.0] + sep])
    s = ob.stresslets(pos, box, Z)
    if axis == "z":
        # c = 1, R_hat = e: A = -2 e, A e + e A = -4 ee; bracket of eq. 12 = -2 I + 6 ee
        icep = 9 / 16 / d**3 * np.diag([0, 0, -4.0])
        h = 45 / 32 / d**3 * np.diag([-2.0, -2.0, 4.0])
    else:
        # c = 0: A = e, A e + e A = 2 ee; bracket = I - 3 xx
        icep = 9 / 16 / d**3 * np.diag([0, 0, 2.0])
        h = 45 / 32 / d**3 * np.diag([-2.0, 1.0, 1.0])
    for a in range(2):  # both spheres carry the same stresslet (the kernel is even in R)
        np.testing.assert_allclose(s.icep[a], icep, atol=1e-14)
        np.testing.assert_allclose(s.h[a], h, atol=1e-14)
    V = L**3
    pi = ob.particle_pressure(ob.particle_stress(s.icep, V) + ob.particle_stress(s.h, V))
    expected = -2 * np.trace(icep) / (3 * V)  # S^H is traceless
    np.testing.assert_allclose(pi, expected, rtol=1e-12)
    # aligned pairs (attracting) give Pi > 0, side-by-side pairs (repelling) Pi < 0, as in the paper
    assert (pi > 0) if axis == "z" else (pi < 0)


def test_stresslets_match_direct_paper_formula_any_field():
    """The chunked moment sums equal eqs. (11)/(12) evaluated pair by pair, for a tilted field."""
    rng = np.random.default_rng(3)
    pos, box = rsa(40, 0.2, rng, aspect=(1.0, 1.2, 0.9))
    e = np.array([0.3, -0.5, 0.8])
    cutoff = 0.45 * box.min()
    ref_icep, ref_h = direct_stresslets(pos, box, e, cutoff)
    s = ob.stresslets(pos, box, e, cutoff=cutoff, chunk=7)  # 7 does not divide 40: padding is exercised
    np.testing.assert_allclose(s.icep, ref_icep, rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(s.h, ref_h, rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(ob.stresslet_icep(pos, box, e, cutoff), ref_icep, rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(ob.stresslet_h(pos, box, e, cutoff), ref_h, rtol=1e-11, atol=1e-14)


@pytest.mark.parametrize("n", [40, 41])
def test_stresslet_sums_over_unordered_pairs_equal_the_particle_sums(n):
    """stresslet_sums (each unordered pair once, counted twice since S_ab = S_ba; for even N the
    offset N/2 lists each pair twice at weight 1/2) against the pair-by-pair eqs. (11)/(12) summed
    over particles, for a tilted field and a cutoff below min(box)/2."""
    rng = np.random.default_rng(5)
    pos, box = rsa(n, 0.2, rng, aspect=(1.0, 1.2, 0.9))
    e = np.array([0.3, -0.5, 0.8])
    cutoff = 0.45 * box.min()
    ref_icep, ref_h = direct_stresslets(pos, box, e, cutoff)
    t = ob.stresslet_sums(pos, box, e, cutoff=cutoff, chunk=3)   # 3 does not divide N // 2: padded offsets
    np.testing.assert_allclose(t.icep, ref_icep.sum(0), rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(t.h, ref_h.sum(0), rtol=1e-11, atol=1e-14)


def test_structure_of_h_and_icep_for_every_configuration():
    rng = np.random.default_rng(4)
    for phi in (0.05, 0.2, 0.3):
        pos, box = rsa(120, phi, rng)
        s = ob.stresslets(pos, box, Z)
        scale = np.abs(s.h).max()
        tr = np.trace(s.h, axis1=1, axis2=2)
        np.testing.assert_allclose(tr, 0.0, atol=1e-13 * scale)            # round-off only
        np.testing.assert_allclose(s.h[:, 2, 2], -(s.h[:, 0, 0] + s.h[:, 1, 1]), atol=1e-13 * scale)
        # S^ICEP lives in the field's row and column only: the xy block is exactly zero
        assert np.all(np.asarray(s.icep)[:, :2, :2] == 0.0)
        assert np.abs(s.icep[:, 2, :]).max() > 0
        np.testing.assert_allclose(s.icep, np.swapaxes(s.icep, 1, 2), atol=0)
        np.testing.assert_allclose(s.h, np.swapaxes(s.h, 1, 2), atol=1e-15 * scale)


def test_rotation_covariance_and_xy_symmetry():
    """Rotating the configuration by 90 degrees about z maps S to Q S Q^T (x <-> y exchange)."""
    rng = np.random.default_rng(5)
    pos, box = rsa(80, 0.25, rng)
    L = box[0]
    Q = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    rot = (pos @ Q.T) % L
    s, sr = ob.stresslets(pos, box, Z), ob.stresslets(rot, box, Z)
    for a, b in ((s.icep, sr.icep), (s.h, sr.h)):
        np.testing.assert_allclose(b, Q @ a @ Q.T, atol=1e-13)
    # mirror x -> -x flips the xz and xy entries only
    mir = pos * np.array([-1.0, 1.0, 1.0]) % L
    sm = ob.stresslets(mir, box, Z)
    P = np.diag([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(sm.h, P @ s.h @ P, atol=1e-13)
    # a tilted field rotated with the configuration (axis permutation z->x->y->z)
    Pm = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    e = np.array([0.2, 0.4, 0.9])
    s1 = ob.stresslets(pos, box, e)
    s2 = ob.stresslets((pos @ Pm.T) % L, box, Pm @ e)
    np.testing.assert_allclose(s2.h, Pm @ s1.h @ Pm.T, atol=1e-13)
    np.testing.assert_allclose(s2.icep, Pm @ s1.icep @ Pm.T, atol=1e-13)


def test_cubic_lattice_icep_vanishes():
    """On a simple cubic lattice each spherical shell has sum R_hat R_hat = (count / 3) I, so eq. 11
    sums to zero exactly; an odd lattice (7^3) puts no pair on the cutoff sphere."""
    d, m = 3.0, 7
    g = np.arange(m) * d + 0.5
    pos = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    box = np.full(3, m * d)
    s = ob.stresslet_icep(pos, box, Z)
    np.testing.assert_allclose(s, 0.0, atol=1e-13)
    assert np.abs(ob.stresslet_h(pos, box, Z)).max() > 1e-3  # S^H does not vanish (fourth moments)


def _ensemble_stress(configs, cutoff_fraction=0.5):
    out = []
    for pos, box in configs:
        s = ob.stresslets(pos, box, Z, cutoff=cutoff_fraction * box.min())
        V = np.prod(box)
        out.append([ob.particle_stress(s.icep, V), ob.particle_stress(s.h, V)])
    return np.asarray(out)  # (configs, 2, 3, 3)


@pytest.fixture(scope="module")
def isotropic_configs():
    rng = np.random.default_rng(11)
    return [rsa(250, 0.25, rng) for _ in range(16)]


def test_isotropic_configurations_have_zero_pressure(isotropic_configs):
    sig = _ensemble_stress(isotropic_configs)
    pi = ob.particle_pressure(sig[:, 0] + sig[:, 1])
    mean, err = np.mean(pi), np.std(pi, ddof=1) / np.sqrt(len(pi))
    assert np.std(pi) > 0                       # the per-configuration values do fluctuate
    assert abs(mean) < 3 * err                  # 3 sigma: fails by chance with probability 0.3%
    # the transverse normal stresses agree (x/y symmetry on average), and S^H is traceless
    dxy = sig[:, 1, 0, 0] - sig[:, 1, 1, 1]
    assert abs(dxy.mean()) < 3 * dxy.std(ddof=1) / np.sqrt(len(dxy))
    # Power: field-aligned dimers give Pi > 0 and side-by-side dimers Pi < 0 far outside that error,
    # close to the value of the contact pairs alone, -(2 / 3V) n_pairs tr S^ICEP(pair) (eq. 11:
    # tr = (9/16)(2 - 6 c^2) / d^3); the rest is the isotropic-like background of the other dimers.
    rng = np.random.default_rng(12)
    for axis, c2 in (((0, 0, 1), 1.0), ((1, 0, 0), 0.0)):
        pos, box = dimers(80, 0.04, rng, axis)
        s = ob.stresslets(pos, box, Z)
        p = ob.particle_pressure(ob.particle_stress(s.icep, np.prod(box)))
        pair_only = -2 / (3 * np.prod(box)) * 80 * 9 / 16 * (2 - 6 * c2) / 2.05**3
        assert abs(p) > 5 * err and np.sign(p) == np.sign(pair_only)
        assert abs(p / pair_only - 1) < 0.3


def test_cutoff_convergence(isotropic_configs):
    """The R^-3 sums converge (conditionally) with the spherical cutoff: the contribution of a shell
    of fixed width falls like r^-2 (pairs ~ r^2 dr with random signs times r^-3)."""
    sig = {f: _ensemble_stress(isotropic_configs, f) for f in (0.2, 0.3, 0.4, 0.5)}
    rms = lambda x: np.sqrt(np.mean(x**2, axis=0))   # noqa: E731  rms over configurations
    inner = rms(sig[0.3] - sig[0.2])
    outer = rms(sig[0.5] - sig[0.4])
    total = rms(sig[0.5])
    comps = [(0, 2, 2), (1, 0, 0), (1, 2, 2)]      # Sigma^ICEP_zz, Sigma^H_xx, Sigma^H_zz
    for c in comps:
        # expected ratio (0.25/0.45)^2 = 0.31; 0.6 leaves room for 16-configuration noise
        assert outer[c] < 0.6 * inner[c]
        # the last shell moves the stress by well under its configuration-to-configuration spread
        assert outer[c] < 0.25 * total[c]


def test_validation_errors():
    pos = np.zeros((4, 3)) + np.arange(4)[:, None]
    box = np.full(3, 10.0)
    with pytest.raises(ValueError, match="cutoff"):
        ob.stresslet_icep(pos, box, Z, cutoff=6.0)
    with pytest.raises(ValueError, match="positions"):
        ob.stresslet_h(pos[:, :2], box, Z)
    with pytest.raises(ValueError, match="box"):
        ob.stresslet_h(pos, box[:2], Z)
    with pytest.raises(ValueError, match="field"):
        ob.stresslet_h(pos, box, np.zeros(3))
    with pytest.raises(ValueError, match="volume"):
        ob.particle_stress(np.zeros((4, 3, 3)), -1.0)
    with pytest.raises(ValueError, match="r_max"):
        ob.radial_distribution(pos, box, 5.5)
    with pytest.raises(ValueError, match="window"):
        ob.relaxation_time(np.arange(10.0), np.zeros(10), window=4)


def test_jit_and_vmap_over_frames():
    rng = np.random.default_rng(6)
    frames = np.stack([rsa(30, 0.2, rng)[0][:30] for _ in range(3)])
    box = np.full(3, (30 * 4 / 3 * np.pi / 0.2) ** (1 / 3))
    f = jax.jit(jax.vmap(lambda p: ob.particle_stress(ob.stresslet_icep(p, box, Z), np.prod(box))))
    got = f(frames)
    for k in range(3):
        np.testing.assert_allclose(got[k], ob.particle_stress(ob.stresslet_icep(frames[k], box, Z), np.prod(box)),
                                   rtol=1e-12)
    gaps = jax.vmap(lambda p: ob.mean_gap(p, box))(frames)
    assert gaps.shape == (3,) and np.all(gaps > 0)
    # an ensemble axis over g: two ensembles of (frames, N, 3)
    ens = np.stack([frames[:2], frames[1:]])
    gs = jax.vmap(lambda f: ob.radial_distribution(f, box, 4.0, 8).g)(ens)
    np.testing.assert_allclose(gs[1], ob.radial_distribution(frames[1:], box, 4.0, 8).g, rtol=1e-12)
    # relaxation times of the three components at once
    t = np.linspace(0, 10, 501)
    c = np.stack([np.exp(-t / w) * np.cos(w * t) for w in (1.0, 2.0, 3.0)], 1)
    taus = jax.vmap(lambda ci: ob.relaxation_time(t, ci), in_axes=1)(c)
    for k in range(3):
        np.testing.assert_allclose(taus[k], ob.relaxation_time(t, c[:, k]), rtol=1e-12)


def test_interparticle_stresslet_virial():
    rng = np.random.default_rng(7)
    n, p = 10, 25
    pos = rng.normal(size=(n, 3)) * 3
    idx = np.array([(i, j) for i in range(n) for j in range(i + 1, n)])[rng.choice(45, p, replace=False)]
    R = pos[idx[:, 1]] - pos[idx[:, 0]]
    F = rng.normal(size=(p, 3))                     # force on a from b; b feels -F
    s = ob.interparticle_stresslet(R, F, idx, n)
    forces = np.zeros((n, 3))
    np.add.at(forces, idx[:, 0], F)
    np.add.at(forces, idx[:, 1], -F)
    virial = -np.einsum("ai,aj->ij", pos, forces)   # -sum x F, origin independent (sum F = 0)
    np.testing.assert_allclose(np.sum(s, 0), 0.5 * (virial + virial.T), rtol=1e-12, atol=1e-12)
    # each pair splits equally between its two spheres
    one = ob.interparticle_stresslet(R[:1], F[:1], idx[:1], n)
    np.testing.assert_allclose(one[idx[0, 0]], one[idx[0, 1]])
    # padding rows (index n, as jax-md pads) and masked rows are dropped; full lists are halved
    pad = ob.interparticle_stresslet(np.vstack([R, R[:3]]), np.vstack([F, F[:3]]),
                                     np.vstack([idx, np.full((3, 2), n)]), n)
    np.testing.assert_allclose(pad, s, atol=1e-14)
    both = ob.interparticle_stresslet(np.vstack([R, -R]), np.vstack([F, -F]), np.vstack([idx, idx[:, ::-1]]), n,
                                      listed_twice=True)
    np.testing.assert_allclose(both, s, atol=1e-14)
    masked = ob.interparticle_stresslet(R, F, idx, n, mask=np.arange(p) < 5)
    np.testing.assert_allclose(masked, ob.interparticle_stresslet(R[:5], F[:5], idx[:5], n), atol=1e-14)
    # a repulsive contact (F on a along -R_ab) gives a positive pressure
    rep = ob.interparticle_stresslet(np.array([[2.0, 0, 0]]), np.array([[-1.0, 0, 0]]), np.array([[0, 1]]), 2)
    assert ob.particle_pressure(ob.particle_stress(rep, 100.0)) > 0


def test_contact_stresslet_of_a_projection():
    """contact_stresslet (dense neighbour list -> interparticle_stresslet) against the direct
    per-slot sum S_a = (1/2) sum_b sym(R_ab F_ab), F_ab = 6 pi (displacement of a by b) / dt."""
    from dipjax import Scene, contact, neighbors, packing
    scene = Scene.from_phi(100, 0.5, tol=1e-3, near_field=False)
    rng = np.random.default_rng(3)
    x = jnp.asarray(packing.pack(scene, seed=2) + rng.normal(scale=0.02, size=(100, 3)))
    idx = neighbors.neighbor_fn(scene).allocate(jnp.mod(x, scene.box)).idx
    disp = contact.project(x, idx, scene, with_displacements=True)[1]
    R, _ = neighbors.pair_displacements(x, idx, scene.box)
    direct = 0.5 * np.einsum("nmi,nmj->nij", R, contact.DRAG * np.asarray(disp) / float(scene.dt))
    direct = 0.5 * (direct + np.swapaxes(direct, 1, 2))
    s = ob.contact_stresslet(x, idx, disp, scene)
    # the projection's pushes are antisymmetric per pair, so even per sphere the two agree (round-off)
    np.testing.assert_allclose(s, direct, rtol=0, atol=1e-12 * np.abs(direct).max())
    assert float(np.trace(np.sum(direct, 0))) < 0           # repulsive contacts: compressive


def test_slab_sums_leave_out_the_pairs_across_the_walls():
    """stresslet_sums over slab_box(box) against the direct sum with the minimum image in x and y
    only and the cutoff min(Lx, Ly)/2 (random spheres in a slab 1 <= z <= Lz - 1, Lz = 8)."""
    rng = np.random.default_rng(5)
    box = np.array([18.0, 18.0, 8.0])
    pos = np.column_stack([rng.uniform(0, 18, (80, 2)), rng.uniform(1, 7, 80)])
    e = np.array([0.0, 0.0, 1.0])
    ref = direct_stresslets(pos, box, e, 9.0, periodic=(True, True, False))
    got = ob.stresslet_sums(jnp.asarray(pos), ob.slab_box(jnp.asarray(box)), e)
    scale = np.abs(ref[1].sum(0)).max()
    for mine, theirs in zip(got, ref):    # O(N^2) sums of O(1) terms: round-off ~1e-13 of the largest
        np.testing.assert_allclose(mine, theirs.sum(0), rtol=0, atol=1e-11 * scale)
    # the check can fail: at one cutoff (4 = Lz/2), wrapping z adds the pairs across the walls, and
    # they change the sums by far more than the tolerance above
    across = (direct_stresslets(pos, box, e, 4.0)[1] - direct_stresslets(pos, box, e, 4.0, (True, True, False))[1])
    assert np.abs(across.sum(0)).max() > 1e-4 * scale


def test_wall_contact_stress_by_hand():
    """Two spheres pushed into the walls (0.1 below z = 1, 0.2 above z = Lz - 1): forces
    DRAG w / dt at levers +1 and -1, so Sigma^W_zz = -(DRAG / dt)(0.1 + 0.2) / V; 0 without walls."""
    from dipjax import Scene, contact, neighbors
    scene = Scene.create(3, (12.0, 12.0, 6.0), dep=False, icep=False, walls=True)
    x = jnp.asarray([[2.0, 2.0, 0.9], [8.0, 8.0, 6.0 - 0.8], [5.0, 2.0, 3.0]])
    idx = neighbors.neighbor_fn(scene).allocate(x).idx
    projected, disp, _ = contact.project(x, idx, scene, with_displacements=True)
    np.testing.assert_allclose(np.asarray(projected)[:2, 2], [1.0, 5.0], atol=1e-12)
    sigma = np.asarray(ob.wall_contact_stress(x, projected, disp, scene))
    expected = -contact.DRAG / float(scene.dt) * (0.1 + 0.2) / (12.0 * 12.0 * 6.0)
    np.testing.assert_allclose(sigma[2, 2], expected, rtol=1e-10)
    assert np.count_nonzero(sigma) == 1 and -np.trace(sigma) / 3 > 0    # the walls push in: positive
    periodic = Scene.create(3, (12.0, 12.0, 12.0), dep=False, icep=False)
    assert np.all(np.asarray(ob.wall_contact_stress(x, x, jnp.zeros_like(disp), periodic)) == 0)


def test_isolated_stresslet_and_flag():
    e = np.array([1.0, 2.0, 2.0]) / 3.0
    s0 = ob.isolated_stresslet(e * 5)                 # direction only
    np.testing.assert_allclose(s0, 9 * np.pi * (np.outer(e, e) - np.eye(3) / 3), rtol=1e-14)
    assert abs(np.trace(s0)) < 1e-13
    n, V = 50, 1000.0
    zeros = np.zeros((n, 3, 3))
    phi = n * 4 / 3 * np.pi / V
    with_iso = ob.particle_stress(zeros, V, field=e, include_isolated=True)
    np.testing.assert_allclose(with_iso, 27 / 4 * phi * (np.outer(e, e) - np.eye(3) / 3), rtol=1e-13)
    np.testing.assert_allclose(ob.particle_stress(zeros, V), 0.0)   # the paper's Sigma^p leaves it out
    assert abs(ob.particle_pressure(with_iso)) < 1e-15
    total, parts, shares = ob.pressure_shares(icep=np.diag([0, 0, -3.0]), p=np.diag([0.01, 0, 0]))
    np.testing.assert_allclose(total, 1 - 0.01 / 3)
    np.testing.assert_allclose(shares["p"], (0.01 / 3) / (1 + 0.01 / 3))
    with pytest.raises(ValueError):
        ob.particle_stress(zeros, V, include_isolated=True)


# ----------------------------------------------------------------------------------------------
# microstructure
# ----------------------------------------------------------------------------------------------
def test_bin_volumes_tile_the_grid():
    """Half-annulus volumes (with the sgn(s) s^2 rule across s = 0) sum to the cylinder's volume."""
    for geometry, bins, total in (("cylindrical", (9, 8), np.pi * 4.0**2 * 8.0),
                                  ("radial", (7,), 4 / 3 * np.pi * 4.0**3),
                                  ("angular", (7, 5), 4 / 3 * np.pi * 4.0**3)):
        vol, _ = _bin_volumes_and_valid(geometry, _edges(geometry, 4.0, bins), 2.0)
        np.testing.assert_allclose(vol.sum(), total, rtol=1e-13)
        assert np.all(vol > 0)


def test_pair_distribution_single_pair_by_hand():
    L = 12.0
    box = np.full(3, L)
    pos = np.array([[1.0, 1.0, 1.0], [4.5, 1.0, 2.5]])  # R = (3.5, 0, 1.5)
    d = ob.pair_distribution(pos, box, r_max=5.0, bins=(10, 10))
    g = np.asarray(d.g)
    # a -> b at (s, z) = (3.5, 1.5): bin s in [3, 4), z in [1, 2); b -> a at (-3.5, -1.5)
    i, k = 8, 6
    vol = np.pi / 2 * (4**2 - 3**2) * 1.0
    expected = 1.0 / (2 / L**3 * vol)            # one ordered pair over N (N-1) / V times the volume
    np.testing.assert_allclose(g[i, k], expected, rtol=1e-13)
    np.testing.assert_allclose(g[9 - i, 9 - k], expected, rtol=1e-13)
    assert np.nansum(g > 0) == 2
    # the excluded volume: bins entirely inside |R| < 2 are masked, those reaching past it are kept
    assert not d.valid[4, 4] and not d.valid[5, 5] and d.valid[4, 2] and d.valid[7, 5]
    assert np.all(np.isnan(g[~np.asarray(d.valid)]))


def test_ideal_gas_gives_g_one():
    rng = np.random.default_rng(8)
    L, n, frames = 12.0, 300, 8
    box = np.full(3, L)
    x = rng.uniform(0, L, (frames, n, 3))
    d = ob.pair_distribution(x, box, r_max=6.0, bins=(12, 12))
    vol, _ = _bin_volumes_and_valid("cylindrical", _edges("cylindrical", 6.0, (12, 12)), 2.0)
    expected = frames * n * (n - 1) / L**3 * vol          # ordered pairs per bin
    zscore = (np.asarray(d.g) - 1.0) * np.sqrt(expected)  # counts ~ Poisson(expected): sigma_g = 1/sqrt(E)
    half = zscore[6:][np.asarray(d.valid)[6:]]            # (s, z) and (-s, -z) hold the same pairs
    assert abs(half.mean()) < 4 / np.sqrt(half.size)
    assert 0.7 < half.std() < 1.3
    r = ob.radial_distribution(x, box, r_max=6.0, bins=12)
    shell = frames * n * (n - 1) / L**3 * 4 / 3 * np.pi * np.diff(np.linspace(0, 6, 13) ** 3)
    zr = (np.asarray(r.g) - 1) * np.sqrt(shell / 2)       # both orders of each pair: sigma = sqrt(2/E)
    zr = zr[np.asarray(r.valid)]
    assert np.all(np.abs(zr) < 4.5)
    a = ob.angular_distribution(x, box, r_max=6.0, bins=(6, 6))
    assert abs(np.nanmean(a.g) - 1) < 0.02                # ~ 1e5 pairs per bin: 1/sqrt(1e4) = 1%


def test_g_error_bars_of_an_ideal_gas():
    """Independent frames of an ideal gas: the block error of g is the counting error of each bin.

    The pair indicators of independent uniform points are pairwise independent, so the count of
    unordered pairs in a shell of volume fraction p = v / V is binomial: sigma_g = sqrt(2 (1 - p) / E)
    with E the expected ordered pairs over all frames."""
    rng = np.random.default_rng(18)
    L, n, frames = 10.0, 120, 128
    x = rng.uniform(0, L, (frames, n, 3))
    d = ob.radial_distribution(x, np.full(3, L), r_max=5.0, bins=5, errors=True)
    plain = ob.radial_distribution(x, np.full(3, L), r_max=5.0, bins=5)
    assert plain.error is None
    np.testing.assert_allclose(d.g, plain.g, rtol=1e-12)        # same g with and without errors
    shell = n * (n - 1) / L**3 * 4 / 3 * np.pi * np.diff(np.linspace(0, 5, 6) ** 3)
    p = 4 / 3 * np.pi * np.diff(np.linspace(0, 5, 6) ** 3) / L**3
    counting = np.sqrt(2 * (1 - p) / (shell * frames))
    ratio = np.asarray(d.error)[np.asarray(d.valid)] / counting[np.asarray(d.valid)]
    # each error rests on >= 16 blocks: its own relative scatter is <= 1/sqrt(2 * 16) = 18%
    assert np.all((ratio > 0.55) & (ratio < 1.45)) and 0.75 < np.mean(ratio) < 1.25


def test_angular_sums_to_radial():
    """Summing g(r, theta) V(r, theta) over theta gives g(r) V(r) exactly (same pair counts)."""
    rng = np.random.default_rng(9)
    pos, box = rsa(150, 0.2, rng)
    r_max = 0.5 * box.min()
    a = ob.angular_distribution(pos, box, r_max, bins=(10, 9), exclusion=0.0)
    r = ob.radial_distribution(pos, box, r_max, bins=10, exclusion=0.0)
    va, _ = _bin_volumes_and_valid("angular", _edges("angular", r_max, (10, 9)), 0.0)
    vr, _ = _bin_volumes_and_valid("radial", _edges("radial", r_max, (10,)), 0.0)
    np.testing.assert_allclose(np.sum(np.asarray(a.g) * va, 1), np.asarray(r.g) * vr, rtol=1e-12, atol=1e-12)


def test_hard_spheres_fill_no_masked_bin_and_streaming_matches():
    rng = np.random.default_rng(10)
    frames = []
    for _ in range(3):
        pos, box = rsa(150, 0.25, rng)
        frames.append(pos)
    frames = np.stack(frames)
    r_max = 0.5 * box.min()
    d = ob.pair_distribution(frames, box, r_max, bins=(16, 16))
    hist = ob.histogram_accumulator("cylindrical", (16, 16), r_max, chunk=13)
    st = hist.init()
    for f in frames:
        st = hist.update(st, f, box)
    assert int(st.frames) == 3
    # counts of masked bins are zero for non-overlapping spheres: nothing is thrown away by the mask
    assert np.all(np.asarray(st.counts)[~np.asarray(d.valid)] == 0)
    np.testing.assert_allclose(hist.finalize(st).g, d.g, rtol=1e-13)


def test_radial_distribution_matches_freud():
    freud = pytest.importorskip("freud")
    rng = np.random.default_rng(13)
    frames = [rsa(250, 0.25, rng)[0] for _ in range(3)]
    box = np.full(3, (250 * 4 / 3 * np.pi / 0.25) ** (1 / 3))
    r_max, bins = 0.45 * box[0], 40
    ours = ob.radial_distribution(np.stack(frames), box, r_max, bins)
    rdf = freud.density.RDF(bins=bins, r_max=r_max, normalization_mode="finite_size")
    fbox = freud.box.Box.cube(box[0])
    for f in frames:
        rdf.compute(system=(fbox, (f - box / 2).astype(np.float32)), reset=False)
    np.testing.assert_allclose(rdf.bin_edges, ours.edges[0], rtol=1e-6)
    valid = np.asarray(ours.valid)
    # freud works in float32: positions rounded to ~1e-6 a may move a pair across a bin edge
    np.testing.assert_allclose(np.asarray(ours.g)[valid], rdf.rdf[valid], rtol=2e-3)
    assert np.all(rdf.rdf[~valid] == 0)
    assert np.nanmax(np.asarray(ours.g)) > 1.5               # a real hard-sphere contact peak


def test_shannon_entropy():
    g = np.array([1.0, 1.0, 2.0, np.nan])                  # P = (1/4, 1/4, 1/2), NaN bin masked
    np.testing.assert_allclose(ob.shannon_entropy(g), 1.5, rtol=1e-14)
    np.testing.assert_allclose(ob.normalized_entropy_deviation(g), 1 - 1.5 / np.log2(3), rtol=1e-14)
    np.testing.assert_allclose(ob.shannon_entropy(7 * g), 1.5, rtol=1e-14)   # normalisation of g
    uniform = np.full((5, 6), 0.8)
    np.testing.assert_allclose(ob.normalized_entropy_deviation(uniform), 0.0, atol=1e-14)
    spike = np.zeros((5, 6))
    spike[2, 3] = 4.0
    np.testing.assert_allclose(ob.normalized_entropy_deviation(spike), 1.0, atol=1e-14)
    mask = np.ones((5, 6), bool)
    mask[0] = False
    np.testing.assert_allclose(ob.shannon_entropy(uniform, mask), np.log2(24), rtol=1e-14)
    with pytest.raises(ValueError):
        ob.shannon_entropy(uniform, mask[:2])


# ----------------------------------------------------------------------------------------------
# dynamics
# ----------------------------------------------------------------------------------------------
def ar1_along(rng, shape, rho, axis=0):
    """Stationary unit-variance AR(1) x_t = rho x_{t-1} + sqrt(1 - rho^2) xi_t along `axis`."""
    xi = rng.normal(size=shape)
    idx = [slice(None)] * len(shape)
    idx[axis] = slice(1, None)
    xi[tuple(idx)] *= np.sqrt(1 - rho**2)          # the first sample is drawn from the stationary law
    return lfilter([1.0], [1.0, -rho], xi, axis=axis)


def ou_velocities(rng, T, n, rho):
    return ar1_along(rng, (T, n, 3), rho)


@pytest.fixture(scope="module")
def ou():
    rng = np.random.default_rng(14)
    tau_frames = 5.0
    rho = np.exp(-1 / tau_frames)
    return ou_velocities(rng, 3000, 150, rho), rho, tau_frames


def test_vacf_of_ornstein_uhlenbeck_is_exponential(ou):
    u, rho, tau = ou
    dt = 0.1
    t, c = ob.velocity_autocorrelation(u, dt, max_lag=40)
    np.testing.assert_allclose(t[:3], [0, 0.1, 0.2])
    expected = np.exp(-t / (tau * dt))
    # statistical error of C(k) ~ sqrt(tau / (N T)) = sqrt(5 / 4.5e5) = 3e-3; 0.02 is > 5 sigma
    np.testing.assert_allclose(c, np.broadcast_to(expected[:, None], c.shape), atol=0.02)
    fit = -1 / np.polyfit(t[:10], np.log(c[:10, 2]), 1)[0]
    assert abs(fit / (tau * dt) - 1) < 0.05
    # streaming correlator equals the FFT result lag by lag
    corr = ob.correlator_accumulator("vacf", 40, u.shape[1], dt)
    st = jax.lax.scan(lambda s, f: (corr.update(s, f), None), corr.init(), u[:600])[0]
    ts, cs = corr.finalize(st)
    np.testing.assert_allclose(cs, ob.velocity_autocorrelation(u[:600], dt, max_lag=40)[1], rtol=1e-10, atol=1e-12)
    # an OU decay has no undershoot that noise cannot explain: no relaxation time
    assert np.isnan(ob.relaxation_time(t, c[:, 2]))


def test_msd_ballistic_then_diffusive(ou):
    u, rho, tau = ou
    dt = 0.1
    x = np.cumsum(u * dt, axis=0)
    t, m = ob.msd(x, dt, max_lag=200)
    k = np.arange(200)
    # exact MSD of the summed AR(1): dt^2 sigma^2 [k + 2 sum_{j<k} (k - j) rho^j]
    j = np.arange(1, 200)
    exact = dt**2 * (k + 2 * np.sum(np.clip(k[:, None] - j[None], 0, None) * rho**j[None], axis=1))
    np.testing.assert_allclose(m[1:], np.broadcast_to(exact[1:, None], m[1:].shape), rtol=0.08)
    slope = lambda y, a, b: np.log(y[b] / y[a]) / np.log(b / a)   # noqa: E731
    # ballistic at lag << tau (exact slope 1.86 between lags 1 and 2 of a 5-frame correlation)...
    assert slope(exact, 1, 2) > 1.85 and np.all(np.abs(slope(m, 1, 2) - slope(exact, 1, 2)) < 0.02)
    # ...diffusive at lag >= 20 tau (exact slope 1.03); the 2% tolerance is ~4 sigma of the estimate
    assert slope(exact, 100, 199) < 1.05 and np.all(np.abs(slope(m, 100, 199) - slope(exact, 100, 199)) < 0.04)
    # streaming correlator and a direct double loop agree with the FFT result
    corr = ob.correlator_accumulator("msd", 30, u.shape[1], dt)
    st = jax.lax.scan(lambda s, f: (corr.update(s, f), None), corr.init(), x[:300])[0]
    _, ms = corr.finalize(st)
    _, mf = ob.msd(x[:300], dt, max_lag=30)
    np.testing.assert_allclose(ms, mf, rtol=1e-9, atol=1e-12)
    direct = np.array([np.mean((x[5:300] - x[:295]) ** 2, axis=(0, 1))])
    np.testing.assert_allclose(mf[5], direct[0], rtol=1e-9)


def _summed_ou(ou, max_lag):
    """The OU velocities summed into positions at dt = 0.1: (dt, x, exact t_c, t, MSD, <u_i^2>)."""
    u, rho, _ = ou
    dt = 0.1
    x = np.cumsum(u * dt, axis=0)
    t, m = ob.msd(x, dt, max_lag=max_lag)
    return dt, x, dt * (1 + rho) / (1 - rho), t, m, np.mean(u**2, axis=(0, 1))


def test_crossover_time_of_ornstein_uhlenbeck_motion(ou):
    """t_c = 2 D / <u^2> against the exact value of the summed AR(1): the MSD's diffusive slope per
    frame is dt^2 sigma^2 (1 + rho) / (1 - rho), so t_c = dt (1 + rho) / (1 - rho) (2 tau as dt -> 0)."""
    u, rho, tau = ou
    dt, x, exact, t, m, u2 = _summed_ou(ou, 240)
    t_c = np.array([float(ob.crossover_time(t, m[:, d], u2[d])) for d in range(3)])
    # the fit runs over lags 60-120 frames (12-24 tau; the residual curvature, exp(-12), is nothing)
    # of 3000 frames x 150 particles: the slope of a difference of MSDs 60 lags apart has a ~5%
    # statistical error per component (the three components here: 0.95-1.07 of exact), so 20% per
    # component and 10% on their mean are 4 and 3.5 sigma.
    np.testing.assert_allclose(t_c, exact, rtol=0.2)
    assert abs(np.mean(t_c) / exact - 1) < 0.1
    assert abs(exact / (2 * tau * dt) - 1) < 0.01      # ... which is twice the correlation time
    # the streaming correlators give the same, with <u^2> from the VACF's lag-0 value (half the frames:
    # ~7% error, so 30% is 4 sigma)
    msd_acc = ob.correlator_accumulator("msd", 240, u.shape[1], dt)
    vacf_acc = ob.correlator_accumulator("vacf", 240, u.shape[1], dt)
    sm = jax.lax.scan(lambda s, f: (msd_acc.update(s, f), None), msd_acc.init(), x[:1500])[0]
    sv = jax.lax.scan(lambda s, f: (vacf_acc.update(s, f), None), vacf_acc.init(), u[:1500])[0]
    np.testing.assert_allclose(ob.correlator_lag_zero(sv), np.mean(u[:1500] ** 2, axis=(0, 1)), rtol=1e-12)
    ts, ms = msd_acc.finalize(sm)
    np.testing.assert_allclose(float(ob.crossover_time(ts, ms[:, 2], ob.correlator_lag_zero(sv)[2])), exact, rtol=0.3)
    # a lag window that ends before the diffusive regime (fit from 2.5 tau): no answer, not a wrong one
    t_short, m_short = ob.msd(x, dt, max_lag=10)
    assert np.isnan(ob.crossover_time(t_short, m_short[:, 0], u2[0]))
    # lags not reached (NaN) are ignored: the largest reached lag sets the fit window
    m_cut = np.where(np.arange(480)[:, None] < 240, np.pad(m, ((0, 240), (0, 0))), np.nan)
    np.testing.assert_allclose(ob.crossover_time(np.arange(480) * dt, m_cut[:, 0], u2[0]), t_c[0], rtol=1e-12)
    with pytest.raises(ValueError, match="same length"):
        ob.crossover_time(t, m[:5, 0], 1.0)


def test_crossover_time_over_a_fixed_window(ou):
    """A window in time units: the default's own window reproduces the default; windows later in
    the diffusive regime agree with the exact value; too early, beyond the run, or malformed is
    refused (NaN or ValueError), never a wrong number."""
    u, rho, tau = ou
    dt, x, exact, t, m, u2 = _summed_ou(ou, 480)
    t_max = float(t[-1])
    default = float(ob.crossover_time(t, m[:, 0], u2[0]))
    same = float(ob.crossover_time(t, m[:, 0], u2[0], fit_window=(0.25 * t_max, 0.5 * t_max)))
    np.testing.assert_allclose(same, default, rtol=1e-12)
    # windows of 60 lags starting at 12, 24 and 40 tau (tau = 0.5 here): each has the ~5% per-component error of
    # the test above, and the mean of three components ~3%; 15% is 5 sigma
    for lo in (6.0, 12.0, 20.0):
        t_c = np.array([float(ob.crossover_time(t, m[:, d], u2[d], fit_window=(lo, lo + 6.0))) for d in range(3)])
        assert abs(np.mean(t_c) / exact - 1) < 0.15, (lo, t_c / exact)
    # from 0.25 t_c: not diffusive yet (the slope there is ~40% of its diffusive value)
    assert np.isnan(ob.crossover_time(t, m[:, 0], u2[0], fit_window=(0.25 * exact, 2 * exact)))
    # a window past the largest lag holds no reached lag
    assert np.isnan(ob.crossover_time(t, m[:, 0], u2[0], fit_window=(2 * t_max, 3 * t_max)))
    for bad in ((5.0, 5.0), (-1.0, 2.0), (1.0, np.inf), (3.0, 1.0)):
        with pytest.raises(ValueError, match="fit_window"):
            ob.crossover_time(t, m[:, 0], u2[0], fit_window=bad)


def test_crossover_time_blocks_error_covers_the_exact_value():
    """Block errors against the exact t_c of summed AR(1) motion over 12 independent data sets of
    3 components: the normalised deviations (value - exact) / error must scatter like a standard
    normal. Their mean square over 36 values is 1 +- 0.24 (chi^2 with 36 dof, a little wider for
    8-block errors, themselves uncertain by ~25 %); 0.4-2.2 is about 3 sigma each way."""
    rho = np.exp(-1 / 5.0)
    dt = 0.1
    exact = dt * (1 + rho) / (1 - rho)
    z = []
    for seed in range(12):
        u = ou_velocities(np.random.default_rng(100 + seed), 2400, 40, rho)
        res = ob.crossover_time_blocks(np.cumsum(u * dt, axis=0), u, dt, (4.0, 8.0), blocks=8)
        assert res.per_block.shape == (8, 3) and res.fit_window == (4.0, 8.0)
        np.testing.assert_allclose(res.value, np.mean(res.per_block, axis=0), rtol=1e-12)
        z.extend((np.asarray(res.value) - exact) / np.asarray(res.error))
    z = np.asarray(z)
    assert 0.4 < np.mean(z**2) < 2.2, np.mean(z**2)
    assert abs(np.mean(z)) < 3 / np.sqrt(len(z)) + 0.2, np.mean(z)   # no bias beyond the noise
    # a window starting at 1.2 t_c, before 1.5 t_c: not diffusive, in every block (with noise,
    # blocks near the threshold would split; any NaN block makes the component NaN)
    early = ob.crossover_time_blocks(np.cumsum(u * dt, axis=0), u, dt, (1.2 * exact, 3.0), blocks=8)
    assert np.all(np.isnan(early.value)) and np.all(np.isnan(early.error))
    with pytest.raises(ValueError, match="cannot hold lag"):
        ob.crossover_time_blocks(np.cumsum(u * dt, axis=0), u, dt, (20.0, 40.0), blocks=8)
    with pytest.raises(ValueError, match="same shape"):
        ob.crossover_time_blocks(np.cumsum(u * dt, axis=0), u[:, :10], dt, (4.0, 8.0), blocks=2)
    with pytest.raises(ValueError, match="blocks"):
        ob.crossover_time_blocks(np.cumsum(u * dt, axis=0), u, dt, (4.0, 8.0), blocks=0)

def test_relaxation_time_of_noisy_damped_oscillation():
    tau, omega = 2.0, 2.0
    t = np.linspace(0, 10, 1001)
    exact = (np.pi - np.arctan(1 / (omega * tau))) / omega     # d/dt [e^{-t/tau} cos(w t)] = 0
    c0 = np.exp(-t / tau) * np.cos(omega * t)
    # noise-free: the parabola fitted over the trough is off only by the trough's asymmetry (1e-2)
    assert abs(ob.relaxation_time(t, c0, window=1) - exact) < 0.015
    assert abs(ob.relaxation_time(t, c0) - exact) < 0.015
    rng = np.random.default_rng(15)
    for _ in range(5):
        c = c0 + rng.normal(scale=0.02, size=t.size)
        # a parabola fitted to ~45 raw points (+-0.22 around the minimum, where C rises by 10%)
        # locates the vertex to sigma_b / C'' ~ 0.02 / sqrt(45 * 0.22^2 / 3) / 1.9 ~ 0.013 (measured 0.007),
        # plus the 0.01 asymmetry bias: 0.05 is > 5 sigma
        assert abs(ob.relaxation_time(t, c) - exact) < 0.05
    # two troughs of nearly equal depth: the FIRST one is taken, even if noise deepens the second
    two = -0.3 * np.exp(-((t - 2) ** 2) / 0.1) - 0.302 * np.exp(-((t - 5) ** 2) / 0.1)
    for _ in range(3):
        assert abs(ob.relaxation_time(t, two + rng.normal(scale=0.02, size=t.size)) - 2.0) < 0.05


def test_mean_gap():
    d, m = 2.5, 5
    g = np.arange(m) * d
    pos = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    np.testing.assert_allclose(ob.mean_gap(pos, np.full(3, m * d)), d - 2, rtol=1e-13)
    # across the periodic boundary
    two = np.array([[0.5, 1.0, 1.0], [9.0, 1.0, 1.0]])
    np.testing.assert_allclose(ob.nearest_neighbor_distance(two, np.full(3, 10.0)), [1.5, 1.5])


# ----------------------------------------------------------------------------------------------
# statistics
# ----------------------------------------------------------------------------------------------
def ar1(rng, n, rho, count):
    return ar1_along(rng, (count, n), rho, axis=1)


def test_block_average_of_ar1():
    rng = np.random.default_rng(16)
    n, rho, count = 1 << 14, 0.9, 64
    xs = ar1(rng, n, rho, count)
    k = np.arange(1, n)
    var_mean = (n + 2 * np.sum((n - k) * rho**k)) / n**2          # exact, unit-variance AR(1)
    tau = (1 + rho) / (2 * (1 - rho))                              # 9.5 samples
    est = jax.vmap(lambda s: ob.block_analysis(s))(jnp.asarray(xs))
    assert np.all(est.converged)
    # mean of error^2 over 64 series: the bias is ~ tau/b <= 1/8 low; the scatter ~ sqrt(2/M/64) ~ 2%
    ratio = np.mean(np.asarray(est.error) ** 2) / var_mean
    assert 0.82 < ratio < 1.05
    assert np.all(np.abs(np.asarray(est.tau) / tau - 1) < 0.35)
    # the spread of the 64 means agrees with the errors (chi^2 with 63 dof: +-35% at ~3 sigma)
    assert 0.65 < np.var(est.mean, ddof=1) / var_mean < 1.35
    # the naive error of uncorrelated samples would be sqrt(19) ~ 4.4 times too small
    mean, err = ob.block_average(xs[0])
    assert err > 3 * np.std(xs[0]) / np.sqrt(n)
    np.testing.assert_allclose(mean, xs[0].mean())


def test_streaming_blocker_matches_batch():
    rng = np.random.default_rng(17)
    xs = ar1(rng, 1500, 0.7, 9).T.reshape(1500, 3, 3)              # a (3, 3) tensor per sample
    blocker = ob.block_accumulator((3, 3))
    st = blocker.init()
    shapes = jax.tree_util.tree_map(jnp.shape, st)
    st = jax.lax.scan(lambda s, x: (blocker.update(s, x), None), st, xs)[0]
    assert jax.tree_util.tree_map(jnp.shape, st) == shapes         # fixed-size state
    a, b = blocker.finalize(st), ob.block_analysis(xs)
    for fa, fb in zip(a, b):
        np.testing.assert_allclose(fa, fb, rtol=1e-9, atol=1e-15)
    constant = ob.block_analysis(np.ones(100))
    assert constant.error == 0 and constant.converged



@pytest.mark.parametrize("field", [(0.0, 0.0, 1.0), (0.6, 0.0, 0.8)])
def test_slab_tail_makes_the_in_slab_sums_cutoff_independent(field):
    """The in-slab sums to r_c plus slab_tail_sums beyond it against an independent sum over the
    explicit lateral images of every sphere (itself included) to |R| = 60 (what lies beyond 60 is
    below 1e-4 of the largest component: the same sum to 120 changes by 6e-5). For 40 spheres in a
    10 x 10 x 6 slab the truncated trace is wrong by 9-20 (its 1/r_c tail); with the tail it is within
    1% of the largest component at r_c = 5 (what remains is the discreteness of the lateral images
    beyond r_c), and it improves with r_c."""
    rng = np.random.default_rng(0)
    box, n, e = np.array([10.0, 10.0, 6.0]), 40, np.asarray(field)
    x = np.column_stack([rng.uniform(0, 10, n), rng.uniform(0, 10, n), rng.uniform(1, 5, n)])
    r_max = 60.0
    m = np.arange(-7, 8)
    images = np.stack(np.meshgrid(m * box[0], m * box[1], indexing="ij"), -1).reshape(-1, 2)
    ref_i, ref_h = np.zeros((3, 3)), np.zeros((3, 3))
    for a in range(n):
        d = x - x[a]
        d[:, :2] -= box[:2] * np.round(d[:, :2] / box[:2])
        R = np.column_stack([(d[:, None, :2] + images[None]).reshape(-1, 2), np.repeat(d[:, 2], len(images))])
        r = np.linalg.norm(R, axis=1)
        i, h = _pair_stresslets_by_formula(R[(r > 1e-9) & (r < r_max)], e)
        ref_i, ref_h = ref_i + i, ref_h + h
    beyond = ob.slab_tail_sums(jnp.asarray(x), box, e, r_max)
    ref_i, ref_h = ref_i + np.asarray(beyond.icep), ref_h + np.asarray(beyond.h)
    scale = max(np.abs(ref_i).max(), np.abs(ref_h).max())
    errors, truncated = [], []
    for r_c in (3.0, 5.0):
        s = ob.stresslet_sums(jnp.asarray(x), ob.slab_box(box), e, r_c)
        t = ob.slab_tail_sums(jnp.asarray(x), box, e, r_c)
        truncated.append(abs(np.trace(np.asarray(s.icep)) - np.trace(ref_i)))
        errors.append(max(np.abs(np.asarray(s.icep + t.icep) - ref_i).max(), np.abs(np.asarray(s.h + t.h) - ref_h).max()))
    assert errors[1] < 0.01 * scale and errors[1] < errors[0]
    assert min(truncated) > 20 * errors[1]          # the truncated trace misses a tail 75-110x larger
    g = jax.grad(lambda y: jnp.trace(ob.slab_tail_sums(y, box, e, 5.0).icep))(jnp.asarray(x))
    assert np.all(np.isfinite(g)) and np.allclose(g[:, :2], 0.0)  # depends on the heights only
