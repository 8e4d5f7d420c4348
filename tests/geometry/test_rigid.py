"""Rigid / similarity alignment: exact recovery, a quaternion (Horn 1987) reference, weights, reflections,
vmap, transform algebra, Rodrigues, the robust fit against gross outliers, and input validation."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from facejax.geometry import rigid

# STRESS=200 pytest ... runs more hypothesis examples
SETTINGS = settings(max_examples=int(os.environ.get("STRESS", 20)), deadline=None)
SIZES = st.sampled_from([3, 8, 50])  # a few fixed sizes keep jit recompiles down


def random_rotation(rng):
    q = rng.standard_normal(4)
    return quat_to_matrix(q / np.linalg.norm(q))


def quat_to_matrix(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def horn(src, dst, w):
    """Naive reference: Horn's closed-form quaternion solution (always a proper rotation)."""
    ms, md = w @ src / w.sum(), w @ dst / w.sum()
    S = (src - ms).T @ (w[:, None] * (dst - md))            # S[a, b] = sum w src_a dst_b
    (xx, xy, xz), (yx, yy, yz), (zx, zy, zz) = S
    N = np.array([[xx + yy + zz, yz - zy, zx - xz, xy - yx],
                  [yz - zy, xx - yy - zz, xy + yx, zx + xz],
                  [zx - xz, xy + yx, -xx + yy - zz, yz + zy],
                  [xy - yx, zx + xz, yz + zy, -xx - yy + zz]])
    R = quat_to_matrix(np.linalg.eigh(N)[1][:, -1])
    scale = np.sum(w * np.sum((dst - md) * ((src - ms) @ R.T), 1)) / np.sum(w * np.sum((src - ms) ** 2, 1))
    return R, md - R @ ms, scale


def cloud(rng, n, spread=50.0):
    return rng.standard_normal((n, 3)) * spread


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), n=SIZES, weighted=st.booleans())
def test_kabsch_recovers_random_transform_float64(seed, n, weighted):
    rng = np.random.default_rng(seed)
    src, R0, t0 = cloud(rng, n), random_rotation(rng), rng.standard_normal(3) * 100
    w = rng.uniform(0.1, 2.0, n) if weighted else None
    with jax.enable_x64(True):
        R, t = rigid.kabsch(src, src @ R0.T + t0, w)
        assert R.dtype == jnp.float64
        np.testing.assert_allclose(R, R0, atol=1e-9)
        np.testing.assert_allclose(t, t0, atol=1e-9 * 100)


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), n=SIZES, log_s=st.floats(-1.5, 1.5))
def test_umeyama_recovers_random_similarity_float64(seed, n, log_s):
    rng = np.random.default_rng(seed)
    src, R0, t0, s0 = cloud(rng, n), random_rotation(rng), rng.standard_normal(3) * 100, np.exp(log_s)
    with jax.enable_x64(True):
        s, R, t = rigid.umeyama(src, s0 * src @ R0.T + t0, rng.uniform(0.1, 2.0, n))
        np.testing.assert_allclose(s, s0, rtol=1e-9)
        np.testing.assert_allclose(R, R0, atol=1e-9)
        np.testing.assert_allclose(t, t0, atol=1e-9 * 100 * max(1.0, s0))


def test_kabsch_float32_recovery():
    rng = np.random.default_rng(0)
    for _ in range(5):
        src, R0, t0 = cloud(rng, 40).astype(np.float32), random_rotation(rng), rng.standard_normal(3) * 100
        R, t = rigid.kabsch(src, (src @ R0.T + t0).astype(np.float32))
        assert R.dtype == jnp.float32
        np.testing.assert_allclose(R, R0, atol=1e-5)
        # t is the difference of ~100 mm centroids: float32 rounding of those gives ~1e-5 relative.
        np.testing.assert_allclose(t, t0, atol=1e-5 * 200)


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), n=SIZES, mirrored=st.booleans())
def test_noisy_fits_match_horn_reference(seed, n, mirrored):
    """Least-squares optimum on noisy, weighted data (and on mirrored targets, where the best proper
    rotation is not the mirror) equals Horn's quaternion method, which is proper by construction."""
    rng = np.random.default_rng(seed)
    src = cloud(rng, n)
    dst = src @ random_rotation(rng).T + rng.standard_normal((n, 3)) * 10 + 5
    if mirrored:
        dst[:, 0] *= -1
    w = rng.uniform(0.1, 2.0, n)
    Rh, th, sh = horn(src, dst, w)
    with jax.enable_x64(True):
        R, t = rigid.kabsch(src, dst, w)
        s, Ru, tu = rigid.umeyama(src, dst, w)
    R, Ru = np.asarray(R), np.asarray(Ru)
    for rot in (R, Ru):
        np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    # A near-degenerate top eigenvalue of Horn's matrix would make the reference itself ill-defined.
    np.testing.assert_allclose(R, Rh, atol=1e-6)
    np.testing.assert_allclose(t, th, atol=1e-6 * 100)
    np.testing.assert_allclose(Ru, Rh, atol=1e-6)
    np.testing.assert_allclose(s, sh, rtol=1e-6)
    np.testing.assert_allclose(tu, np.average(dst, 0, w) - sh * Rh @ np.average(src, 0, w), atol=1e-4)


