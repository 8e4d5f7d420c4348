"""What a trained Shape Transformer is used for (thesis Sec. 3.3.2): reconstruction on
any topology, completion and sparse encoding, code optimisation, style mixing, local interpolation,
attention-radius probes, code sampling and identity/expression retargeting.

Single shapes, unbatched: points are (N, 3) mm, codes (D,). Canonical query points of a new topology
come from :func:`facejax.geometry.resample.embedded_points` of its embedding on the canonical mesh.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float, Int

from facejax.models import shape_transformer as st

__all__ = ["reconstruct", "decode_points", "complete_shape", "encode_regions", "codes_per_point", "style_mix",
           "interpolate", "local_interpolate", "sample_codes", "decode_with_radius", "project", "retarget"]

PROJECT_MODES = ("global", "per_region", "per_vertex")
# decode_with_radius is called per vertex and radius: one compilation per (config, point count)
_decode = jax.jit(st.decode, static_argnums=1)


def _pts(x, name: str) -> Array:
    x = jnp.asarray(x, jnp.float32)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] == 0:
        raise ValueError(f"{name} must be a non-empty (N, 3) array, got shape {x.shape}")
    return x


def _code(params, cfg: st.Config, z, name: str = "z") -> Array:
    z = jnp.asarray(z, jnp.float32)
    if z.shape != (cfg.code,):
        raise ValueError(f"{name} must be a ({cfg.code},) code, got shape {z.shape}")
    return z


def decode_points(params: dict, cfg: st.Config, z, queries: Float[Array, "M 3"], *, chunk_size: int | None = None,
                  code_axes: str = "auto") -> Float[Array, "M 3"]:
    """Decoded surface points (M, 3) mm = ``queries`` + offsets, for one code (D,), (blocks, D), (M, D) or
    (blocks, M, D)."""
    queries = _pts(queries, "queries")
    return queries + st.decode(params, cfg, jnp.asarray(z)[None], queries[None], chunk_size=chunk_size,
                               code_axes=code_axes)[0]


def reconstruct(params: dict, cfg: st.Config, canonical: Float[Array, "V 3"], shape: Float[Array, "V 3"], *,
                queries: Float[Array, "M 3"] | None = None, chunk_size: int | None = None) -> Float[Array, "M 3"]:
    """Auto-encode ``shape`` (V, 3) mm, in correspondence with ``canonical`` (V, 3): encode every vertex,
    decode at ``queries`` (default: the canonical vertices)."""
    canonical, shape = _pts(canonical, "canonical"), _pts(shape, "shape")
    if shape.shape != canonical.shape:
        raise ValueError(f"shape {shape.shape} must match canonical {canonical.shape}")
    z = st.encode(params, cfg, canonical[None], (shape - canonical)[None], chunk_size=chunk_size)[0]
    return decode_points(params, cfg, z, canonical if queries is None else queries, chunk_size=chunk_size)


def complete_shape(params: dict, cfg: st.Config, points: Float[Array, "N 3"], offsets: Float[Array, "N 3"],
                   queries: Float[Array, "M 3"], *, chunk_size: int | None = None) -> Float[Array, "M 3"]:
    """Encode a partial or sparse shape (canonical ``points`` with their ``offsets``, e.g. a face with the
    cheek removed, or 100 markers) and decode the whole shape at ``queries``: (M, 3) mm."""
    points, offsets = _pts(points, "points"), _pts(offsets, "offsets")
    z = st.encode(params, cfg, points[None], offsets[None], chunk_size=chunk_size)[0]
    return decode_points(params, cfg, z, queries, chunk_size=chunk_size)


def encode_regions(params: dict, cfg: st.Config, points: Float[Array, "N 3"], offsets: Float[Array, "N 3"],
                   labels: Int[Array, "N"]) -> dict[int, Array]:
    """One code per region: ``{label: code (D,)}``, each from encoding only that region's points."""
    points, offsets = _pts(points, "points"), _pts(offsets, "offsets")
    labels = np.asarray(labels)
    if labels.shape != (points.shape[0],):
        raise ValueError(f"labels must be ({points.shape[0]},), got {labels.shape}")
    return {int(r): st.encode(params, cfg, points[None, labels == r], offsets[None, labels == r])[0]
            for r in np.unique(labels)}


def codes_per_point(codes: dict[int, Array], labels: Int[Array, "M"]) -> Float[Array, "M D"]:
    """Per-point codes (M, D) from region codes ``{label: (D,)}`` and each point's region label (M,)."""
    labels = np.asarray(labels)
    missing = set(np.unique(labels).tolist()) - set(codes)
    if missing:
        raise ValueError(f"no code for region labels {sorted(missing)}")
    keys = sorted(codes)
    table = jnp.stack([codes[k] for k in keys])
    return table[np.searchsorted(keys, labels)]


