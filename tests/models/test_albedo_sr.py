"""Tests of the albedo super-resolution GAN (facejax.models.albedo_sr, thesis Sec. 3.2.1-3.2.2)."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from facejax.models import albedo_sr as sr
from facejax.models import uv_texture as ut
from facejax.nn import conv

CFG = sr.Config.tiny()
B, H = 2, 32


@pytest.fixture(scope="module")
def gen():
    return sr.generator_init(jax.random.PRNGKey(0), CFG)


@pytest.fixture(scope="module")
def disc():
    return sr.discriminator_init(jax.random.PRNGKey(1), CFG)


@pytest.fixture(scope="module")
def images():
    k1, k2 = jax.random.split(jax.random.PRNGKey(2))
    coarse = jax.random.uniform(k1, (B, H // 4, H // 4, 3))
    a_up = ut.upsample(coarse, 4)
    real = jnp.clip(a_up + 0.1 * jax.random.normal(k2, a_up.shape), 0.0, 1.0)
    return a_up, real


def test_config_defaults_and_param_shapes(gen):
    cfg = sr.Config()
    assert (cfg.base, cfg.n_down, cfg.n_res, cfg.n_scales, cfg.disc_base, cfg.bottleneck) == (64, 4, 9, 3, 64, 1024)
    assert (cfg.lambda_l1, cfg.lambda_perc, cfg.lambda_adv, cfg.lambda_gp, cfg.lr, cfg.betas) == (10, 10, 1, 10, 1e-4,
                                                                                                  (0.0, 0.9))
    assert gen["inp"]["w"].shape == (7, 7, 3, 8)
    assert [p["w"].shape for p in gen["down"]] == [(3, 3, 8, 16), (3, 3, 16, 32)]
    assert len(gen["res"]) == 2 and gen["res"][0]["conv1"]["w"].shape == (3, 3, 32, 32)
    assert [p["w"].shape for p in gen["up"]] == [(3, 3, 32, 16), (3, 3, 16, 8)]
    assert gen["out"]["w"].shape == (7, 7, 8, 3)
    # N(0, 0.02) weights, zero biases (Pix2PixHD init); 288 draws -> std within ~15 %.
    w = np.asarray(gen["res"][0]["conv1"]["w"])
    assert abs(w.std() - 0.02) < 0.003 and float(jnp.abs(gen["out"]["b"]).max()) == 0.0
    # The paper-size layout, by shape only (no 170M-parameter allocation).
    full = jax.eval_shape(lambda k: sr.generator_init(k, cfg), jax.random.PRNGKey(0))
    assert len(full["down"]) == 4 and len(full["res"]) == 9 and full["res"][8]["conv2"]["w"].shape == (3, 3, 1024, 1024)
    assert [p["w"].shape[-1] for p in full["up"]] == [512, 256, 128, 64]
    x = jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.float32)
    out = jax.eval_shape(lambda p, x: sr.super_resolve(p, cfg, x), full, x)
    assert out.shape == (1, 64, 64, 3)
    with pytest.raises(ValueError, match="n_scales"):
        sr.Config(n_scales=0)


def test_generator_shapes_and_fully_convolutional(gen, images):
    a_up, _ = images
    f = jax.jit(sr.generator_apply, static_argnums=1)
    res = f(gen, CFG, a_up)
    assert res.shape == a_up.shape and bool(jnp.all(jnp.isfinite(res)))
    big = ut.upsample(a_up, 2)                     # 64 x 64
    assert f(gen, CFG, big).shape == (B, 2 * H, 2 * H, 3)
    rect = jnp.zeros((1, 16, 24, 3))               # non-square, multiples of 2**n_down = 4
    assert f(gen, CFG, rect).shape == (1, 16, 24, 3)
    with pytest.raises(ValueError, match="multiples"):
        sr.generator_apply(gen, CFG, jnp.zeros((1, 18, 16, 3)))
    with pytest.raises(ValueError, match="a_up"):
        sr.generator_apply(gen, CFG, jnp.zeros((1, 16, 16, 4)))


def test_zero_last_layer_returns_a_up_exactly(gen, images):
    a_up, _ = images
    p = dict(gen, out={"w": jnp.zeros_like(gen["out"]["w"]), "b": jnp.zeros_like(gen["out"]["b"])})
    np.testing.assert_array_equal(np.asarray(sr.super_resolve(p, CFG, a_up)), np.asarray(a_up))
    # ... while the randomly initialised generator does change it.
    assert float(jnp.abs(sr.super_resolve(gen, CFG, a_up) - a_up).max()) > 0


def test_reflect_pad_matches_numpy():
    x = np.random.default_rng(0).normal(size=(2, 5, 6, 3)).astype(np.float32)
    for p in (1, 3):
        ref = np.pad(x, ((0, 0), (p, p), (p, p), (0, 0)), mode="reflect")
        np.testing.assert_array_equal(np.asarray(sr.reflect_pad(jnp.asarray(x), p)), ref)
    # PyTorch ReflectionPad semantics: the edge pixel is not repeated.
    assert float(sr.reflect_pad(jnp.asarray(x), 1)[0, 0, 1, 0]) == x[0, 1, 0, 0]
    with pytest.raises(ValueError, match="reflection"):
        sr.reflect_pad(jnp.asarray(x), 5)


def _np_avgpool_excl(x):
    """3x3 stride 2 padding 1 average over real pixels only, by loops."""
    b, h, w, c = x.shape
    ho, wo = (h - 1) // 2 + 1, (w - 1) // 2 + 1
    out = np.zeros((b, ho, wo, c), np.float64)
    for i in range(ho):
        for j in range(wo):
            r0, r1 = max(2 * i - 1, 0), min(2 * i + 2, h)
            c0, c1 = max(2 * j - 1, 0), min(2 * j + 2, w)
            out[:, i, j] = x[:, r0:r1, c0:c1].mean(axis=(1, 2))
    return out


def test_avgpool_excludes_padding():
    x = np.random.default_rng(1).uniform(size=(1, 8, 8, 6)).astype(np.float32)
    y = np.asarray(sr._downsample(jnp.asarray(x)))
    # Corner output (0, 0): window rows/cols -1..1, of which only the 2 x 2 block 0..1 is real.
    np.testing.assert_allclose(y[0, 0, 0], x[0, :2, :2].mean(axis=(0, 1)), rtol=1e-6)
    # Edge output (0, 1): rows 0..1 x cols 1..3 (6 real pixels).
    np.testing.assert_allclose(y[0, 0, 1], x[0, :2, 1:4].mean(axis=(0, 1)), rtol=1e-6)
    np.testing.assert_allclose(y, _np_avgpool_excl(x), rtol=1e-5)


def test_discriminator_shapes_and_scales(disc, images):
    a_up, real = images
    out = jax.jit(sr.discriminator_apply, static_argnums=1)(disc, CFG, a_up, real)
    # Conv4x4 padding 2: s2 maps n -> n/2 + 1, s1 maps n -> n + 1. 32 -> 17, 9, 5, 6, 7; 16 -> 5; 8 -> 4.
    assert [m.shape for m in out.maps] == [(B, 7, 7, 1), (B, 5, 5, 1), (B, 4, 4, 1)]
    assert out.values.shape == (3, B)
    np.testing.assert_allclose(np.asarray(out.values[1]), np.asarray(out.maps[1]).mean(axis=(1, 2, 3)), rtol=1e-5)
    assert disc["scales"][0]["convs"][0]["w"].shape == (4, 4, 6, 8)
    assert [c["w"].shape[-1] for c in disc["scales"][2]["convs"]] == [8, 16, 32, 64, 1]
    # Scale 1 sees the input pooled once (checked against the numpy pooling reference).
    x = np.concatenate([np.asarray(a_up), np.asarray(real)], axis=-1)
    ref = sr._patchgan(disc["scales"][1], jnp.asarray(_np_avgpool_excl(x), jnp.float32), CFG.slope)
    np.testing.assert_allclose(np.asarray(out.maps[1]), np.asarray(ref), rtol=1e-4, atol=1e-6)
    # The critic is conditional: changing a_up alone changes its value.
    other = sr.discriminator_apply(disc, CFG, 1.0 - a_up, real).values
    assert float(jnp.abs(other - out.values).max()) > 0


def test_gradient_penalty_linear_critic():
    key = jax.random.PRNGKey(3)
    k1, k2, k3 = jax.random.split(key, 3)
    real = jax.random.uniform(k1, (4, 8, 8, 3))
    fake = jax.random.uniform(k2, (4, 8, 8, 3))
    w = jax.random.normal(k3, (8, 8, 3))
    w_unit = w / jnp.linalg.norm(w)

    def linear(scale):
        return lambda x: scale * jnp.sum(x * w_unit, axis=(1, 2, 3))

    assert float(sr.gradient_penalty(linear(1.0), real, fake, key)) < 1e-8
    # Gradient norm 2 everywhere -> (2 - 1)^2 = 1 exactly; norm 0.5 -> 0.25.
    np.testing.assert_allclose(float(sr.gradient_penalty(linear(2.0), real, fake, key)), 1.0, rtol=1e-5)
    np.testing.assert_allclose(float(sr.gradient_penalty(linear(0.5), real, fake, key)), 0.25, rtol=1e-5)
    # A nonlinear critic: grad = 2x, norms vary per interpolate; compare with the closed form.
    alpha = jax.random.uniform(key, (4, 1, 1, 1))
    x_hat = alpha * real + (1 - alpha) * fake
    expect = np.mean((2 * np.linalg.norm(np.asarray(x_hat).reshape(4, -1), axis=1) - 1) ** 2)
    got = float(sr.gradient_penalty(lambda x: jnp.sum(x ** 2, axis=(1, 2, 3)), real, fake, key))
    assert got > 0.1
    np.testing.assert_allclose(got, expect, rtol=1e-5)


def test_wgan_loss_signs(gen, disc, images):
    a_up, real = images
    cfg0 = sr.Config.tiny(lambda_gp=0.0)
    fake = sr.super_resolve(gen, CFG, a_up)
    d_real = sr.discriminator_apply(disc, CFG, a_up, real).values
    d_fake = sr.discriminator_apply(disc, CFG, a_up, fake).values
    loss_d, aux = sr.critic_loss(disc, cfg0, a_up, fake, real, jax.random.PRNGKey(0))
    np.testing.assert_allclose(float(loss_d), float(jnp.sum(d_fake.mean(1)) - jnp.sum(d_real.mean(1))), rtol=1e-5)
    # With the penalty: loss = -W + lambda GP, GP >= 0.
    loss_gp, aux_gp = jax.jit(sr.critic_loss, static_argnums=1)(disc, CFG, a_up, fake, real, jax.random.PRNGKey(0))
    assert float(aux_gp["gp"]) > 0
    np.testing.assert_allclose(float(loss_gp), float(-aux_gp["wasserstein"] + 10 * aux_gp["gp"]), rtol=1e-5)
    # Generator: only the adversarial term -> L_G = -sum_p mean D_p(fake).
    cfg_adv = sr.Config.tiny(lambda_l1=0.0, lambda_perc=0.0)
    loss_g, _ = sr.generator_loss(gen, cfg_adv, disc, a_up, real)
    np.testing.assert_allclose(float(loss_g), float(-jnp.sum(d_fake.mean(1))), rtol=1e-5)
    # Direction: a few critic SGD steps widen the real-fake gap; generator steps raise D(fake).
    gd = jax.jit(jax.grad(lambda d: sr.critic_loss(d, cfg0, a_up, fake, real, jax.random.PRNGKey(0))[0]))
    d2 = disc
    for _ in range(3):
        d2 = jax.tree.map(lambda p, g: p - 1e-2 * g, d2, gd(d2))
    gap = lambda d: float(jnp.sum(sr.discriminator_apply(d, CFG, a_up, real).values
                                  - sr.discriminator_apply(d, CFG, a_up, fake).values))
    assert gap(d2) > gap(disc)
    gg = jax.jit(jax.grad(lambda g: sr.generator_loss(g, cfg_adv, disc, a_up, real)[0]))(gen)
    g2 = jax.tree.map(lambda p, g: p - 1e-2 * g, gen, gg)
    d_fake2 = sr.discriminator_apply(disc, CFG, a_up, sr.super_resolve(g2, CFG, a_up)).values
    assert float(jnp.sum(d_fake2.mean(1))) > float(jnp.sum(d_fake.mean(1)))


def test_perceptual_features_and_loss(images):
    a_up, real = images
    fn = sr.default_features_fn(CFG)
    feats = fn(real)
    assert [f.shape for f in feats] == [(B, 32, 32, 4), (B, 16, 16, 8), (B, 8, 8, 8), (B, 4, 4, 8), (B, 2, 2, 8)]
    assert all(float(f.min()) >= 0 for f in feats)                      # ReLU taps
    assert float(sr.perceptual_loss(fn, real, real, CFG.vgg_weights)) == 0.0
    assert float(sr.perceptual_loss(fn, a_up, real, CFG.vgg_weights)) > 0.0
    # Weights are applied per layer: only the last layer weighted -> the mean |diff| of relu5_1.
    fa = fn(a_up)
    np.testing.assert_allclose(float(sr.perceptual_loss(fn, a_up, real, (0, 0, 0, 0, 1.0))),
                               float(jnp.mean(jnp.abs(fa[4] - feats[4]))), rtol=1e-5)


def test_l1_mask():
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(2, 1, 6, 6, 3)).astype(np.float32)
    m = (rng.uniform(size=(1, 6, 6, 1)) > 0.5).astype(np.float32)
    ref = np.abs(a - b)[np.broadcast_to(m, a.shape) > 0].mean()
    np.testing.assert_allclose(float(sr.l1_loss(jnp.asarray(a), jnp.asarray(b), jnp.asarray(m))), ref, rtol=1e-5)
    with pytest.raises(ValueError, match="mask"):
        sr.l1_loss(jnp.asarray(a), jnp.asarray(b), jnp.ones((1, 5, 6, 1)))


def test_adam_steps_lower_l1(gen, disc, images):
    a_up, real = images
    # A learnable target: a brightness offset (the output bias can absorb it within a few steps).
    target = a_up + 0.05
    cfg = sr.Config.tiny(lambda_perc=0.0, lambda_adv=0.0, lr=1e-3)
    opt = optax.adam(cfg.lr)
    loss_fn = lambda g: sr.generator_loss(g, cfg, disc, a_up, target)[0]
    step_grad = jax.jit(jax.value_and_grad(loss_fn))
    params, state = gen, opt.init(gen)
    losses = []
    for _ in range(8):
        v, g = step_grad(params)
        losses.append(float(v))
        upd, state = opt.update(g, state, params)
        params = optax.apply_updates(params, upd)
    assert losses[-1] < 0.5 * losses[0], losses
    assert all(b < a for a, b in zip(losses, losses[1:])), losses


def test_up_block_matches_pytorch_convtranspose_reference(gen):
    # The generator's up layers must be ConvTranspose2d(k=3, stride=2, padding=1, output_padding=1):
    # out[2i + ki - 1, 2j + kj - 1] += x[i, j] @ w[ki, kj], on a (2H, 2W) canvas. Scatter by loops.
    p = gen["up"][1]                                   # (3, 3, 16, 8)
    x = np.random.default_rng(5).normal(size=(1, 4, 5, 16)).astype(np.float32)
    w = np.asarray(p["w"], np.float64)
    ref = np.zeros((1, 8 + 2, 10 + 2, 8))              # 1-pixel margin each side, cropped below
    for i in range(4):
        for j in range(5):
            for ki in range(3):
                for kj in range(3):
                    ref[0, 2 * i + ki, 2 * j + kj] += x[0, i, j] @ w[ki, kj]
    ref = ref[:, 1:9, 1:11] + np.asarray(p["b"])
    got = conv.transpose_apply(p, jnp.asarray(x), stride=2, padding=1, output_padding=1)
    np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-4, atol=1e-6)


# ---------------------------------------------------------------------------------------- train_sr & data
# One critic scale and a one-level generator keep the compilation (WGAN-GP's double backprop above all)
# to a few seconds.
TRAIN_CFG = sr.Config.tiny(n_scales=1, n_down=1, n_res=1, lr=1e-3)


def _pairs():
    rng = np.random.default_rng(7)
    coarse = rng.uniform(0.2, 0.8, (3, 8, 8, 3)).astype(np.float32)
    a_up = np.asarray(ut.upsample(jnp.asarray(coarse), 4))               # (3, 32, 32, 3)
    return a_up, a_up + 0.05                                             # learnable: a brightness offset


def _l1(g, cfg, a_up, target):
    return float(np.mean(np.abs(np.asarray(sr.super_resolve(g, cfg, jnp.asarray(a_up))) - target)))


def test_train_sr_adversarial_lowers_l1_and_moves_the_critics():
    a_up, target = _pairs()
    g0 = sr.generator_init(jax.random.PRNGKey(0), TRAIN_CFG)
    g, d, hist = sr.train_sr(jax.random.PRNGKey(1), TRAIN_CFG, a_up, target, np.ones((32, 32)), 12, n_critic=1,
                             gen_params=g0, progress=False)
    before, after = _l1(g0, TRAIN_CFG, a_up, target), _l1(g, TRAIN_CFG, a_up, target)
    assert after < 0.5 * before, (before, after)
    assert len(hist["l1"]) == 12 and np.isfinite(hist["loss_g"]).all()
    assert set(hist) >= {"loss_d", "wasserstein", "gp", "adv"} and np.all(np.asarray(hist["gp"]) > 0)
    # The critics were updated: Adam moved them away from their initialisation (train_sr's key split).
    d0 = sr.discriminator_init(jax.random.split(jax.random.PRNGKey(1), 3)[1], TRAIN_CFG)
    assert float(jnp.abs(d["scales"][0]["convs"][0]["w"] - d0["scales"][0]["convs"][0]["w"]).max()) > 1e-4


def test_train_sr_without_adversary_lowers_l1_on_crops_and_never_touches_a_critic(monkeypatch):
    a_up, target = _pairs()
    sr._sr_steps.cache_clear()           # the jitted steps are traced afresh, under the patch below

    def boom(*args, **kwargs):
        raise AssertionError("critic used")

    for name in ("discriminator_apply", "discriminator_init", "critic_loss"):
        monkeypatch.setattr(sr, name, boom)
    g0 = sr.generator_init(jax.random.PRNGKey(0), TRAIN_CFG)
    # 16 x 16 random crops of the 32 x 32 pairs; the trained generator then runs on whole images.
    g, d, hist = sr.train_sr(jax.random.PRNGKey(2), TRAIN_CFG, a_up, target, None, 12, adversarial=False,
                             crop=16, gen_params=g0, progress=False)
    before, after = _l1(g0, TRAIN_CFG, a_up, target), _l1(g, TRAIN_CFG, a_up, target)
    assert after < 0.5 * before, (before, after)
    assert d is None and len(hist["l1"]) == 12 and "loss_d" not in hist and not np.any(hist["adv"])
    with pytest.raises(AssertionError, match="critic used"):    # the patch does bite when a critic is needed
        sr.train_sr(jax.random.PRNGKey(2), TRAIN_CFG, a_up, target, None, 1, adversarial=True, progress=False)
    sr._sr_steps.cache_clear()           # drop the steps traced with the patched functions


def test_reconstruction_loss_is_generator_loss_without_adversary(gen, disc, images):
    a_up, real = images
    m = (jax.random.uniform(jax.random.PRNGKey(3), a_up.shape[:3] + (1,)) > 0.3).astype(jnp.float32)
    loss, aux = sr.reconstruction_loss(gen, CFG, a_up, real, mask=m)
    ref, ref_aux = sr.generator_loss(gen, sr.Config.tiny(lambda_adv=0.0), disc, a_up, real, mask=m)
    np.testing.assert_allclose(float(loss), float(ref), rtol=1e-5)
    # By hand: 10 * masked L1 (numpy) + 10 * perceptual.
    fake = np.asarray(sr.super_resolve(gen, CFG, a_up))
    mm = np.broadcast_to(np.asarray(m), fake.shape)
    l1 = np.abs(fake - np.asarray(real))[mm > 0].mean()
    np.testing.assert_allclose(float(aux["l1"]), l1, rtol=1e-5)
    np.testing.assert_allclose(float(loss), 10 * l1 + 10 * float(ref_aux["perceptual"]), rtol=1e-5)


def test_train_sr_validation():
    a_up, target = _pairs()
    with pytest.raises(ValueError, match="crop"):
        sr.train_sr(jax.random.PRNGKey(4), TRAIN_CFG, a_up, target, None, 1, crop=17, progress=False)
    with pytest.raises(ValueError, match="mask"):
        sr.train_sr(jax.random.PRNGKey(4), TRAIN_CFG, a_up, target, np.ones((32, 31)), 1, progress=False)
    with pytest.raises(ValueError, match="a_up and target"):
        sr.train_sr(jax.random.PRNGKey(4), TRAIN_CFG, a_up, target[:, :16], None, 1, progress=False)
    with pytest.raises(ValueError, match="finite"):
        sr.train_sr(jax.random.PRNGKey(4), TRAIN_CFG, a_up * np.nan, target, None, 1, progress=False)


def test_he_init_and_zero_output():
    """He init: conv weights with std sqrt(2 / fan_in); zero_output: the generator returns A_up exactly."""
    cfg = sr.Config.tiny(base=16, weight_init="he", zero_output=True)
    g = sr.generator_init(jax.random.PRNGKey(0), cfg)
    w = np.asarray(g["res"][0]["conv1"]["w"])
    fan_in = w.shape[0] * w.shape[1] * w.shape[2]
    assert np.std(w) == pytest.approx(np.sqrt(2.0 / fan_in), rel=0.05)
    a_up = jax.random.uniform(jax.random.PRNGKey(1), (1, 16, 16, 3))
    np.testing.assert_array_equal(np.asarray(sr.super_resolve(g, cfg, a_up)), np.asarray(a_up))
    with pytest.raises(ValueError, match="weight_init"):
        sr.Config(weight_init="xavier")
