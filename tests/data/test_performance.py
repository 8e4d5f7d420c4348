"""Tests for synthfaces.performance: blendweight sequences, head motion and the rigid helpers.

Statistics are computed here with plain numpy (FFT, run lengths); rotations are checked against
scipy's Rotation, an independent implementation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from facejax.data.synthfaces import performance as P
from facejax.data.synthfaces.expressions import EXPRESSIONS, INDEX

BLINK = [INDEX["eyes_closed_left"], INDEX["eyes_closed_right"]]
KEYS = [jax.random.key(s) for s in range(4)]


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, length) of every run of True in a 1-D boolean array."""
    edges = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return list(zip(starts, ends - starts))


# ------------------------------------------------------------------------ performance


@pytest.mark.parametrize("kind", P.KINDS)
@pytest.mark.parametrize("n", [0, 1, 7, 301])
def test_shape_dtype_range(kind, n):
    b = P.performance(jax.random.key(3), n, kind)
    assert b.shape == (n, 24) and b.dtype == jnp.float32
    b = np.asarray(b)
    assert np.all(b >= 0.0) and np.all(b <= 1.0)
    assert np.all(b[:, INDEX["neutral"]] == 0.0)


@pytest.mark.parametrize("kind", P.KINDS)
def test_deterministic_prefix_and_key_dependent(kind):
    a = np.asarray(P.performance(jax.random.key(1), 400, kind))
    np.testing.assert_array_equal(a, np.asarray(P.performance(jax.random.key(1), 400, kind)))
    # A raw PRNGKey works too and is deterministic.
    raw = np.asarray(P.performance(jax.random.PRNGKey(1), 400, kind))
    np.testing.assert_array_equal(raw, np.asarray(P.performance(jax.random.PRNGKey(1), 400, kind)))
    # The first frames of a longer sequence are the shorter sequence.
    np.testing.assert_array_equal(a[:250], np.asarray(P.performance(jax.random.key(1), 250, kind)))
    other = np.asarray(P.performance(jax.random.key(2), 400, kind))
    assert np.abs(a - other).max() > 0.1


@pytest.mark.parametrize("kind", P.KINDS)
def test_smooth_per_frame(kind):
    for key in KEYS:
        b = np.asarray(P.performance(key, 1800, kind))
        step = np.abs(np.diff(b, axis=0))
        if kind == "dialogue":
            assert step[:, BLINK].max() <= P.BLINK_MAX_STEP
            step = np.delete(step, BLINK, axis=1)
        assert step.max() <= P.MAX_STEP, (kind, step.max())


def test_dialogue_jaw_spectrum_in_syllable_band():
    for key in KEYS:
        jaw = np.asarray(P.performance(key, 30 * P.FPS, "dialogue"))[:, INDEX["jaw_open"]]
        power = np.abs(np.fft.rfft(jaw - jaw.mean())) ** 2
        freq = np.fft.rfftfreq(len(jaw), 1.0 / P.FPS)
        band = power[(freq >= 2.0) & (freq <= 8.0)].sum() / power.sum()
        assert band > 0.6, band
        per_hz = np.bincount(freq.astype(int), power)     # 1 Hz bins: [0, 1), [1, 2), ...
        assert 2 <= np.argmax(per_hz) < 8


def test_dialogue_uses_the_mouth_channels():
    b = np.asarray(P.performance(jax.random.key(0), 30 * P.FPS, "dialogue"))
    for name in ("jaw_open", "funnel", "kiss", "compress", "stretch_wide", "upper_lip_raise",
                 "lower_lip_depress", "brows_up", "smile"):
        assert b[:, INDEX[name]].max() > 0.15, name
    # Small smiles only.
    assert b[:, INDEX["smile"]].max() <= 0.35 + 1e-6


