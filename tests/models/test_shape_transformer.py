"""Shape Transformer core (our checks): parameter counts, permutation invariance/equivariance,
exact chunked decoding, padding, style sanity, radius-equivalence, BatchNorm calibration, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st_

from facejax import train as _train
from facejax.models import shape_transformer as st

CFG = st.Config(width=16, code=16, heads=2, blocks=2)
TOL = dict(rtol=1e-5, atol=1e-5)


def _randomised(cfg=CFG, seed=0):
    """Params with every constant-initialised leaf perturbed (so LayerScale, BN, biases all matter)."""
    p = st.init(jax.random.PRNGKey(seed), cfg, st.Normaliser(np.array([1.0, -2.0, 0.5]), 3.0, 0.7))
    leaves, tree = jax.tree_util.tree_flatten(p)
    keys = jax.random.split(jax.random.PRNGKey(seed + 100), len(leaves))
    leaves = [l + 0.1 * jax.random.normal(k, l.shape) if l.ndim else l for k, l in zip(keys, leaves)]
    p = jax.tree_util.tree_unflatten(tree, leaves)
    for part in ("encoder", "decoder"):          # keep variances positive
        for blk in p[part]["blocks"]:
            blk["lpi"]["bn_stats"]["var"] = jnp.abs(blk["lpi"]["bn_stats"]["var"]) + 0.5
    return p


def _data(seed, b=2, n=40, m=50):
    k = jax.random.split(jax.random.PRNGKey(seed), 3)
    return (3 * jax.random.normal(k[0], (b, n, 3)), jax.random.normal(k[1], (b, n, 3)),
            3 * jax.random.normal(k[2], (b, m, 3)))


@pytest.mark.parametrize("width,lpi,count", [(64, "dense", 0.540e6), (96, "dense", 1.204e6), (128, "dense", 2.132e6),
                                             (64, "depthwise", 0.475e6), (96, "depthwise", 1.059e6),
                                             (128, "depthwise", 1.872e6)])
def test_parameter_counts_of_spec_table(width, lpi, count):
    # Shapes only (jax.eval_shape traces init without running it): an eager init of the 2 M-parameter
    # model took up to 99 s on 2 busy cores, and the count depends on the shapes alone.
    p = jax.eval_shape(lambda: st.init(jax.random.PRNGKey(0), st.Config(width=width, code=width, lpi=lpi)))
    assert abs(st.n_params(p) - count) / count < 1e-3


@settings(max_examples=6, deadline=None)
@given(seed=st_.integers(0, 2 ** 16), data=st_.data())
def test_encoder_invariant_and_decoder_equivariant_to_point_order(seed, data):
    p = _randomised(seed=seed % 7)
    pts, off, q = _data(seed, b=1, n=12, m=15)
    perm_e = np.array(data.draw(st_.permutations(range(12))))
    perm_d = np.array(data.draw(st_.permutations(range(15))))
    z = st.encode(p, CFG, pts, off)
    np.testing.assert_allclose(st.encode(p, CFG, pts[:, perm_e], off[:, perm_e]), z, **TOL)
    np.testing.assert_allclose(st.decode(p, CFG, z, q[:, perm_d]), st.decode(p, CFG, z, q)[:, perm_d], **TOL)


@pytest.mark.parametrize("code_kind", ["global", "layers", "tokens", "layers_tokens"])
def test_chunked_decoding_equals_decoding_all_at_once(code_kind):
    p = _randomised()
    _, _, q = _data(1, m=53)
    shapes = {"global": (2, 16), "layers": (2, 2, 16), "tokens": (2, 53, 16), "layers_tokens": (2, 2, 53, 16)}
    z = jax.random.normal(jax.random.PRNGKey(3), shapes[code_kind])
    whole = st.decode(p, CFG, z, q)
    for chunk in (7, 52):
        np.testing.assert_allclose(st.decode(p, CFG, z, q, chunk_size=chunk), whole, **TOL)
    pts, off, _ = _data(2, n=41)
    np.testing.assert_allclose(st.encode(p, CFG, pts, off, chunk_size=8), st.encode(p, CFG, pts, off), **TOL)


def test_independent_chunks_are_separate_attention_contexts():
    p = _randomised()
    _, _, q = _data(4, b=1, m=30)
    z = jax.random.normal(jax.random.PRNGKey(5), (1, 16))
    got = st.decode(p, CFG, z, q, chunk_size=8, mode="independent", seed=3)
    perm = np.random.default_rng(3).permutation(30)
    for part in np.array_split(perm, [8, 16, 24]):       # the chunks, each decoded alone
        np.testing.assert_allclose(got[:, part], st.decode(p, CFG, z, q[:, part]), **TOL)
    assert not np.allclose(got, st.decode(p, CFG, z, q), atol=1e-3)    # context matters


def test_padded_masked_batch_equals_single_unpadded_samples():
    p = _randomised()
    pts, off, q = _data(6, b=2, n=20, m=25)
    emask = np.ones((2, 20), bool); emask[1, 13:] = False
    dmask = np.ones((2, 25), bool); dmask[0, 17:] = False
    junk = lambda a, m: jnp.where(m[..., None], a, 1e3)           # noqa: E731 - padding content must not matter
    z = st.encode(p, CFG, junk(pts, emask), junk(off, emask), jnp.asarray(emask))
    out = st.decode(p, CFG, z, junk(q, dmask), jnp.asarray(dmask))
    for b in range(2):
        zb = st.encode(p, CFG, pts[b:b + 1, emask[b]], off[b:b + 1, emask[b]])
        np.testing.assert_allclose(z[b:b + 1], zb, **TOL)
        np.testing.assert_allclose(out[b:b + 1, dmask[b]], st.decode(p, CFG, zb, q[b:b + 1, dmask[b]]), **TOL)


def test_decoding_a_subset_equals_masking_the_other_tokens():
    """The radius experiment's premise: XCA with tokens outside a ball masked = decoding only the ball."""
    p = _randomised()
    _, _, q = _data(7, b=1, m=40)
    z = jax.random.normal(jax.random.PRNGKey(8), (1, 16))
    inside = np.asarray(jnp.linalg.norm(q[0] - q[0, 0], axis=-1) < 4.0)
    masked = st.decode(p, CFG, z, q, jnp.asarray(inside)[None])
    np.testing.assert_allclose(masked[:, inside], st.decode(p, CFG, z, q[:, inside]), **TOL)