def test_reflection_gives_proper_rotation_not_mirror():
    rng = np.random.default_rng(1)
    src = cloud(rng, 20)
    mirror = np.diag([1.0, 1.0, -1.0])
    with jax.enable_x64(True):
        R, _ = rigid.kabsch(src, src @ mirror.T)
    R = np.asarray(R)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(R, horn(src, src @ mirror.T, np.ones(20))[0], atol=1e-8)
    assert np.abs(R - mirror).max() > 0.1


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1))
def test_fits_are_equivariant(seed):
    """Moving the target by (R1, t1) composes the fit with (R1, t1), on noisy data."""
    rng = np.random.default_rng(seed)
    src = cloud(rng, 8)
    dst = src @ random_rotation(rng).T + rng.standard_normal((8, 3)) * 5
    R1, t1 = random_rotation(rng), rng.standard_normal(3) * 50
    with jax.enable_x64(True):
        R, t = rigid.kabsch(src, dst)
        Rm, tm = rigid.kabsch(src, dst @ R1.T + t1)
        Rc, tc = rigid.compose(R1, t1, R, t)
    np.testing.assert_allclose(Rm, Rc, atol=1e-9)
    np.testing.assert_allclose(tm, tc, atol=1e-8)


def test_zero_weight_points_are_ignored():
    rng = np.random.default_rng(2)
    src, R0, t0 = cloud(rng, 30), random_rotation(rng), np.array([3.0, -4.0, 5.0])
    dst = src @ R0.T + t0
    w = np.ones(30)
    w[:10] = 0.0
    dst[:10] += rng.standard_normal((10, 3)) * 1000       # garbage that must have no influence
    with jax.enable_x64(True):
        R, t = rigid.kabsch(src, dst, w)
        s, Ru, tu = rigid.umeyama(src, dst, w)
    np.testing.assert_allclose(R, R0, atol=1e-10)
    np.testing.assert_allclose(t, t0, atol=1e-9)
    np.testing.assert_allclose([s], [1.0], atol=1e-10)
    np.testing.assert_allclose(Ru, R0, atol=1e-10)


def test_vmap_and_jit_over_batch():
    rng = np.random.default_rng(3)
    src = cloud(rng, 4 * 12).reshape(4, 12, 3).astype(np.float32)
    Rs = np.stack([random_rotation(rng) for _ in range(4)])
    ts = rng.standard_normal((4, 3)) * 10
    dst = (np.einsum("bij,bnj->bni", Rs, src) + ts[:, None]).astype(np.float32)
    w = rng.uniform(0.5, 1.5, (4, 12)).astype(np.float32)
    R, t = jax.jit(jax.vmap(rigid.kabsch))(src, dst)
    assert R.shape == (4, 3, 3) and t.shape == (4, 3)
    np.testing.assert_allclose(R, Rs, atol=1e-5)
    np.testing.assert_allclose(t, ts, atol=1e-4)             # |t| ~ 10 mm in float32
    s, Rw, tw = jax.vmap(rigid.umeyama)(src, dst, w)
    for b in range(4):
        sb, Rb, tb = rigid.umeyama(src[b], dst[b], w[b])
        np.testing.assert_allclose(Rw[b], Rb, atol=1e-6)
        np.testing.assert_allclose(s[b], sb, rtol=1e-6)


def test_weighted_procrustes_over_padded_problems_matches_horn():
    """The unchecked kernel vmapped over zero-padded point sets (as the ALM uses it) recovers each
    similarity, agrees with Horn's reference, and checks shapes."""
    rng = np.random.default_rng(4)
    src = cloud(rng, 3 * 10).reshape(3, 10, 3)
    Rs, ss = np.stack([random_rotation(rng) for _ in range(3)]), np.array([0.5, 1.0, 2.0])
    ts = rng.standard_normal((3, 3)) * 10
    dst = ss[:, None, None] * np.einsum("bij,bnj->bni", Rs, src) + ts[:, None]
    w = np.ones((3, 10))
    w[0, 6:] = w[1, 8:] = 0.0                                   # padding: zero weight, garbage points
    dst[w == 0] = 1e3
    with jax.enable_x64(True):
        for with_scale in (False, True):
            s, R, t = jax.vmap(lambda a, b, c: rigid.weighted_procrustes(a, b, c, with_scale))(src, dst, w)
            for k in range(3):
                Rh, th, sh = horn(src[k], dst[k], w[k])
                np.testing.assert_allclose(R[k], Rh, atol=1e-10)
                if with_scale:
                    np.testing.assert_allclose([s[k]], [ss[k]], rtol=1e-10)
                    np.testing.assert_allclose(t[k], ts[k], atol=1e-9)
                else:
                    assert float(s[k]) == 1.0
                    np.testing.assert_allclose(t[k], th, atol=1e-9)
    with pytest.raises(ValueError, match="w \\(n,\\)"):
        rigid.weighted_procrustes(src[0], dst[0], w[0, :5], False)
    with pytest.raises(ValueError, match="src \\(n, 3\\)"):
        rigid.weighted_procrustes(src[0, :, :2], dst[0, :, :2], w[0], True)