def test_dialogue_blinks():
    for key in KEYS:
        b = np.asarray(P.performance(key, 60 * P.FPS, "dialogue"))
        left, right = b[:, BLINK[0]], b[:, BLINK[1]]
        np.testing.assert_array_equal(left, right)
        runs = _runs(left > 1e-6)
        starts = np.array([s for s, _ in runs]) / P.FPS
        gaps = np.diff(starts)
        # Start-to-start: a 2-6 s gap plus the blink itself (about 0.16 s); one frame of rounding.
        assert gaps.min() >= 2.0 and gaps.max() <= 6.0 + 0.2 + 1.0 / P.FPS, gaps
        for s, n in runs[:-1]:                            # the last may be cut by the end of the clip
            assert 3 <= n <= 6, n                        # 150-170 ms at 30 fps
            assert left[s:s + n].max() >= 0.8


def test_workout_reaches_many_expressions_in_30s():
    for key in KEYS:
        b = np.asarray(P.performance(key, 30 * P.FPS, "workout"))
        reached = {EXPRESSIONS[i] for i in range(24) if b[:, i].max() >= 0.95}
        assert len(reached) >= 12, sorted(reached)
        # Every pose is held for at least half a second: long runs of identical frames.
        holds = [n for s, n in _runs(np.all(np.diff(b, axis=0) == 0.0, axis=1)) if n >= 0.45 * P.FPS]
        assert len(holds) >= 15


def test_keyframes_have_holds_and_sparse_keys():
    for key in KEYS:
        b = np.asarray(P.performance(key, 60 * P.FPS, "keyframes"))
        still = np.all(np.diff(b, axis=0) == 0.0, axis=1)
        holds = [(s, n) for s, n in _runs(still) if n >= 5]
        assert len(holds) >= 20
        assert sum(n for _, n in holds) > 0.2 * len(still)
        for s, _ in holds:
            assert np.count_nonzero(b[s]) <= 4


@pytest.mark.parametrize("bad", [dict(n_frames=-1), dict(n_frames=2.5), dict(n_frames=True),
                                 dict(kind="speech"), dict(key=0), dict(key=np.zeros(2, np.float32))])
def test_performance_validation(bad):
    args = dict(key=jax.random.key(0), n_frames=10, kind="dialogue") | bad
    with pytest.raises(ValueError):
        P.performance(args["key"], args["n_frames"], args["kind"])


# ------------------------------------------------------------------------ head motion


@pytest.mark.parametrize("max_rot, max_t", [(15.0, 20.0), (3.0, 1.0), (60.0, 50.0)])
def test_head_motion_bounded_and_smooth(max_rot, max_t):
    for key in KEYS:
        rotvec, trans = P.head_motion(key, 120 * P.FPS, max_rotation_deg=max_rot, max_translation_mm=max_t)
        assert rotvec.shape == (3600, 3) and trans.shape == (3600, 3)
        assert rotvec.dtype == jnp.float32 and trans.dtype == jnp.float32
        rotvec, trans = np.asarray(rotvec, np.float64), np.asarray(trans, np.float64)
        max_rad = np.deg2rad(max_rot)
        assert np.linalg.norm(rotvec, axis=1).max() <= max_rad * (1 + 1e-6)
        assert np.abs(trans).max() <= max_t * (1 + 1e-6)
        # It actually moves: a good part of the range is used.
        assert np.linalg.norm(rotvec, axis=1).max() > 0.2 * max_rad
        assert np.abs(trans).max() > 0.1 * max_t
        # Sinusoids under 0.8 Hz with amplitudes summing to A move at most 2 pi 0.8 A per second.
        vmax = 2 * np.pi * 0.8 / P.FPS
        assert np.linalg.norm(np.diff(rotvec, axis=0), axis=1).max() <= vmax * max_rad
        assert np.abs(np.diff(trans, axis=0)).max() <= vmax * max_t
        # Nearly all energy under 1 Hz (Hann window against leakage).
        sig = np.concatenate([rotvec, trans], 1)
        power = np.abs(np.fft.rfft((sig - sig.mean(0)) * np.hanning(len(sig))[:, None], axis=0)) ** 2
        freq = np.fft.rfftfreq(len(sig), 1.0 / P.FPS)
        assert power[freq > 1.0].sum() < 1e-4 * power.sum()


