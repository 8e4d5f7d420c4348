"""Shape Transformer: a topology-independent 3-D shape autoencoder with XCiT attention (thesis Sec. 3.3).

A *canonical shape* gives a continuous domain of 3-D query points; a *code* says how to deform it. The
**encoder** maps canonical points and their offsets to a target shape, in any number and order, to a
code; the **decoder** maps a code and any set of canonical query points to one offset per point:

    tokens_n = concat(PosMLP_enc(c_n), OffsetMLP(o_n))                        (Sec. 3.3.1)
    z        = Linear(LN(XCiT^4([q0, tokens])_0))                             q0 a learned query token
    u_m      = PosMLP_dec(q_m);  U_b = XCiT_b(U_{b-1} * s_b(z))               (Sec. 3.3.1, style-modulated)
    offset_m = sigma_o * ResMLP(LN(U_4))_m

XCA (cross-covariance attention) couples tokens only through sums over tokens, so cost and memory are
linear in the number of points, and a point set of any size can be decoded **chunk by chunk, exactly**:
per block, the sums are accumulated over chunks before the chunks are transformed (``mode="exact"``).
``mode="independent"`` is the thesis's cheaper scheme: a random partition into chunks, each its own
attention context.

Everything public is in millimetres; the model works in normalised units (canonical centred and divided
by its RMS radius, offsets divided by their RMS), stored in ``params["norm"]`` and never trained.

Codes: (B, D) one per shape; (B, blocks, D) one per decoder block (style mixing); (B, M, D) one per
query point (local codes); (B, blocks, M, D) both.

The identity/expression **disentangled** variant (thesis Sec. 3.3.2) splits the code in halves: the identity half
is the encoder's code of the subject's neutral (so every expression of a subject shares it by
construction) and the expression half is an MLP of the blendweights (``expression_source="blendweights"``)
or the second half of the encoder's code of the target (``"encoder"``, for data without blendweights).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from facejax import checks
from facejax.nn import dense, mlp, norm, xca, xcit

__all__ = ["Config", "Normaliser", "init", "n_params", "prepare_dataset", "normaliser_for", "with_normaliser",
           "encode", "decode", "apply", "identity_code", "expression_code", "disentangled_code",
           "loss", "make_loss_fn", "make_sampler", "calibrate_batchnorm", "DECODE_MODES"]

DECODE_MODES = ("exact", "independent")
_BLOCK_INIT = "trunc_normal"   # XCiT: linear layers in the blocks ~ trunc-normal, std 0.02 (XCiT's init)
_MLP_INIT = "glorot_uniform"   # point / style / output MLPs: four 0.02-std layers in a row would start with
                               # a vanishing signal (no norm layer between them) (our choice)


@dataclass(frozen=True)
class Config:
    """Architecture (thesis Sec. 3.3.1; defaults = the face / hand models: C = D = 64).

    width: token width C. code: code size D (the disentangled variant uses D = width, split in halves).
    heads: XCA heads. blocks: XCiT blocks in the encoder and in the decoder. mlp_ratio: block MLP hidden /
    C. lpi: "dense" | "depthwise" | "linear" (:mod:`facejax.nn.xcit`). point_depth: layers of the position
    and offset MLPs. style_depth: layers of each style MLP (the first style_depth - 1 shared by all
    blocks). out_depth: layers of the residual output MLP. concat_positions: concatenate the encoder's
    position and offset features (each C/2) rather than add them (each C) (Appendix A.1.3).
    disentangled / n_blend / expression_source: see the module docstring.
    """
    width: int = 64
    code: int = 64
    heads: int = 4
    blocks: int = 4
    mlp_ratio: float = 4.0
    lpi: str = "dense"
    point_depth: int = 4
    style_depth: int = 5
    out_depth: int = 4
    concat_positions: bool = True
    disentangled: bool = False
    n_blend: int = 24
    expression_source: str = "blendweights"
    ln_eps: float = 1e-6

    def __post_init__(self):
        if self.width <= 0 or self.code <= 0 or self.blocks <= 0:
            raise ValueError(f"width, code and blocks must be positive, got {self.width}, {self.code}, {self.blocks}")
        if self.width % self.heads:
            raise ValueError(f"heads={self.heads} must divide width={self.width}")
        if self.concat_positions and self.width % 2:
            raise ValueError(f"concatenated position/offset features need an even width, got {self.width}")
        if min(self.point_depth, self.style_depth, self.out_depth) < 2:
            raise ValueError("point_depth, style_depth and out_depth must be at least 2")
        if self.expression_source not in ("blendweights", "encoder"):
            raise ValueError(f"expression_source must be 'blendweights' or 'encoder', got {self.expression_source!r}")
        if self.disentangled and (self.code != self.width or self.width % 2):
            raise ValueError(f"the disentangled variant needs an even code == width, got code={self.code}, "
                             f"width={self.width}")

    @property
    def n_id(self) -> int:
        """Identity half of a disentangled code."""
        return self.code // 2

    @property
    def encoder_out(self) -> int:
        """Size of the encoder's output: the whole code, or the identity half (disentangled, blendweights)."""
        if self.disentangled and self.expression_source == "blendweights":
            return self.n_id
        return self.code


