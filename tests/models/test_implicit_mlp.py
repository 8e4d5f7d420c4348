"""Tests of the DeepSDF-style Implicit MLP offset auto-decoder (facejax.models.implicit_mlp, thesis Table 3.3)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

from facejax import train
from facejax.models import implicit_mlp as im

TINY = im.Config(code=4, width=16, depth=4, skip=2)


def _np_forward(net, cfg, z, pts):
    """Reference DeepSDF forward in float64 numpy: x = [z, xyz]; layer `skip` sees [h, x]; ReLU; linear out."""
    pts = np.asarray(pts, np.float64)
    z = np.asarray(z, np.float64)
    if z.ndim == pts.ndim - 1:
        z = np.repeat(z[..., None, :], pts.shape[-2], axis=-2)
    x = np.concatenate([z, pts], -1)
    h = x
    for k, layer in enumerate(net["layers"]):
        if k == cfg.skip:
            h = np.concatenate([h, x], -1)
        if "v" in layer:
            v = np.asarray(layer["v"], np.float64)
            w = np.asarray(layer["g"], np.float64) * v / np.sqrt(np.sum(v ** 2, axis=0))
        else:
            w = np.asarray(layer["w"], np.float64)
        h = np.maximum(h @ w + np.asarray(layer["b"], np.float64), 0.0)
    return h @ np.asarray(net["out"]["w"], np.float64) + np.asarray(net["out"]["b"], np.float64)


def _randomised(params, seed):
    """Give biases and gains random values (init has zero biases and g = ||v||, which hides mistakes)."""
    rng = np.random.default_rng(seed)
    net = jax.tree.map(lambda a: jnp.asarray(np.asarray(a) * (1 + 0.3 * rng.normal(size=a.shape))
                                             + 0.1 * rng.normal(size=a.shape), jnp.float32) if a.ndim == 1 else a,
                       params["net"])
    return {"net": net, "codes": params["codes"]}


# jitted once per config: far fewer compilations than op-by-op dispatch on this small machine
APPLY = jax.jit(im.apply, static_argnums=1)
FORWARD = jax.jit(im._forward, static_argnums=1)


def _rand(seed, shape):
    return np.random.default_rng(seed).normal(size=shape).astype(np.float32)


def _sphere(n):
    """n Fibonacci points on the unit sphere."""
    i = np.arange(n) + 0.5
    phi, theta = np.arccos(1 - 2 * i / n), np.pi * (1 + 5 ** 0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], -1).astype(np.float32)


def test_param_shapes_and_defaults():
    cfg = im.Config()
    assert (cfg.code, cfg.width, cfg.depth, cfg.skip, cfg.weight_norm, cfg.dropout, cfg.code_reg) == \
        (64, 512, 8, 4, True, 0.0, 1e-4)
    p = im.init(jax.random.PRNGKey(0), cfg, 300)
    shapes = [layer["v"].shape for layer in p["net"]["layers"]]
    # DeepSDF bookkeeping: layer 3 outputs 512 - 67 so that [h, (z, xyz)] at layer 4 is 512 wide
    assert shapes == [(67, 512), (512, 512), (512, 512), (512, 445)] + [(512, 512)] * 4
    assert p["net"]["out"]["w"].shape == (512, 3)
    for layer in p["net"]["layers"]:
        np.testing.assert_allclose(layer["g"], np.linalg.norm(np.asarray(layer["v"]), axis=0), rtol=1e-6)
        assert float(jnp.abs(layer["b"]).max()) == 0.0
    # hand count: v + g + b per hidden layer, then the output layer, then the codes
    sizes = [(67, 512), (512, 512), (512, 512), (512, 445)] + [(512, 512)] * 4
    net = sum(a * b + 2 * b for a, b in sizes) + 512 * 3 + 3
    assert im.n_params(p["net"]) == net and im.n_params(p) == net + 300 * 64
    # codes ~ N(0, 0.01^2): 19,200 draws, so the sample std is within ~1% of 0.01
    assert p["codes"].shape == (300, 64)
    assert abs(float(jnp.std(p["codes"])) - 0.01) < 5e-4 and abs(float(jnp.mean(p["codes"]))) < 5e-4
    plain = im.init(jax.random.PRNGKey(0), dataclasses.replace(cfg, weight_norm=False, skip=None), 1)
    assert [sorted(layer) for layer in plain["net"]["layers"]] == [["b", "w"]] * 8
    assert plain["net"]["layers"][3]["w"].shape == (512, 512)


def test_matches_numpy_reference_and_code_forms():
    p = _randomised(im.init(jax.random.PRNGKey(1), TINY, 3), 2)
    z = _rand(3, (2, 4))
    pts = _rand(4, (2, 7, 3))
    out = APPLY(p["net"], TINY, z, pts)
    assert out.shape == (2, 7, 3)
    # float32 through 5 layers vs float64: ~1e-6 relative
    np.testing.assert_allclose(out, _np_forward(p["net"], TINY, z, pts), rtol=1e-5, atol=1e-5)
    # one code per point, all equal, is the same as one code per shape
    zm = jnp.broadcast_to(z[:, None], (2, 7, 4))
    np.testing.assert_allclose(APPLY(p["net"], TINY, zm, pts), out, rtol=1e-6, atol=1e-6)
    # per-point codes really are per point: a different code for point 0 changes only point 0
    zm2 = zm.at[:, 0].add(1.0)
    diff = np.abs(np.asarray(APPLY(p["net"], TINY, zm2, pts) - out)).max(-1)
    assert np.all(diff[:, 0] > 1e-4) and np.all(diff[:, 1:] == 0)
    jitted = jax.jit(im.apply, static_argnums=1)(p["net"], TINY, z, pts)
    np.testing.assert_allclose(jitted, out, rtol=1e-6, atol=1e-6)


def test_skip_layer_receives_code_and_xyz():
    p = _randomised(im.init(jax.random.PRNGKey(0), TINY, 1), 1)
    z = _rand(2, (2, 4))
    pts = _rand(3, (2, 5, 3))
    x = jnp.concatenate([jnp.broadcast_to(z[:, None], (2, 5, 4)), pts], -1)
    _, inputs = FORWARD(p["net"], TINY, x, None)
    skip_in = inputs[TINY.skip]
    assert skip_in.shape == (2, 5, TINY.width)
    np.testing.assert_array_equal(skip_in[..., -7:-3], np.broadcast_to(z[:, None], (2, 5, 4)))
    np.testing.assert_array_equal(skip_in[..., -3:], pts)
    # perturbing xyz moves the re-injected columns by exactly the perturbation
    dx = jnp.zeros_like(x).at[..., -3:].set(0.25)
    _, inputs2 = FORWARD(p["net"], TINY, x + dx, None)
    np.testing.assert_allclose(inputs2[TINY.skip][..., -3:] - skip_in[..., -3:], 0.25, atol=1e-6)

    # Cut the input out of layer 0: then (z, xyz) can only reach the output through the skip ...
    cfg = dataclasses.replace(TINY, weight_norm=False)
    q = _randomised(im.init(jax.random.PRNGKey(0), cfg, 1), 1)
    q["net"]["layers"][0]["w"] = jnp.zeros_like(q["net"]["layers"][0]["w"])
    base = APPLY(q["net"], cfg, z, pts)
    assert float(jnp.abs(APPLY(q["net"], cfg, z, pts + 0.25) - base).max()) > 1e-3
    assert float(jnp.abs(APPLY(q["net"], cfg, z + 0.25, pts) - base).max()) > 1e-3
    # ... and cutting the skip rows too makes the output constant
    w = q["net"]["layers"][cfg.skip]["w"]
    q["net"]["layers"][cfg.skip]["w"] = w.at[-cfg.d_in:].set(0.0)
    base = APPLY(q["net"], cfg, z, pts)
    np.testing.assert_array_equal(APPLY(q["net"], cfg, z + 0.25, pts + 0.25), base)


def test_weight_norm_reparameterisation():
    cfg_wn, cfg_plain = TINY, dataclasses.replace(TINY, weight_norm=False)
    wn = im.init(jax.random.PRNGKey(5), cfg_wn, 2)
    plain = im.init(jax.random.PRNGKey(5), cfg_plain, 2)
    for a, b in zip(wn["net"]["layers"], plain["net"]["layers"]):
        np.testing.assert_array_equal(a["v"], b["w"])                 # same draws, g = ||v|| at init
    z = _rand(6, (3, 4))
    pts = _rand(7, (3, 6, 3))
    ref = APPLY(plain["net"], cfg_plain, z, pts)
    np.testing.assert_allclose(APPLY(wn["net"], cfg_wn, z, pts), ref, rtol=1e-5, atol=1e-6)
    # W = g v / ||v||: invariant to a per-column scale of v ...
    scale = jnp.linspace(0.5, 3.0, wn["net"]["layers"][1]["v"].shape[1])
    wn2 = jax.tree.map(lambda a: a, wn)
    wn2["net"]["layers"][1]["v"] = wn["net"]["layers"][1]["v"] * scale
    np.testing.assert_allclose(APPLY(wn2["net"], cfg_wn, z, pts), ref, rtol=1e-5, atol=1e-6)
    # ... and linear in g: g * 2 equals plain weights * 2 for that layer
    wn2["net"]["layers"][1]["g"] = 2.0 * wn["net"]["layers"][1]["g"]
    plain2 = jax.tree.map(lambda a: a, plain)
    plain2["net"]["layers"][1]["w"] = 2.0 * plain["net"]["layers"][1]["w"]
    np.testing.assert_allclose(APPLY(wn2["net"], cfg_wn, z, pts), APPLY(plain2["net"], cfg_plain, z, pts),
                               rtol=1e-5, atol=1e-6)


def test_dropout_only_with_a_key():
    cfg = dataclasses.replace(TINY, width=64, dropout=0.25)
    p = _randomised(im.init(jax.random.PRNGKey(0), cfg, 1), 1)
    z = _rand(2, (4, 4))
    pts = _rand(3, (4, 50, 3))
    x = jnp.concatenate([jnp.broadcast_to(z[:, None], (4, 50, 4)), pts], -1)
    a = APPLY(p["net"], cfg, z, pts)
    np.testing.assert_array_equal(a, APPLY(p["net"], cfg, z, pts))             # deterministic
    b, got = FORWARD(p["net"], cfg, x, jax.random.PRNGKey(9))
    assert float(jnp.abs(b - a).max()) > 1e-3
    # layer 1's input is layer 0's ReLU output after dropout: each unit is 0 or kept and scaled by 1/(1-p)
    ref = np.asarray(FORWARD(p["net"], cfg, x, None)[1][1])
    got = np.asarray(got[1])
    kept = got != 0
    np.testing.assert_allclose(got[kept], ref[kept] / 0.75, rtol=1e-6)
    frac = kept[ref != 0].mean()                                  # ~ 0.75 over ~6,000 active units
    assert abs(frac - 0.75) < 0.03
    # dropout = 0 ignores the key
    cfg0 = dataclasses.replace(cfg, dropout=0.0)
    np.testing.assert_array_equal(APPLY(p["net"], cfg0, z, pts, jax.random.PRNGKey(9)), a)


def test_loss_matches_reference():
    cfg = dataclasses.replace(TINY, code_reg=0.1)
    p = _randomised(im.init(jax.random.PRNGKey(0), cfg, 5), 1)
    p["codes"] = _rand(2, (5, 4))
    index = jnp.array([3, 0, 3])
    pts = _rand(3, (3, 8, 3))
    off = _rand(4, (3, 8, 3))
    loss = jax.jit(im.loss, static_argnums=1)
    l, aux = loss(p, cfg, {"index": index, "points": pts, "offsets": off})
    zc = np.asarray(p["codes"], np.float64)[np.asarray(index)]
    mse = np.mean((_np_forward(p["net"], cfg, zc, pts) - np.asarray(off, np.float64)) ** 2)
    norm2 = np.mean(np.sum(zc ** 2, -1))
    np.testing.assert_allclose(aux["mse"], mse, rtol=1e-5)
    np.testing.assert_allclose(aux["code_norm2"], norm2, rtol=1e-6)
    np.testing.assert_allclose(l, mse + 0.1 * norm2, rtol=1e-5)
    # only the indexed codes get a gradient
    g = jax.jit(jax.grad(lambda q: im.loss(q, cfg, {"index": index, "points": pts, "offsets": off})[0]))(p)
    nonzero = np.abs(np.asarray(g["codes"])).sum(-1) > 0
    np.testing.assert_array_equal(nonzero, [True, False, False, True, False])


def test_bad_inputs():
    p = im.init(jax.random.PRNGKey(0), TINY, 3)
    net, z, pts = p["net"], jnp.zeros((2, 4)), jnp.zeros((2, 5, 3))
    for bad_z, bad_pts in [(jnp.zeros((2, 5)), pts),            # wrong code size
                           (z, jnp.zeros((2, 5, 2))),           # points not 3-D
                           (jnp.zeros((2, 6, 4)), pts),         # per-point codes for the wrong M
                           (z, jnp.zeros((2, 0, 3))),           # empty
                           (z, jnp.full((2, 5, 3), jnp.nan)),
                           (jnp.zeros((2, 1, 1, 4)), pts)]:     # too many axes
        with pytest.raises(ValueError):
            im.apply(net, TINY, bad_z, bad_pts)
    with pytest.raises(ValueError, match="weight_norm"):
        im.apply(net, dataclasses.replace(TINY, weight_norm=False), z, pts)
    with pytest.raises(ValueError, match="code"):
        im.apply(net, dataclasses.replace(TINY, code=5), jnp.zeros((2, 5)), pts)
    batch = {"index": jnp.array([0, 3]), "points": pts, "offsets": pts}
    with pytest.raises(ValueError, match="index"):
        im.loss(p, TINY, batch)                                   # out of range
    with pytest.raises(ValueError, match="index"):
        im.loss(p, TINY, {**batch, "index": jnp.array([0.0, 1.0])})
    with pytest.raises(ValueError):
        im.loss(p, TINY, {**batch, "index": jnp.array([0, 1]), "offsets": jnp.zeros((2, 4, 3))})
    with pytest.raises(ValueError, match="init"):
        im.fit_codes(net, TINY, pts, pts, steps=2, init=jnp.zeros((2, 5)))
    with pytest.raises(ValueError):
        im.fit_codes(net, TINY, pts, pts, lr=0.0)
    with pytest.raises(ValueError):
        im.fit_codes(net, TINY, pts, jnp.zeros((2, 4, 3)))
    with pytest.raises(ValueError):
        im.init(jax.random.PRNGKey(0), TINY, 0)
    for bad in (dict(code=0), dict(depth=4, skip=4), dict(skip=0), dict(width=7, code=4), dict(dropout=1.0),
                dict(dropout=-0.1), dict(code_reg=-1.0)):
        with pytest.raises(ValueError):
            im.Config(**{**dataclasses.asdict(TINY), **bad})
    im.Config(width=7, code=4, skip=None, depth=2)                # no skip: no width constraint


@pytest.fixture(scope="module")
def teacher():
    """A random network (code 4, width 32) and the offsets it produces for three known codes ~ N(0, 0.3^2)."""
    cfg = im.Config(code=4, width=32, depth=4, skip=2, code_reg=0.0)
    net = _randomised(im.init(jax.random.PRNGKey(11), cfg, 1), 12)["net"]
    z_true = 0.3 * _rand(13, (3, 4))
    pts = jnp.broadcast_to(jnp.asarray(_sphere(200)), (3, 200, 3))
    return cfg, net, z_true, pts, _np_forward(net, cfg, z_true, pts).astype(np.float32)


def test_fit_codes_recovers_a_code(teacher):
    cfg, net, z_true, pts, target = teacher
    z = im.fit_codes(net, cfg, pts, target)                       # from 0, 800 Adam steps at 5e-3
    assert z.shape == (3, 4)
    err0 = np.mean((_np_forward(net, cfg, np.zeros((3, 4)), pts) - target) ** 2, axis=(1, 2))
    err = np.mean((_np_forward(net, cfg, z, pts) - target) ** 2, axis=(1, 2))
    # Small codes (the scale training produces from N(0, 0.01^2) starts): 800 steps recover them. The fit
    # is not convex; codes of norm ~1 from 0 can end in a local minimum.
    assert np.all(err < 1e-6 * err0), (err, err0)
    np.testing.assert_allclose(z, z_true, atol=1e-3)
    # zero steps return the start
    np.testing.assert_array_equal(im.fit_codes(net, cfg, pts, target, steps=0, init=z_true), z_true)


def test_fit_codes_with_regularisation_matches_scipy(teacher):
    # With code_reg > 0 the optimum is pulled towards 0; compare with a derivative-free scipy minimisation
    # of the same objective written with the numpy reference network.
    cfg, net, z_true, pts, target = teacher
    cfg = dataclasses.replace(cfg, code_reg=0.05)
    z = np.asarray(im.fit_codes(net, cfg, pts[:1], target[:1], steps=1500))[0]

    def objective(c):
        return np.mean((_np_forward(net, cfg, c[None], pts[:1]) - target[:1]) ** 2) + 0.05 * np.sum(c ** 2)

    ref = scipy.optimize.minimize(objective, np.zeros(4), method="Nelder-Mead",
                                  options={"xatol": 1e-7, "fatol": 1e-12, "maxiter": 20000})
    assert objective(z) <= ref.fun + 1e-6
    np.testing.assert_allclose(z, ref.x, atol=2e-3)              # same minimiser (float32 Adam vs float64)
    assert np.sum(z ** 2) < np.sum(np.asarray(z_true[0]) ** 2)    # shrunk towards the prior mean


def test_overfits_toy_shapes_with_train():
    # 4 shapes on a unit sphere, offsets smooth functions of the point that differ per shape.
    pts = _sphere(256)
    x, y, zc = pts.T
    offsets = np.stack([np.stack([np.sin(2 * x + i), np.cos(3 * y) * (i - 1.5) / 2, x * zc * (1 + i)], -1) / 2
                        for i in range(4)]).astype(np.float32)
    P = np.broadcast_to(pts, (4, 256, 3))
    cfg = im.Config(code=8, width=64, depth=4, skip=2)
    params = im.init(jax.random.PRNGKey(0), cfg, 4)

    @jax.jit
    def data(step, key):                                          # a fresh random 64-point subset per shape
        idx = jax.vmap(lambda k: jax.random.permutation(k, 256)[:64])(jax.random.split(key, 4))
        take = jax.vmap(lambda a, i: a[i])
        return {"index": jnp.arange(4), "points": take(P, idx), "offsets": take(offsets, idx)}

    full = {"index": jnp.arange(4), "points": P, "offsets": offsets}
    first = float(im.loss(params, cfg, full)[1]["mse"])
    res = train.train(im.make_loss_fn(cfg), params, data,
                      train.TrainConfig(steps=600, lr=1e-2, schedule="cosine", log_every=0), progress=False)
    last = float(im.loss(res.state.params, cfg, full)[1]["mse"])
    # A code-free model can at best predict the per-point mean over shapes; beating that shows the codes work.
    code_free = float(np.mean((offsets - offsets.mean(0)) ** 2))
    assert last < 0.02 * first and last < 0.05 * code_free, (first, last, code_free)
