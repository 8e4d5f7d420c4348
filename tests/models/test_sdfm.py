"""Tests of the Semantic Deep Face Model (facejax.models.sdfm, thesis Sec. 3.2)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

from facejax import train
from facejax.data import synthfaces as sf
from facejax.models import sdfm
from facejax.synth import training_data

V = 300
TINY = sdfm.Config(n_id=4, n_exp=8, lr=1e-3)


@pytest.fixture(scope="module")
def params():
    return sdfm.init(jax.random.PRNGKey(1), TINY, V)


@pytest.fixture(scope="module")
def data():
    top = sf.topology.grid(20, 15)            # 300 vertices
    assert top.uv.shape[0] == V
    ds, _ = training_data.sdfm_dataset(jax.random.PRNGKey(0), top.uv, 4, n_frames=5)
    return ds


def test_param_shapes_and_defaults():
    cfg = sdfm.Config()
    assert (cfg.n_id, cfg.n_exp, cfg.n_blend, cfg.n_layers, cfg.slope, cfg.width, cfg.lr) == (32, 256, 24, 4, 0.01,
                                                                                                288, 5e-4)
    p = sdfm.init(jax.random.PRNGKey(0), sdfm.Config(albedo=False), 50)
    assert p["id"]["inp"]["w"].shape == (150, 32)
    assert p["exp"]["inp"]["w"].shape == (24, 256)
    assert len(p["dec"]["blocks"]["blocks"]) == 4 and p["dec"]["blocks"]["blocks"][0]["fc"]["w"].shape == (288, 288)
    assert p["dec"]["out"]["w"].shape == (288, 150)
    assert float(jnp.abs(p["dec"]["out"]["b"]).max()) == 0.0          # zero biases
    assert sdfm.n_vertices(p, sdfm.Config(albedo=False)) == 50


@pytest.mark.parametrize("albedo", [True, False])
def test_output_shapes_batch_vmap_jit(albedo):
    cfg = sdfm.Config(n_id=4, n_exp=8, albedo=albedo)
    c = cfg.channels
    p = sdfm.init(jax.random.PRNGKey(0), cfg, 20)
    x = jax.random.normal(jax.random.PRNGKey(1), (2, 3, 20, c))
    b = jax.random.uniform(jax.random.PRNGKey(2), (2, 3, 24))
    out = sdfm.apply(p, cfg, x, b, key=jax.random.PRNGKey(3))
    assert out.displacements.shape == (2, 3, 20, c)
    assert out.mu_id.shape == out.logvar_id.shape == out.z_id.shape == (2, 3, 4)
    assert out.mu_exp.shape == out.z_exp.shape == (2, 3, 8)
    jitted = jax.jit(sdfm.apply, static_argnums=1)(p, cfg, x, b)
    vm = jax.vmap(lambda xi, bi: sdfm.apply(p, cfg, xi, bi).displacements)(x[0], b[0])
    np.testing.assert_allclose(jitted.displacements[0], vm, rtol=1e-5, atol=1e-5)
    # Without a key the codes are the means; with one they are not.
    assert np.array_equal(jitted.z_id, jitted.mu_id)
    assert not np.allclose(out.z_id, out.mu_id)
    # One identity code broadcasts against a sequence of expression codes.
    assert sdfm.decode(p, cfg, jnp.zeros(4), jnp.zeros((7, 8))).shape == (7, 20, c)


def test_disentangled_by_design(params):
    k = jax.random.split(jax.random.PRNGKey(5), 4)
    x1, x2 = (jax.random.normal(kk, (3, V, 6)) for kk in k[:2])
    b1, b2 = (jax.random.uniform(kk, (3, 24)) for kk in k[2:])
    o11, o21, o12 = (sdfm.apply(params, TINY, x, b) for x, b in ((x1, b1), (x2, b1), (x1, b2)))
    # The expression code is a function of b alone, the identity code of the neutral alone.
    assert np.array_equal(o11.mu_exp, o21.mu_exp) and np.array_equal(o11.logvar_exp, o21.logvar_exp)
    assert np.array_equal(o11.mu_id, o12.mu_id) and np.array_equal(o11.logvar_id, o12.logvar_id)
    assert not np.allclose(o11.mu_id, o21.mu_id) and not np.allclose(o11.mu_exp, o12.mu_exp)
    # Only the decoder combines them.
    assert not np.allclose(o11.displacements, o21.displacements)
    assert not np.allclose(o11.displacements, o12.displacements)


def test_kl_matches_gaussian_formula():
    rng = np.random.default_rng(0)
    mu, logvar = rng.normal(size=(5, 7)), rng.normal(size=(5, 7))
    ours = np.asarray(sdfm.kl_divergence(jnp.asarray(mu, jnp.float32), jnp.asarray(logvar, jnp.float32)))
    for i in range(5):
        # General KL(N(m, S) || N(0, I)) = 1/2 (tr S + m^T m - k - log det S), with dense S.
        S = np.diag(np.exp(logvar[i]))
        ref = 0.5 * (np.trace(S) + mu[i] @ mu[i] - 7 - np.linalg.slogdet(S)[1])
        np.testing.assert_allclose(ours[i], ref, rtol=1e-5)


def test_loss_terms_and_albedo_mask(params):
    k = jax.random.split(jax.random.PRNGKey(7), 3)
    batch = {"x_id": jax.random.normal(k[0], (4, V, 6)), "b": jax.random.uniform(k[1], (4, 24)),
             "target": jax.random.normal(k[2], (4, V, 6)), "albedo_mask": jnp.array([1.0, 0.0, 1.0, 0.0])}
    cfg = sdfm.Config(n_id=4, n_exp=8, kl_weight=0.01, albedo_weight=0.5)
    total, aux = sdfm.loss(params, cfg, batch, None)
    out = sdfm.apply(params, cfg, batch["x_id"], batch["b"])
    pred, tgt, m = (np.asarray(a, np.float64) for a in (out.displacements, batch["target"], batch["albedo_mask"]))
    l1g = np.abs(pred[..., :3] - tgt[..., :3]).mean()
    l1a = np.mean([m[i] * np.abs(pred[i, :, 3:] - tgt[i, :, 3:]).mean() for i in range(4)])
    kl = lambda mu, lv: np.mean(-0.5 * np.sum(1 + lv - mu ** 2 - np.exp(lv), -1))   # noqa: E731
    kls = kl(np.asarray(out.mu_id), np.asarray(out.logvar_id)) + kl(np.asarray(out.mu_exp), np.asarray(out.logvar_exp))
    np.testing.assert_allclose(float(total), l1g + 0.5 * l1a + 0.01 * kls, rtol=1e-5)
    np.testing.assert_allclose(float(aux["l1_alb"]), l1a, rtol=1e-5)
    # A masked sample's albedo target does not matter; an unmasked one's does.
    t = np.array(batch["target"])
    t[1, :, 3:] += 5.0
    assert float(sdfm.loss(params, cfg, dict(batch, target=t), None)[0]) == pytest.approx(float(total), rel=1e-6)
    t[0, :, 3:] += 5.0
    assert float(sdfm.loss(params, cfg, dict(batch, target=t), None)[0]) > float(total) + 0.1


def test_normaliser_round_trip():
    rng = np.random.default_rng(1)
    neutrals, alb = rng.normal(size=(5, 10, 3)) * 3, rng.uniform(size=(5, 10, 3))
    norm = sdfm.build_reference(neutrals, alb)
    np.testing.assert_allclose(norm.mean_neutral, neutrals.mean(0), rtol=1e-6)
    np.testing.assert_allclose(norm.sigma_geo, np.std(neutrals - neutrals.mean(0)), rtol=1e-6)
    d = sdfm.to_displacements(norm, neutrals, alb)
    assert d.shape == (5, 10, 6)
    v, a = sdfm.from_displacements(norm, d)
    np.testing.assert_allclose(v, neutrals, atol=1e-5)
    np.testing.assert_allclose(a, alb, atol=1e-6)


def _synthetic_shapes(rng, nb=24, n=40):
    neutral = rng.normal(size=(n, 3)) * 50.0            # a large common part, as real shapes have
    return neutral + rng.normal(size=(nb, n, 3)) * np.r_[0.0, np.ones(nb - 1)][:, None, None]


def test_fit_blendweights_recovers_affine_weights():
    rng = np.random.default_rng(2)
    shapes = _synthetic_shapes(rng)
    w = rng.normal(size=24) * 0.5
    w[0] = 1.0 - w[1:].sum()                            # affine, with negative weights
    frame = np.einsum("j,jvc->vc", w, shapes)
    b = sdfm.fit_blendweights(shapes, frame)
    np.testing.assert_allclose(b, w, atol=1e-8)
    assert abs(b.sum() - 1.0) < 1e-12


def test_fit_blendweights_bounded():
    rng = np.random.default_rng(3)
    shapes = _synthetic_shapes(rng)
    w = np.r_[0.0, rng.uniform(-0.5, 0.5, size=11), rng.uniform(0.5, 1.5, size=12)]   # some free, some active
    w[0] = 1.0 - w[1:].sum()
    frame = np.einsum("j,jvc->vc", w, shapes) + rng.normal(size=shapes.shape[1:]) * 0.1
    b = sdfm.fit_blendweights(shapes, frame, bounds=(0.0, 1.0))
    assert b[1:].min() >= -1e-12 and b[1:].max() <= 1 + 1e-12 and abs(b.sum() - 1) < 1e-12
    energy = lambda x: np.sum((np.einsum("j,jvc->vc", x, shapes) - frame) ** 2)   # noqa: E731
    # An independent solver (SLSQP on the full vector with the sum constraint) cannot do better.
    ref = scipy.optimize.minimize(energy, np.full(24, 1 / 24), method="SLSQP",
                                  bounds=[(None, None)] + [(0, 1)] * 23,
                                  constraints=[{"type": "eq", "fun": lambda x: x.sum() - 1}],
                                  options={"maxiter": 500, "ftol": 1e-12})
    assert energy(b) <= ref.fun * (1 + 1e-6)
    # KKT of the delta form: zero gradient on free weights, pointing outwards on the active bounds.
    D = (shapes[1:] - shapes[0]).reshape(23, -1)
    g = D @ (np.einsum("j,jvc->vc", b, shapes) - frame).ravel()
    scale = np.abs(g).max()
    lo, hi, free = b[1:] <= 1e-9, b[1:] >= 1 - 1e-9, (b[1:] > 1e-9) & (b[1:] < 1 - 1e-9)
    assert lo.any() and hi.any() and free.any()
    assert np.all(np.abs(g[free]) < 1e-6 * scale) and np.all(g[lo] > -1e-6 * scale) and np.all(g[hi] < 1e-6 * scale)
    # Inside the box the bounded fit is the unbounded one.
    w_in = rng.uniform(0.05, 0.3, size=24)
    w_in[0] = 1 - w_in[1:].sum()
    np.testing.assert_allclose(sdfm.fit_blendweights(shapes, np.einsum("j,jvc->vc", w_in, shapes), (0, 1)), w_in,
                               atol=1e-7)


def test_dataset_assembly(data, params):
    S, nb = 4, 24
    assert data.identity_inputs.shape == (S, V, 6) and data.target.shape == (S * nb + S * 5, V, 6)
    np.testing.assert_array_equal(data.b[:S * nb], np.tile(np.eye(nb), (S, 1)))      # statics: one-hot
    np.testing.assert_allclose(data.b[S * nb:].sum(1), 1.0, atol=1e-5)              # dynamics: affine fit
    np.testing.assert_array_equal(data.albedo_mask, np.r_[np.ones(S * nb), np.zeros(S * 5)])
    # R is the mean neutral, so the identity inputs' geometry averages to zero.
    np.testing.assert_allclose(data.identity_inputs[..., :3].mean(0), 0.0, atol=1e-5)
    # The identity encoder sees only the neutral: the statics' neutral rows are exactly the inputs, and
    # every sample of a subject gets a bit-identical mu_id.
    np.testing.assert_array_equal(data.target[::nb][:S], data.identity_inputs)
    bt = sdfm.batch(data, np.arange(data.b.shape[0]))
    mu = np.asarray(sdfm.encode_identity(params, TINY, bt["x_id"])[0])
    for s in range(S):
        rows = mu[data.subject == s]
        assert (rows == rows[0]).all()


def test_training_lowers_loss_and_reconstructs(data, params):
    loss_fn = sdfm.make_loss_fn(TINY)
    full = sdfm.batch(data, np.arange(data.b.shape[0]))
    before = float(loss_fn(params, full, None)[0])
    res = train.train(loss_fn, params, sdfm.make_sampler(data, 32),
                      train.TrainConfig(steps=200, lr=TINY.lr, log_every=50), progress=False)
    after = float(loss_fn(res.state.params, full, None)[0])
    assert after < 0.5 * before
    # Static shapes in mm: the model beats both the mean neutral and, per expression, the mean over
    # subjects (which needs the identity-specific part the decoder learns from the identity code).
    n = 4 * 24
    pred, _ = sdfm.synthesize(res.state.params, TINY, data.normaliser,
                              sdfm.encode_identity(res.state.params, TINY, full["x_id"][:n])[0], full["b"][:n])
    truth, _ = sdfm.from_displacements(data.normaliser, jnp.asarray(data.target[:n]))
    err = lambda a, b: float(jnp.linalg.norm(a - b, axis=-1).mean())   # noqa: E731
    t4 = truth.reshape(4, 24, V, 3)
    e_model, e_mean = err(pred, truth), err(data.normaliser.mean_neutral, truth)
    e_expr_mean = err(t4.mean(0, keepdims=True), t4)
    assert e_model < 0.7 * e_mean and e_model < e_expr_mean


def test_applications(params, data):
    norm = data.normaliser
    verts, alb = sdfm.from_displacements(norm, jnp.asarray(data.identity_inputs))
    z = sdfm.identity_code(params, TINY, norm, verts[0], alb[0])
    assert z.shape == (4,)
    seq = sdfm.affine_blendweights(TINY, [sf.INDEX["smile"], 3], np.array([[0.0, 0.0], [0.5, 0.2], [1.0, 0.0]]))
    np.testing.assert_allclose(seq.sum(1), 1.0)
    np.testing.assert_array_equal(seq[0], np.eye(24)[0])
    out_v, out_a = sdfm.retarget_blendweights(params, TINY, norm, verts[1], seq, alb[1])
    assert out_v.shape == out_a.shape == (3, V, 3)
    # The neutral of the retarget equals synthesising the target's own code at e_0.
    z1 = sdfm.identity_code(params, TINY, norm, verts[1], alb[1])
    np.testing.assert_allclose(out_v[0], sdfm.synthesize(params, TINY, norm, z1, np.eye(24)[0])[0], atol=1e-4)
    sweep, _ = sdfm.expression_sweep(params, TINY, norm, z, 5, weights=[0.0, 1.0])
    np.testing.assert_allclose(sweep[1], sdfm.synthesize(params, TINY, norm, z, np.eye(24)[5])[0], atol=1e-4)
    zs = sdfm.sample_identities(jax.random.PRNGKey(0), TINY, 6)
    path = sdfm.interpolate(zs[0], zs[1], jnp.linspace(0, 1, 5))
    np.testing.assert_allclose(path[0], zs[0], atol=1e-6)
    np.testing.assert_allclose(path[-1], zs[1], atol=1e-6)
    np.testing.assert_allclose(path[2], 0.5 * (zs[0] + zs[1]), atol=1e-6)


def test_bad_inputs_raise(params):
    x, b = jnp.zeros((V, 6)), jnp.zeros(24)
    with pytest.raises(ValueError, match="last axis of length 24"):
        sdfm.encode_expression(params, TINY, jnp.zeros(23))
    with pytest.raises(ValueError, match="299 vertices but the model has 300"):
        sdfm.encode_identity(params, TINY, jnp.zeros((299, 6)))
    with pytest.raises(ValueError, match=r"\(\.\.\., 300, 6\)"):
        sdfm.apply(params, TINY, jnp.zeros((V, 3)), b)
    with pytest.raises(ValueError, match="NaN"):
        sdfm.apply(params, TINY, x.at[3, 1].set(jnp.nan), b)
    with pytest.raises(ValueError, match="NaN"):
        sdfm.encode_expression(params, TINY, b.at[0].set(jnp.nan))
    with pytest.raises(ValueError, match="z_id"):
        sdfm.decode(params, TINY, jnp.zeros(5), jnp.zeros(8))
    with pytest.raises(ValueError, match="vertices, expected 40"):
        sdfm.fit_blendweights(np.zeros((24, 40, 3)), np.zeros((39, 3)))
    with pytest.raises(ValueError, match="NaN"):
        sdfm.fit_blendweights(np.zeros((24, 40, 3)), np.full((40, 3), np.nan))
    with pytest.raises(ValueError, match="lo < hi"):
        sdfm.fit_blendweights(np.zeros((24, 40, 3)), np.zeros((40, 3)), bounds=(1, 0))
    with pytest.raises(ValueError, match="n_id must be positive"):
        sdfm.Config(n_id=0)
    with pytest.raises(ValueError, match="indices must be in"):
        sdfm.affine_blendweights(TINY, [24], [1.0])


def test_superposition_interpolation_and_editing(params, data):
    norm = data.normaliser
    verts, alb = sdfm.from_displacements(norm, jnp.asarray(data.identity_inputs))
    z = sdfm.identity_code(params, TINY, norm, verts[0], alb[0])
    # superimpose == synthesize at the hand-built affine vector
    b = np.eye(24)[0] * (1 - 0.7 - 0.4)
    b[5] += 0.7
    b[3] += 0.4
    np.testing.assert_allclose(sdfm.superimpose(params, TINY, norm, z, [5, 3], [0.7, 0.4])[0],
                               sdfm.synthesize(params, TINY, norm, z, b)[0], atol=1e-4)
    # interpolation: end points are the two expressions, the tracked vertex is that vertex's path
    ba, bb = np.eye(24)[2], np.eye(24)[9]
    v, a, traj = sdfm.interpolate_expressions(params, TINY, norm, z, ba, bb, ts=np.linspace(0, 1, 5), track_vertex=17)
    np.testing.assert_allclose(v[0], sdfm.synthesize(params, TINY, norm, z, ba)[0], atol=1e-4)
    np.testing.assert_allclose(v[-1], sdfm.synthesize(params, TINY, norm, z, bb)[0], atol=1e-4)
    np.testing.assert_array_equal(traj, v[:, 17])
    with pytest.raises(ValueError, match="track_vertex"):
        sdfm.interpolate_expressions(params, TINY, norm, z, ba, bb, track_vertex=V)
    # editing: raised-cosine fade around the key-frames, sum b stays 1, nothing outside the fall-off moves
    seq = np.tile(np.eye(24)[0], (40, 1))
    out = sdfm.edit_performance(seq, [10, 30], 2, 0.5, falloff=4)
    np.testing.assert_allclose(out.sum(1), 1.0)
    np.testing.assert_allclose(out[[10, 30], 2], 0.5)
    np.testing.assert_allclose(out[12, 2], 0.5 * (0.5 + 0.5 * np.cos(np.pi * 2 / 4)))
    assert np.all(out[:7, 2] == 0) and np.all(out[14:27, 2] == 0)
    np.testing.assert_array_equal(np.delete(out, [0, 2], axis=1), np.delete(seq, [0, 2], axis=1))
    with pytest.raises(ValueError, match="expr_index"):
        sdfm.edit_performance(seq, [3], 0, 0.5)
    with pytest.raises(ValueError, match="keyframes"):
        sdfm.edit_performance(seq, [40], 2, 0.5)


def test_sample_identities_from_fitted_codes():
    rng = np.random.default_rng(0)
    codes = rng.normal(size=(4000, 4)) * np.array([5.0, 1.0, 0.2, 2.0]) + np.array([3.0, 0.0, -1.0, 0.5])
    z = np.asarray(sdfm.sample_identities(jax.random.PRNGKey(0), TINY, 4000, codes=codes))
    np.testing.assert_allclose(z.mean(0), codes.mean(0), atol=0.3)
    np.testing.assert_allclose(z.std(0), codes.std(0), rtol=0.1)
    assert np.asarray(sdfm.sample_identities(jax.random.PRNGKey(0), TINY, 3)).shape == (3, 4)
    with pytest.raises(ValueError, match="codes"):
        sdfm.sample_identities(jax.random.PRNGKey(0), TINY, 3, codes=np.zeros((5, 3)))


def test_sampler_identity_mixing(data):
    """Synthetic rows: the neutral and the target are the same convex combination of two subjects'
    neutral and static expression j, with b = e_j (recovered by least squares from the neutral alone)."""
    sample = sdfm.make_sampler(data, 16, mix=0.5)
    bt = sample(0, jax.random.PRNGKey(3))
    assert all(v.shape[0] == 16 for v in bt.values())
    S, nb = data.identity_inputs.shape[0], 24
    X = data.identity_inputs.reshape(S, -1)
    for r in range(8, 16):
        j = int(np.argmax(bt["b"][r]))
        np.testing.assert_array_equal(bt["b"][r], np.eye(nb)[j])
        best = None
        for a in range(S):
            for c in range(S):
                if a == c:
                    continue
                d = X[a] - X[c]
                al = float(d @ (bt["x_id"][r].ravel() - X[c]) / (d @ d))
                res = np.abs(al * X[a] + (1 - al) * X[c] - bt["x_id"][r].ravel()).max()
                if best is None or res < best[0]:
                    best = (res, a, c, al)
        res, a, c, al = best
        assert res < 1e-4 and 0 <= al <= 1
        want = al * data.target[a * nb + j] + (1 - al) * data.target[c * nb + j]
        np.testing.assert_allclose(bt["target"][r], want, atol=1e-4)
    assert bt["albedo_mask"][8:].min() == 1.0
    with pytest.raises(ValueError, match="mix"):
        sdfm.make_sampler(data, 16, mix=1.0)