class Normaliser(NamedTuple):
    """Canonical centroid (3,) mm, canonical RMS radius (mm) and RMS of the training offsets (mm)."""
    centre: np.ndarray
    radius: float
    offset_scale: float


# --- init ------------------------------------------------------------------------------------------------

def _point_mlp(key, d_in: int, width: int, depth: int) -> dict:
    return mlp.init(key, [d_in] + [width] * depth, w_init=_MLP_INIT)


def init(key, cfg: Config, normaliser: Normaliser | None = None) -> dict:
    """Parameters of the model (a nested dict); ``normaliser`` (from :func:`prepare_dataset`) defaults to
    the identity (centre 0, radius 1, offset scale 1)."""
    c = cfg.width
    ks = iter(jax.random.split(key, 16 + 2 * cfg.blocks))
    half = c // 2 if cfg.concat_positions else c
    block = lambda k: xcit.init(k, c, heads=cfg.heads, mlp_ratio=cfg.mlp_ratio, lpi=cfg.lpi,  # noqa: E731
                                w_init=_BLOCK_INIT)
    encoder = {
        "pos": _point_mlp(next(ks), 3, half, cfg.point_depth),
        "offset": _point_mlp(next(ks), 3, half, cfg.point_depth),
        "query": 0.02 * jax.random.truncated_normal(next(ks), -2.0, 2.0, (c,)),
        "blocks": [block(next(ks)) for _ in range(cfg.blocks)],
        "head_norm": norm.layer_init(c),
        "head": dense.init(next(ks), c, cfg.encoder_out, w_init=_BLOCK_INIT),
    }
    heads = []
    for _ in range(cfg.blocks):
        h = dense.init(next(ks), c, c, w_init=_BLOCK_INIT)
        heads.append({"w": h["w"], "b": jnp.ones((c,))})     # modulation starts near identity (StyleGAN2)
    decoder = {
        "pos": _point_mlp(next(ks), 3, c, cfg.point_depth),
        "style_trunk": mlp.init(next(ks), [cfg.code] + [c] * (cfg.style_depth - 1), w_init=_MLP_INIT),
        "style_heads": heads,
        "blocks": [block(next(ks)) for _ in range(cfg.blocks)],
        "out_norm": norm.layer_init(c),
        "out_res": [dense.init(next(ks), c, c, w_init=_MLP_INIT) for _ in range(cfg.out_depth - 1)],
        "out": dense.init(next(ks), c, 3, w_init=_MLP_INIT),
    }
    params = {"norm": _norm_params(normaliser), "encoder": encoder, "decoder": decoder}
    if cfg.disentangled and cfg.expression_source == "blendweights":
        params["expression"] = mlp.init(next(ks), [cfg.n_blend, c, c, c, cfg.code - cfg.n_id], w_init=_MLP_INIT)
    return params


def _norm_params(n: Normaliser | None) -> dict:
    if n is None:
        n = Normaliser(np.zeros(3), 1.0, 1.0)
    centre = np.asarray(n.centre, np.float32)
    if centre.shape != (3,) or not np.all(np.isfinite(centre)) or not (n.radius > 0 and n.offset_scale > 0):
        raise ValueError(f"normaliser needs a finite (3,) centre and positive scales, got {n}")
    return {"centre": jnp.asarray(centre), "radius": jnp.float32(n.radius), "offset_scale": jnp.float32(n.offset_scale)}


