"""Albedo super-resolution of the SDFM (thesis Sec. 3.2.1-3.2.2): a residual Pix2PixHD generator
``G_Res`` and multi-scale conditional PatchGAN critics trained with WGAN-GP, L1 and perceptual losses.

Images are NHWC float32 linear RGB. The coarse 256^2 UV albedo is bilinearly upscaled
(:func:`facejax.models.uv_texture.upsample`) to ``a_up`` (B, H, W, 3); the generator predicts a residual
and ``A' = a_up + G_Res(a_up)`` (:func:`super_resolve`). No normalisation layers anywhere (as in the thesis).

Params are nested dicts::

    generator:      inp, down/k, res/k/{conv1,conv2}, up/k, out       ({"w": HWIO, "b": (O,)} each)
    discriminator:  scales/p/convs/k                                   (p = 0 full resolution, 1 half, ...)
    perceptual:     convs/<name>   (VGG-19 layout conv1_1 ... conv5_1, see :func:`vgg19_init`)

Every function taking ``cfg`` is jittable with ``cfg`` static. Training (thesis Sec. 3.2.2; betas ours): Adam (lr 1e-4,
betas (0, 0.9), see :func:`optimizers`), ``cfg.n_critic`` steps of :func:`critic_loss` per step of
:func:`generator_loss`; :func:`train_sr` runs that loop, on pairs such as :func:`facejax.synth.training_data.sr_data`'s.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float
from tqdm.auto import tqdm

from facejax.nn import activations, conv, pool

__all__ = ["Config", "DiscOutput", "reflect_pad", "generator_init", "generator_apply",
           "super_resolve", "discriminator_init", "discriminator_apply", "gradient_penalty", "critic_loss",
           "generator_loss", "l1_loss", "perceptual_loss", "vgg19_init", "vgg19_features", "make_features_fn",
           "default_features_fn", "optimizers", "VGG_LAYERS", "reconstruction_loss", "train_sr"]


# ------------------------------------------------------------------------------------------------ config

@dataclass(frozen=True)
class Config:
    """Albedo-SR settings (thesis Sec. 3.2.1-3.2.2; [T] thesis, [R] our resolution).

    Generator [R, Pix2PixHD global generator, norms removed]: ``base`` channels after the 7x7 stem (64),
    ``n_down`` stride-2 downsamplings doubling channels (4), ``n_res`` residual blocks at
    ``base * 2**n_down`` channels (9). Critics: ``n_scales`` PatchGANs (3) of widths ``disc_base *
    (1, 2, 4, 8)`` (64), leaky slope 0.2. Losses: lambda_l1 = lambda_perc = 10, lambda_adv = 1,
    lambda_gp = 10, perceptual layer weights ``vgg_weights`` (1/32 ... 1). ``vgg_widths``: channels of
    the five VGG-19 stages (64, 128, 256, 512, 512 for real VGG-19 weights; smaller only for the random
    stand-in). Optimiser: Adam lr 1e-4, betas (0, 0.9), n_critic = 5. :meth:`tiny` is a cheap variant
    for tests. Generator init: ``weight_init`` "normal002" (Pix2PixHD's N(0, 0.02)) or "he" (He-normal,
    std sqrt(2 / fan_in)) [R]: Pix2PixHD's init assumes the norm layers the thesis removes; without them
    N(0, 0.02) shrinks the signal several-fold per conv (a base-16 generator's residual starts at ~6e-5)
    and Adam barely moves it in a few hundred steps. ``zero_output``: zero the last conv, so training
    starts from A' = A_up exactly.
    """
    base: int = 64
    n_down: int = 4
    n_res: int = 9
    n_scales: int = 3
    disc_base: int = 64
    slope: float = 0.2
    lambda_l1: float = 10.0
    lambda_perc: float = 10.0
    lambda_adv: float = 1.0
    lambda_gp: float = 10.0
    vgg_widths: tuple[int, ...] = (64, 128, 256, 512, 512)
    vgg_weights: tuple[float, ...] = (1 / 32, 1 / 16, 1 / 8, 1 / 4, 1.0)
    lr: float = 1e-4
    betas: tuple[float, float] = (0.0, 0.9)
    n_critic: int = 5
    weight_init: str = "normal002"
    zero_output: bool = False

    def __post_init__(self):
        for name in ("base", "n_down", "n_scales", "disc_base", "n_critic"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.n_res < 0:
            raise ValueError(f"n_res must be >= 0, got {self.n_res}")
        for name in ("lambda_l1", "lambda_perc", "lambda_adv", "lambda_gp", "slope"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if len(self.vgg_widths) != 5 or len(self.vgg_weights) != 5 or min(self.vgg_widths) <= 0:
            raise ValueError(f"vgg_widths and vgg_weights need 5 entries (positive widths), got "
                             f"{self.vgg_widths} and {self.vgg_weights}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.weight_init not in ("normal002", "he"):
            raise ValueError(f"weight_init must be 'normal002' or 'he', got {self.weight_init!r}")

    @classmethod
    def tiny(cls, **overrides) -> "Config":
        """A small configuration for tests and smoke runs (base 8, 2 downsamplings, 2 residual blocks)."""
        kw = dict(base=8, n_down=2, n_res=2, disc_base=8, vgg_widths=(4, 8, 8, 8, 8))
        kw.update(overrides)
        return cls(**kw)

    @property
    def bottleneck(self) -> int:
        """Channels of the residual blocks: base * 2**n_down (1024 for the defaults)."""
        return self.base * 2 ** self.n_down


def _normal002(key, shape, fan_in, fan_out, dtype=jnp.float32):
    # Pix2PixHD's weights_init: conv weights N(0, 0.02), biases zero.
    return 0.02 * jax.random.normal(key, shape, dtype)


def _he(key, shape, fan_in, fan_out, dtype=jnp.float32):
    return jnp.sqrt(2.0 / fan_in) * jax.random.normal(key, shape, dtype)


def _conv_init(key, cin: int, cout: int, k: int, w_init=_normal002) -> dict:
    return conv.init(key, cin, cout, k, w_init=w_init)


# ----------------------------------------------------------------------------------------------- helpers

def reflect_pad(x: Float[Array, "b h w c"], p: int) -> Float[Array, "b h2 w2 c"]:
    """Reflection padding by ``p`` pixels on each spatial side (PyTorch's ReflectionPad2d, edge pixel not
    repeated): (B, H, W, C) -> (B, H + 2p, W + 2p, C). Needs p < H and p < W."""
    if x.ndim != 4:
        raise ValueError(f"x must be NHWC (B, H, W, C), got shape {x.shape}")
    if p >= x.shape[1] or p >= x.shape[2]:
        raise ValueError(f"reflection padding {p} needs H, W > {p}, got {x.shape[1:3]}")
    return jnp.pad(x, ((0, 0), (p, p), (p, p), (0, 0)), mode="reflect")


def _check_image(x, name: str, channels: int = 3) -> None:
    if getattr(x, "ndim", None) != 4 or x.shape[-1] != channels:
        raise ValueError(f"{name} must be (B, H, W, {channels}), got shape {getattr(x, 'shape', None)}")


# --------------------------------------------------------------------------------------------- generator

def generator_init(key, cfg: Config) -> dict:
    """Conv weights by ``cfg.weight_init`` (default N(0, 0.02)) and zero biases for ``G_Res`` (Pix2PixHD's init).

    inp: 7x7 3->base; down/k: 3x3 base 2^k -> base 2^(k+1); res/k/conv{1,2}: 3x3 at ``cfg.bottleneck``;
    up/k: transposed 3x3 halving channels (kernel (3, 3, in, out)); out: 7x7 base -> 3.
    """
    w = _normal002 if cfg.weight_init == "normal002" else _he
    keys = iter(jax.random.split(key, 2 + 2 * cfg.n_down + 2 * cfg.n_res))
    c = cfg.base
    params = {"inp": _conv_init(next(keys), 3, c, 7, w), "down": [], "res": [], "up": []}
    for _ in range(cfg.n_down):
        params["down"].append(_conv_init(next(keys), c, 2 * c, 3, w))
        c *= 2
    for _ in range(cfg.n_res):
        params["res"].append({"conv1": _conv_init(next(keys), c, c, 3, w), "conv2": _conv_init(next(keys), c, c, 3, w)})
    for _ in range(cfg.n_down):
        params["up"].append(conv.transpose_init(next(keys), c, c // 2, 3, w_init=w))
        c //= 2
    params["out"] = _conv_init(next(keys), c, 3, 7, w)
    if cfg.zero_output:
        params["out"] = jax.tree.map(jnp.zeros_like, params["out"])
    return params


def generator_apply(params: dict, cfg: Config, a_up: Float[Array, "b h w 3"]) -> Float[Array, "b h w 3"]:
    """The residual ``A_res = G_Res(a_up)`` (B, H, W, 3); H and W must be multiples of 2**n_down.

    Fully convolutional: any such size works. Layout (Pix2PixHD's, norms removed): ReflectionPad3 + Conv7x7 + ReLU;
    n_down x [Conv3x3 s2 p1 + ReLU]; n_res x [RefPad1-Conv3x3-ReLU-RefPad1-Conv3x3 + identity];
    n_down x [ConvTranspose3x3 s2 p1 output_padding 1 + ReLU]; ReflectionPad3 + Conv7x7 -> 3, linear.
    """
    _check_image(a_up, "a_up")
    m = 2 ** cfg.n_down
    if a_up.shape[1] % m or a_up.shape[2] % m:
        raise ValueError(f"a_up height and width must be multiples of 2**n_down = {m}, got {a_up.shape[1:3]}")
    relu = activations.relu
    h = relu(conv.apply(params["inp"], reflect_pad(a_up, 3), padding="VALID"))
    for p in params["down"]:
        h = relu(conv.apply(p, h, stride=2, padding=1))
    for p in params["res"]:
        r = relu(conv.apply(p["conv1"], reflect_pad(h, 1), padding="VALID"))
        h = h + conv.apply(p["conv2"], reflect_pad(r, 1), padding="VALID")
    for p in params["up"]:
        # (H - 1) 2 + 3 - 2 + 1 = 2H: exactly doubles, as PyTorch's ConvTranspose2d(3, 2, 1, 1).
        h = relu(conv.transpose_apply(p, h, stride=2, padding=1, output_padding=1))
    return conv.apply(params["out"], reflect_pad(h, 3), padding="VALID")


def super_resolve(params: dict, cfg: Config, a_up: Float[Array, "b h w 3"]) -> Float[Array, "b h w 3"]:
    """``A' = a_up + G_Res(a_up)`` (thesis Sec. 3.2.1), (B, H, W, 3) linear RGB."""
    return a_up + generator_apply(params, cfg, a_up)


# ----------------------------------------------------------------------------------------- discriminator

class DiscOutput(NamedTuple):
    """Critic outputs. ``maps[p]``: (B, h_p, w_p, 1) patch map of scale p (0 = full resolution);
    ``values``: (P, B), the mean of each map (the critic value D_p of each sample)."""
    maps: list
    values: Array


def _disc_widths(cfg: Config) -> list[int]:
    b = cfg.disc_base
    return [b, 2 * b, 4 * b, 8 * b, 1]


_DISC_STRIDES = (2, 2, 2, 1, 1)


def discriminator_init(key, cfg: Config) -> dict:
    """``cfg.n_scales`` PatchGANs, each five 4x4 convs 6 -> d, 2d, 4d, 8d -> 1 (d = disc_base), N(0, 0.02)."""
    params = {"scales": []}
    for ks in jax.random.split(key, cfg.n_scales):
        cin, convs = 6, []
        for k, cout in zip(jax.random.split(ks, 5), _disc_widths(cfg)):
            convs.append(_conv_init(k, cin, cout, 4))
            cin = cout
        params["scales"].append({"convs": convs})
    return params


def _patchgan(p: dict, x, slope: float):
    n = len(p["convs"])
    for i, (c, s) in enumerate(zip(p["convs"], _DISC_STRIDES)):
        x = conv.apply(c, x, stride=s, padding=2)
        if i < n - 1:  # no activation after the last conv: a WGAN critic outputs unbounded scores
            x = activations.leaky_relu(x, slope)
    return x


def _downsample(x):
    # Pix2PixHD: AvgPool2d(3, stride=2, padding=1, count_include_pad=False).
    return pool.avg_pool(x, 3, 2, padding=1, count_include_pad=False)


def discriminator_apply(params: dict, cfg: Config, a_up: Float[Array, "b h w 3"],
                        texture: Float[Array, "b h w 3"]) -> DiscOutput:
    """Conditional multi-scale critics on ``concat(a_up, texture)`` (B, H, W, 6) (thesis Sec. 3.2.1).

    Scale p sees the input average-pooled p times (3x3, stride 2, padding 1 excluded from the mean).
    Each conv has padding 2, so a map is (B, ~H / 2^(p+3) + 3, ..., 1). No norm, no sigmoid.
    """
    _check_image(a_up, "a_up")
    _check_image(texture, "texture")
    if a_up.shape != texture.shape:
        raise ValueError(f"a_up {a_up.shape} and texture {texture.shape} must have the same shape")
    if len(params["scales"]) != cfg.n_scales:
        raise ValueError(f"params hold {len(params['scales'])} scales, cfg.n_scales = {cfg.n_scales}")
    x = jnp.concatenate([a_up, texture], axis=-1)
    maps = []
    for i, p in enumerate(params["scales"]):
        if i:
            x = _downsample(x)
        maps.append(_patchgan(p, x, cfg.slope))
    values = jnp.stack([jnp.mean(m, axis=(1, 2, 3)) for m in maps])
    return DiscOutput(maps, values)


# ------------------------------------------------------------------------------------------------ losses

def gradient_penalty(critic_fn: Callable[[Array], Array], real: Float[Array, "b h w c"],
                     fake: Float[Array, "b h w c"], key) -> Float[Array, ""]:
    """WGAN-GP term ``E[(||grad_x D(x)||_2 - 1)^2]`` at ``x = alpha real + (1 - alpha) fake``,
    alpha ~ U[0, 1] per sample (Gulrajani et al. 2017).

    ``critic_fn`` maps a batch (B, H, W, C) to per-sample scores (B,) with samples independent of each
    other (true of these norm-free critics), so the gradient of their sum gives every sample's gradient.
    The fake is treated as a constant (no gradient flows into the generator from this term).
    """
    if real.shape != fake.shape:
        raise ValueError(f"real {real.shape} and fake {fake.shape} must have the same shape")
    fake = jax.lax.stop_gradient(fake)
    alpha = jax.random.uniform(key, (real.shape[0],) + (1,) * (real.ndim - 1), real.dtype)
    x_hat = alpha * real + (1.0 - alpha) * fake
    g = jax.grad(lambda x: jnp.sum(critic_fn(x)))(x_hat)
    # Small epsilon inside the root keeps the gradient of the norm finite at g = 0.
    norms = jnp.sqrt(jnp.sum(g ** 2, axis=tuple(range(1, g.ndim))) + 1e-12)
    return jnp.mean((norms - 1.0) ** 2)


def _masked(x, mask):
    return x if mask is None else x * mask


def _check_mask(mask, ref) -> None:
    if mask is not None and (mask.ndim != 4 or mask.shape[:3] != ref.shape[:3] or mask.shape[3] not in (1, 3)):
        raise ValueError(f"mask must be (B, H, W, 1) or (B, H, W, 3) matching {ref.shape[:3]}, got {mask.shape}")


def critic_loss(disc_params: dict, cfg: Config, a_up: Float[Array, "b h w 3"], fake: Float[Array, "b h w 3"],
                real: Float[Array, "b h w 3"], key, mask: Float[Array, "b h w 1"] | None = None
                ) -> tuple[Array, dict]:
    """``sum_p L_D_p`` (WGAN-GP, thesis Sec. 3.2.2): ``mean D_p(a_up, fake) - mean D_p(a_up, real) + lambda_gp GP_p``.

    ``fake`` is the generator output A' (gradient stopped here), ``real`` the ground truth A_GT. With a
    chart ``mask`` (1 inside UV charts) both textures are multiplied by it, so texels outside charts
    carry no signal. Returns (loss, {"wasserstein": sum_p (mean D_p(real) - mean D_p(fake)), "gp": sum_p GP_p}).
    One alpha draw is shared by the scales (each critic still gets the expectation it needs).
    """
    _check_mask(mask, real)
    fake = _masked(jax.lax.stop_gradient(fake), mask)
    real = _masked(real, mask)
    d_fake = discriminator_apply(disc_params, cfg, a_up, fake).values      # (P, B)
    d_real = discriminator_apply(disc_params, cfg, a_up, real).values
    gp = jnp.zeros(())
    for p in range(cfg.n_scales if cfg.lambda_gp else 0):  # skip the double backprop when unweighted
        critic = lambda x, p=p: discriminator_apply(disc_params, cfg, a_up, x).values[p]
        gp = gp + gradient_penalty(critic, real, fake, key)
    w_dist = jnp.sum(jnp.mean(d_real, axis=1) - jnp.mean(d_fake, axis=1))
    return -w_dist + cfg.lambda_gp * gp, {"wasserstein": w_dist, "gp": gp}


def l1_loss(pred: Float[Array, "b h w c"], target: Float[Array, "b h w c"],
            mask: Float[Array, "b h w 1"] | None = None) -> Float[Array, ""]:
    """Mean absolute error; with ``mask`` the mean over masked-in texels (and channels) only."""
    if pred.shape != target.shape:
        raise ValueError(f"pred {pred.shape} and target {target.shape} must have the same shape")
    err = jnp.abs(pred - target)
    if mask is None:
        return jnp.mean(err)
    _check_mask(mask, pred)
    m = jnp.broadcast_to(mask, err.shape)
    return jnp.sum(err * m) / jnp.maximum(jnp.sum(m), 1.0)


def perceptual_loss(features_fn: Callable[[Array], Sequence[Array]], pred: Float[Array, "b h w 3"],
                    target: Float[Array, "b h w 3"], weights: Sequence[float]) -> Float[Array, ""]:
    """``sum_l w_l mean|phi_l(pred) - phi_l(target)|`` with ``features_fn`` the list phi_1..phi_L (thesis Sec. 3.2.2).

    The target's features are constants (gradient stopped): the feature network is frozen.
    """
    fp, ft = features_fn(pred), features_fn(target)
    if len(fp) != len(weights):
        raise ValueError(f"features_fn gave {len(fp)} feature maps, expected {len(weights)} (one per weight)")
    return sum(w * jnp.mean(jnp.abs(a - jax.lax.stop_gradient(b))) for w, a, b in zip(weights, fp, ft))


def generator_loss(gen_params: dict, cfg: Config, disc_params: dict, a_up: Float[Array, "b h w 3"],
                   real: Float[Array, "b h w 3"], features_fn: Callable[[Array], Sequence[Array]] | None = None,
                   mask: Float[Array, "b h w 1"] | None = None) -> tuple[Array, dict]:
    """``L_G = lambda_1 L1 + lambda_perc perceptual - lambda_adv sum_p mean D_p(a_up, A')`` (thesis Sec. 3.2.2).

    ``features_fn``: image (B, H, W, 3) -> list of 5 feature maps (e.g. :func:`make_features_fn` over real
    VGG-19 weights loaded from a local file); ``None`` uses :func:`default_features_fn` (random weights,
    a stand-in). With ``mask`` the L1 is averaged inside the charts and the perceptual and adversarial
    terms see masked textures. Gradients flow into ``gen_params`` only if the caller differentiates them;
    ``disc_params`` should be held fixed by the caller. Returns (loss, {"l1", "perceptual", "adv"}).
    """
    fake_m, l1, perc = _reconstruction_terms(gen_params, cfg, a_up, real, features_fn, mask)
    adv = jnp.sum(jnp.mean(discriminator_apply(disc_params, cfg, a_up, fake_m).values, axis=1))
    total = cfg.lambda_l1 * l1 + cfg.lambda_perc * perc - cfg.lambda_adv * adv
    return total, {"l1": l1, "perceptual": perc, "adv": adv}


def _reconstruction_terms(gen_params, cfg, a_up, real, features_fn, mask):
    """(masked fake, L1, perceptual) shared by the generator's adversarial and plain losses."""
    _check_image(real, "real")
    _check_mask(mask, real)
    if features_fn is None:
        features_fn = default_features_fn(cfg)
    fake = super_resolve(gen_params, cfg, a_up)
    l1 = l1_loss(fake, real, mask)
    fake_m = _masked(fake, mask)
    perc = (perceptual_loss(features_fn, fake_m, _masked(real, mask), cfg.vgg_weights)
            if cfg.lambda_perc else jnp.zeros(()))
    return fake_m, l1, perc


# ----------------------------------------------------------------------------- perceptual feature network

# VGG-19 convolutions up to relu5_1, grouped by stage; a 2x2 max pool precedes stages 2-5. The tap of
# stage s is the ReLU after its first conv (relu{s}_1), as in Pix2PixHD's VGGLoss.
VGG_LAYERS = (("conv1_1",), ("conv1_2", "conv2_1"), ("conv2_2", "conv3_1"),
              ("conv3_2", "conv3_3", "conv3_4", "conv4_1"), ("conv4_2", "conv4_3", "conv4_4", "conv5_1"))
_IMAGENET_MEAN = jnp.array([0.485, 0.456, 0.406], jnp.float32)
_IMAGENET_STD = jnp.array([0.229, 0.224, 0.225], jnp.float32)


def _vgg_channels(widths):
    # Output channels of each named conv: convS_k has widths[S - 1] channels.
    return {name: widths[int(name[4]) - 1] for stage in VGG_LAYERS for name in stage}


def vgg19_init(key, widths: Sequence[int] = (64, 128, 256, 512, 512)) -> dict:
    """Random He-normal weights in the VGG-19 layout (3x3 convs up to conv5_1): ``{"convs": {name: conv}}``.

    A stand-in: the thesis uses ImageNet-trained VGG-19, whose weights must be loaded from a local file
    into this same dict layout (HWIO kernels) - nothing is downloaded. Random ReLU conv features still
    make a useful multi-scale image metric (they respond to local structure and edges at 5 receptive-field
    sizes), which is what the tests and smoke runs need.
    """
    chans = _vgg_channels(tuple(widths))
    names = [n for stage in VGG_LAYERS for n in stage]
    params, cin = {}, 3
    for k, name in zip(jax.random.split(key, len(names)), names):
        params[name] = conv.init(k, cin, chans[name], 3, w_init="he_normal")
        cin = chans[name]
    return {"convs": params}


def vgg19_features(params: dict, image: Float[Array, "b h w 3"]) -> list[Array]:
    """[relu1_1, relu2_1, relu3_1, relu4_1, relu5_1] of ``image`` (B, H, W, 3) in [0, 1]; stage s is at
    1/2^(s-1) resolution. Input normalised by the ImageNet mean/std (our choice)."""
    _check_image(image, "image")
    x = (image - _IMAGENET_MEAN) / _IMAGENET_STD
    feats = []
    for s, stage in enumerate(VGG_LAYERS):
        if s:
            x = pool.max_pool(x, 2)
        for name in stage:
            x = activations.relu(conv.apply(params["convs"][name], x, padding=1))
        feats.append(x)
    return feats


def make_features_fn(vgg_params: dict) -> Callable[[Array], list[Array]]:
    """``image -> vgg19_features(vgg_params, image)`` (frozen weights closed over)."""
    return functools.partial(vgg19_features, vgg_params)


@functools.lru_cache(maxsize=8)
def default_features_fn(cfg: Config) -> Callable[[Array], list[Array]]:
    """The stand-in perceptual network: VGG-19 layout of widths ``cfg.vgg_widths`` with fixed random
    weights (key 0). See :func:`vgg19_init` for why; pass real weights through :func:`make_features_fn`."""
    # Concrete even when first called under jit: a cached tracer would leak into later traces.
    with jax.ensure_compile_time_eval():
        params = vgg19_init(jax.random.PRNGKey(0), cfg.vgg_widths)
    return make_features_fn(params)


def optimizers(cfg: Config) -> tuple[optax.GradientTransformation, optax.GradientTransformation]:
    """(generator, critic) Adam optimisers, lr ``cfg.lr`` and betas ``cfg.betas`` (thesis Sec. 3.2.2)."""
    b1, b2 = cfg.betas
    return optax.adam(cfg.lr, b1=b1, b2=b2), optax.adam(cfg.lr, b1=b1, b2=b2)


# -------------------------------------------------------------------------------------------- training

def reconstruction_loss(gen_params: dict, cfg: Config, a_up: Float[Array, "b h w 3"], real: Float[Array, "b h w 3"],
                        features_fn: Callable[[Array], Sequence[Array]] | None = None,
                        mask: Float[Array, "b h w 1"] | None = None) -> tuple[Array, dict]:
    """:func:`generator_loss` without its adversarial term: ``lambda_1 L1 + lambda_perc perceptual``, with
    the same masking, and no critic evaluated at all. Returns (loss, {"l1", "perceptual", "adv": 0})."""
    _, l1, perc = _reconstruction_terms(gen_params, cfg, a_up, real, features_fn, mask)
    return cfg.lambda_l1 * l1 + cfg.lambda_perc * perc, {"l1": l1, "perceptual": perc, "adv": jnp.zeros(())}


@functools.lru_cache(maxsize=16)
def _sr_steps(cfg: Config, features_fn: Callable, adversarial: bool):
    """Jitted (generator step, critic step) for one setting; cached so repeated runs reuse compilations."""
    opt_g, opt_d = optimizers(cfg)

    def g_loss(g, d, a_up, real, mask):
        if adversarial:
            return generator_loss(g, cfg, d, a_up, real, features_fn, mask)
        return reconstruction_loss(g, cfg, a_up, real, features_fn, mask)

    @jax.jit
    def gen_step(g, g_state, d, a_up, real, mask):
        (loss, aux), grads = jax.value_and_grad(g_loss, has_aux=True)(g, d, a_up, real, mask)
        updates, g_state = opt_g.update(grads, g_state, g)
        return optax.apply_updates(g, updates), g_state, dict(aux, loss_g=loss)

    @jax.jit
    def critic_step(d, d_state, g, a_up, real, mask, key):
        fake = super_resolve(g, cfg, a_up)
        (loss, aux), grads = jax.value_and_grad(critic_loss, has_aux=True)(d, cfg, a_up, fake, real, key, mask)
        updates, d_state = opt_d.update(grads, d_state, d)
        return optax.apply_updates(d, updates), d_state, dict(aux, loss_d=loss)

    return opt_g, opt_d, gen_step, critic_step


def _batch_mask(mask, shape) -> np.ndarray | None:
    # Accept one (H, W) / (H, W, 1) chart mask for all pairs, or per pair (N, H, W) / (N, H, W, 1).
    if mask is None:
        return None
    m = np.asarray(mask, np.float32)
    n, h, w = shape[:3]
    if m.shape == (h, w, 1):
        m = m[..., 0]
    if m.shape == (h, w):
        m = np.broadcast_to(m, (n, h, w))
    if m.shape == (n, h, w):
        m = m[..., None]
    if m.shape != (n, h, w, 1):
        raise ValueError(f"mask must be (H, W), (H, W, 1), (N, H, W) or (N, H, W, 1) for images {shape}, "
                         f"got {np.shape(mask)}")
    return m


def train_sr(key, cfg: Config, a_up: Float[np.ndarray, "n h w 3"], target: Float[np.ndarray, "n h w 3"],
             mask=None, steps: int = 1000, *, adversarial: bool = True, n_critic: int | None = None,
             features_fn: Callable[[Array], Sequence[Array]] | None = None, batch_size: int = 2,
             crop: int | None = None, gen_params: dict | None = None, disc_params: dict | None = None,
             progress: bool = True) -> tuple[dict, dict | None, dict]:
    """Train ``G_Res`` (and the critics) on pairs ``a_up`` -> ``target`` (N, H, W, 3) (thesis Sec. 3.2.2).

    Each of ``steps`` generator updates (Adam, :func:`optimizers`) minimises :func:`generator_loss` on a
    random batch of ``batch_size`` pairs; with ``adversarial`` it is preceded by ``n_critic`` (default
    ``cfg.n_critic``) WGAN-GP updates of the critics (:func:`critic_loss`), each on a fresh batch
    (Gulrajani et al. 2017, Alg. 1). ``adversarial=False`` trains L1 + perceptual only
    (:func:`reconstruction_loss`): no critic is created or evaluated and ``disc_params`` comes back None.
    ``mask``: chart mask (H, W), (H, W, 1), (N, H, W) or (N, H, W, 1), 1 inside the charts (losses are
    restricted to it).
    ``crop``: train on random ``crop x crop`` windows (a multiple of 2**n_down; the generator is fully
    convolutional), much cheaper than whole textures. ``gen_params`` / ``disc_params``: start from these
    instead of fresh initialisations. ``features_fn``: the perceptual network (default
    :func:`default_features_fn`, random weights).

    Returns ``(gen_params, disc_params, history)``; history holds one entry per generator step of
    "l1", "perceptual", "adv", "loss_g" and, when adversarial, the last critic step's "loss_d",
    "wasserstein", "gp". Deterministic for a key. Raises FloatingPointError on a non-finite loss.
    """
    a_up, target = np.asarray(a_up, np.float32), np.asarray(target, np.float32)
    if a_up.ndim != 4 or a_up.shape[-1] != 3 or target.shape != a_up.shape:
        raise ValueError(f"a_up and target must both be (N, H, W, 3), got {a_up.shape} and {target.shape}")
    if not (np.isfinite(a_up).all() and np.isfinite(target).all()):
        raise ValueError("a_up and target must be finite (found NaN or inf)")
    m = _batch_mask(mask, a_up.shape)
    n, h, w = a_up.shape[:3]
    n_critic = cfg.n_critic if n_critic is None else n_critic
    if steps < 0 or batch_size < 1 or (adversarial and n_critic < 1):
        raise ValueError(f"need steps >= 0, batch_size >= 1, n_critic >= 1; got {steps}, {batch_size}, {n_critic}")
    size = 2 ** cfg.n_down
    c = crop
    if c is not None and (c < size or c % size or c > min(h, w)):
        raise ValueError(f"crop must be a multiple of 2**n_down = {size} and <= {min(h, w)}, got {crop}")
    if c is None and (h % size or w % size):
        raise ValueError(f"image height and width must be multiples of 2**n_down = {size}, got {(h, w)}")
    if features_fn is None:
        features_fn = default_features_fn(cfg)
    opt_g, opt_d, gen_step, critic_step = _sr_steps(cfg, features_fn, bool(adversarial))

    k_gen, k_disc, k_loop = jax.random.split(key, 3)
    g = generator_init(k_gen, cfg) if gen_params is None else gen_params
    d = None
    if adversarial:
        d = discriminator_init(k_disc, cfg) if disc_params is None else disc_params
    g_state = opt_g.init(g)
    d_state = opt_d.init(d) if adversarial else None
    # Host-side batch / crop draws (numpy indexing of host arrays), seeded from the key.
    rng = np.random.default_rng(int(jax.random.randint(k_loop, (), 0, np.iinfo(np.int32).max)))

    def sample():
        idx = rng.integers(0, n, batch_size)
        if c is None:
            sl = [(i, slice(None), slice(None)) for i in idx]
        else:
            ys, xs = rng.integers(0, h - c + 1, batch_size), rng.integers(0, w - c + 1, batch_size)
            sl = [(i, slice(y, y + c), slice(x, x + c)) for i, y, x in zip(idx, ys, xs)]
        pick = lambda arr: None if arr is None else jnp.asarray(np.stack([arr[s] for s in sl]))   # noqa: E731
        return pick(a_up), pick(target), pick(m)

    history: dict[str, list[float]] = {}
    bar = tqdm(range(steps), disable=not progress, desc="albedo SR" + (" (adv)" if adversarial else ""))
    for step in bar:
        aux = {}
        if adversarial:
            for j in range(n_critic):
                k_gp = jax.random.fold_in(k_loop, step * n_critic + j)
                d, d_state, aux_d = critic_step(d, d_state, g, *sample(), k_gp)
            aux.update(aux_d)
        g, g_state, aux_g = gen_step(g, g_state, d, *sample())
        aux.update(aux_g)
        for name, value in aux.items():
            history.setdefault(name, []).append(float(value))
        if not all(np.isfinite(history[k][-1]) for k in aux):
            raise FloatingPointError(f"non-finite SR loss at generator step {step}: "
                                     f"{ {k: history[k][-1] for k in aux} }")
        if progress:
            bar.set_postfix(l1=f"{history['l1'][-1]:.4f}")
    return g, d, history