def style_mix(params: dict, cfg: st.Config, z_per_block: Float[Array, "L D"], queries: Float[Array, "M 3"],
              **kw) -> Float[Array, "M 3"]:
    """Decode with a different code per decoder block (``z_per_block`` (blocks, D)), e.g. shape A's code in
    the first two blocks and shape B's in the last two (thesis Fig. 3.26)."""
    z = jnp.asarray(z_per_block, jnp.float32)
    if z.shape != (cfg.blocks, cfg.code):
        raise ValueError(f"z_per_block must be ({cfg.blocks}, {cfg.code}), got {z.shape}")
    return decode_points(params, cfg, z, queries, code_axes="layers", **kw)


def interpolate(params: dict, cfg: st.Config, z_a, z_b, ts, queries: Float[Array, "M 3"], **kw
                ) -> Float[Array, "T M 3"]:
    """Shapes (T, M, 3) mm decoded from the linear code blends (1 - t) z_a + t z_b, t in ``ts``."""
    z_a, z_b = _code(params, cfg, z_a, "z_a"), _code(params, cfg, z_b, "z_b")
    return jnp.stack([decode_points(params, cfg, (1 - t) * z_a + t * z_b, queries, **kw) for t in np.asarray(ts)])


def local_interpolate(params: dict, cfg: st.Config, z_a, z_b, t: float, region: Float[Array, "M"],
                      queries: Float[Array, "M 3"], **kw) -> Float[Array, "M 3"]:
    """Interpolate only inside a region: point m gets code z_a + t w_m (z_b - z_a), ``region`` w (M,) in
    [0, 1] (a 0/1 mask, or a soft one for a smooth seam). Per-point codes need no retraining because the
    decoder modulates every token separately (thesis Sec. 3.3.1)."""
    z_a, z_b = _code(params, cfg, z_a, "z_a"), _code(params, cfg, z_b, "z_b")
    w = jnp.asarray(region, jnp.float32)
    if w.shape != (jnp.shape(queries)[0],):
        raise ValueError(f"region must be ({jnp.shape(queries)[0]},), got {w.shape}")
    z = z_a[None] + (t * w)[:, None] * (z_b - z_a)[None]
    return decode_points(params, cfg, z, queries, code_axes="tokens", **kw)


def sample_codes(train_codes: Float[Array, "S D"], n: int, key) -> Float[Array, "n D"]:
    """``n`` codes from a full-covariance Gaussian fitted to ``train_codes`` (S, D) (our choice)."""
    c = np.asarray(train_codes, np.float64)
    if c.ndim != 2 or c.shape[0] < 2:
        raise ValueError(f"train_codes must be (S >= 2, D), got shape {c.shape}")
    mean, cov = c.mean(0), np.cov(c, rowvar=False) + 1e-8 * np.eye(c.shape[1])
    return jax.random.multivariate_normal(key, jnp.asarray(mean), jnp.asarray(cov), (n,)).astype(jnp.float32)


def decode_with_radius(params: dict, cfg: st.Config, z, canonical: Float[Array, "V 3"], center: int,
                       radius: float, *, mode: str = "fixed_count", k: int | None = None, draws: int = 5,
                       seed: int = 0) -> Float[Array, "3"]:
    """Offset (3,) mm at canonical vertex ``center`` when it may attend only to points within ``radius`` mm
    (thesis Fig. 3.19): with XCA that means decoding only canonical points inside the ball.
    ``mode="all_in_ball"`` decodes the whole ball; ``"fixed_count"`` decodes ``k`` points drawn from the
    ball (the centre always among them) and averages ``draws`` draws, so the number of decoded points
    is the same for every radius."""
    canonical = _pts(canonical, "canonical")
    z = _code(params, cfg, z)
    if not 0 <= center < canonical.shape[0]:
        raise ValueError(f"center {center} out of range for {canonical.shape[0]} vertices")
    if radius <= 0:
        raise ValueError(f"radius must be positive, got {radius}")
    c = np.asarray(canonical)
    ball = np.flatnonzero(np.linalg.norm(c - c[center], axis=1) <= radius)
    others = ball[ball != center]
    if mode == "all_in_ball":
        sets = [np.concatenate([[center], others])]
    elif mode == "fixed_count":
        if k is None or k < 1:
            raise ValueError(f"fixed_count needs k >= 1, got {k}")
        if others.size < k - 1:
            raise ValueError(f"only {others.size + 1} points within {radius} mm of vertex {center}; k={k}")
        rng = np.random.default_rng(seed)
        sets = [np.concatenate([[center], rng.choice(others, k - 1, replace=False)]) for _ in range(draws)]
    else:
        raise ValueError(f"mode must be 'fixed_count' or 'all_in_ball', got {mode!r}")
    q = jnp.stack([canonical[s] for s in sets])                       # (draws, K, 3), centre first
    out = _decode(params, cfg, jnp.broadcast_to(z, (len(sets), cfg.code)), q)
    return jnp.mean(out[:, 0], axis=0)


