"""Tests for facejax.retarget.patch_fit: patch blendshape models, the fit of Eq. 4.10 and the transfer."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from facejax.data import synthfaces as sf
from facejax.geometry import mesh, rigid
from facejax.retarget import patch_fit as pf
from facejax.retarget import patches as pt

N_TRAIN = 16                       # neutral + 15 expressions in the rig; the other 8 are held out
HELD_OUT = list(range(N_TRAIN, 24))


@pytest.fixture(scope="module")
def data():
    top = sf.topology.grid_for("5k")
    ids = sf.sample_identities(jax.random.PRNGKey(0), 2)
    shapes = np.asarray(sf.faces_for(ids, top.uv, jnp.eye(24)), np.float64)     # (2, 24, V, 3)
    lay = pt.build_patch_layout(shapes[0, 0], top.faces, 60, 2)
    src = pf.build_patch_blendshape_model(shapes[0, :N_TRAIN], lay)
    tgt = pf.build_patch_blendshape_model(shapes[1, :N_TRAIN], lay)
    return dict(S=shapes[0], T=shapes[1], faces=top.faces, lay=lay, src=src, tgt=tgt)


@pytest.fixture(scope="module")
def exact_system(data):
    return pf.prepare_fit(data["src"], lam_reg=0.0)


@pytest.fixture(scope="module")
def default_system(data):
    return pf.prepare_fit(data["src"])


def _rigid_motion(seed):
    rng = np.random.default_rng(seed)
    Q = np.asarray(rigid.rotvec_to_matrix(jnp.asarray(rng.normal(0, 0.15, 3), jnp.float32)), np.float64)
    return Q, rng.normal(0, 10.0, 3)


def test_model_arrays(data):
    src, S, lay = data["src"], data["S"], data["lay"]
    idx, mask = np.asarray(lay.index), np.asarray(lay.mask)
    base, deltas = np.asarray(src.base), np.asarray(src.deltas)
    assert src.n_shapes == N_TRAIN and deltas.shape == (lay.n_patches, N_TRAIN - 1) + idx.shape[1:] + (3,)
    for p in range(0, lay.n_patches, 7):
        r = idx[p][mask[p]]
        np.testing.assert_allclose(base[p][mask[p]], S[0, r], atol=1e-4)
        for i in (0, 4, 14):
            np.testing.assert_allclose(deltas[p, i][mask[p]], S[i + 1, r] - S[0, r], atol=1e-4)
    assert not base[~mask].any() and not deltas.transpose(0, 2, 1, 3)[~mask].any()
    onehot = np.zeros((lay.n_patches, N_TRAIN - 1))
    onehot[:, 6] = 1.0
    np.testing.assert_allclose(pt.blend(lay, pf.evaluate_patches(src, onehot)), S[7], atol=1e-4)


def test_blend_target_gives_the_target_shapes(data):
    """One-hot coefficients give the target's training shapes (both stitches reproduce a shape every
    patch agrees on); a batch is the frames one by one; bad stitch and rank are refused."""
    tgt, T, lay = data["tgt"], data["T"], data["lay"]
    alpha = np.zeros((3, lay.n_patches, N_TRAIN - 1), np.float32)
    for b, k in enumerate((2, 5, 11)):
        alpha[b, :, k - 1] = 1.0
    batch = np.asarray(pf.blend_target(tgt, alpha, "ring"))
    np.testing.assert_allclose(batch, T[[2, 5, 11]], atol=1e-4)
    np.testing.assert_allclose(np.asarray(pf.blend_target(tgt, alpha[1], "uniform")), T[5], atol=1e-4)
    # vmapped or not, the same float32 sums (coordinates ~100 mm, ulp ~1e-5 mm) up to their order
    np.testing.assert_allclose(np.asarray(pf.blend_target(tgt, alpha[2], "ring")), batch[2], atol=1e-4)
    with pytest.raises(ValueError, match="stitch"):
        pf.blend_target(tgt, alpha[0], "max")
    with pytest.raises(ValueError, match="alpha_t"):
        pf.blend_target(tgt, alpha[0, 0], "ring")


def test_training_shapes_recovered_exactly_without_regulariser(data, exact_system):
    """lam_reg = 0: a training shape is fitted exactly by one-hot coefficients (E = 0), even under a
    rigid motion, and transfers to the target's corresponding shape (Eq. 4.10 at lam_reg = 0)."""
    src, tgt, S, T = data["src"], data["tgt"], data["S"], data["T"]
    ks = [1, 2, 5, 10, 12]
    Q, t = _rigid_motion(0)
    frames = np.stack([S[k] for k in ks] + [S[k] @ Q.T + t for k in ks])
    out, fit = pf.patch_retarget(src, tgt, frames, system=exact_system)
    alpha = np.asarray(fit.alpha)
    for j, k in enumerate(ks + ks):
        expect = np.zeros(alpha.shape[1:])
        expect[:, k - 1] = 1.0
        # float32 moments: coefficients of patches that a shape barely moves are the least determined
        np.testing.assert_allclose(alpha[j], expect, atol=2e-3)
        np.testing.assert_allclose(np.asarray(out[j]), T[k], atol=0.02)
        assert float(fit.fit_rms_mm[j]) < 5e-3
    np.testing.assert_allclose(np.asarray(fit.R[:5]), np.broadcast_to(np.eye(3), (5, 3, 3)), atol=1e-4)
    np.testing.assert_allclose(np.asarray(fit.R[5:]), np.broadcast_to(Q, (5, 3, 3)), atol=1e-4)
    np.testing.assert_allclose(np.asarray(fit.t[5:]), np.broadcast_to(t, (5, 3)), atol=2e-3)
    # the batched fit is the per-frame fit
    one = pf.fit_patch_blendshapes(src, frames[6], system=exact_system)
    np.testing.assert_allclose(np.asarray(one.alpha), alpha[6], atol=1e-4)


