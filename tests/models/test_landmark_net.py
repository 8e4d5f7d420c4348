"""Tests of the 2-D landmark -> SDFM expression-code network (facejax.models.landmark_net, thesis Sec. 3.2.3)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from facejax import train
from facejax.data import synthfaces as sf
from facejax.models import landmark_net as ln
from facejax.models import sdfm
from facejax.synth import training_data

TOP = sf.topology.grid(8, 6)            # 48 vertices: a very coarse face
V = TOP.uv.shape[0]
SCFG = sdfm.Config(n_id=4, n_exp=8, n_layers=1, albedo=False, lr=3e-3)
LCFG = ln.Config(width=64, n_layers=1, lr=3e-3)


@pytest.fixture(scope="module")
def world():
    """A tiny geometry-only SDFM trained for a few seconds on 3 SynthFaceDB identities."""
    ds, idents = training_data.sdfm_dataset(jax.random.PRNGKey(0), TOP.uv, 3, albedo=False)
    p0 = sdfm.init(jax.random.PRNGKey(1), SCFG, V)
    res = train.train(sdfm.make_loss_fn(SCFG), p0, sdfm.make_sampler(ds, 32),
                      train.TrainConfig(steps=150, lr=SCFG.lr, log_every=50), progress=False)
    neutrals = np.asarray(sdfm.from_displacements(ds.normaliser, jnp.asarray(ds.identity_inputs))[0])
    return {"sp": res.state.params, "norm": ds.normaliser, "idents": idents, "neutrals": neutrals}


@pytest.fixture(scope="module")
def actor(world):
    """A per-actor landmark net (identity 0): training set, a held-out set, trained params."""
    one = jax.tree.map(lambda a: a[:1], world["idents"])
    tr = training_data.landmark_data(jax.random.PRNGKey(2), one, TOP.uv, world["norm"], SCFG, 1200,
                                     n_perf_frames=60)
    te = training_data.landmark_data(jax.random.PRNGKey(3), one, TOP.uv, world["norm"], SCFG, 200)
    params, res = ln.train_landmark_net(jax.random.PRNGKey(4), world["sp"], SCFG, tr, LCFG, steps=1000,
                                        progress=False)
    return {"tr": tr, "te": te, "params": params, "res": res}


def _face_landmarks(rng, n=()):
    """Plausible-ish random landmark sets (..., 68, 2): a spread of points with the eye corners apart."""
    lm = rng.normal(size=n + (68, 2)) * 30.0 + 200.0
    lm[..., 36, :] = [150.0, 180.0]
    lm[..., 45, :] = [250.0, 185.0]
    return lm


# ----------------------------------------------------------------------------------------- normalisation

def test_normalize_hand_computed_example():
    lm = np.zeros((68, 2))
    lm[36] = [1.0, 2.0]
    lm[45] = [5.0, 2.0]          # inter-ocular distance 4
    lm[0] = [0.0, 6.8]
    # centroid = ((1 + 5) / 68, (2 + 2 + 6.8) / 68) = (6/68, 10.8/68) = (0.0882353, 0.1588235)
    out = np.asarray(ln.normalize_landmarks(lm))
    assert out.shape == (136,) and out.dtype == np.float32
    cx, cy = 6.0 / 68.0, 10.8 / 68.0
    np.testing.assert_allclose(out[0:2], [(0 - cx) / 4, (6.8 - cy) / 4], rtol=1e-6)          # point 0: x0, y0
    np.testing.assert_allclose(out[72:74], [(1 - cx) / 4, (2 - cy) / 4], rtol=1e-6)          # point 36
    np.testing.assert_allclose(out[90:92], [(5 - cx) / 4, (2 - cy) / 4], rtol=1e-6)          # point 45
    np.testing.assert_allclose(out[2:4], [-cx / 4, -cy / 4], rtol=1e-6)                      # a point at 0
    # Interleaved flattening: the x's and y's sum to 0 separately (centred) and the eye corners are 1 apart.
    np.testing.assert_allclose([out[0::2].sum(), out[1::2].sum()], 0.0, atol=1e-6)
    assert np.hypot(*(out[90:92] - out[72:74])) == pytest.approx(1.0, rel=1e-6)


def test_normalize_invariances_and_batching():
    rng = np.random.default_rng(0)
    lm = _face_landmarks(rng, (5,))
    base = np.asarray(ln.normalize_landmarks(lm))
    assert base.shape == (5, 136)
    # Translation and uniform scale are factored out...
    moved = 2.7 * lm + np.array([-40.0, 13.0])
    np.testing.assert_allclose(ln.normalize_landmarks(moved), base, rtol=1e-5, atol=1e-6)
    # ...but an in-plane rotation is not: it rotates every normalised point by the same rotation.
    a = np.deg2rad(20.0)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    rot = np.asarray(ln.normalize_landmarks(lm @ R.T)).reshape(5, 68, 2)
    np.testing.assert_allclose(rot, base.reshape(5, 68, 2) @ R.T, rtol=1e-5, atol=1e-6)
    assert np.abs(rot.reshape(5, 136) - base).max() > 0.1
    # Arbitrary leading axes, and jit agrees with eager.
    lm4 = lm[:4].reshape(2, 2, 68, 2)
    np.testing.assert_allclose(ln.normalize_landmarks(lm4), base[:4].reshape(2, 2, 136), rtol=1e-6)
    np.testing.assert_allclose(jax.jit(ln.normalize_landmarks)(lm), base, rtol=1e-5, atol=1e-6)


def test_normalize_bad_inputs():
    lm = _face_landmarks(np.random.default_rng(1))
    with pytest.raises(ValueError, match=r"\(\.\.\., 68, 2\)"):
        ln.normalize_landmarks(lm[:67])
    with pytest.raises(ValueError, match=r"\(\.\.\., 68, 2\)"):
        ln.normalize_landmarks(np.zeros((68, 3)))
    with pytest.raises(ValueError, match="NaN"):
        ln.normalize_landmarks(np.where(np.arange(68)[:, None] == 3, np.nan, lm))
    bad = lm.copy()
    bad[45] = bad[36]
    with pytest.raises(ValueError, match="eye corners .* coincide"):
        ln.normalize_landmarks(np.stack([lm, bad]))


# ------------------------------------------------------------------------------------------ network / loss

def test_config_and_init():
    cfg = ln.Config()
    assert (cfg.width, cfg.n_layers, cfg.slope, cfg.geometry_weight, cfg.lr) == (256, 4, 0.01, 1.0, 5e-4)
    shapes = jax.eval_shape(lambda k: ln.init(k, cfg, 256), jax.random.PRNGKey(0))
    assert shapes["inp"]["w"].shape == (136, 256) and shapes["out"]["w"].shape == (256, 256)
    assert len(shapes["blocks"]["blocks"]) == 4 and shapes["blocks"]["blocks"][3]["fc"]["w"].shape == (256, 256)
    p = ln.init(jax.random.PRNGKey(0), LCFG, 8)
    assert float(jnp.abs(p["out"]["b"]).max()) == 0.0 and ln.n_codes(p) == 8
    # Glorot uniform: |w| <= sqrt(6 / (fan_in + fan_out)) and variance 2 / (fan_in + fan_out).
    w = np.asarray(p["inp"]["w"])
    assert np.abs(w).max() <= np.sqrt(6 / (136 + 64))
    assert w.var() == pytest.approx(2 / (136 + 64), rel=0.05)
    # The input standardisation: identity by default, training-set mean and scalar RMS when given.
    assert float(jnp.abs(p["input"]["mean"]).max()) == 0.0 and float(p["input"]["scale"]) == 1.0
    lm = np.random.default_rng(0).normal(size=(50, 136)) * 0.3 + 2.0
    q = ln.init(jax.random.PRNGKey(0), LCFG, 8, lm)
    np.testing.assert_allclose(q["input"]["mean"], lm.mean(0), rtol=1e-5)
    np.testing.assert_allclose(float(q["input"]["scale"]), np.sqrt(((lm - lm.mean(0)) ** 2).mean()), rtol=1e-5)
    # apply(x) of the standardised net == apply((x - mean) / scale) of the same net without it.
    x = jnp.asarray(lm[:3], jnp.float32)
    q_plain = dict(q, input=p["input"])
    np.testing.assert_allclose(ln.apply(q, LCFG, x), ln.apply(q_plain, LCFG, (x - lm.mean(0)) / q["input"]["scale"]),
                               rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="width must be positive"):
        ln.Config(width=0)
    with pytest.raises(ValueError, match="last axis of 136"):
        ln.apply(p, LCFG, jnp.zeros((2, 135)))


def _random_batch(seed, B=4, c=3):
    rng = np.random.default_rng(seed)
    f32 = lambda a: a.astype(np.float32)                             # noqa: E731
    return {"landmarks": f32(rng.normal(size=(B, 136)) * 0.5), "b": f32(rng.uniform(size=(B, 24))),
            "x_id": f32(rng.normal(size=(B, V, c))), "target": f32(rng.normal(size=(B, V, c)))}


def test_loss_matches_reference(world):
    sp = world["sp"]
    cfg = ln.Config(width=64, n_layers=1, geometry_weight=0.5)      # LCFG's shapes, another weight
    p = ln.init(jax.random.PRNGKey(5), cfg, SCFG.n_exp)
    batch = _random_batch(6)
    total, aux = jax.jit(ln.loss, static_argnums=(1, 3))(p, cfg, sp, SCFG, batch)

    # Reference: the SDFM's pieces called one by one, errors in float64 numpy.
    @jax.jit
    def pieces(p, sp, batch):
        z = ln.apply(p, cfg, batch["landmarks"])
        mu_id = sdfm.encode_identity(sp, SCFG, batch["x_id"])[0]
        return z, sdfm.encode_expression(sp, SCFG, batch["b"])[0], sdfm.decode(sp, SCFG, mu_id, z)
    z, mu_exp, geo = (np.asarray(a, np.float64) for a in pieces(p, sp, batch))
    l1c = np.abs(z - mu_exp).mean()
    l1g = np.abs(geo - np.asarray(batch["target"])).mean()
    np.testing.assert_allclose(float(aux["l1_code"]), l1c, rtol=1e-5)
    np.testing.assert_allclose(float(aux["l1_geo"]), l1g, rtol=1e-5)
    np.testing.assert_allclose(float(total), l1c + 0.5 * l1g, rtol=1e-5)
    # A net of the wrong code size is refused.
    with pytest.raises(ValueError, match="predicts 7 codes but the SDFM has n_exp = 8"):
        ln.loss(dict(p, out={"w": p["out"]["w"][:, :7], "b": p["out"]["b"][:7]}), cfg, sp, SCFG, batch)


def test_sdfm_is_frozen(world):
    sp = world["sp"]
    p = ln.init(jax.random.PRNGKey(7), LCFG, SCFG.n_exp)
    batch = _random_batch(8)
    # The batch is an argument, not a closed-over constant, so the SDFM's concrete-input checks stay off.
    g_sdfm = jax.jit(jax.grad(lambda s, bt: ln.loss(p, LCFG, s, SCFG, bt)[0]))(sp, batch)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(g_sdfm))
    loss_fn = ln.make_loss_fn(LCFG, sp, SCFG)                      # what facejax.train.train differentiates
    g_net = jax.jit(jax.grad(lambda q, bt: loss_fn(q, bt, None)[0]))(p, batch)
    for name in ("inp", "blocks", "out"):
        assert float(max(jnp.abs(g).max() for g in jax.tree.leaves(g_net[name]))) > 0, name
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(g_net["input"]))   # frozen stats
    # Control: the same objective written without stop_gradient does reach the SDFM's decoder and
    # expression encoder, so the zeros above come from freezing, not from the graph's structure.

    def unfrozen(s, bt):
        z = ln.apply(p, LCFG, bt["landmarks"])
        geo = sdfm.decode(s, SCFG, sdfm.encode_identity(s, SCFG, bt["x_id"])[0], z)
        return jnp.mean(jnp.abs(z - sdfm.encode_expression(s, SCFG, bt["b"])[0])) + \
            jnp.mean(jnp.abs(geo - bt["target"]))
    g_ctrl = jax.jit(jax.grad(unfrozen))(sp, batch)
    for name in ("dec", "exp", "id"):
        assert float(max(jnp.abs(g).max() for g in jax.tree.leaves(g_ctrl[name]))) > 0, name


# ------------------------------------------------------------------------------------------ training set

def _pinhole(points, f, c=256.0, d=700.0):
    """Frontal OpenCV camera at (0, 0, d) looking at the origin: image x = world x, image y = -world y."""
    depth = d - points[..., 2]
    return np.stack([f * points[..., 0] / depth + c, -f * points[..., 1] / depth + c], -1)


def test_training_set_against_independent_reference(world):
    norm, idents = world["norm"], world["idents"]
    two = jax.tree.map(lambda a: a[:2], idents)                     # pooled: two identities
    still = dict(max_rotation_deg=0.0, max_translation_mm=0.0, scale_jitter=0.0)
    d0 = training_data.landmark_data(jax.random.PRNGKey(9), two, TOP.uv, norm, SCFG, 6, n_perf_frames=4, **still)
    n = 10
    assert d0.landmarks.shape == (2 * n, 136) and d0.pixels.shape == (2 * n, 68, 2)
    assert d0.target.shape == (2 * n, V, 3) and d0.identity_inputs.shape == (2, V, 3)
    np.testing.assert_array_equal(d0.subject, np.repeat([0, 1], n))
    # Affine blendweights; random ones have 1-4 active expressions with weights in [0, 1]; performance
    # frames (the last 4 of each identity) have weights in [0, 1] too.
    np.testing.assert_allclose(d0.b.sum(1), 1.0, atol=1e-5)
    assert np.all((d0.b[:, 1:] >= 0) & (d0.b[:, 1:] <= 1))
    assert np.all((d0.b[:, 1:] > 0).sum(1) <= 4)
    # Reference: SynthFaceDB evaluated per identity on each sample's own blendweights (one 24-row batch,
    # reusing the compilations the fixtures already paid for), then a hand-written pinhole projection.
    f = 512 * 85.0 / 36.0                                            # 85 mm lens, 36 mm sensor, 512 px
    for s in range(2):
        rows = np.flatnonzero(d0.subject == s)
        bs = np.zeros((24, 24), np.float32)
        bs[:n], bs[n] = d0.b[rows], np.eye(24)[0]                  # the samples, then the neutral
        ident = jax.tree.map(lambda a: a[s], idents)
        lm3 = np.asarray(training_data.landmarks_fn()(ident, bs), np.float64)   # vmapped sf.landmarks
        verts = np.asarray(sf.faces_for(jax.tree.map(lambda a: a[s:s + 1], idents), TOP.uv, bs))[0]
        np.testing.assert_allclose(d0.pixels[rows], _pinhole(lm3[:n], f), atol=2e-3)
        np.testing.assert_allclose(d0.target[rows], (verts[:n] - norm.mean_neutral) / norm.sigma_geo, atol=2e-5)
        np.testing.assert_allclose(d0.identity_inputs[s], (verts[n] - norm.mean_neutral) / norm.sigma_geo, atol=2e-5)
    np.testing.assert_allclose(d0.landmarks, ln.normalize_landmarks(d0.pixels), atol=1e-6)
    bt = ln.batch(d0, [0, 15])
    np.testing.assert_array_equal(bt["x_id"], d0.identity_inputs[[0, 1]])
    # Pose jitter (same key: same blendweights) moves and scales the image landmarks; normalising removes
    # most of it, the rest (rotation, perspective) is what the network must learn to ignore.
    d1 = training_data.landmark_data(jax.random.PRNGKey(9), two, TOP.uv, norm, SCFG, 6, n_perf_frames=4)
    np.testing.assert_array_equal(d1.b, d0.b)
    iod = lambda px: np.linalg.norm(px[:, 45] - px[:, 36], axis=1)    # noqa: E731
    ratio = iod(d1.pixels) / iod(d0.pixels)
    assert ratio.std() > 0.02 and np.abs(d1.pixels - d0.pixels).max() > 10.0
    raw = np.abs(d1.pixels / iod(d1.pixels)[:, None, None] - d0.pixels / iod(d0.pixels)[:, None, None]).mean()
    assert np.abs(d1.landmarks - d0.landmarks).mean() < 0.25 * raw


def test_training_set_albedo_model(world):
    """An XYZRGB SDFM: the identity inputs carry the neutral albedo as columns 3-5."""
    idents = world["idents"]
    cfg = sdfm.Config(n_id=4, n_exp=8, n_layers=1)
    albs = np.stack([np.asarray(sf.albedo(jax.tree.map(lambda a: a[s], idents), TOP.uv, np.eye(24)[0]))
                     for s in range(3)])
    norm = sdfm.build_reference(world["neutrals"], albs)
    one = jax.tree.map(lambda a: a[1:2], idents)
    d = training_data.landmark_data(jax.random.PRNGKey(10), one, TOP.uv, norm, cfg, 3)
    assert d.identity_inputs.shape == (1, V, 6) and d.target.shape == (3, V, 3)
    np.testing.assert_allclose(d.identity_inputs[0, :, 3:], (albs[1] - norm.mean_albedo) / norm.sigma_alb, atol=1e-5)
    with pytest.raises(ValueError, match="geometry-only"):
        training_data.landmark_data(jax.random.PRNGKey(10), one, TOP.uv, world["norm"], cfg, 3)
    # An albedo model needs the neutral's albedo to track.
    p = jax.eval_shape(lambda: sdfm.init(jax.random.PRNGKey(0), cfg, V))   # shapes suffice to fail
    pl = ln.init(jax.random.PRNGKey(0), LCFG, 8)
    with pytest.raises(ValueError, match="albedo"):
        ln.track_video(p, cfg, norm, pl, LCFG, world["neutrals"][1], d.pixels)


# ------------------------------------------------------------------------------------ learning / tracking

def test_trained_net_beats_mean_code(world, actor):
    sp, tr, te, p = world["sp"], actor["tr"], actor["te"], actor["params"]
    hist = actor["res"].history
    assert hist[-1]["loss"] < 0.7 * hist[0]["loss"]
    z_tr = np.asarray(sdfm.encode_expression(sp, SCFG, tr.b)[0])
    z_te = np.asarray(sdfm.encode_expression(sp, SCFG, te.b)[0])
    pred = np.asarray(ln.landmarks_to_expression(p, LCFG, te.pixels))
    err = np.abs(pred - z_te).mean()
    baseline = np.abs(z_tr.mean(0) - z_te).mean()                   # predict the training mean code
    print(f"held-out code L1: net {err:.4f}, mean-code baseline {baseline:.4f}")
    assert err < 0.7 * baseline
    # In millimetres on the held-out frames, against what a perfect code would decode to (the tiny SDFM's
    # own reconstruction error is not the landmark net's to fix): tracking beats decoding the mean code.
    norm, nt0 = world["norm"], world["neutrals"][0]
    tracked = np.asarray(ln.track_video(sp, SCFG, norm, p, LCFG, nt0, te.pixels))
    z_id = sdfm.identity_code(sp, SCFG, norm, nt0)
    mm = lambda z: np.asarray(sdfm.from_displacements(norm, sdfm.decode(sp, SCFG, z_id, jnp.asarray(z)))[0])  # noqa
    oracle, mean_code = mm(z_te), mm(z_tr.mean(0))
    e_track = np.linalg.norm(tracked - oracle, axis=-1).mean()
    e_mean = np.linalg.norm(mean_code[None] - oracle, axis=-1).mean()
    truth = np.asarray(sdfm.from_displacements(norm, jnp.asarray(te.target))[0])
    print(f"held-out geometry vs perfect-code decode: tracked {e_track:.3f} mm, mean code {e_mean:.3f} mm; "
          f"vs ground truth: tracked {np.linalg.norm(tracked - truth, axis=-1).mean():.3f} mm, perfect code "
          f"{np.linalg.norm(oracle - truth, axis=-1).mean():.3f} mm")
    assert e_track < 0.7 * e_mean


def test_track_video_and_retargeting(world, actor):
    sp, norm, p, nt = world["sp"], world["norm"], actor["params"], world["neutrals"]
    seq = actor["te"].pixels[:5]
    out = np.asarray(ln.track_video(sp, SCFG, norm, p, LCFG, nt[0], seq))
    assert out.shape == (5, V, 3)
    # Frame t is the subject's identity code decoded with the code predicted from frame t alone.
    z_id = sdfm.identity_code(sp, SCFG, norm, nt[0])
    z2 = ln.apply(p, LCFG, ln.normalize_landmarks(seq[2]))
    np.testing.assert_allclose(out[2], sdfm.from_displacements(norm, sdfm.decode(sp, SCFG, z_id, z2))[0], atol=1e-3)
    # Retargeting onto the subject's own neutral is tracking; onto another identity it is not.
    own = np.asarray(ln.track_video(sp, SCFG, norm, p, LCFG, nt[0], seq, target_neutral=nt[0]))
    np.testing.assert_array_equal(own, out)
    other = np.asarray(ln.track_video(sp, SCFG, norm, p, LCFG, nt[0], seq, target_neutral=nt[2]))
    assert other.shape == (5, V, 3) and np.abs(other - out).max() > 1.0
    np.testing.assert_allclose(other[0], ln.track_video(sp, SCFG, norm, p, LCFG, nt[2], seq[:1])[0], atol=1e-4)


def test_bad_inputs_raise(world, actor):
    sp, norm, p, nt = world["sp"], world["norm"], actor["params"], world["neutrals"]
    seq = actor["te"].pixels[:3]
    with pytest.raises(ValueError, match="68, 2"):
        ln.track_video(sp, SCFG, norm, p, LCFG, nt[0], seq[:, :67])
    with pytest.raises(ValueError, match="NaN"):
        ln.track_video(sp, SCFG, norm, p, LCFG, nt[0], np.where(seq > 300, np.nan, seq))
    with pytest.raises(ValueError, match=r"neutral must be \(48, 3\)"):
        ln.track_video(sp, SCFG, norm, p, LCFG, nt[0][:-1], seq)
    with pytest.raises(ValueError, match=r"target_neutral must be \(48, 3\)"):
        ln.track_video(sp, SCFG, norm, p, LCFG, nt[0], seq, target_neutral=nt[1][:40])
    with pytest.raises(ValueError, match=r"\(T, 68, 2\)"):
        ln.track_video(sp, SCFG, norm, p, LCFG, nt[0], seq[0])
    with pytest.raises(ValueError, match="neutral .* is required"):
        ln.track_video(sp, SCFG, norm, p, LCFG, None, seq)
    with pytest.raises(ValueError, match="68, 2"):
        ln.landmarks_to_expression(p, LCFG, np.zeros((10, 2)))
    one = jax.tree.map(lambda a: a[:1], world["idents"])
    with pytest.raises(ValueError, match="outside the image"):
        training_data.landmark_data(jax.random.PRNGKey(0), one, TOP.uv, norm, SCFG, 4, max_translation_mm=400.0)
    with pytest.raises(ValueError, match="scale_jitter"):
        training_data.landmark_data(jax.random.PRNGKey(0), one, TOP.uv, norm, SCFG, 4, scale_jitter=1.5)
    with pytest.raises(ValueError, match=r"uv must be \(48, 2\)"):
        training_data.landmark_data(jax.random.PRNGKey(0), one, TOP.uv[:10], norm, SCFG, 4)