def test_apply_compose_invert():
    rng = np.random.default_rng(4)
    R1, R2 = random_rotation(rng), random_rotation(rng)
    t1, t2 = rng.standard_normal(3), rng.standard_normal(3)
    x = rng.standard_normal((5, 2, 3))
    with jax.enable_x64(True):
        np.testing.assert_allclose(rigid.apply(R1, t1, x, s=2.0), 2.0 * np.einsum("ij,abj->abi", R1, x) + t1,
                                   atol=1e-12)
        Rc, tc = rigid.compose(R1, t1, R2, t2)
        np.testing.assert_allclose(rigid.apply(Rc, tc, x), rigid.apply(R1, t1, rigid.apply(R2, t2, x)), atol=1e-12)
        Ri, ti = rigid.invert(R1, t1)
        np.testing.assert_allclose(rigid.apply(Ri, ti, rigid.apply(R1, t1, x)), x, atol=1e-12)
        Re, te = rigid.compose(Ri, ti, R1, t1)
        np.testing.assert_allclose(Re, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(te, 0.0, atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 1e-7, 1e-3, 0.5, 2.0, np.pi - 1e-6])
def test_rodrigues_and_rotation_angle_match_scipy(angle):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    with jax.enable_x64(True):
        R = rigid.rotvec_to_matrix(angle * axis)
        np.testing.assert_allclose(R, Rotation.from_rotvec(angle * axis).as_matrix(), atol=1e-13)
        np.testing.assert_allclose(rigid.rotation_angle(R), angle, atol=1e-9)


def test_rodrigues_gradients_finite_difference():
    with jax.enable_x64(True):
        f = jax.jit(rigid.rotvec_to_matrix)
        jac_fwd, jac_rev = jax.jit(jax.jacfwd(f)), jax.jit(jax.jacrev(f))
        h = 1e-6
        for r in (np.zeros(3), np.array([1e-5, -2e-5, 1e-5]), np.array([0.4, -1.1, 0.7])):
            fd = np.stack([(np.asarray(f(r + h * e)) - np.asarray(f(r - h * e))) / (2 * h) for e in np.eye(3)], -1)
            np.testing.assert_allclose(jac_fwd(r), fd, atol=1e-8)
            np.testing.assert_allclose(jac_rev(r), fd, atol=1e-8)
        # at the identity d R / d r_k is the generator [e_k]x
        np.testing.assert_allclose(jac_fwd(np.zeros(3))[:, :, 2], [[0, -1, 0], [1, 0, 0], [0, 0, 0]], atol=1e-12)
        assert np.all(np.isfinite(jax.grad(lambda r: rigid.rotation_angle(rigid.rotvec_to_matrix(r)))(
            jnp.zeros(3))))


def outlier_problem(seed, n=100, frac=0.2):
    rng = np.random.default_rng(seed)
    src, R0, t0 = cloud(rng, n), random_rotation(rng), rng.standard_normal(3) * 30
    dst = src @ R0.T + t0
    bad = rng.permutation(n)[: int(frac * n)]
    dst[bad] += rng.standard_normal((len(bad), 3)) * 100 + np.sign(rng.standard_normal((len(bad), 3))) * 50
    return src.astype(np.float32), dst.astype(np.float32), R0, t0, bad


def errors(R, t, R0, t0):
    return np.degrees(float(rigid.rotation_angle(jnp.asarray(R0.T, jnp.float32) @ R))), np.abs(t - t0).max()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_robust_fit_ignores_20_percent_gross_outliers(seed):
    src, dst, R0, t0, bad = outlier_problem(seed)
    plain = errors(*rigid.kabsch(src, dst), R0, t0)
    assert plain[0] > 1.0 and plain[1] > 1.0            # least squares is dragged away by the outliers
    R, t, info = rigid.robust_rigid(src, dst, loss="huber", scale=1.0)
    huber = errors(R, t, R0, t0)
    # Huber caps each outlier's pull at the scale (1 mm) but does not remove it: a bias of order
    # scale * sqrt(#outliers) / #inliers remains, so the tolerance is 0.2 deg / 0.2 mm, not 1e-5.
    assert huber[0] < 0.2 and huber[1] < 0.2 and bool(info["converged"])
    R, t, info = rigid.robust_rigid(src, dst, loss="geman_mcclure", scale=1.0)
    gm = errors(R, t, R0, t0)
    # Redescending loss: far outliers have ~zero influence, float32 recovery. Angle from a float32
    # matrix is accurate to ~1e-3 deg near zero (sqrt of rounding noise), t to float32 at ~100 mm.
    assert gm[0] < 2e-3 and gm[1] < 1e-4 * 100 and bool(info["converged"])
    inlier = np.ones(len(src), bool)
    inlier[bad] = False
    assert np.all(info["weights"][inlier] > 0.99) and np.all(info["weights"][~inlier] < 1e-3)