def test_training_shapes_with_thesis_weights(data, default_system):
    """With lam_reg = 35, lam_o = 100 the shape that moves a patch dominates its coefficients and the
    transfer stays close to the target shape (the ridge shrinks coefficients a little)."""
    src, tgt, S, T = data["src"], data["tgt"], data["S"], data["T"]
    ks = [sf.INDEX[n] for n in ("jaw_open", "stretch_wide", "cheek_puff", "brows_up")]
    out, fit = pf.patch_retarget(src, tgt, np.stack([S[k] for k in ks]), system=default_system)
    D = np.asarray(src.deltas)
    for j, k in enumerate(ks):
        a = np.asarray(fit.alpha[j])
        energy = (D[:, k - 1] ** 2).sum((1, 2))
        moving = energy >= 0.25 * energy.max()
        assert a[moving, k - 1].min() > 0.8 and a[moving, k - 1].max() < 1.0 + 1e-3
        assert np.abs(np.delete(a[moving], k - 1, axis=1)).max() < 0.25
        err = np.linalg.norm(np.asarray(out[j]) - T[k], axis=1)
        disp = np.linalg.norm(T[k] - T[0], axis=1)
        assert np.sqrt(np.mean(err ** 2)) < 0.1 * np.sqrt(np.mean(disp ** 2))