def test_zero_style_weights_with_unit_bias_make_the_decoder_code_independent():
    p = _randomised()
    for h in p["decoder"]["style_heads"]:
        h["w"], h["b"] = jnp.zeros_like(h["w"]), jnp.ones_like(h["b"])
    _, _, q = _data(9)
    z1, z2 = jax.random.normal(jax.random.PRNGKey(1), (2, 2, 16))
    np.testing.assert_allclose(st.decode(p, CFG, z1, q), st.decode(p, CFG, z2, q), **TOL)
    assert not np.allclose(st.decode(_randomised(), CFG, z1, q), st.decode(_randomised(), CFG, z2, q), atol=1e-3)


def test_normaliser_and_prepare_dataset_against_numpy():
    rng = np.random.default_rng(0)
    shapes = rng.normal(size=(5, 30, 3)).astype(np.float32) * 10 + 4
    canon, off, norm = st.prepare_dataset(shapes)
    np.testing.assert_allclose(canon, shapes.mean(0), rtol=1e-6)
    np.testing.assert_allclose(off, shapes - shapes.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(norm.centre, canon.mean(0), rtol=1e-5)
    np.testing.assert_allclose(norm.radius, np.sqrt(((canon - canon.mean(0)) ** 2).sum(-1).mean()), rtol=1e-5)
    np.testing.assert_allclose(norm.offset_scale, np.sqrt((off.astype(np.float64) ** 2).mean()), rtol=1e-5)
    c2, _, _ = st.prepare_dataset(shapes, 2)
    np.testing.assert_array_equal(c2, shapes[2])
    # outputs are in mm: scaling the data and the normaliser together scales the decoded offsets
    p = st.init(jax.random.PRNGKey(0), CFG, norm)
    p10 = st.with_normaliser(p, st.Normaliser(norm.centre * 10, norm.radius * 10, norm.offset_scale * 10))
    q = jnp.asarray(canon)[None]
    z = st.encode(p, CFG, q, jnp.asarray(off[:1]))
    np.testing.assert_allclose(st.encode(p10, CFG, 10 * q, 10 * jnp.asarray(off[:1])), z, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(st.decode(p10, CFG, z, 10 * q), 10 * st.decode(p, CFG, z, q), rtol=1e-4, atol=1e-4)


def test_batchnorm_calibration_reproduces_batch_statistics():
    p = _randomised()
    pts, off, q = _data(10, b=3)
    batch = {"enc_points": pts, "enc_offsets": off, "queries": q, "targets": jnp.zeros_like(q)}
    calibrated = st.calibrate_batchnorm(p, CFG, [batch, batch])
    # with the population = this batch, stored-statistics mode equals batch-statistics mode
    want, _ = st.loss(p, CFG, batch, bn="batch")
    got, _ = st.loss(calibrated, CFG, batch, bn="stats")
    np.testing.assert_allclose(got, want, rtol=1e-5)
    assert not np.isclose(st.loss(p, CFG, batch, bn="stats")[0], want, rtol=1e-3)


def test_sampler_batches():
    rng = np.random.default_rng(1)
    canon = rng.normal(size=(30, 3)).astype(np.float32)
    off = rng.normal(size=(6, 30, 3)).astype(np.float32)
    data = st.make_sampler(canon, off, 4, encoder_points=np.arange(0, 30, 3), decoder_points=7)
    bt = data(0, jax.random.PRNGKey(0))
    assert bt["enc_points"].shape == (4, 10, 3) and bt["queries"].shape == (4, 7, 3)
    np.testing.assert_array_equal(bt["enc_points"][0], canon[::3])
    for i in range(4):      # every target is the offset of the queried vertex of one training shape
        v = [int(np.flatnonzero((canon == qq).all(1))[0]) for qq in bt["queries"][i]]
        s = [j for j in range(6) if np.array_equal(off[j][::3], bt["enc_offsets"][i])]
        assert len(s) == 1 and np.array_equal(bt["targets"][i], off[s[0]][v])


@pytest.mark.slow
def test_overfits_eight_shapes_below_five_hundredths_of_a_mm():
    """Sanity check: overfit 8 synthetic face-sized shapes (coarse smooth deformations) to < 0.05 mm."""
    rng = np.random.default_rng(0)
    u = rng.uniform(-1, 1, (120, 2))
    canon = np.c_[70 * u, 20 * (1 - u[:, 0] ** 2 - 0.5 * u[:, 1] ** 2)].astype(np.float32)
    amp = rng.normal(size=(8, 3, 3))
    shapes = canon + np.einsum("skc,nk->snc", amp, np.c_[np.ones(120), u]).astype(np.float32) * 3
    canonical, offsets, norm = st.prepare_dataset(shapes)
    cfg = st.Config(width=32, code=16, heads=4, blocks=2)
    params = st.init(jax.random.PRNGKey(0), cfg, norm)
    batch = {"enc_points": np.broadcast_to(canonical, (8, 120, 3)), "enc_offsets": offsets,
             "queries": np.broadcast_to(canonical, (8, 120, 3)), "targets": offsets}
    res = _train.train(st.make_loss_fn(cfg), params, lambda s, k: batch,
                       _train.TrainConfig(steps=3000, lr=2e-3, schedule="cosine", warmup_steps=50,
                                          final_lr_frac=0.01, clip_norm=1.0, log_every=0),
                       progress=False)
    p = st.calibrate_batchnorm(res.state.params, cfg, [batch])
    pred = st.decode(p, cfg, st.encode(p, cfg, batch["enc_points"], offsets), batch["queries"])
    err = np.linalg.norm(np.asarray(pred) - offsets, axis=-1).mean()
    assert err < 0.05, err


def test_disentangled_codes_share_identity_across_expressions():
    cfg = st.Config(width=16, code=16, heads=2, blocks=2, disentangled=True, n_blend=5)
    p = st.init(jax.random.PRNGKey(0), cfg)
    pts, off, q = _data(11, b=1)
    b = jax.nn.one_hot(jnp.array([1, 3]), 5)
    z = st.disentangled_code(p, cfg, jnp.repeat(pts, 2, 0), jnp.repeat(off, 2, 0), b)
    assert z.shape == (2, 16)
    np.testing.assert_allclose(z[0, :8], z[1, :8], **TOL)
    np.testing.assert_allclose(z[:, 8:], st.expression_code(p, cfg, b), **TOL)
    assert not np.allclose(z[0, 8:], z[1, 8:])
    batch = {"enc_points": jnp.repeat(pts, 2, 0), "enc_offsets": jnp.repeat(off, 2, 0), "b": b,
             "queries": jnp.repeat(q, 2, 0), "targets": jnp.ones((2, 50, 3))}
    g = jax.grad(lambda pp: st.loss(pp, cfg, batch)[0])(p)
    assert float(jnp.abs(g["expression"]["layers"][0]["w"]).sum()) > 0    # the expression MLP is trained


def test_bad_input_raises_clear_errors():
    p = st.init(jax.random.PRNGKey(0), CFG)
    pts, off, q = _data(12)
    z = st.encode(p, CFG, pts, off)
    with pytest.raises(ValueError, match="empty point set"):
        st.encode(p, CFG, pts[:, :0], off[:, :0])
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        st.encode(p, CFG, pts[..., :2], off[..., :2])
    with pytest.raises(ValueError, match="must have 40 points"):
        st.encode(p, CFG, pts, off[:, :30])
    with pytest.raises(ValueError, match="empty point set"):
        st.decode(p, CFG, z, q[:, :0])
    with pytest.raises(ValueError, match="codes must be"):
        st.decode(p, CFG, z[:, :10], q)
    with pytest.raises(ValueError, match="ambiguous"):
        st.decode(p, CFG, jnp.zeros((2, 2, 16)), q[:, :2])
    with pytest.raises(ValueError, match="same batch"):
        st.decode(p, CFG, z[:1], q)
    with pytest.raises(ValueError, match="chunk_size"):
        st.decode(p, CFG, z, q, chunk_size=0)
    with pytest.raises(ValueError, match="mode must be"):
        st.decode(p, CFG, z, q, chunk_size=4, mode="fast")
    with pytest.raises(ValueError, match="bn='stats'"):
        st.decode(p, CFG, z, q, chunk_size=4, bn="batch")
    with pytest.raises(ValueError, match="heads"):
        st.Config(width=18, heads=4)
    with pytest.raises(ValueError, match="NaN"):
        st.prepare_dataset(np.full((2, 3, 3), np.nan))