def test_robust_fit_equals_least_squares_when_all_residuals_are_inliers():
    # Huber is quadratic below the scale, so with small noise it has the same optimum as Kabsch.
    rng = np.random.default_rng(5)
    src = cloud(rng, 100).astype(np.float32)
    dst = (src @ random_rotation(rng).T + rng.standard_normal((100, 3)) * 0.1 + 7.0).astype(np.float32)
    w = rng.uniform(0.5, 1.5, 100).astype(np.float32)
    Rk, tk = rigid.kabsch(src, dst, w)
    init = (rigid.rotvec_to_matrix(jnp.array([0.1, 0.0, -0.1])) @ Rk, jnp.zeros(3))   # start 8 deg off
    R, t, info = rigid.robust_rigid(src, dst, w, loss="huber", scale=10.0, init=init)
    np.testing.assert_allclose(R, Rk, atol=1e-5)
    np.testing.assert_allclose(t, tk, atol=1e-5 * 100)        # float32 at ~100 mm
    np.testing.assert_allclose(info["weights"], w)           # every point below the scale keeps its weight


def test_robust_fit_under_jit():
    src, dst, R0, t0, _ = outlier_problem(7)
    R, t, _ = jax.jit(lambda a, b: rigid.robust_rigid(a, b, loss="huber"))(src, dst)
    R1, t1, _ = rigid.robust_rigid(src, dst, loss="huber")
    np.testing.assert_allclose(R, R1, atol=1e-6)
    np.testing.assert_allclose(t, t1, atol=1e-4)
    assert errors(R, t, R0, t0)[0] < 0.2


GOOD = np.random.default_rng(9).standard_normal((6, 3))


@pytest.mark.parametrize("src, dst, w, match", [
    (GOOD[:, :2], GOOD[:, :2], None, r"\(n, 3\)"),
    (GOOD, GOOD[:5], None, "same number of points"),
    (GOOD[:2], GOOD[:2], None, "at least 3"),
    (np.where(np.arange(18).reshape(6, 3) == 4, np.nan, GOOD), GOOD, None, "src must be finite"),
    (GOOD, np.where(np.arange(18).reshape(6, 3) == 4, np.inf, GOOD), None, "dst must be finite"),
    (GOOD, GOOD, np.array([1, 1, 1, 1, 1, -1.0]), "non-negative"),
    (GOOD, GOOD, np.zeros(6), "positive weight"),
    (GOOD, GOOD, np.array([1, 1, 0, 0, 0, 0.0]), "positive weight"),
    (GOOD, GOOD, np.ones(5), r"shape \(6,\)"),
    (GOOD, GOOD, np.array([1, 1, np.nan, 1, 1, 1]), "weights must be finite"),
    (np.outer(np.arange(6.0), [1.0, 2.0, 3.0]), GOOD, None, "collinear"),
    (GOOD, np.ones((6, 3)), None, "collinear"),
])
def test_invalid_inputs_raise(src, dst, w, match):
    for fn in (rigid.kabsch, rigid.umeyama, rigid.robust_rigid):
        with pytest.raises(ValueError, match=match):
            fn(src, dst, w)


def test_invalid_robust_options_raise():
    with pytest.raises(ValueError, match="loss"):
        rigid.robust_rigid(GOOD, GOOD, loss="l1")
    with pytest.raises(ValueError, match="scale"):
        rigid.robust_rigid(GOOD, GOOD, scale=0.0)
    with pytest.raises(ValueError, match="max_steps"):
        rigid.robust_rigid(GOOD, GOOD, max_steps=0)
    with pytest.raises(ValueError, match="init"):
        rigid.robust_rigid(GOOD, GOOD, init=(np.eye(3),))
    with pytest.raises(ValueError, match=r"R \(3, 3\)"):
        rigid.robust_rigid(GOOD, GOOD, init=(np.eye(2), np.zeros(3)))
    with pytest.raises(ValueError, match="last axis"):
        rigid.apply(np.eye(3), np.zeros(3), np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        rigid.rotation_angle(np.eye(2))