def test_fit_is_a_stationary_point_of_eq_4_10(data):
    """The fit's (alpha, R, t) zero the gradient of a naive float64 implementation of Eq. 4.10 (loops
    over patches, neighbours from the mesh edges), with per-shape preferences gamma != 1."""
    src, S, lay, faces = data["src"], data["S"], data["lay"], data["faces"]
    gamma = np.random.default_rng(1).uniform(0.5, 1.0, N_TRAIN - 1)
    system = pf.prepare_fit(src, gamma)
    Q0, t0 = _rigid_motion(2)
    X = S[sf.INDEX["jaw_left"]] @ Q0.T + t0
    fit = pf.fit_patch_blendshapes(src, X, system=system)

    # (patch, vertex) pairs as flat lists, and N(p) from the mesh edges joining different cores
    idx, mask = np.asarray(lay.index), np.asarray(lay.mask)
    pp, kk = np.nonzero(mask)
    vv = idx[pp, kk]
    core = np.asarray(lay.core)
    e = mesh.edges(faces)
    nbr = {(a, b) for u, v in zip(core[e[:, 0]], core[e[:, 1]]) if u != v for a, b in ((u, v), (v, u))}
    pa, pb = np.array(sorted(nbr)).T            # ordered pairs: each neighbour pair both ways (Eq. 4.9)

    with jax.enable_x64(True):
        S64, X64, g64 = jnp.asarray(S[:N_TRAIN]), jnp.asarray(X), jnp.asarray(gamma)
        R_fit, t_fit = jnp.asarray(fit.R, jnp.float64), jnp.asarray(fit.t, jnp.float64)

        def energy(alpha, w, tau):
            Q = rigid.rotvec_to_matrix(w) @ R_fit
            t = t_fit + tau
            model = S64[0, vv] + jnp.einsum("ni,inc->nc", alpha[pp] * g64, S64[1:, vv] - S64[0, vv])
            e_fit = jnp.sum((X64[vv] - (model @ Q.T + t)) ** 2)
            e_o = jnp.sum((alpha[pa] - alpha[pb]) ** 2)
            return e_fit + 35.0 * jnp.sum(alpha ** 2) + 100.0 * e_o

        grad = jax.jit(jax.grad(energy, argnums=(0, 1, 2)))
        a = jnp.asarray(fit.alpha, jnp.float64)
        z = jnp.zeros(3)
        np.testing.assert_allclose(float(energy(a, z, z)), float(fit.energy), rtol=1e-4)
        ga, gw, gt = grad(a, z, z)
        # reference scales: the same gradients a small step away from the solution
        ga_ref = grad(a + 0.05, z, z)[0]
        _, gw_ref, gt_ref = grad(a, jnp.full(3, 1e-3), jnp.full(3, 0.1))
        assert float(jnp.linalg.norm(ga)) < 1e-3 * float(jnp.linalg.norm(ga_ref))
        assert float(jnp.linalg.norm(gw)) < 1e-3 * float(jnp.linalg.norm(gw_ref))
        assert float(jnp.linalg.norm(gt)) < 1e-3 * float(jnp.linalg.norm(gt_ref))

    # plain alternation converges to the same minimum, only more slowly
    alt = pf.fit_patch_blendshapes(src, X, system=system, solver="alternate", n_alt=80)
    np.testing.assert_allclose(np.asarray(alt.alpha), np.asarray(fit.alpha), atol=2e-3)
    assert abs(float(alt.energy) - float(fit.energy)) < 1e-3 * float(fit.energy)


def test_fit_is_invariant_to_rigid_motion_of_the_frame(data, default_system):
    src, tgt, S = data["src"], data["tgt"], data["S"]
    Q, t = _rigid_motion(3)
    X = S[sf.INDEX["frown"]]
    (out_a, out_b), fit = pf.patch_retarget(src, tgt, np.stack([X, X @ Q.T + t]), system=default_system)
    np.testing.assert_allclose(np.asarray(fit.alpha[1]), np.asarray(fit.alpha[0]), atol=2e-4)
    np.testing.assert_allclose(np.asarray(fit.R[1]), Q @ np.asarray(fit.R[0]), atol=1e-4)
    np.testing.assert_allclose(np.asarray(fit.t[1]), Q @ np.asarray(fit.t[0]) + t, atol=5e-3)
    np.testing.assert_allclose(np.asarray(out_b), np.asarray(out_a), atol=5e-3)
    np.testing.assert_allclose(float(fit.energy[1]), float(fit.energy[0]), rtol=1e-3)


