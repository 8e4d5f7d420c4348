"""Tests for facejax.retarget.evaluation against hand-computed values (thesis Sec. 4.2.4)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from facejax.retarget import evaluation as ev


# ------------------------------------------------------------------------------------------- splits

def test_leave_out_split():
    train, val = ev.leave_out_split()
    assert len(train) == 16 and len(val) == 4 and train.dtype.kind == "i" and val.dtype.kind == "i"
    np.testing.assert_array_equal(np.sort(np.r_[train, val]), np.arange(20))
    assert train[0] == 0 and 0 not in val
    assert np.all(np.diff(train) > 0) and np.all(np.diff(val) > 0)
    again = ev.leave_out_split(20, 4, 0)
    np.testing.assert_array_equal(again[0], train)
    np.testing.assert_array_equal(again[1], val)
    # different seeds give different held-out sets, and every expression gets held out sometimes
    vals = [tuple(ev.leave_out_split(20, 4, s)[1]) for s in range(60)]
    assert len(set(vals)) > 50
    assert set(np.concatenate(vals)) == set(range(1, 20))
    # smallest case: one expression kept, the rest held out
    train, val = ev.leave_out_split(5, 3, 7)
    assert 0 in train and len(train) == 2 and len(val) == 3


@pytest.mark.parametrize("kwargs", [dict(n_shapes=2), dict(n_out=0), dict(n_out=19), dict(n_shapes=20.0),
                                    dict(seed=-1), dict(n_out=True)])
def test_leave_out_split_bad_inputs(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        ev.leave_out_split(**kwargs)


# ------------------------------------------------------------------------------------------- errors

def test_per_vertex_error():
    A = np.zeros((2, 3, 3))
    B = np.array([[[3.0, 4.0, 0.0], [0.0, 0.0, 0.0], [1.0, 2.0, 2.0]],
                  [[0.0, 0.0, -5.0], [2.0, 3.0, 6.0], [1.0, 1.0, 1.0]]])
    want = np.array([[5.0, 0.0, 3.0], [5.0, 7.0, np.sqrt(3.0)]])
    np.testing.assert_allclose(np.asarray(ev.per_vertex_error(A, B)), want, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(ev.per_vertex_error(B[1], A[1])), want[1], rtol=1e-6)
    jitted = jax.jit(ev.per_vertex_error)(jnp.asarray(A, jnp.float32), jnp.asarray(B, jnp.float32))
    np.testing.assert_allclose(np.asarray(jitted), want, rtol=1e-6)
    with pytest.raises(ValueError, match="same shape"):
        ev.per_vertex_error(A, B[:, :2])
    with pytest.raises(ValueError, match="same shape"):
        ev.per_vertex_error(A[..., :2], B[..., :2])
    bad = B.copy()
    bad[0, 1, 2] = np.nan
    with pytest.raises(ValueError, match="finite"):
        ev.per_vertex_error(A, bad)


def test_error_summary():
    # 2 frames x 4 vertices; region labels 0, 0, 2, 1 (label 3 unused)
    err = np.array([[1.0, 3.0, 0.0, 10.0],
                    [2.0, 2.0, 4.0, 6.0]])
    s = ev.error_summary(err)
    assert set(s) == {"mean", "p95", "max"}
    assert s["mean"] == pytest.approx(28.0 / 8)
    assert s["max"] == 10.0
    # sorted values 0 1 2 2 3 4 6 10: rank 0.95 * 7 = 6.65 -> 6 + 0.65 * (10 - 6)
    assert s["p95"] == pytest.approx(8.6)
    regions = np.array([0, 0, 2, 1])
    s = ev.error_summary(err, regions, ["skin", "brows", "eyes", "inner_mouth"])
    assert s["regions"] == pytest.approx({"skin": 2.0, "brows": 8.0, "eyes": 2.0})
    assert list(s["regions"]) == ["skin", "brows", "eyes"]
    assert ev.error_summary(err[0], regions)["regions"] == pytest.approx({"0": 2.0, "1": 10.0, "2": 0.0})
    with pytest.raises(ValueError, match="regions"):
        ev.error_summary(err, regions[:3])
    with pytest.raises(ValueError, match="regions"):
        ev.error_summary(err, regions.astype(float))
    with pytest.raises(ValueError, match=">= 0"):
        ev.error_summary(err, np.array([0, -1, 0, 0]))
    with pytest.raises(ValueError, match="no name"):
        ev.error_summary(err, regions, ["skin", "brows"])
    with pytest.raises(ValueError, match="needs regions"):
        ev.error_summary(err, None, ["skin"])
    with pytest.raises(ValueError, match="finite"):
        ev.error_summary(np.array([1.0, np.nan]))
    with pytest.raises(ValueError, match=">= 0"):
        ev.error_summary(np.array([1.0, -0.5]))
    with pytest.raises(ValueError, match="non-empty"):
        ev.error_summary(np.zeros((2, 0)))


# magma's end colours from matplotlib's published colour table (_cm_listed.py), sRGB
MAGMA_0 = np.array([0.001462, 0.000466, 0.013866])
MAGMA_1 = np.array([0.987053, 0.991438, 0.749504])


def _decode(c):
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def test_error_heatmap_colors():
    err = np.array([0.0, 2.0, 4.0, 9.0])
    srgb = ev.error_heatmap_colors(err, 2.0, srgb=True)
    assert srgb.shape == (4, 3)
    np.testing.assert_allclose(srgb[0], MAGMA_0, atol=1e-6)
    for k in (1, 2, 3):                          # at and above vmax: clipped to the top colour
        np.testing.assert_allclose(srgb[k], MAGMA_1, atol=1e-6)
    lin = ev.error_heatmap_colors(err, 2.0)      # default: decoded to linear RGB
    np.testing.assert_allclose(lin[0], _decode(MAGMA_0), atol=1e-7)
    np.testing.assert_allclose(lin[3], _decode(MAGMA_1), atol=1e-6)
    # monotone brightness along the ramp, all values in [0, 1]
    ramp = ev.error_heatmap_colors(np.linspace(0, 1, 50), 1.0)
    assert ramp.min() >= 0 and ramp.max() <= 1
    assert np.all(np.diff(ramp.sum(1)) > 0)
    # viridis: a different map with its own end colours (_cm_listed.py)
    v = ev.error_heatmap_colors(np.array([0.0, 1.0]), 1.0, "viridis", srgb=True)
    np.testing.assert_allclose(v, [[0.267004, 0.004874, 0.329415], [0.993248, 0.906157, 0.143936]], atol=1e-6)
    with pytest.raises(ValueError, match="vmax_mm"):
        ev.error_heatmap_colors(err, 0.0)
    with pytest.raises(ValueError, match="vmax_mm"):
        ev.error_heatmap_colors(err, float("nan"))
    with pytest.raises(ValueError, match="cmap"):
        ev.error_heatmap_colors(err, 1.0, "not_a_map")
    with pytest.raises(ValueError, match=r"\(V,\)"):
        ev.error_heatmap_colors(err[None], 1.0)
    with pytest.raises(ValueError, match="finite"):
        ev.error_heatmap_colors(np.array([np.inf]), 1.0)


# ---------------------------------------------------------------------------------- shape selection

def test_select_shapes_by_deformation():
    # 5 shapes of 2 vertices; shape i moves vertex 0 by d_i along x: energies 4, 1, 9, 0.25
    S = np.zeros((5, 2, 3))
    S[:, 1] = 7.0                                # an offset shared by all shapes changes nothing
    S[1:, 0, 0] = [2.0, 1.0, 3.0, 0.5]
    np.testing.assert_array_equal(ev.select_shapes_by_deformation(S, 3), [0, 1, 3])
    np.testing.assert_array_equal(ev.select_shapes_by_deformation(S, 1), [0])
    np.testing.assert_array_equal(ev.select_shapes_by_deformation(S, 5), [0, 1, 2, 3, 4])
    # with a target (3 vertices): target energies 0, 16, 0, 100 -> totals 4, 17, 9, 100.25
    T = np.zeros((5, 3, 3))
    T[2, 2, 1] = 4.0
    T[4, 0, 2] = -10.0
    np.testing.assert_array_equal(ev.select_shapes_by_deformation(S, 3, T), [0, 2, 4])
    np.testing.assert_array_equal(ev.select_shapes_by_deformation(S, 4, T), [0, 2, 3, 4])
    # ties go to the lower index
    tie = np.zeros((4, 1, 3))
    tie[1:, 0, 0] = [1.0, -1.0, 1.0]
    np.testing.assert_array_equal(ev.select_shapes_by_deformation(tie, 3), [0, 1, 2])
    with pytest.raises(ValueError, match="budget"):
        ev.select_shapes_by_deformation(S, 0)
    with pytest.raises(ValueError, match="budget"):
        ev.select_shapes_by_deformation(S, 6)
    with pytest.raises(ValueError, match="T must have shape"):
        ev.select_shapes_by_deformation(S, 3, T[:4])
    with pytest.raises(ValueError, match="S must have shape"):
        ev.select_shapes_by_deformation(S[..., :2], 3)
    bad = S.copy()
    bad[2, 1, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        ev.select_shapes_by_deformation(bad, 3)
