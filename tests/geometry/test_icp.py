"""ICP: correspondences and their masks, rigid convergence, and the non-rigid step."""

import jax
import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from facejax.data import synthfaces as sf
from facejax.geometry import icp, laplacian as lp
from facejax.geometry.mesh import vertex_normals
from facejax.geometry.sparse import WarmSolver

IDENT = sf.sample_identity(jax.random.PRNGKey(5))
TEMPLATE = sf.topology.grid_for(1500)
TGT_TOP = sf.topology.irregular(4000, seed=3)
TGT = np.asarray(sf.face(IDENT, TGT_TOP.uv), np.float64)
SRC = np.asarray(sf.face(IDENT, TEMPLATE.uv), np.float64)
FX, FY = sf.layout.uv_to_face(TEMPLATE.uv)
FACE = (np.abs(FX) < 70) & (FY > -90) & (FY < 80)
TARGET = icp.make_target(TGT, TGT_TOP.faces)


def test_matches_on_the_same_surface_are_exact():
    m = icp.match(SRC[FACE], TARGET, normals=np.asarray(vertex_normals(SRC, TEMPLATE.faces))[FACE])
    assert np.median(m.distance) < 0.05          # same surface, different sampling: chord error only
    assert (m.weights[m.distance < 1] > 0.5).mean() > 0.95


def test_invalid_target_regions_and_boundaries_reject_matches():
    fx, fy = sf.layout.uv_to_face(TGT_TOP.uv)
    valid = ~((np.abs(fx) < 20) & (np.abs(fy - sf.layout.MOUTH_Y) < 10))
    target = icp.make_target(TGT, TGT_TOP.faces, valid=valid)
    m = icp.match(SRC, target)
    mouth = (np.abs(FX) < 15) & (np.abs(FY - sf.layout.MOUTH_Y) < 6)
    assert (m.weights[mouth] == 0).all()
    border = (np.abs(FX) > 139) | (FY < -149) | (FY > 94)        # the template's own rim lands on the scan's border
    assert (m.weights[border] == 0).mean() > 0.9
    m2 = icp.match(SRC, TARGET, valid=~mouth)
    assert (m2.weights[mouth] == 0).all()


def test_weights_follow_distance_and_normal_compatibility():
    n = np.asarray(vertex_normals(SRC, TEMPLATE.faces))[FACE]
    p = SRC[FACE] + 3.0 * n                                        # 3 mm off the surface
    m = icp.match(p, TARGET, normals=n, d_max=10.0)
    ok = m.weights > 0
    expected = np.exp(-m.distance[ok] ** 2 / (2 * 5.0 ** 2)) * np.sum(n[ok] * m.normals[ok], axis=1)
    assert np.allclose(m.weights[ok], expected, atol=1e-9)
    flipped = icp.match(p, TARGET, normals=-n, d_max=10.0)
    assert (flipped.weights == 0).all()                            # opposite normals never match
    far = icp.match(p, TARGET, normals=n, d_max=2.0)
    assert (far.weights == 0).all()


@settings(max_examples=6, deadline=None)
@given(st.floats(-15.0, 15.0), st.integers(0, 1000))
def test_rigid_icp_converges_from_rotations_up_to_15_degrees(angle, seed):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3); axis /= np.linalg.norm(axis)
    R0 = Rotation.from_rotvec(np.deg2rad(angle) * axis).as_matrix()
    t0 = rng.uniform(-5, 5, 3)
    moved = (SRC[FACE] - SRC[FACE].mean(0)) @ R0.T + SRC[FACE].mean(0) + t0
    R, t, hist = icp.rigid_icp(moved, TARGET, iterations=60, point_to_plane=True, d_max=40.0)
    err = np.linalg.norm(moved @ R.T + t - SRC[FACE], axis=1)
    # The target is a 4k-vertex piecewise-linear sampling of the surface; its chord error biases the
    # optimum by about 0.1 mm, which bounds how close the recovered alignment can get.
    assert err.mean() < 0.2 and err.max() < 0.3, hist[-1]


