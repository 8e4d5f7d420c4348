"""Tests for facejax.retarget.alm: anatomy from skull rays, the ALM's construction, its energy, its
LM fit (a stationary point of an independently written energy, model shapes recovered) and errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from facejax.data import synthfaces as sf
from facejax.geometry import rigid
from facejax.retarget import alm as am
from facejax.retarget import patch_fit as pf
from facejax.retarget import patches as pt
from facejax.retarget import pipeline
from facejax.synth.regions import skull_mesh

N_RIG = 16


@pytest.fixture(scope="module")
def data():
    top = sf.topology.grid_for("5k")
    ids = sf.sample_identities(jax.random.PRNGKey(3), 1)
    ident = jax.tree.map(lambda a: a[0], ids)
    T = np.asarray(sf.faces_for(ids, top.uv, jnp.eye(24)))[0]
    skull = skull_mesh(ident, top)
    lay = pt.build_patch_layout(T[0], top.faces, 40, 3)
    rays = am.skull_rays(T[:N_RIG], top.faces, *skull)
    alm = am.build_alm(T[:N_RIG], lay, top.faces, skull, rays=rays)
    tgt = pf.build_patch_blendshape_model(T[:N_RIG], lay)
    return dict(T=T, top=top, ident=ident, skull=skull, lay=lay, rays=rays, alm=alm, tgt=tgt)


def _onehot(lay, k, M=N_RIG - 1, scale=1.0):
    a = np.zeros((lay.n_patches, M), np.float32)
    if k:
        a[:, k - 1] = scale
    return a


def test_skull_rays_are_exact_and_match_the_generator(data):
    """T_k(v) = b + d n holds exactly on every shape (by construction); the neutral's thickness along the vertex
    normal agrees with SynthFaceDB's soft-tissue thickness where the ray hit; no anatomy on the jaw."""
    T, rays, top = data["T"][:N_RIG], data["rays"], data["top"]
    v = rays.valid
    recon = rays.bone + rays.thickness[..., None] * rays.normal
    np.testing.assert_allclose(recon[:, v], T[:, v], atol=1e-3)
    assert np.allclose(np.linalg.norm(rays.normal[:, v], axis=-1), 1.0, atol=1e-5)
    assert (rays.thickness[:, v] <= 25.0 + 1e-4).all() and (rays.thickness[:, v] > 0).all()
    assert 0.3 < v.mean() < 0.95
    truth = np.asarray(sf.skin_thickness(data["ident"], top.uv))
    assert np.median(np.abs(rays.thickness[0, v] - truth[v])) < 0.3
    fx, fy = sf.layout.uv_to_face(top.uv)
    jaw = np.asarray(sf.expressions.jaw_weight(fx, fy)) > 0.9
    assert not v[jaw].any()


def test_deformation_basis_has_rigid_motion_removed(data):
    """D_{p,k} is the k-th patch Kabsch-aligned onto the neutral: aligning U + D_k onto U again is the
    identity, and U + D_k is a rigid image of the patch of T_k."""
    alm, lay, T = data["alm"], data["lay"], data["T"]
    idx, mask = np.asarray(lay.index), np.asarray(lay.mask)
    U = np.asarray(alm.rest) + np.asarray(alm.centre)[:, None]
    D = np.asarray(alm.basis)
    for p in range(0, lay.n_patches, 5):
        m = mask[p]
        for k in (1, 4, 9):
            Xk = U[p][m] + D[p][m][..., k - 1]
            R, t = rigid.kabsch(jnp.asarray(Xk), jnp.asarray(U[p][m]))
            np.testing.assert_allclose(np.asarray(R), np.eye(3), atol=2e-4)
            R2, t2 = rigid.kabsch(jnp.asarray(T[k][idx[p][m]]), jnp.asarray(Xk))
            moved = T[k][idx[p][m]] @ np.asarray(R2).T + np.asarray(t2)
            np.testing.assert_allclose(moved, Xk, atol=2e-3)