def test_head_motion_deterministic_prefix():
    r1, t1 = P.head_motion(jax.random.key(5), 300)
    r2, t2 = P.head_motion(jax.random.key(5), 100)
    np.testing.assert_array_equal(np.asarray(r1)[:100], np.asarray(r2))
    np.testing.assert_array_equal(np.asarray(t1)[:100], np.asarray(t2))
    r3, _ = P.head_motion(jax.random.key(6), 300)
    assert np.abs(np.asarray(r1) - np.asarray(r3)).max() > 1e-3


@pytest.mark.parametrize("bad", [dict(max_rotation_deg=-1.0), dict(max_rotation_deg=200.0),
                                 dict(max_translation_mm=float("nan")), dict(n_frames=-3)])
def test_head_motion_validation(bad):
    args = dict(n_frames=10) | bad
    n = args.pop("n_frames")
    with pytest.raises(ValueError):
        P.head_motion(jax.random.key(0), n, **args)


# ------------------------------------------------------------------------ rotations


SPECIAL = np.array([[0.0, 0.0, 0.0], [1e-8, 0.0, 0.0], [0.0, 3e-4, -2e-4], [2e-3, 1e-3, 0.0],
                    [0.0, 0.0, np.pi - 1e-4], [1.0, -2.0, 0.5], [-0.3, 0.2, 0.1]])


def _check_rotations(rotvecs):
    r = np.asarray(P.rotation_matrix(jnp.asarray(rotvecs, jnp.float32)), np.float64)
    ref = Rotation.from_rotvec(np.asarray(rotvecs, np.float64)).as_matrix()
    # Entries are O(1): float32 rounding of the inputs and the trigonometry gives ~1e-7 errors.
    np.testing.assert_allclose(r, ref, atol=2e-6)
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=2e-6)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=3e-6)


def test_rotation_matrix_special_values():
    _check_rotations(SPECIAL)
    assert P.rotation_matrix(SPECIAL.reshape(7, 1, 3)).shape == (7, 1, 3, 3)
    np.testing.assert_array_equal(np.asarray(P.rotation_matrix(np.zeros(3))), np.eye(3))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0, allow_nan=False), min_size=3, max_size=3))
def test_rotation_matrix_matches_scipy(v):
    _check_rotations(np.array([v]))


def test_rotation_matrix_gradients():
    with jax.enable_x64(True):
        for v in (np.array([0.3, -0.7, 0.2]), np.array([1e-5, 2e-5, -1e-5])):
            check_grads(lambda w: P.rotation_matrix(w), (jnp.asarray(v, jnp.float64),), order=1,
                        modes=["fwd", "rev"])
        # At zero, dR/dw_i is the generator skew(e_i): exact, and finite despite the square root.
        jac = np.asarray(jax.jacfwd(P.rotation_matrix)(jnp.zeros(3, jnp.float64)))   # (3, 3, 3)
        generators = [np.array([[0, 0, 0], [0, 0, -1], [0, 1, 0]]), np.array([[0, 0, 1], [0, 0, 0], [-1, 0, 0]]),
                      np.array([[0, -1, 0], [1, 0, 0], [0, 0, 0]])]
        for i in range(3):
            np.testing.assert_allclose(jac[..., i], generators[i], atol=1e-12)


def test_apply_rigid_matches_naive():
    rng = np.random.default_rng(0)
    verts = rng.normal(size=(5, 40, 3)) * 50.0
    rotvec, trans = rng.normal(size=(5, 3)), rng.normal(size=(5, 3)) * 10.0
    out = np.asarray(jax.jit(P.apply_rigid)(verts.astype(np.float32), rotvec.astype(np.float32),
                                            trans.astype(np.float32)))
    ref = np.stack([verts[i] @ Rotation.from_rotvec(rotvec[i]).as_matrix().T + trans[i] for i in range(5)])
    # float32 products of ~100 mm coordinates: a few ulps of 100 (~1e-5 mm).
    np.testing.assert_allclose(out, ref, atol=5e-5)
    one = np.asarray(P.apply_rigid(verts[0], rotvec[0], trans[0]))
    np.testing.assert_allclose(one, ref[0], atol=5e-5)
    with pytest.raises(ValueError):
        P.apply_rigid(verts[0, :, :2], rotvec[0], trans[0])
    with pytest.raises(ValueError):
        P.rotation_matrix(np.zeros((4, 2)))