def with_normaliser(params: dict, normaliser: Normaliser) -> dict:
    """A copy of ``params`` using ``normaliser``."""
    return dict(params, norm=_norm_params(normaliser))


def n_params(params: dict) -> int:
    """Number of trained parameters: everything but the normaliser and BatchNorm's stored statistics."""
    def count(tree, path=()):
        if isinstance(tree, dict):
            return sum(count(v, path + (k,)) for k, v in tree.items() if k not in ("norm", "bn_stats"))
        if isinstance(tree, (list, tuple)):
            return sum(count(v, path) for v in tree)
        return int(np.prod(np.shape(tree)))
    return count(params)


# --- data preparation (Sec. 3.3.1) -----------------------------------------------------------------------

def prepare_dataset(shapes: Float[Array, "S V 3"], canonical: str | int | np.ndarray = "mean"
                    ) -> tuple[np.ndarray, np.ndarray, Normaliser]:
    """Canonical shape, per-shape offsets and the normaliser of registered training ``shapes`` (S, V, 3) mm.

    canonical: "mean" (mean training shape; COMA, SDFM, MANO), an index into ``shapes``, or a (V, 3) array
    (e.g. the mean of DFAUST's rest shapes). Returns ``(canonical (V, 3), offsets (S, V, 3), normaliser)``.
    """
    shapes = np.asarray(shapes, np.float32)
    if shapes.ndim != 3 or shapes.shape[-1] != 3 or shapes.shape[0] == 0 or shapes.shape[1] == 0:
        raise ValueError(f"shapes must be a non-empty (S, V, 3) array, got shape {shapes.shape}")
    checks.finite(shapes, "shapes")
    if isinstance(canonical, str):
        if canonical != "mean":
            raise ValueError(f"canonical must be 'mean', an index or a (V, 3) array, got {canonical!r}")
        canon = shapes.mean(0)
    elif np.ndim(canonical) == 0:
        if not 0 <= int(canonical) < shapes.shape[0]:
            raise ValueError(f"canonical index {canonical} out of range for {shapes.shape[0]} shapes")
        canon = shapes[int(canonical)]
    else:
        canon = np.asarray(canonical, np.float32)
        if canon.shape != shapes.shape[1:]:
            raise ValueError(f"canonical must have shape {shapes.shape[1:]}, got {canon.shape}")
    return canon, shapes - canon, normaliser_for(canon, shapes - canon)


def normaliser_for(canonical: Float[Array, "V 3"], offsets: Float[Array, "S V 3"]) -> Normaliser:
    """Centroid and RMS radius of ``canonical``; RMS of all coordinates of ``offsets`` (our normalisation)."""
    canonical, offsets = np.asarray(canonical, np.float64), np.asarray(offsets, np.float64)
    centre = canonical.mean(0)
    radius = float(np.sqrt(np.mean(np.sum((canonical - centre) ** 2, -1))))
    scale = float(np.sqrt(np.mean(offsets ** 2)))
    if radius <= 0 or scale <= 0:
        raise ValueError("degenerate canonical shape or all-zero offsets: cannot normalise")
    return Normaliser(centre, radius, scale)


# --- checks ----------------------------------------------------------------------------------------------

def _check_points(x, name: str, n: int | None = None) -> Array:
    return jnp.asarray(checks.points(x, name, n, lead=1), jnp.float32)       # (B, N, 3)


def _check_mask(mask, shape, name: str):
    if mask is None:
        return None
    if getattr(mask, "shape", None) != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {getattr(mask, 'shape', None)}")
    return jnp.asarray(mask, bool)


def _normalise_points(params, x):
    n = jax.lax.stop_gradient(params["norm"])
    return (x - n["centre"]) / n["radius"]


def _offset_scale(params):
    return jax.lax.stop_gradient(params["norm"]["offset_scale"])


# --- the block stack, whole or chunk by chunk -------------------------------------------------------------

def _pad_to(x, length: int, axis: int):
    pad = length - x.shape[axis]
    if pad == 0:
        return x
    widths = [(0, 0)] * x.ndim
    widths[axis] = (0, pad)
    return jnp.pad(x, widths)


