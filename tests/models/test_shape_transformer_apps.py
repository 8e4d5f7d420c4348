"""Shape Transformer applications: code optimisation, per-point and per-block codes, radius probes, sampling,
retargeting; each against an independent route to the same answer."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from facejax.models import shape_transformer as st
from facejax.models import shape_transformer_apps as apps

CFG = st.Config(width=16, code=8, heads=2, blocks=2)


@pytest.fixture(scope="module")
def model():
    p = st.init(jax.random.PRNGKey(0), CFG, st.Normaliser(np.zeros(3), 5.0, 0.5))
    # at init the style heads are near identity (weights std 0.02): make the code matter, as after training
    for i, h in enumerate(p["decoder"]["style_heads"]):
        h["w"] = 0.5 * jax.random.normal(jax.random.PRNGKey(10 + i), h["w"].shape)
    rng = np.random.default_rng(0)
    canon = rng.normal(size=(60, 3)).astype(np.float32) * 5
    return p, canon


def _code(seed, n=8):
    return jax.random.normal(jax.random.PRNGKey(seed), (n,))


def test_project_global_recovers_a_decodable_target(model):
    p, canon = model
    target = np.asarray(st.decode(p, CFG, _code(1)[None], canon[None])[0])
    z0 = _code(1) + 0.5 * _code(11)            # start in the target's basin: the fit is not convex
    before = np.abs(np.asarray(st.decode(p, CFG, z0[None], canon[None])[0]) - target).mean()
    z = apps.project(p, CFG, canon, target, init=z0, steps=1000, lr=5e-2)
    after = np.abs(np.asarray(apps.decode_points(p, CFG, z, canon)) - canon - target).mean()
    assert z.shape == (8,) and after < 0.01 * before, (before, after)


def test_project_per_vertex_fits_an_arbitrary_target_better_than_global(model):
    p, canon = model
    target = np.random.default_rng(1).normal(size=canon.shape).astype(np.float32) * 0.3
    err = {}
    for mode, steps in (("global", 300), ("per_vertex", 300)):
        z = apps.project(p, CFG, canon, target, mode=mode, steps=steps, lr=5e-2)
        err[mode] = np.abs(np.asarray(apps.decode_points(p, CFG, z, canon, code_axes="tokens")) - canon - target).mean()
    assert err["per_vertex"] < 0.7 * err["global"], err


def test_project_per_region_codes_and_codes_per_point(model):
    p, canon = model
    labels = (canon[:, 0] > 0).astype(np.int32)
    target = np.asarray(st.decode(p, CFG, _code(2)[None], canon[None])[0])
    codes = apps.project(p, CFG, canon, target, mode="per_region", region_labels=labels, steps=5)
    assert codes.shape == (2, 8)
    per_point = apps.codes_per_point({0: codes[0], 1: codes[1]}, labels)
    np.testing.assert_array_equal(per_point, np.asarray(codes)[labels])
    with pytest.raises(ValueError, match="no code"):
        apps.codes_per_point({0: codes[0]}, labels)


def test_per_point_and_per_block_codes_reduce_to_a_global_code(model):
    p, canon = model
    z = _code(3)
    want = apps.decode_points(p, CFG, z, canon)
    np.testing.assert_allclose(apps.style_mix(p, CFG, jnp.stack([z, z]), canon), want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(apps.local_interpolate(p, CFG, z, _code(4), 0.0, np.ones(60), canon), want,
                               rtol=1e-5, atol=1e-5)
    za, zb = _code(5), _code(6)
    np.testing.assert_allclose(apps.local_interpolate(p, CFG, za, zb, 1.0, np.ones(60), canon),
                               apps.decode_points(p, CFG, zb, canon), rtol=1e-5, atol=1e-5)
    strip = apps.interpolate(p, CFG, za, zb, [0.0, 0.5], canon)
    np.testing.assert_allclose(strip[1], apps.decode_points(p, CFG, 0.5 * (za + zb), canon), rtol=1e-5, atol=1e-5)
    # a region-restricted blend changes points inside the region more than outside
    region = (canon[:, 1] > 0).astype(np.float32)
    mixed = np.asarray(apps.local_interpolate(p, CFG, za, zb, 1.0, region, canon))
    base = np.asarray(apps.decode_points(p, CFG, za, canon))
    moved = np.linalg.norm(mixed - base, axis=1)
    assert moved[region > 0].mean() > 2 * moved[region == 0].mean()


def test_decode_with_radius_modes(model):
    p, canon = model
    z = _code(7)
    full = np.asarray(st.decode(p, CFG, z[None], canon[None])[0])
    centre = 5
    big = apps.decode_with_radius(p, CFG, z, canon, centre, 1e4, mode="all_in_ball")
    np.testing.assert_allclose(big, full[centre], rtol=1e-5, atol=1e-5)   # the whole shape is in the ball
    ball = np.flatnonzero(np.linalg.norm(canon - canon[centre], axis=1) <= 8.0)
    k_all = apps.decode_with_radius(p, CFG, z, canon, centre, 8.0, k=len(ball), draws=2)
    np.testing.assert_allclose(k_all, apps.decode_with_radius(p, CFG, z, canon, centre, 8.0, mode="all_in_ball"),
                               rtol=1e-5, atol=1e-5)    # k = ball size: every draw is the whole ball
    with pytest.raises(ValueError, match="only"):
        apps.decode_with_radius(p, CFG, z, canon, centre, 1e-3, k=4)


def test_sample_codes_matches_the_fitted_gaussian():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(4, 4))
    train = rng.normal(size=(500, 4)) @ a + 3.0
    s = np.asarray(apps.sample_codes(train, 20000, jax.random.PRNGKey(0)))
    np.testing.assert_allclose(s.mean(0), train.mean(0), atol=0.1)
    np.testing.assert_allclose(np.cov(s, rowvar=False), np.cov(train, rowvar=False), atol=0.15 * np.abs(a.T @ a).max())


def test_retarget_equals_decoding_the_concatenated_code():
    cfg = st.Config(width=16, code=16, heads=2, blocks=2, disentangled=True, n_blend=4)
    p = st.init(jax.random.PRNGKey(1), cfg)
    q = np.random.default_rng(3).normal(size=(30, 3)).astype(np.float32)
    z_id, b = _code(8, 8), jnp.eye(4)[:3]
    got = apps.retarget(p, cfg, z_id, b, q)
    z = jnp.concatenate([jnp.tile(z_id, (3, 1)), st.expression_code(p, cfg, b)], -1)
    np.testing.assert_allclose(got, q + st.decode(p, cfg, z, jnp.tile(q, (3, 1, 1))), rtol=1e-5, atol=1e-5)


def test_reconstruct_and_complete_agree_with_the_core(model):
    p, canon = model
    shape = canon + np.random.default_rng(4).normal(size=canon.shape).astype(np.float32)
    want = canon + st.apply(p, CFG, canon[None], (shape - canon)[None], canon[None])[0]
    np.testing.assert_allclose(apps.reconstruct(p, CFG, canon, shape), want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(apps.complete_shape(p, CFG, canon, shape - canon, canon), want, rtol=1e-5, atol=1e-5)
    codes = apps.encode_regions(p, CFG, canon, shape - canon, (canon[:, 0] > 0).astype(int))
    np.testing.assert_allclose(codes[1], st.encode(p, CFG, canon[None, canon[:, 0] > 0],
                                                   (shape - canon)[None, canon[:, 0] > 0])[0], rtol=1e-5, atol=1e-6)


def test_bad_input(model):
    p, canon = model
    with pytest.raises(ValueError, match=r"\(8,\) code"):
        apps.interpolate(p, CFG, jnp.zeros(5), jnp.zeros(8), [0.5], canon)
    with pytest.raises(ValueError, match="non-empty"):
        apps.decode_points(p, CFG, jnp.zeros(8), canon[:0])
    with pytest.raises(ValueError, match="mode must be"):
        apps.project(p, CFG, canon, canon, mode="local")
    with pytest.raises(ValueError, match="z_per_block"):
        apps.style_mix(p, CFG, jnp.zeros((3, 8)), canon)
    with pytest.raises(ValueError, match="region"):
        apps.local_interpolate(p, CFG, jnp.zeros(8), jnp.zeros(8), 0.5, np.ones(3), canon)