def test_fit_explains_held_out_expressions(data, default_system):
    """Held-out expressions (not in the rig) are reconstructed much better than by the neutral."""
    src, S, lay = data["src"], data["S"], data["lay"]
    frames = np.stack([S[k] for k in HELD_OUT])
    fit = pf.fit_patch_blendshapes(src, frames, system=default_system)
    recon = jax.vmap(lambda a: pt.blend(lay, pf.evaluate_patches(src, a)))(fit.alpha)
    recon = np.einsum("bvj,bij->bvi", np.asarray(recon), np.asarray(fit.R)) + np.asarray(fit.t)[:, None]
    err = np.sqrt(np.mean(np.sum((recon - frames) ** 2, -1), 1))
    base = np.sqrt(np.mean(np.sum((frames - S[0]) ** 2, -1), 1))
    assert (err < 0.7 * base).all()
    assert np.mean(err / base) < 0.5


def test_strength_controls(data, exact_system):
    src, tgt, S, T, lay = data["src"], data["tgt"], data["S"], data["T"], data["lay"]
    k = sf.INDEX["smile"]
    X = S[k]
    zero, _ = pf.patch_retarget(src, tgt, X, system=exact_system, global_strength=0.0)
    np.testing.assert_allclose(np.asarray(zero), T[0], atol=1e-4)
    big, _ = pf.patch_retarget(src, tgt, X, system=exact_system, global_strength=1.5)
    np.testing.assert_allclose(np.asarray(big), T[0] + 1.5 * (T[k] - T[0]), atol=0.03)
    # a per-patch map: 0 on the subject's left half (+x), 1 elsewhere
    P = lay.n_patches
    core = np.asarray(lay.core)
    left = np.array([S[0, core == p, 0].mean() > 0 for p in range(P)])
    sp_ = np.where(left, 0.0, 1.0)
    part, _ = pf.patch_retarget(src, tgt, X, system=exact_system, patch_strength=sp_)
    idx, mask = np.asarray(lay.index), np.asarray(lay.mask)
    covering = [set() for _ in range(lay.n_verts)]
    for p, v in zip(*np.nonzero(mask)):
        covering[idx[p, v]].add(p)
    only_off = np.array([all(left[p] for p in c) for c in covering])
    only_on = np.array([not any(left[p] for p in c) for c in covering])
    assert only_off.sum() > 100 and only_on.sum() > 100
    np.testing.assert_allclose(np.asarray(part)[only_off], T[0][only_off], atol=1e-4)
    np.testing.assert_allclose(np.asarray(part)[only_on], T[k][only_on], atol=0.02)
    # kappa acts like patch strength; both multiply
    coeff = np.random.default_rng(0).normal(size=(P, N_TRAIN - 1))
    a = pf.transfer_coefficients(coeff, None, 2.0, sp_, np.full(P, 0.5))
    np.testing.assert_allclose(np.asarray(a), coeff * sp_[:, None], rtol=1e-6)


def test_gamma_preferences(data):
    """gamma < 1 shrinks a shape during the fit; alpha * gamma is transferred, which undoes it
    (lam_reg = 0: the target shape is still reproduced); with the ridge, lowering the other shapes'
    gamma moves weight onto the preferred shape."""
    src, tgt, S, T = data["src"], data["tgt"], data["S"], data["T"]
    k = sf.INDEX["jaw_open"]
    gamma = np.ones(N_TRAIN - 1)
    gamma[k - 1] = 0.5
    out, fit = pf.patch_retarget(src, tgt, S[k], gamma=gamma, lam_reg=0.0)
    np.testing.assert_allclose(np.asarray(fit.alpha[:, k - 1]), 2.0, atol=5e-3)
    np.testing.assert_allclose(np.asarray(out), T[k], atol=0.02)

    X = S[sf.INDEX["jaw_left"]]                       # held out: several shapes can explain it
    share = []
    for g_other in (1.0, 0.3):
        g = np.full(N_TRAIN - 1, g_other)
        g[k - 1] = 1.0
        fit = pf.fit_patch_blendshapes(src, X, g)
        a_t = np.asarray(pf.transfer_coefficients(fit.alpha, g))
        share.append(np.abs(a_t[:, k - 1]).sum() / np.abs(a_t).sum())
    assert share[1] > share[0] + 0.05