def _run_blocks(blocks: list, x, mask, styles, cfg: Config, bn: str, chunk: int | None):
    """Apply ``blocks`` to tokens ``x`` (B, M, C), each after modulation by ``styles[:, b]`` ((B, L, 1|M, C)
    or None). With ``chunk`` the XCA sums of each block are accumulated over chunks of ``chunk`` tokens,
    so only one chunk's intermediates are alive at a time; the result equals the unchunked one.
    Returns ``(x, [batch BN statistics per block])``."""
    collected = []
    if chunk is None or chunk >= x.shape[1]:
        for b, p in enumerate(blocks):
            if styles is not None:
                x = x * styles[:, b]
            x, st = xcit.apply(p, x, heads=cfg.heads, mask=mask, eps=cfg.ln_eps, bn=bn, return_bn_stats=True)
            collected.append(st)
        return x, collected
    if bn != "stats":
        raise ValueError("chunked evaluation needs BatchNorm's stored statistics (bn='stats')")
    bsz, m, c = x.shape
    n_chunks = -(-m // chunk)
    valid = jnp.ones((bsz, m), bool) if mask is None else mask
    # (n_chunks, B, chunk, ...): padded tokens are masked, so they enter no sum
    split = lambda a: jnp.moveaxis(_pad_to(a, n_chunks * chunk, 1).reshape(bsz, n_chunks, chunk, *a.shape[2:]),  # noqa: E731
                                   1, 0)
    xs, ms = split(x), split(valid)
    per_token = styles is not None and styles.shape[2] != 1
    ss = jnp.moveaxis(split(jnp.moveaxis(styles, 2, 1)), 3, 2) if per_token else None   # (n, B, L, chunk, C)
    for b, p in enumerate(blocks):
        if styles is not None:
            xs = xs * (ss[:, :, b] if per_token else styles[None, :, b])

        def accumulate(total, inputs):
            xc, mc = inputs
            st = xcit.attention_statistics(p, xc, heads=cfg.heads, mask=mc, eps=cfg.ln_eps)
            return jax.tree.map(jnp.add, total, st), None

        dh = c // cfg.heads
        zeros = {"qk": jnp.zeros((bsz, cfg.heads, dh, dh)), "qq": jnp.zeros((bsz, cfg.heads, dh)),
                 "kk": jnp.zeros((bsz, cfg.heads, dh))}
        total, _ = jax.lax.scan(accumulate, zeros, (xs, ms))
        attn = xca.attention_from_statistics(p["attn"], total)
        xs = jax.lax.map(lambda a: xcit.apply(p, a[0], heads=cfg.heads, mask=a[1], eps=cfg.ln_eps, bn="stats",
                                              attn=attn), (xs, ms))
        collected.append(None)
    x = jnp.moveaxis(xs, 0, 1).reshape(bsz, n_chunks * chunk, c)[:, :m]
    return x, collected


# --- encoder ---------------------------------------------------------------------------------------------

def _encode(params, cfg: Config, points, offsets, mask, bn: str, chunk):
    p = params["encoder"]
    pos = mlp.apply(p["pos"], _normalise_points(params, points), activation="gelu")
    off = mlp.apply(p["offset"], offsets / _offset_scale(params), activation="gelu")
    tokens = jnp.concatenate([pos, off], -1) if cfg.concat_positions else pos + off
    b = tokens.shape[0]
    tokens = jnp.concatenate([jnp.broadcast_to(p["query"], (b, 1, cfg.width)), tokens], 1)
    if mask is not None:
        mask = jnp.concatenate([jnp.ones((b, 1), bool), mask], 1)
    out, stats = _run_blocks(p["blocks"], tokens, mask, None, cfg, bn, chunk)
    z = dense.apply(p["head"], norm.layer_apply(p["head_norm"], out[:, 0], cfg.ln_eps))
    return z, stats


def encode(params: dict, cfg: Config, points: Float[Array, "B N 3"], offsets: Float[Array, "B N 3"],
           mask: Bool[Array, "B N"] | None = None, *, chunk_size: int | None = None,
           bn: str = "stats") -> Float[Array, "B d"]:
    """Code of each shape from canonical ``points`` (B, N, 3) mm and their ``offsets`` to the shape (B, N, 3)
    mm, any N >= 1 and order; ``mask`` (B, N) marks valid points of padded sets. Returns (B, D), or the
    identity half (B, D/2) for the disentangled model with blendweights. ``chunk_size`` bounds memory
    (same result, see :func:`decode`). ``bn="batch"`` uses BatchNorm batch statistics (training)."""
    points = _check_points(points, "points")
    offsets = _check_points(offsets, "offsets", points.shape[1])
    if offsets.shape[0] != points.shape[0]:
        raise ValueError(f"points and offsets need the same batch, got {points.shape[0]} and {offsets.shape[0]}")
    mask = _check_mask(mask, points.shape[:2], "mask")
    return _encode(params, cfg, points, offsets, mask, bn, _check_chunk(chunk_size))[0]


def _check_chunk(chunk):
    if chunk is not None and (int(chunk) != chunk or chunk < 1):
        raise ValueError(f"chunk_size must be a positive int or None, got {chunk!r}")
    return None if chunk is None else int(chunk)


# --- decoder ---------------------------------------------------------------------------------------------

def _styles(params, cfg: Config, z, m: int, code_axes: str):
    """Style vectors (B, blocks, 1 | M, C) of codes ``z`` in any of the four layouts of the module docstring."""
    p = params["decoder"]
    d, nb = cfg.code, cfg.blocks
    shape = getattr(z, "shape", None)
    if shape is None or shape[-1] != d or len(shape) not in (2, 3, 4):
        raise ValueError(f"codes must be (B, {d}), (B, {nb}, {d}), (B, M, {d}) or (B, {nb}, M, {d}); "
                         f"got shape {shape}")
    z = jnp.asarray(z, jnp.float32)
    if z.ndim == 3:
        kind = code_axes
        if kind == "auto":
            if shape[1] == nb == m:
                raise ValueError(f"codes (B, {nb}, {d}) are ambiguous with {m} queries: pass code_axes="
                                 "'layers' or 'tokens'")
            kind = "layers" if shape[1] == nb else "tokens" if shape[1] == m else None
        if kind == "layers" and shape[1] == nb:
            z = z[:, :, None]
        elif kind == "tokens" and shape[1] == m:
            z = jnp.broadcast_to(z[:, None], (shape[0], nb, m, d))
        else:
            raise ValueError(f"codes of shape {shape} match neither {nb} blocks nor {m} queries")
    elif z.ndim == 2:
        z = jnp.broadcast_to(z[:, None, None], (shape[0], nb, 1, d))
    elif shape[1] != nb or shape[2] != m:
        raise ValueError(f"per-block per-token codes must be (B, {nb}, {m}, {d}), got {shape}")
    g = mlp.apply(p["style_trunk"], z, activation="relu", final_activation="relu")     # shared layers
    return jnp.stack([dense.apply(h, g[:, b]) for b, h in enumerate(p["style_heads"])], 1)


def _decode_tokens(params, cfg: Config, styles, queries, mask, bn: str, chunk):
    p = params["decoder"]
    u = mlp.apply(p["pos"], _normalise_points(params, queries), activation="gelu")
    u, stats = _run_blocks(p["blocks"], u, mask, styles, cfg, bn, chunk)
    v = norm.layer_apply(p["out_norm"], u, cfg.ln_eps)
    for layer in p["out_res"]:
        v = v + jax.nn.gelu(dense.apply(layer, v), approximate=False)
    return dense.apply(p["out"], v) * _offset_scale(params), stats


def decode(params: dict, cfg: Config, z, queries: Float[Array, "B M 3"], mask: Bool[Array, "B M"] | None = None,
           *, chunk_size: int | None = None, mode: str = "exact", seed: int = 0, bn: str = "stats",
           code_axes: str = "auto") -> Float[Array, "B M 3"]:
    """Offsets (B, M, 3) mm at canonical ``queries`` (B, M, 3) mm for codes ``z`` (see the module docstring
    for the code layouts; ``code_axes`` = "layers" | "tokens" settles a (B, blocks, D) vs (B, M, D) tie).

    chunk_size: decode at most this many points at a time. ``mode="exact"`` accumulates XCA's sums
    over the chunks, block by block: the result equals decoding all points at once, memory is
    O(M C) for the tokens plus one chunk's intermediates. ``mode="independent"``: a random partition
    (``seed``) into chunks of ``chunk_size``, each decoded as its own attention context (the thesis's
    scheme; results depend on the partition). ``mask`` (B, M): valid queries of padded sets.
    """
    queries = _check_points(queries, "queries")
    mask = _check_mask(mask, queries.shape[:2], "mask")
    chunk = _check_chunk(chunk_size)
    if mode not in DECODE_MODES:
        raise ValueError(f"mode must be one of {DECODE_MODES}, got {mode!r}")
    styles = _styles(params, cfg, z, queries.shape[1], code_axes)
    if styles.shape[0] != queries.shape[0]:
        raise ValueError(f"codes and queries need the same batch, got {styles.shape[0]} and {queries.shape[0]}")
    if mode == "exact" or chunk is None or chunk >= queries.shape[1]:
        return _decode_tokens(params, cfg, styles, queries, mask, bn, chunk)[0]
    return _decode_independent(params, cfg, styles, queries, mask, chunk, seed, bn)


def _decode_independent(params, cfg, styles, queries, mask, chunk, seed, bn):
    b, m, _ = queries.shape
    n = -(-m // chunk)
    perm = jnp.asarray(np.random.default_rng(seed).permutation(m))
    valid = jnp.ones((b, m), bool) if mask is None else mask
    take = lambda a, axis: jnp.moveaxis(  # noqa: E731
        _pad_to(jnp.take(a, perm, axis=axis), n * chunk, axis).reshape(
            *a.shape[:axis], n, chunk, *a.shape[axis + 1:]), axis, 0)
    qs, ms = take(queries, 1), take(valid, 1)                                  # (n, B, chunk, ...)
    per_token = styles.shape[2] != 1
    ss = take(styles, 2) if per_token else None                               # (n, B, L, chunk, C)

    def one(i):
        st = ss[i] if per_token else styles
        return _decode_tokens(params, cfg, st, qs[i], ms[i], bn, None)[0]

    out = jax.lax.map(one, jnp.arange(n))                                      # (n, B, chunk, 3)
    out = jnp.moveaxis(out, 0, 1).reshape(b, n * chunk, 3)[:, :m]
    return jnp.zeros_like(out).at[:, perm].set(out)


def apply(params: dict, cfg: Config, enc_points, enc_offsets, queries, enc_mask=None, dec_mask=None, *,
          bn: str = "stats", chunk_size: int | None = None) -> Float[Array, "B M 3"]:
    """Auto-encode: offsets (B, M, 3) mm at ``queries`` of the shapes given by ``enc_points`` +
    ``enc_offsets`` (B, N, 3). Not for the disentangled variant (see :func:`disentangled_code`)."""
    if cfg.disentangled:
        raise ValueError("the disentangled model needs a neutral and blendweights: use disentangled_code + decode")
    z = encode(params, cfg, enc_points, enc_offsets, enc_mask, bn=bn, chunk_size=chunk_size)
    return decode(params, cfg, z, queries, dec_mask, bn=bn, chunk_size=chunk_size)


# --- disentangled variant (Sec. 3.3.2) -------------------------------------------------------------------

def identity_code(params: dict, cfg: Config, neutral_points, neutral_offsets, mask=None, *,
                  bn: str = "stats") -> Float[Array, "B n_id"]:
    """Identity half (B, D/2) of the code: the encoder on the subject's neutral (points, offsets (B, N, 3))."""
    if not cfg.disentangled:
        raise ValueError("identity_code needs Config(disentangled=True)")
    return encode(params, cfg, neutral_points, neutral_offsets, mask, bn=bn)[:, :cfg.n_id]


def expression_code(params: dict, cfg: Config, b: Float[Array, "B nb"]) -> Float[Array, "B n_exp"]:
    """Expression half (B, D/2) of the code from blendweights ``b`` (B, n_blend): the Expression MLP."""
    if not (cfg.disentangled and cfg.expression_source == "blendweights"):
        raise ValueError("expression_code needs Config(disentangled=True, expression_source='blendweights')")
    if getattr(b, "shape", (None,))[-1] != cfg.n_blend or jnp.ndim(b) != 2:
        raise ValueError(f"blendweights must be (B, {cfg.n_blend}), got shape {getattr(b, 'shape', None)}")
    return mlp.apply(params["expression"], jnp.asarray(b, jnp.float32), activation="relu")


def disentangled_code(params: dict, cfg: Config, neutral_points, neutral_offsets, b=None, target_points=None,
                      target_offsets=None, *, bn: str = "stats") -> Float[Array, "B D"]:
    """concat(identity code of the neutral, expression code) (B, D): the expression half comes from the
    blendweights ``b`` (B, n_blend), or for ``expression_source="encoder"`` from the encoder's code of
    the target (``target_points``, ``target_offsets``)."""
    z_id = identity_code(params, cfg, neutral_points, neutral_offsets, bn=bn)
    if cfg.expression_source == "blendweights":
        if b is None:
            raise ValueError("blendweights b are required (expression_source='blendweights')")
        return jnp.concatenate([z_id, expression_code(params, cfg, b)], -1)
    if target_points is None or target_offsets is None:
        raise ValueError("target_points and target_offsets are required (expression_source='encoder')")
    z_t = encode(params, cfg, target_points, target_offsets, bn=bn)
    return jnp.concatenate([z_id, z_t[:, cfg.n_id:]], -1)


# --- loss and training data ------------------------------------------------------------------------------

def _batch_code(params, cfg: Config, batch: dict, bn: str):
    if not cfg.disentangled:
        return _encode(params, cfg, batch["enc_points"], batch["enc_offsets"], batch.get("enc_mask"), bn, None)
    z_id, stats = _encode(params, cfg, batch["enc_points"], batch["enc_offsets"], batch.get("enc_mask"), bn, None)
    z_id = z_id[:, :cfg.n_id]
    if cfg.expression_source == "blendweights":
        z_exp = expression_code(params, cfg, batch["b"])
    else:
        z_t, more = _encode(params, cfg, batch["target_points"], batch["target_offsets"], batch.get("target_mask"),
                            bn, None)
        z_exp, stats = z_t[:, cfg.n_id:], stats + more
    return jnp.concatenate([z_id, z_exp], -1), stats


def _forward(params, cfg: Config, batch: dict, bn: str):
    z, enc_stats = _batch_code(params, cfg, batch, bn)
    queries = batch["queries"]
    styles = _styles(params, cfg, z, queries.shape[1], "auto")
    pred, dec_stats = _decode_tokens(params, cfg, styles, queries, batch.get("dec_mask"), bn, None)
    return pred, enc_stats + dec_stats


def loss(params: dict, cfg: Config, batch: dict, key=None, *, bn: str = "batch") -> tuple[Array, dict]:
    """Mean squared error of the decoded offsets in normalised units (the thesis's L2 loss) over valid points.

    batch: ``enc_points``, ``enc_offsets`` (B, N, 3) mm (the subject's neutral for the disentangled
    model), optional ``enc_mask`` (B, N); ``queries``, ``targets`` (B, M, 3) mm (target offsets at the
    queries), optional ``dec_mask``; disentangled: ``b`` (B, n_blend) or ``target_points`` /
    ``target_offsets``. aux: ``rmse_mm`` (root mean squared offset error per coordinate, mm)."""
    pred, _ = _forward(params, cfg, batch, bn)
    err = (pred - batch["targets"]) / _offset_scale(params)
    w = jnp.ones(err.shape[:2]) if batch.get("dec_mask") is None else batch["dec_mask"].astype(err.dtype)
    mse = jnp.sum(jnp.square(err) * w[..., None]) / (3.0 * jnp.maximum(jnp.sum(w), 1.0))
    return mse, {"rmse_mm": jnp.sqrt(mse) * _offset_scale(params)}


def make_loss_fn(cfg: Config):
    """``loss_fn(params, batch, key) -> (loss, aux)`` for :func:`facejax.train.train`."""
    return lambda params, batch, key: loss(params, cfg, batch, key)


def make_sampler(canonical: Float[Array, "V 3"], offsets: Float[Array, "S V 3"], batch_size: int, *,
                 encoder_points: np.ndarray | None = None, decoder_points: int | None = None,
                 blendweights: np.ndarray | None = None, neutral_of: np.ndarray | None = None):
    """``data(step, key) -> batch`` for :func:`loss` from training ``offsets`` (S, V, 3) mm of one topology.

    Sampling strategies (thesis Sec. 3.3.2): the encoder sees all vertices, or the fixed index set
    ``encoder_points`` (e.g. :func:`facejax.geometry.resample.dart_throw`); the decoder sees all
    vertices, or ``decoder_points`` random vertices per shape and step. Disentangled data:
    ``blendweights`` (S, n_blend) of each shape and ``neutral_of`` (S,), the index of each shape's
    subject neutral (the encoder then sees the neutral).
    """
    canonical, offsets = np.asarray(canonical, np.float32), np.asarray(offsets, np.float32)
    s, v = offsets.shape[:2]
    if canonical.shape != (v, 3) or offsets.ndim != 3:
        raise ValueError(f"canonical (V, 3) and offsets (S, V, 3) must match, got {canonical.shape}, {offsets.shape}")
    if not 1 <= batch_size:
        raise ValueError(f"batch_size must be positive, got {batch_size}")
    enc_idx = np.arange(v) if encoder_points is None else np.asarray(encoder_points)
    if enc_idx.size == 0 or enc_idx.min() < 0 or enc_idx.max() >= v:
        raise ValueError("encoder_points must be a non-empty set of vertex indices")
    if decoder_points is not None and not 1 <= decoder_points <= v:
        raise ValueError(f"decoder_points must be in [1, {v}], got {decoder_points}")
    source = np.arange(s) if neutral_of is None else np.asarray(neutral_of)
    enc_canon = canonical[enc_idx]

    def data(step, key):
        k_shape, k_pts = jax.random.split(key)
        idx = np.asarray(jax.random.choice(k_shape, s, (batch_size,), replace=s < batch_size))
        if decoder_points is None:
            dec = np.broadcast_to(np.arange(v), (batch_size, v))
        else:
            keys = jax.random.split(k_pts, batch_size)
            dec = np.stack([np.asarray(jax.random.choice(k, v, (decoder_points,), replace=False)) for k in keys])
        batch = {"enc_points": np.broadcast_to(enc_canon, (batch_size,) + enc_canon.shape),
                 "enc_offsets": offsets[source[idx]][:, enc_idx],
                 "queries": canonical[dec], "targets": np.take_along_axis(offsets[idx], dec[..., None], 1)}
        if blendweights is not None:
            batch["b"] = np.asarray(blendweights, np.float32)[idx]
        return batch

    return data


def calibrate_batchnorm(params: dict, cfg: Config, batches: Iterable[dict]) -> dict:
    """Set every block's stored BatchNorm statistics to the population statistics of ``batches`` (training
    batches of :func:`loss`'s form, forward in batch-statistics mode): the mean of the batch means and the
    pooled variance. This replaces BatchNorm's usual running averages, which a pure training loop
    cannot carry."""
    if cfg.lpi == "linear":
        return params
    fwd = jax.jit(lambda p, bt: _forward(p, cfg, bt, "batch")[1])
    sums, n = None, 0
    for bt in batches:
        stats = fwd(params, jax.tree.map(jnp.asarray, bt))
        moments = [{"mean": s["mean"], "sq": s["var"] + jnp.square(s["mean"])} for s in stats]
        sums = moments if sums is None else jax.tree.map(jnp.add, sums, moments)
        n += 1
    if n == 0:
        raise ValueError("calibrate_batchnorm needs at least one batch")
    nb = cfg.blocks
    if cfg.disentangled and cfg.expression_source == "encoder":
        # the encoder ran on the neutral and on the target: pool both populations' moments
        sums = [jax.tree.map(lambda a, b: (a + b) / 2, sums[i], sums[nb + i]) for i in range(nb)] + sums[2 * nb:]
    pop = [{"mean": s["mean"] / n, "var": s["sq"] / n - jnp.square(s["mean"] / n)} for s in sums]
    enc_pop = pop[:nb]
    dec_pop = pop[-nb:]
    out = dict(params)
    out["encoder"] = dict(params["encoder"], blocks=[xcit.set_bn_stats(p, s)
                                                     for p, s in zip(params["encoder"]["blocks"], enc_pop)])
    out["decoder"] = dict(params["decoder"], blocks=[xcit.set_bn_stats(p, s)
                                                     for p, s in zip(params["decoder"]["blocks"], dec_pop)])
    return out