def test_point_to_point_icp_converges_more_slowly():
    R0 = Rotation.from_rotvec(np.deg2rad(12.0) * np.array([0.0, 1.0, 0.0])).as_matrix()
    moved = (SRC[FACE] - SRC[FACE].mean(0)) @ R0.T + SRC[FACE].mean(0) + np.array([2.0, -3.0, 1.0])
    start = np.linalg.norm(moved - SRC[FACE], axis=1).mean()
    R, t, hist = icp.rigid_icp(moved, TARGET, iterations=60, point_to_plane=False, d_max=40.0)
    err = np.linalg.norm(moved @ R.T + t - SRC[FACE], axis=1).mean()
    assert err < 0.05 * start and err < 1.0
    d = [h["mean_distance"] for h in hist]
    assert all(b <= a + 1e-9 for a, b in zip(d, d[1:]))          # ICP never increases its energy here


def test_nonrigid_step_moves_the_template_onto_the_scan():
    smile = np.asarray(sf.face(IDENT, TGT_TOP.uv, sf.one_hot("smile")), np.float64)
    target = icp.make_target(smile, TGT_TOP.faces)
    L = lp.row_normalized_laplacian(SRC, TEMPLATE.faces)
    X = SRC.copy()
    gt = np.asarray(sf.face(IDENT, TEMPLATE.uv, sf.one_hot("smile")), np.float64)
    before = np.linalg.norm(X - gt, axis=1)[FACE].mean()
    for plane in (False, True, True):
        m = icp.match(X, target, normals=np.asarray(vertex_normals(X, TEMPLATE.faces)), d_max=10.0, tau_n=0.5)
        X = icp.nonrigid_step(X, m, L, X, w_icp=1.0, w_laplacian=1.0, point_to_plane=plane)
    after_scan = icp.match(X, target).distance[FACE].mean()
    assert after_scan < 0.3 * icp.match(SRC, target).distance[FACE].mean()
    assert np.isfinite(X).all() and before > 0.5


def test_bad_inputs_raise():
    with pytest.raises(ValueError):
        icp.match(np.full((3, 3), np.nan), TARGET)
    with pytest.raises(ValueError, match="no valid vertex"):
        icp.make_target(TGT, TGT_TOP.faces, valid=np.zeros(len(TGT), bool))
    m = icp.match(SRC, TARGET)
    L = lp.row_normalized_laplacian(SRC, TEMPLATE.faces)
    with pytest.raises(ValueError, match="landmark indices"):
        icp.nonrigid_step(SRC, m, L, SRC, landmarks=[len(SRC)], landmark_targets=np.zeros((1, 3)))
    with pytest.raises(ValueError, match="make_gram"):                  # a bare L^T L is not a Gram
        icp.nonrigid_step(SRC, m, L, SRC, laplacian_gram=(L.T @ L).tocsr())
    with pytest.raises(ValueError, match=f"for {len(SRC)} vertices"):
        icp.nonrigid_step(SRC, m, L, SRC, laplacian_gram=icp.make_gram(L[:10, :10]))
    with pytest.raises(ValueError, match="square"):
        icp.make_gram(L[:10])


