"""The "Implicit MLP" baseline of Table 3.3 (thesis Sec. 3.3.2): a DeepSDF-style auto-decoder that
predicts the offset of each canonical point from (code, point), with no attention between points.

Network (Park et al. 2019, DeepSDF, with its reference settings): ``depth`` fully connected layers of
``width`` units, each followed by ReLU (and dropout when training with a key), then a linear layer to the
3-D offset. The input ``x = concat(z, xyz)`` (D + 3) is re-injected at layer ``skip`` (0-based, DeepSDF's
``latent_in = [4]``): that layer's input is ``concat(h, x)``, and, as in DeepSDF, the layer before it
outputs ``width - (D + 3)`` units so the concatenation is ``width`` wide. With ``weight_norm`` each hidden
layer stores ``W = g * v / ||v||`` (Salimans & Kingma 2016, norms per output unit, PyTorch's
``weight_norm(dim=0)``); init sets ``g = ||v||`` so the initial network equals its plain counterpart.

Auto-decoding. There is no encoder: each training shape i owns a code ``codes[i]`` (a parameter, drawn
from N(0, 0.01^2) as in DeepSDF) optimised jointly with the network under a ``code_reg * ||z||^2``
penalty; new shapes get codes by :func:`fit_codes` with the network frozen (our defaults: Adam, lr 5e-3, 800
steps on the L2 offset loss).

Units. Points are canonical positions and offsets targets, both in the caller's normalised units
(our normalisation: centred canonical / r_c, offsets / sigma_o).

Params::

    net/layers/k/{v, g, b}   (weight_norm)  or  net/layers/k/{w, b}     k = 0 .. depth - 1
    net/out/{w, b}           (width -> 3, plain linear as in DeepSDF)
    codes                    (n_shapes, D)

Functions taking ``cfg`` are jittable with ``cfg`` static. Training: ``facejax.train.train(make_loss_fn(cfg),
init(key, cfg, n_shapes), data, TrainConfig(...))`` with batches ``{"index", "points", "offsets"}``.
(DeepSDF uses separate learning rates for network and codes; wrap the optimiser with ``optax.multi_transform``
if that matters; the generic loop uses one.)
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float

from facejax import checks
from facejax.nn import dense

__all__ = ["Config", "CODE_INIT_STD", "init", "apply", "loss", "make_loss_fn", "fit_codes", "n_params"]

CODE_INIT_STD = 0.01  # DeepSDF (Park et al. 2019, Sec. 5): codes initialised from N(0, 0.01^2)


@dataclass(frozen=True)
class Config:
    """code: code size D (64, the Shape Transformer's; DeepSDF used 256 and the thesis's DeepSDF run 512);
    width / depth: hidden FC layers (512 x 8 [R, DeepSDF]); skip: 0-based index of the layer whose input
    gets ``concat(z, xyz)`` re-injected (4 [R, DeepSDF]; None = no skip); weight_norm: reparameterise
    hidden layers as g v / ||v|| (True [R, DeepSDF]); dropout: drop probability after every hidden ReLU,
    only when a key is given (0.0 for offsets (our choice); DeepSDF used 0.2); code_reg: weight of ||z||^2 per shape
    (1e-4 [R, DeepSDF])."""
    code: int = 64
    width: int = 512
    depth: int = 8
    skip: int | None = 4
    weight_norm: bool = True
    dropout: float = 0.0
    code_reg: float = 1e-4

    def __post_init__(self):
        for name in ("code", "width", "depth"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.skip is not None:
            if not 1 <= int(self.skip) < self.depth:
                raise ValueError(f"skip must be None or in [1, depth={self.depth}), got {self.skip}")
            if self.width <= self.code + 3:
                raise ValueError(f"with a skip, width ({self.width}) must exceed code + 3 ({self.code + 3}): "
                                 "the layer before it outputs width - (code + 3) units")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if not self.code_reg >= 0:
            raise ValueError(f"code_reg must be >= 0, got {self.code_reg}")

    @property
    def d_in(self) -> int:
        """Network input size D + 3."""
        return self.code + 3

    def layer_sizes(self) -> list[tuple[int, int]]:
        """(d_in, d_out) of each hidden layer (DeepSDF's skip bookkeeping)."""
        sizes = []
        for k in range(self.depth):
            d_in = self.d_in if k == 0 else self.width
            d_out = self.width - self.d_in if self.skip is not None and k == self.skip - 1 else self.width
            sizes.append((d_in, d_out))
        return sizes


# ------------------------------------------------------------------------------------------------- init

def init(key, cfg: Config, n_shapes: int) -> dict:
    """``{"net": ..., "codes": (n_shapes, D)}``. Hidden layers: He-uniform weights (our choice) (keeps the ReLU
    stack's activations at unit scale; DeepSDF took PyTorch's default), zero biases, ``g = ||v||``;
    output layer: Glorot-uniform, zero bias; codes ~ N(0, CODE_INIT_STD^2)."""
    if int(n_shapes) <= 0:
        raise ValueError(f"n_shapes must be positive, got {n_shapes}")
    k_net, k_codes = jax.random.split(key)
    keys = jax.random.split(k_net, cfg.depth + 1)
    layers = []
    for k, (d_in, d_out) in zip(keys[:-1], cfg.layer_sizes()):
        p = dense.init(k, d_in, d_out, w_init="he_uniform")
        if cfg.weight_norm:
            p = {"v": p["w"], "g": jnp.linalg.norm(p["w"], axis=0), "b": p["b"]}
        layers.append(p)
    net = {"layers": layers, "out": dense.init(keys[-1], cfg.width, 3)}
    codes = CODE_INIT_STD * jax.random.normal(k_codes, (int(n_shapes), cfg.code))
    return {"net": net, "codes": codes}


def n_params(params: dict) -> int:
    """Number of scalar parameters (codes included when ``params`` holds them)."""
    return sum(int(np.size(p)) for p in jax.tree.leaves(params))


# ------------------------------------------------------------------------------------------- validation

def _check_array(x, what: str) -> Array:
    x = jnp.asarray(x)
    if x.size == 0:
        raise ValueError(f"{what} is empty (shape {x.shape})")
    return checks.finite(x, what)          # concrete values only: skipped inside a jit trace


def _check_points(x, what: str) -> Array:
    return jnp.asarray(checks.points(x, what, lead=None))      # (..., M, 3), usually (B, M, 3)


def _check_net(net: dict, cfg: Config) -> None:
    layers = net.get("layers", [])
    key = "v" if cfg.weight_norm else "w"
    if len(layers) != cfg.depth or key not in layers[0]:
        found = sorted(layers[0]) if layers else []
        raise ValueError(f"net params do not match cfg: expected {cfg.depth} layers with {key!r} "
                         f"(weight_norm={cfg.weight_norm}), got {len(layers)} layers with {found}")
    if layers[0][key].shape[0] != cfg.d_in:
        raise ValueError(f"net params take inputs of size {layers[0][key].shape[0]}, but cfg.code + 3 = {cfg.d_in}")


def _codes_per_point(z, points: Array, cfg: Config) -> Array:
    z = _check_array(z, "z")
    if z.shape[-1] != cfg.code:
        raise ValueError(f"z must end in the code size {cfg.code}, got shape {z.shape}")
    if z.ndim == points.ndim - 1:                     # one code per shape: (B, D) -> (B, 1, D)
        z = z[..., None, :]
    elif z.ndim != points.ndim:
        raise ValueError(f"z must be (B, D) or (B, M, D) for points {points.shape}, got shape {z.shape}")
    target = points.shape[:-1] + (cfg.code,)
    try:
        return jnp.broadcast_to(z, target)
    except ValueError:
        raise ValueError(f"z {z.shape} does not broadcast against points {points.shape}") from None


# ------------------------------------------------------------------------------------------------ apply

def _weight(layer: dict) -> Array:
    if "v" in layer:  # weight norm, per output unit (column of the (d_in, d_out) matrix)
        return layer["g"] * layer["v"] / jnp.linalg.norm(layer["v"], axis=0)
    return layer["w"]


def _forward(net: dict, cfg: Config, x: Array, key) -> tuple[Array, list[Array]]:
    """Offsets and the input of every hidden layer (the skip layer's ends with ``x``), for tests and probes."""
    keys = jax.random.split(key, cfg.depth) if key is not None and cfg.dropout > 0 else [None] * cfg.depth
    h, inputs = x, []
    for k, (layer, dk) in enumerate(zip(net["layers"], keys)):
        if k == cfg.skip:
            h = jnp.concatenate([h, x], -1)          # DeepSDF skip: re-inject (z, xyz)
        inputs.append(h)
        h = jax.nn.relu(h @ _weight(layer) + layer["b"])
        if dk is not None:                            # inverted dropout, training only
            keep = jax.random.bernoulli(dk, 1.0 - cfg.dropout, h.shape)
            h = jnp.where(keep, h / (1.0 - cfg.dropout), 0.0)
    return dense.apply(net["out"], h), inputs


def apply(net_params: dict, cfg: Config, z: Float[Array, "*b D"] | Float[Array, "*b M D"],
          points: Float[Array, "*b M 3"], key=None) -> Float[Array, "*b M 3"]:
    """Offsets (B, M, 3) at canonical ``points`` (B, M, 3) for codes ``z`` (B, D) (one per shape) or
    (B, M, D) (one per point). Any leading batch axes work the same way. ``key`` turns dropout on
    (``cfg.dropout > 0``); None = inference."""
    _check_net(net_params, cfg)
    points = _check_points(points, "points")
    zp = _codes_per_point(z, points, cfg)
    x = jnp.concatenate([zp, points.astype(zp.dtype)], -1)
    return _forward(net_params, cfg, x, key)[0]


# ----------------------------------------------------------------------------------------------- losses

def _objective(net, cfg, z, points, offsets, key):
    """Per-shape mean squared offset error (B,) and ||z||^2 (B,)."""
    pred = apply(net, cfg, z, points, key)
    return jnp.mean((pred - offsets) ** 2, axis=(-2, -1)), jnp.sum(z ** 2, -1)


def loss(params: dict, cfg: Config, batch: dict, key=None) -> tuple[Array, dict]:
    """Auto-decoder loss: ``mean_b [ MSE_b + code_reg ||z_b||^2 ]`` with ``z_b = codes[index_b]``.

    batch: ``index`` (B,) training-shape ids, ``points`` (B, M, 3) canonical points and ``offsets``
    (B, M, 3) their target offsets (M may be a random subset each step). MSE over points and coordinates
    in normalised units (DeepSDF's clamped L1 is for SDF values; offsets use L2 like the Shape Transformer).
    Returns (loss, {"mse", "code_norm2"}) with code_norm2 the batch mean of ||z||^2.
    """
    codes = params["codes"]
    index = jnp.asarray(batch["index"])
    if index.ndim != 1 or not jnp.issubdtype(index.dtype, jnp.integer):
        raise ValueError(f"index must be (B,) integers, got shape {index.shape} dtype {index.dtype}")
    if checks.is_concrete(index) and index.size:
        # numpy, not jnp: inside a jit trace jnp.min of a closed-over array would be traced
        lo, hi = int(np.min(np.asarray(index))), int(np.max(np.asarray(index)))
        if lo < 0 or hi >= codes.shape[0]:
            raise ValueError(f"index must be in [0, {codes.shape[0]}), got range [{lo}, {hi}]")
    points = _check_points(batch["points"], "points")
    offsets = _check_points(batch["offsets"], "offsets")
    if offsets.shape != points.shape or points.shape[0] != index.shape[0]:
        raise ValueError(f"need index (B,), points and offsets (B, M, 3); got {index.shape}, {points.shape}, "
                         f"{offsets.shape}")
    mse, norm2 = _objective(params["net"], cfg, codes[index], points, offsets, key)
    mse, norm2 = jnp.mean(mse), jnp.mean(norm2)
    return mse + cfg.code_reg * norm2, {"mse": mse, "code_norm2": norm2}


def make_loss_fn(cfg: Config):
    """``loss_fn(params, batch, key) -> (loss, aux)`` for :func:`facejax.train.train`."""
    return functools.partial(_loss_for_train, cfg=cfg)


def _loss_for_train(params, batch, key, *, cfg):
    return loss(params, cfg, batch, key)


# ---------------------------------------------------------------------------------------------- fitting

def fit_codes(net_params: dict, cfg: Config, points: Float[Array, "B M 3"], offsets: Float[Array, "B M 3"],
              steps: int = 800, lr: float = 5e-3, init: Float[Array, "B D"] | None = None) -> Float[Array, "B D"]:
    """Codes (B, D) of new shapes, the network frozen (our defaults: Adam, lr 5e-3, 800 steps).

    Minimises, independently per shape, the training objective ``MSE_b + code_reg ||z_b||^2`` over
    ``points`` (B, M, 3) with target ``offsets`` (B, M, 3), starting from ``init`` (B, D) (default 0, the
    prior mean). No dropout. One jitted ``lax.scan`` of ``steps`` Adam updates.
    """
    _check_net(net_params, cfg)
    points, offsets = _check_points(points, "points"), _check_points(offsets, "offsets")
    if points.ndim != 3 or offsets.shape != points.shape:
        raise ValueError(f"points and offsets must both be (B, M, 3), got {points.shape} and {offsets.shape}")
    if int(steps) < 0 or not lr > 0:
        raise ValueError(f"need steps >= 0 and lr > 0, got steps={steps}, lr={lr}")
    B = points.shape[0]
    z0 = jnp.zeros((B, cfg.code), points.dtype) if init is None else _check_array(init, "init")
    if z0.shape != (B, cfg.code):
        raise ValueError(f"init must be ({B}, {cfg.code}), got shape {z0.shape}")
    return _adam_fit(net_params, cfg, points, offsets, z0, jnp.asarray(lr, jnp.float32), steps=int(steps))


@functools.partial(jax.jit, static_argnames=("cfg", "steps"))
def _adam_fit(net, cfg, points, offsets, z0, lr, *, steps):
    opt = optax.adam(lr)

    def objective(z):
        # Summed over shapes: shape b's gradient is that of its own objective, independent of B.
        mse, norm2 = _objective(net, cfg, z, points, offsets, None)
        return jnp.sum(mse + cfg.code_reg * norm2)

    def step(carry, _):
        z, s = carry
        g = jax.grad(objective)(z)
        upd, s = opt.update(g, s, z)
        return (optax.apply_updates(z, upd), s), None

    (z, _), _ = jax.lax.scan(step, (z0, opt.init(z0)), None, length=steps)
    return z
