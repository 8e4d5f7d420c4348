"""Tests for facejax.retarget.pipeline, the two-step retarget (patch fit + transfer + ALM + stitch):
the properties of issue 6 (model shapes reproduced, strength 0 gives the neutral, invariance to a
rigid motion of the source frame), the artist controls and bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facejax.data import synthfaces as sf
from facejax.retarget import patch_fit as pf
from facejax.retarget import patches as pt
from facejax.retarget import pipeline
from facejax.synth.regions import skull_mesh

N_RIG = 20


@pytest.fixture(scope="module")
def data():
    top = sf.topology.grid_for("5k")
    ids = sf.sample_identities(jax.random.PRNGKey(5), 2)
    shapes = np.asarray(sf.faces_for(ids, top.uv, jnp.eye(24)))
    skull = skull_mesh(jax.tree.map(lambda a: a[1], ids), top)
    S, T = shapes[0], shapes[1]
    rt = pipeline.prepare(S[:N_RIG], T[:N_RIG], top.faces, skull=skull, n_patches=50, overlap_rings=3)
    exact = pipeline.prepare(S[:N_RIG], T[:N_RIG], top.faces, skull=skull, layout=rt.layout, lam_reg=0.0)
    return dict(S=S, T=T, top=top, skull=skull, rt=rt, exact=exact)


def _rigid(seed):
    rng = np.random.default_rng(seed)
    return Rotation.from_rotvec(rng.normal(0, 0.2, 3)).as_matrix(), rng.uniform(-15, 15, 3)


def test_model_shapes_reproduced_exactly_without_regularisers(data):
    """lam_reg = 0 (exact case; one-hot coefficients also zero the overlap term): source model shape k, under a rigid motion, comes out as the
    target's model shape k after the whole two-step retarget."""
    S, T = data["S"], data["T"]
    Q, t = _rigid(0)
    ks = [1, 2, 7, 12, 19]
    out = np.asarray(pipeline.retarget(data["exact"], np.stack([S[k] @ Q.T + t for k in ks])))
    for j, k in enumerate(ks):
        assert np.abs(out[j] - T[k]).max() < 0.03, k


def test_model_shapes_close_with_thesis_weights(data):
    """With the thesis defaults (lam_reg 35, lam_o 100) the ridge shrinks coefficients a little: a model
    shape comes back within 10% RMS of its displacement from the neutral."""
    S, T = data["S"], data["T"]
    ks = [sf.INDEX[n] for n in ("jaw_open", "smile", "cheek_puff", "brows_up")]
    out = np.asarray(pipeline.retarget(data["rt"], S[ks]))
    for j, k in enumerate(ks):
        err = np.linalg.norm(out[j] - T[k], axis=1)
        disp = np.linalg.norm(T[k] - T[0], axis=1)
        assert np.sqrt(np.mean(err ** 2)) < 0.1 * np.sqrt(np.mean(disp ** 2)), sf.EXPRESSIONS[k]


def test_strength_zero_gives_the_target_neutral(data):
    S, T = data["S"], data["T"]
    out = np.asarray(pipeline.retarget(data["rt"], S[sf.INDEX["kiss"]], global_strength=0.0))
    assert np.abs(out - T[0]).max() < 1e-3


def test_invariant_to_rigid_motion_of_the_source(data):
    S = data["S"]
    b = np.zeros(24, np.float32)
    b[[sf.INDEX["smile"], sf.INDEX["jaw_open"], sf.INDEX["frown"]]] = [0.6, 0.4, 0.5]   # frown: not in the rig
    X = np.asarray(sf.faces_for(jax.tree.map(lambda a: a[None], _ident(data)), data["top"].uv, b[None]))[0, 0]
    Q, t = _rigid(1)
    a, c = np.asarray(pipeline.retarget(data["rt"], np.stack([X, X @ Q.T + t])))
    assert np.abs(a - c).max() < 0.01


def _ident(data):
    return jax.tree.map(lambda a: a[0], sf.sample_identities(jax.random.PRNGKey(5), 2))


def test_strength_controls_behave_predictably(data):
    """Local-only results are linear in the transferred coefficients: strength 1.5 moves every vertex
    1.5x as far from the neutral; a zero painted strength keeps the patches it covers at the neutral
    (exactly where every patch containing the vertex is off); the ALM result follows."""
    S, T, rt = data["S"], data["T"], data["rt"]
    X = S[sf.INDEX["smile"]]
    one = np.asarray(pipeline.retarget(rt, X, use_alm=False))
    big = np.asarray(pipeline.retarget(rt, X, use_alm=False, global_strength=1.5))
    np.testing.assert_allclose(big - T[0], 1.5 * (one - T[0]), atol=2e-3)
    lay = rt.layout
    centre = np.asarray(lay.seeds)
    off = np.asarray(data["top"].uv)[centre, 0] < 0.5                      # one half of the face
    s_p = np.where(off, 0.0, 1.0).astype(np.float32)
    half = np.asarray(pipeline.retarget(rt, X, use_alm=False, patch_strength=s_p))
    idx, mask = np.asarray(lay.index), np.asarray(lay.mask)
    touched = np.zeros(lay.n_verts, bool)
    touched[idx[~off][mask[~off]]] = True                                    # vertices in some "on" patch
    np.testing.assert_allclose(half[~touched], T[0][~touched], atol=1e-3)
    assert np.linalg.norm(half[touched] - T[0][touched], axis=1).max() > 1.0
    with_alm = np.asarray(pipeline.retarget(rt, X, patch_strength=s_p))
    assert np.linalg.norm(with_alm[~touched] - T[0][~touched], axis=1).mean() < 0.05


def test_sequence_is_per_frame_and_batches_agree(data):
    S, rt = data["S"], data["rt"]
    frames = S[[2, 5, 9]]
    seq = np.asarray(pipeline.retarget_sequence(rt, frames, batch_size=2))
    one = np.asarray(pipeline.retarget_frame(rt, frames[2]))
    np.testing.assert_allclose(seq[2], one, atol=2e-3)


def test_bad_input(data):
    S, T, top, rt, skull = data["S"], data["T"], data["top"], data["rt"], data["skull"]
    with pytest.raises(ValueError, match="shapes"):
        pipeline.prepare(S[:20], T[:19], top.faces, skull=skull, layout=rt.layout)
    bad = S[3].copy()
    bad[10, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        pipeline.retarget(rt, bad)
    with pytest.raises(ValueError, match="patch_strength"):
        pipeline.retarget(rt, S[3], patch_strength=np.ones(rt.layout.n_patches + 1))
    with pytest.raises(ValueError, match="X_src"):
        pipeline.retarget(rt, S[3, :100])
    no_skull = pipeline.prepare(S[:5], T[:5], top.faces, layout=rt.layout)
    with pytest.raises(ValueError, match="skull"):
        pipeline.retarget(no_skull, S[3])
    other = pt.build_patch_layout(T[0], top.faces, 50, 3, seed=7)             # another layout, same P?
    mixed = rt._replace(target=pf.build_patch_blendshape_model(T[:N_RIG], other))
    with pytest.raises(ValueError, match="layout|patches|cores"):
        pipeline.retarget(mixed, S[3])