def test_projected_point_to_plane_iterates_to_the_exact_point_to_plane_solution():
    """With fixed correspondences and reference, repeating the projected (V x V) step converges to the
    exact (3V x 3V) point-to-plane minimiser: the two share their fixed points."""
    smile = np.asarray(sf.face(IDENT, TGT_TOP.uv, sf.one_hot("smile")), np.float64)
    target = icp.make_target(smile, TGT_TOP.faces)
    L = lp.row_normalized_laplacian(SRC, TEMPLATE.faces)
    m = icp.match(SRC, target, normals=np.asarray(vertex_normals(SRC, TEMPLATE.faces)), d_max=10.0, tau_n=0.5)
    # a stiff regulariser: tangential sliding then converges fast (each projected step contracts the
    # tangential gap by about c / (c + regulariser), so with w_laplacian ~ 1 it takes hundreds of steps)
    kw = dict(w_icp=1.0, w_laplacian=100.0, landmarks=np.arange(0, len(SRC), 10),
              landmark_targets=SRC[::10] + 0.5)
    exact = icp.nonrigid_step(SRC, m, L, SRC, point_to_plane=True, **kw)
    X, solver = SRC.copy(), WarmSolver(rtol=1e-10, max_iterations=50)
    gaps = []
    for _ in range(60):
        X = icp.nonrigid_step(X, m, L, SRC, point_to_plane="projected", solver=solver, **kw)
        gaps.append(np.abs(X - exact).max())
    assert gaps[0] > 0.1                                   # one projected step is not the exact step ...
    assert gaps[-1] < 1e-6                                 # ... but the iteration reaches it
    with pytest.raises(ValueError, match="point_to_plane"):
        icp.nonrigid_step(SRC, m, L, SRC, point_to_plane="plane")


def test_reweight_gives_the_weights_of_a_fresh_search():
    """Reweighting an unrestricted search under other normals / mask / d_max / tau_n equals a new
    search of the same points with those settings (the registration reuses end-of-stage searches)."""
    smile = np.asarray(sf.face(IDENT, TGT_TOP.uv, sf.one_hot("smile")), np.float64)
    target = icp.make_target(smile, TGT_TOP.faces)
    normals = np.asarray(vertex_normals(SRC, TEMPLATE.faces))
    valid = np.arange(len(SRC)) % 3 > 0
    free = icp.match(SRC, target, valid=valid, d_max=np.inf, tau_n=-1.0)
    for d_max, tau_n in ((10.0, 0.5), (2.0, 0.8), (np.inf, 0.0)):
        fresh = icp.match(SRC, target, normals=normals, valid=valid, d_max=d_max, tau_n=tau_n)
        again = icp.reweight(free, normals=normals, valid=valid, d_max=d_max, tau_n=tau_n)
        assert (fresh.weights > 0).sum() > 0
        np.testing.assert_allclose(again.weights, fresh.weights, atol=1e-12)
        np.testing.assert_allclose(again.points, fresh.points)