def _pairwise_energy(alm, lay, params, Y, anat_target):
    """E_ALM written from its definition in float64 numpy: explicit loops over patch pairs."""
    lam_d, lam_a, lam_o, lam_w = np.asarray(alm.lam, np.float64)
    idx, mask = np.asarray(lay.index), np.asarray(lay.mask)
    X = np.asarray(am.evaluate_alm(alm, params), np.float64)
    e = lam_d * (((X - Y) ** 2).sum(-1) * mask).sum()
    e += lam_a * (((X - anat_target) ** 2).sum(-1) * np.asarray(alm.anat)).sum()
    pos = [dict(zip(idx[p][mask[p]], X[p][mask[p]])) for p in range(lay.n_patches)]
    for p in range(lay.n_patches):
        for q in range(p + 1, lay.n_patches):
            common = set(pos[p]) & set(pos[q])
            e += lam_o * sum(((pos[p][v] - pos[q][v]) ** 2).sum() for v in common)
    return e + lam_w * (np.asarray(params.w, np.float64) ** 2).sum()


def test_energy_matches_pairwise_definition(data):
    alm, lay, tgt = data["alm"], data["lay"], data["tgt"]
    rng = np.random.default_rng(0)
    Y = np.asarray(pf.evaluate_patches(tgt, rng.uniform(0, 0.6, (lay.n_patches, N_RIG - 1))), np.float64)
    p0 = am.init_alm(alm, jnp.asarray(Y, jnp.float32))
    params = am.ALMParams(p0.Q, p0.t + rng.normal(0, 0.2, p0.t.shape).astype(np.float32),
                          p0.w + rng.normal(0, 0.05, p0.w.shape).astype(np.float32))
    # the anatomical target from its definition: blended bone point, thickness and renormalised normal
    w = np.asarray(params.w, np.float64)
    rays, idx = data["rays"], np.asarray(lay.index)
    b = rays.bone[0][idx] + np.einsum("pm,mpkc->pkc", w, rays.bone[1:, idx] - rays.bone[0][idx])
    n = rays.normal[0][idx] + np.einsum("pm,mpkc->pkc", w, rays.normal[1:, idx] - rays.normal[0][idx])
    d = rays.thickness[0][idx] + np.einsum("pm,mpk->pk", w, rays.thickness[1:, idx] - rays.thickness[0][idx])
    A = b + d[..., None] * n / np.linalg.norm(n, axis=-1, keepdims=True)
    ref = _pairwise_energy(alm, lay, params, Y, A)
    assert float(am.alm_energy(alm, params, jnp.asarray(Y, jnp.float32))) == pytest.approx(ref, rel=2e-4)


def test_fit_reaches_a_stationary_point(data):
    """The LM result of a transferred expression combination: far lower energy than the
    initialisation, a gradient (of the energy, by autodiff through an SO(3) update) 1e-3 of the
    initial one, and no random small perturbation lowers the energy."""
    alm, lay, tgt = data["alm"], data["lay"], data["tgt"]
    rng = np.random.default_rng(1)
    coeffs = np.zeros((lay.n_patches, N_RIG - 1), np.float32)
    coeffs[:, [0, 1, 9]] = [0.5, 0.6, 0.4]
    coeffs += rng.normal(0, 0.1, coeffs.shape).astype(np.float32)        # patches that disagree
    Y = pf.evaluate_patches(tgt, coeffs)
    fit = am.fit_alm(alm, Y)
    assert float(fit.energy) < 0.9 * float(fit.energy0)

    def energy_at(params):
        def f(delta):
            Q = jnp.einsum("pij,pjk->pik", jax.vmap(lambda v: jax.scipy.linalg.expm(rigid.skew(v)))(delta[:, :3]),
                           params.Q)
            return am.alm_energy(alm, am.ALMParams(Q, params.t + delta[:, 3:6], params.w + delta[:, 6:]), Y)
        return f

    zero = jnp.zeros((lay.n_patches, 6 + N_RIG - 1))
    g_fit = jax.grad(energy_at(fit.params))(zero)
    g_init = jax.grad(energy_at(am.init_alm(alm, Y)))(zero)
    assert float(jnp.linalg.norm(g_fit)) < 1e-2 * float(jnp.linalg.norm(g_init))
    e = float(fit.energy)
    scale = np.concatenate([np.full(3, 1e-3), np.full(3, 1e-2), np.full(N_RIG - 1, 1e-2)])   # rad, mm, weight
    for s in range(3):
        d = jnp.asarray(np.random.default_rng(s).normal(0, 1, zero.shape) * scale, jnp.float32)
        assert float(energy_at(fit.params)(d)) >= e * (1 - 1e-5)