def test_bad_inputs(data, default_system):
    src, tgt, S, T, lay, faces = data["src"], data["tgt"], data["S"], data["T"], data["lay"], data["faces"]
    X = S[3]
    other = pt.build_patch_layout(S[0], faces, 40, 2)
    with pytest.raises(ValueError, match="layouts differ"):
        pf.patch_retarget(src, pf.build_patch_blendshape_model(T[:N_TRAIN], other), X)
    reseeded = pt.build_patch_layout(S[0], faces, 60, 2, seed=5)
    if reseeded.n_patches == lay.n_patches:
        with pytest.raises(ValueError, match="cores differ"):
            pf.check_compatible(src, pf.build_patch_blendshape_model(T[:N_TRAIN], reseeded))
    with pytest.raises(ValueError, match="shapes"):
        pf.patch_retarget(src, pf.build_patch_blendshape_model(T[:N_TRAIN - 1], lay), X)
    nan = X.copy()
    nan[10, 2] = np.nan
    with pytest.raises(ValueError, match="finite"):
        pf.fit_patch_blendshapes(src, nan, system=default_system)
    with pytest.raises(ValueError, match="finite"):
        pf.patch_retarget(src, tgt, np.stack([X, nan]), system=default_system)
    with pytest.raises(ValueError, match="X_src"):
        pf.fit_patch_blendshapes(src, X[:-1], system=default_system)
    P = lay.n_patches
    with pytest.raises(ValueError, match="patch_strength"):
        pf.patch_retarget(src, tgt, X, system=default_system, patch_strength=np.ones(P + 1))
    with pytest.raises(ValueError, match="patch_strength"):
        pf.patch_retarget(src, tgt, X, system=default_system, patch_strength=-np.ones(P))
    with pytest.raises(ValueError, match="kappa"):
        pf.transfer_coefficients(np.zeros((P, N_TRAIN - 1)), kappa=np.ones(3))
    with pytest.raises(ValueError, match="global_strength"):
        pf.transfer_coefficients(np.zeros((P, N_TRAIN - 1)), global_strength=float("nan"))
    with pytest.raises(ValueError, match="gamma"):
        pf.prepare_fit(src, np.full(N_TRAIN - 1, 1.5))
    with pytest.raises(ValueError, match="gamma"):
        pf.prepare_fit(src, np.ones(N_TRAIN))
    with pytest.raises(ValueError, match="gamma"):
        pf.patch_retarget(src, tgt, X, system=default_system, gamma=np.ones(N_TRAIN - 1))
    with pytest.raises(ValueError, match="positive definite"):
        g = np.ones(N_TRAIN - 1)
        g[3] = 0.0
        pf.prepare_fit(src, g, lam_reg=0.0)
    with pytest.raises(ValueError, match="lam_reg"):
        pf.prepare_fit(src, lam_reg=-1.0)
    with pytest.raises(ValueError, match="n_alt"):
        pf.fit_patch_blendshapes(src, X, system=default_system, n_alt=0)
    with pytest.raises(ValueError, match="solver"):
        pf.fit_patch_blendshapes(src, X, system=default_system, solver="lbfgs")
    with pytest.raises(ValueError, match="stitch"):
        pf.patch_retarget(src, tgt, X, system=default_system, stitch="max")
    with pytest.raises(ValueError, match="shapes"):
        pf.build_patch_blendshape_model(S[:1], lay)
    with pytest.raises(ValueError, match="vertices"):
        pf.build_patch_blendshape_model(S[:4, :-1], lay)
    with pytest.raises(ValueError, match="coeffs"):
        pf.evaluate_patches(src, np.zeros((P, N_TRAIN)))