def test_gram_plus_diagonal_matches_the_sparse_sum():
    L = lp.row_normalized_laplacian(SRC, TEMPLATE.faces)
    gram = icp.make_gram(L)
    G = (L.T @ L).tocsr()
    assert (gram.matrix != G).nnz == 0
    np.testing.assert_array_equal(gram.matrix.indices[gram.diagonal], np.arange(len(SRC)))     # one per row
    np.testing.assert_array_equal(np.repeat(np.arange(len(SRC)), np.diff(gram.matrix.indptr))[gram.diagonal],
                                  np.arange(len(SRC)))
    d = np.random.default_rng(0).uniform(0.0, 2.0, G.shape[0])
    ref = (3.5 * G + sp.diags(d)).toarray()
    np.testing.assert_allclose(icp._gram_plus_diagonal(gram, 3.5, d).toarray(), ref, rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(icp._gram_plus_diagonal(gram, 3.5, 2 * d).toarray(),
                               (3.5 * G + sp.diags(2 * d)).toarray(), rtol=1e-13, atol=1e-12)   # the Gram is reused
    # an empty Laplacian column leaves L^T L's (0, 0) unstored: the general sum
    H = icp.make_gram(sp.csr_matrix(np.array([[0.0, 1.0], [0.0, 1.0]])))
    assert H.diagonal is None
    np.testing.assert_allclose(icp._gram_plus_diagonal(H, 2.0, np.array([1.0, 1.0])).toarray(),
                               [[1.0, 0.0], [0.0, 5.0]])


def test_gram_state_is_explicit():
    """No module-level cache: steps alternating between two Laplacians of different sparsity patterns
    (each with its Gram built once) give bit for bit what a fresh step builds for itself."""
    assert not [k for k, v in vars(icp).items() if not k.startswith("__") and isinstance(v, (dict, list, set))]
    L = lp.row_normalized_laplacian(SRC, TEMPLATE.faces)
    V = len(SRC)
    extra = sp.csr_matrix(([0.2, 0.2], ([0, V - 1], [V - 1, 0])), shape=(V, V))   # couples two far vertices
    L2 = (L + extra).tocsr()
    grams = [icp.make_gram(L), icp.make_gram(L2)]
    assert grams[0].matrix.nnz != grams[1].matrix.nnz
    m = icp.match(SRC + 0.3, TARGET, normals=np.asarray(vertex_normals(SRC, TEMPLATE.faces)))
    kw = dict(w_laplacian=2.0, landmarks=np.arange(0, V, 25), landmark_targets=SRC[::25])
    for lap, gram in [(L, grams[0]), (L2, grams[1])] * 2:
        for plane in (False, "projected"):
            fresh = icp.nonrigid_step(SRC, m, lap, SRC, point_to_plane=plane, **kw)
            held = icp.nonrigid_step(SRC, m, lap, SRC, point_to_plane=plane, laplacian_gram=gram, **kw)
            np.testing.assert_array_equal(held, fresh)
    a = icp.nonrigid_step(SRC, m, L, SRC, laplacian_gram=grams[0], **kw)
    b = icp.nonrigid_step(SRC, m, L2, SRC, laplacian_gram=grams[1], **kw)
    assert np.abs(a - b).max() > 1e-6                   # the two patterns really are different problems


def test_a_target_confidence_weights_each_match_where_it_lands():
    """With a per-vertex confidence, a match's weight is the plain weight times the confidence
    interpolated over the matched triangle: for a confidence linear in position that is the linear
    function at the matched point itself. A fresh search and a reweighted unrestricted one agree, and
    a point cloud takes its nearest point's confidence."""
    lo, hi = TGT[:, 0].min(), TGT[:, 0].max()
    conf_at = lambda p: (p[:, 0] - lo) / (hi - lo)
    target = icp.make_target(TGT, TGT_TOP.faces, confidence=conf_at(TGT))
    normals = np.asarray(vertex_normals(SRC, TEMPLATE.faces))[FACE]
    p = SRC[FACE] + 1.0 * normals
    plain = icp.match(p, TARGET, normals=normals, d_max=10.0)
    weighted = icp.match(p, target, normals=normals, d_max=10.0)
    assert (plain.weights > 0).mean() > 0.9
    np.testing.assert_allclose(weighted.weights, plain.weights * conf_at(plain.points), atol=1e-9)
    np.testing.assert_allclose(weighted.confidence, conf_at(plain.points), atol=1e-9)
    free = icp.match(p, target, d_max=np.inf, tau_n=-1.0)
    np.testing.assert_allclose(icp.reweight(free, normals=normals, d_max=10.0).weights, weighted.weights, atol=1e-12)
    assert icp.match(p, TARGET).confidence is None                  # no confidence given, none reported

    tgt_n = np.asarray(vertex_normals(TGT, TGT_TOP.faces))
    cloud = icp.make_target(TGT, None, normals=tgt_n, confidence=conf_at(TGT))
    cm = icp.match(p, cloud, normals=normals, d_max=10.0)
    nearest = cloud.cloud.query(p)[1]
    np.testing.assert_allclose(cm.confidence, conf_at(TGT)[nearest])
    with pytest.raises(ValueError, match="confidence"):
        icp.make_target(TGT, TGT_TOP.faces, confidence=np.full(len(TGT), 1.5))
    with pytest.raises(ValueError, match="confidence"):
        icp.make_target(TGT, TGT_TOP.faces, confidence=np.ones(3))