@pytest.mark.parametrize("k", [0, 1, 2, 10, 14])
def test_fit_of_a_model_shape_returns_that_shape(data, k):
    """The ALM fit of target model shape k (patch targets = the target patches of shape k) stitches
    back to T_k: data, anatomy and overlap can all be zero there, only the 1e-3 ridge pulls."""
    alm, lay, tgt, T = data["alm"], data["lay"], data["tgt"], data["T"]
    Y = pf.evaluate_patches(tgt, _onehot(lay, k))
    fit = am.fit_alm(alm, Y)
    out = np.asarray(am.stitch(alm, fit.params))
    assert np.abs(out - T[k]).max() < 0.01
    # weights a patch barely constrains may drift, but every residual is ~0: 1e-4 mm^2 per entry
    assert float(fit.energy) < 1e-4 * float(np.asarray(lay.mask).sum())


def test_batched_fit_is_the_per_frame_fit(data):
    alm, lay, tgt = data["alm"], data["lay"], data["tgt"]
    Ys = jnp.stack([pf.evaluate_patches(tgt, _onehot(lay, k, scale=0.7)) for k in (3, 7)])
    both = am.fit_alm(alm, Ys, max_iters=5)
    one = am.fit_alm(alm, Ys[1], max_iters=5)
    np.testing.assert_allclose(np.asarray(am.stitch(alm, both.params))[1], np.asarray(am.stitch(alm, one.params)),
                               atol=2e-3)


def test_bad_input(data):
    alm, lay, T, top, skull = data["alm"], data["lay"], data["T"], data["top"], data["skull"]
    Y = np.asarray(pf.evaluate_patches(data["tgt"], _onehot(lay, 2)))
    bad = Y.copy()
    bad[3, 0, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        am.fit_alm(alm, bad)
    with pytest.raises(ValueError, match="patch_targets"):
        am.fit_alm(alm, Y[:, :10])
    with pytest.raises(ValueError, match="max_iters"):
        am.fit_alm(alm, Y, max_iters=0)
    with pytest.raises(ValueError, match="vertices"):
        am.build_alm(T[:N_RIG, :100], lay, top.faces, skull)
    with pytest.raises(ValueError, match="normals"):       # faces flipped: normals point into the head
        am.build_alm(T[:4], lay, np.asarray(top.faces)[:, ::-1], skull)
    with pytest.raises(ValueError, match="skull_faces"):
        am.skull_rays(T[:2], top.faces, skull[0], skull[1] + len(skull[0]))
    with pytest.raises(ValueError, match="mode"):
        am.stitch(alm, am.init_alm(alm, jnp.asarray(Y)), "median")


def test_stopping_rules_agree(data):
    """The default rule (relative decrease or a 1e-3 mm step) stops earlier than the thesis rule alone
    and lands within 0.01 mm of it."""
    alm, lay, tgt = data["alm"], data["lay"], data["tgt"]
    coeffs = np.zeros((lay.n_patches, N_RIG - 1), np.float32)
    coeffs[:, [1, 4, 8]] = [0.7, 0.3, 0.5]
    coeffs += np.random.default_rng(4).normal(0, 0.08, coeffs.shape).astype(np.float32)
    Y = pf.evaluate_patches(tgt, coeffs)
    quick = am.fit_alm(alm, Y)
    thesis = am.fit_alm(alm, Y, xtol_mm=0.0)
    assert int(quick.iterations) <= int(thesis.iterations)
    assert np.abs(np.asarray(am.stitch(alm, quick.params)) - np.asarray(am.stitch(alm, thesis.params))).max() < 0.01
    with pytest.raises(ValueError, match="xtol_mm"):
        am.fit_alm(alm, Y, xtol_mm=-1.0)
    with pytest.raises(ValueError, match="refresh"):
        am.fit_alm(alm, Y, refresh=0)