def project(params: dict, cfg: st.Config, queries: Float[Array, "M 3"], target_offsets: Float[Array, "M 3"], *,
            init=None, mode: str = "global", region_labels: Int[Array, "M"] | None = None,
            steps: int = 500, lr: float = 1e-2) -> Float[Array, "..."]:
    """Fit codes so the decoded offsets at ``queries`` (M, 3) match ``target_offsets`` (M, 3) mm (known
    correspondence), the network frozen; Adam (cosine-decayed from ``lr``) inside one jitted ``lax.scan``
    (thesis Sec. 3.3.2, Fig. 3.23).

    mode: "global" -> (D,); "per_region" -> (R, D), one code per label of ``region_labels`` (M,) (labels
    0..R-1); "per_vertex" -> (M, D). ``init`` (D,) (e.g. the encoder's code) starts every code; default
    a fixed small random code. Returns the fitted codes (per_region and per_vertex decode with
    :func:`codes_per_point`-style per-point codes).
    """
    queries, target = _pts(queries, "queries"), _pts(target_offsets, "target_offsets")
    if target.shape != queries.shape:
        raise ValueError(f"target_offsets {target.shape} must match queries {queries.shape}")
    if mode not in PROJECT_MODES:
        raise ValueError(f"mode must be one of {PROJECT_MODES}, got {mode!r}")
    if steps < 1:
        raise ValueError(f"steps must be positive, got {steps}")
    # Not zeros by default: the style MLP's ReLUs (zero biases at init) give a zero code zero gradient.
    z0 = 0.1 * jax.random.normal(jax.random.PRNGKey(0), (cfg.code,)) if init is None else \
        _code(params, cfg, init, "init")
    m = queries.shape[0]
    if mode == "global":
        codes, expand = z0, lambda c: c
    elif mode == "per_vertex":
        codes, expand = jnp.tile(z0, (m, 1)), lambda c: c
    else:
        if region_labels is None:
            raise ValueError("per_region needs region_labels")
        labels = jnp.asarray(np.asarray(region_labels), jnp.int32)
        if labels.shape != (m,) or int(labels.min()) < 0:
            raise ValueError(f"region_labels must be ({m},) non-negative ints, got shape {labels.shape}")
        codes, expand = jnp.tile(z0, (int(labels.max()) + 1, 1)), lambda c: c[labels]
    scale = params["norm"]["offset_scale"]

    def objective(c):
        pred = st.decode(params, cfg, expand(c)[None], queries[None], code_axes="tokens")[0]
        return jnp.mean(jnp.square((pred - target) / scale))

    # cosine decay to 1% of lr: a constant Adam step leaves the codes jittering at about lr
    opt = optax.adam(optax.cosine_decay_schedule(lr, steps, alpha=0.01))

    @jax.jit
    def run(c):
        def step(carry, _):
            c, s = carry
            loss, g = jax.value_and_grad(objective)(c)
            u, s = opt.update(g, s, c)
            return (optax.apply_updates(c, u), s), loss
        (c, _), losses = jax.lax.scan(step, (c, opt.init(c)), None, length=steps)
        return c, losses

    return run(codes)[0]


def retarget(params: dict, cfg: st.Config, z_id: Float[Array, "n_id"], b_sequence: Float[Array, "T nb"],
             queries: Float[Array, "M 3"], **kw) -> Float[Array, "T M 3"]:
    """Disentangled model: the identity ``z_id`` (D/2,) performing blendweights ``b_sequence`` (T, n_blend):
    shapes (T, M, 3) mm (blendshape-based retargeting, thesis Fig. 3.29)."""
    z_id = jnp.asarray(z_id, jnp.float32)
    if z_id.shape != (cfg.n_id,):
        raise ValueError(f"z_id must be ({cfg.n_id},), got {z_id.shape}")
    z_exp = st.expression_code(params, cfg, jnp.asarray(b_sequence, jnp.float32))
    queries = _pts(queries, "queries")
    z = jnp.concatenate([jnp.broadcast_to(z_id, (z_exp.shape[0], cfg.n_id)), z_exp], -1)
    q = jnp.broadcast_to(queries, (z.shape[0],) + queries.shape)
    return q + st.decode(params, cfg, z, q, **kw)
