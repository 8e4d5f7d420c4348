"""SpiralNet++ mesh-convolution autoencoder: a fixed-topology baseline for the Shape Transformer
comparison (thesis Table 3.1). Gong et al. 2019, "SpiralNet++: A Fast and Highly Efficient Mesh
Convolution Operator", on the COMA mesh hierarchy of Ranjan et al. 2018.

Three pieces, top to bottom:

* :func:`spiral_indices` (host, numpy): per vertex, the vertex then its rings walked in one rotational
  direction, truncated to a fixed length. A spiral convolution gathers those neighbours' features,
  flattens them and applies one dense layer (:func:`spiral_conv`), so the operator is anisotropic
  without any local coordinate frame.
* :func:`build_hierarchy` (host): the COMA pyramid. Each level is the previous one decimated by
  quadric edge collapse (libigl ``qslim``); the coarse vertices are a *subset* of the fine ones
  (down-sampling = selection), and every fine vertex is up-sampled from the barycentric weights of its
  closest point on the coarse surface. Operators are stored as dense gather indices and weights, so
  :func:`downsample` / :func:`upsample` are plain jnp gathers (jit / vmap / grad friendly).
* The model (frozen :class:`Config`, :func:`init`, :func:`encode`, :func:`decode`, :func:`apply`,
  :func:`loss`, :func:`make_loss_fn`). Encoder: per level ``l = 0..n-1`` spiral conv + ELU at level
  ``l``, then down-sample to ``l+1``; flatten; dense to the code. Decoder (mirror): dense to the
  coarsest level, per level up-sample + spiral conv + ELU, a last spiral conv to 3 channels (linear).

Data convention. Inputs are offsets from the canonical mesh (the mesh the hierarchy was built on) in
*normalised units*: the caller divides millimetre offsets by the offset RMS and multiplies decoded
offsets back before measuring errors. Vertex order is that of the training topology.

Params::

    encoder/convs/l/{w, b}    l = 0..n-1   (L * C_in -> channels[l]) at level l
    encoder/code/{w, b}                    (V_n * channels[-1] -> code)
    decoder/code/{w, b}                    (code -> V_n * channels[-1])
    decoder/convs/k/{w, b}    k = 0..n-1   at level n-1-k (coarse to fine), -> channels[n-1-k]
    decoder/out/{w, b}                     (L * channels[0] -> 3) at level 0, no activation

The :class:`Hierarchy` is host data closed over by the model functions (it is not a pytree and never
traced); ``make_loss_fn(cfg, hier)`` closes over both, as :func:`facejax.train.train` expects.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jaxtyping import Array, Float, Int

from facejax import checks
from facejax.geometry import _igl
from facejax.geometry import mesh as mesh_lib
from facejax.nn import dense

__all__ = ["spiral_indices", "Hierarchy", "build_hierarchy", "operators", "downsample", "upsample",
           "spiral_conv", "Config", "init", "encode", "decode", "apply", "loss", "make_loss_fn",
           "n_params"]


# ----------------------------------------------------------------------------------------------
# Spiral sequences (host)

def _ordered_fans(faces: np.ndarray, n_verts: int) -> list[tuple[list[int], bool]]:
    """Per vertex, its neighbours in counter-clockwise order (the face winding) and whether the fan
    is closed (interior vertex). An open fan starts at the boundary neighbour with no predecessor."""
    # Face (a, b, c) counter-clockwise: around a, b is followed by c (and cyclically for b and c).
    succ: list[dict[int, int]] = [dict() for _ in range(n_verts)]
    for a, b, c in faces.tolist():
        for v, p, q in ((a, b, c), (b, c, a), (c, a, b)):
            if p in succ[v]:
                raise ValueError(f"vertex {v} has a non-manifold or inconsistently oriented fan: "
                                 f"directed edge ({v}, {p}) is used by two faces")
            succ[v][p] = q
    fans = []
    for v in range(n_verts):
        nxt = succ[v]
        targets = set(nxt.values())
        starts = sorted(p for p in nxt if p not in targets)   # boundary: open fans start here
        order, seen = [], set()
        for s in starts + sorted(nxt):   # open pieces first, then any closed cycle, from its lowest index
            while s not in seen:
                order.append(s)
                seen.add(s)
                if s not in nxt:
                    break
                s = nxt[s]
        fans.append((order, not starts))
    return fans


def spiral_indices(faces: Int[np.ndarray, "F 3"], n_verts: int, length: int = 9, dilation: int = 1
                   ) -> Int[np.ndarray, "V length"]:
    """Spiral sequences (V, length) int32 of a consistently oriented manifold mesh (open or closed).

    Row ``v`` starts with ``v``, then its 1-ring in counter-clockwise order (the face winding: each
    consecutive pair ``(v, r_k, r_k+1)`` is a mesh face), starting at the lowest-index neighbour of an
    interior vertex or at the boundary neighbour of a boundary vertex. Each further ring is found by
    walking the previous ring in order and, around each of its vertices, taking the not yet visited
    neighbours counter-clockwise from the last visited one, so the sequence keeps spiralling outward in
    the same direction (SpiralNet++, Gong et al. 2019). The walk is ``length * dilation`` long and
    every ``dilation``-th entry is kept (entry 0 is always ``v``).

    Padding: when the connected neighbourhood has fewer than ``length * dilation`` vertices (tiny
    coarse levels, or isolated vertices) the remaining slots repeat ``v`` itself. That turns the
    missing neighbours into extra self-weights instead of inventing neighbours (SpiralNet++ falls back
    to Euclidean nearest vertices, which can jump across the open mouth or eyes of a face mesh).
    Boundary vertices need no padding on a mesh of useful size: their rings are half-rings but keep
    growing.
    """
    n_verts = int(n_verts)
    if n_verts <= 0:
        raise ValueError(f"n_verts must be positive, got {n_verts}")
    f = mesh_lib.check_faces(faces, n_verts)   # shape / dtype / index-range checks
    if int(length) < 1:
        raise ValueError(f"spiral length must be >= 1, got {length}")
    if int(dilation) < 1:
        raise ValueError(f"dilation must be >= 1, got {dilation}")
    length, dilation = int(length), int(dilation)
    need = length * dilation
    fans = _ordered_fans(f, n_verts)
    out = np.empty((n_verts, length), np.int32)
    for v in range(n_verts):
        spiral, visited = [v], {v}
        ring = list(fans[v][0])
        spiral += ring
        visited.update(ring)
        while len(spiral) < need and ring:
            new: list[int] = []
            for u in ring:
                fan, closed = fans[u]
                if closed:
                    # rotate so the walk starts just after the last visited neighbour of a visited run
                    for i in range(len(fan)):
                        if fan[i] in visited and fan[(i + 1) % len(fan)] not in visited:
                            fan = fan[i + 1:] + fan[:i + 1]
                            break
                for w in fan:
                    if w not in visited:
                        new.append(w)
                        visited.add(w)
            spiral += new
            ring = new
        spiral = spiral[:need][::dilation]
        out[v] = spiral + [v] * (length - len(spiral))
    return out


# ----------------------------------------------------------------------------------------------
# Mesh hierarchy (host)

@dataclass(frozen=True, eq=False)
class Hierarchy:
    """The COMA mesh pyramid of one topology; level 0 is the input mesh, level ``n`` the coarsest.

    meshes: ``n + 1`` :class:`~facejax.geometry.mesh.Mesh` (float64 numpy verts, in the input units);
    level ``l + 1``'s vertices are a subset of level ``l``'s.
    spirals: ``n + 1`` int32 ``(V_l, spiral_length)`` arrays (:func:`spiral_indices`).
    down: ``n`` int32 ``(V_{l+1},)``: level-``l`` index of each kept vertex (down-sampling = gather).
    up_idx, up_w: ``n`` int32 / float32 ``(V_l, 3)``: the coarse corners and barycentric weights of
    each level-``l`` vertex's closest point on the level-``l+1`` surface (up-sampling = weighted gather).
    Hashed by identity, so it can be a static jit argument; arrays are jnp (device) constants.
    """
    meshes: tuple
    spirals: tuple
    down: tuple
    up_idx: tuple
    up_w: tuple
    factors: tuple
    spiral_length: int
    dilation: int

    @property
    def n_levels(self) -> int:
        """Number of down-sampling steps ``n``."""
        return len(self.down)

    @property
    def n_verts(self) -> tuple[int, ...]:
        """Vertex count per level, ``(V_0, ..., V_n)``."""
        return tuple(m.n_verts for m in self.meshes)


def _decimate(verts: np.ndarray, faces: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric edge collapse to about ``target`` vertices; returns (coarse faces into the kept
    vertices, kept vertex indices). qslim only takes a face budget, so the budget is corrected by the
    vertex ratio until the count is within 1 % (one correction suffices in practice)."""
    budget = max(1, round(len(faces) * target / len(verts)))
    for _ in range(8):
        g, birth = _igl.qslim(verts, faces, budget)
        n = len(birth)
        if abs(n - target) <= max(1, 0.01 * target):
            break
        budget = max(1, round(budget * target / n))
    # COMA keeps original vertices (collapse to an endpoint): snap each coarse vertex back to the fine
    # vertex it was born from, discarding qslim's optimal placement.
    return np.asarray(g, np.int32), np.asarray(birth, np.int32)


def build_hierarchy(verts: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"],
                    factors: tuple[float, ...] = (4, 4, 4, 4), *, spiral_length: int = 9,
                    dilation: int = 1) -> Hierarchy:
    """The COMA / SpiralNet++ hierarchy of the canonical mesh ``(verts, faces)``.

    Level ``l + 1`` is level ``l`` decimated by ``factors[l]`` in vertex count (libigl ``qslim``,
    quadric error metric; works on open meshes such as the face/neck surface, whose boundary shrinks
    slightly inwards at coarse levels), its vertices snapped to their birth vertices so
    down-sampling is a selection. Up-sampling weights are the barycentrics of each fine vertex's
    closest point on the coarse mesh (:func:`facejax.geometry.mesh.locate`): kept vertices map to
    themselves, fine vertices outside the coarse surface (near the boundary) to the nearest boundary
    point. The mesh must be manifold and consistently oriented; verts in any unit (mm).
    """
    m = mesh_lib.validate(np.asarray(verts, np.float64), faces)
    factors = tuple(float(x) for x in factors)
    if not factors:
        raise ValueError("factors is empty; need at least one down-sampling factor")
    if any(not x > 1 for x in factors):
        raise ValueError(f"every down-sampling factor must be > 1, got {factors}")
    keys, count = np.unique(np.sort(np.concatenate([m.faces[:, [0, 1]], m.faces[:, [1, 2]],
                                                    m.faces[:, [2, 0]]]), 1), axis=0, return_counts=True)
    if (count > 2).any():
        e = keys[np.argmax(count > 2)]
        raise ValueError(f"mesh is not edge-manifold: edge ({e[0]}, {e[1]}) is shared by more than two faces")
    meshes = [m]
    down, up_idx, up_w = [], [], []
    for l, factor in enumerate(factors):
        fine = meshes[-1]
        target = math.ceil(fine.n_verts / factor)
        if target < 3:
            raise ValueError(f"level {l} has {fine.n_verts} vertices; down-sampling by {factor} leaves "
                             f"{target} (< 3): too many or too large factors {factors} for this mesh")
        g, kept = _decimate(np.asarray(fine.verts), fine.faces, target)
        coarse = mesh_lib.Mesh(np.asarray(fine.verts)[kept], g)
        loc = mesh_lib.locate(np.asarray(fine.verts), coarse)
        meshes.append(coarse)
        down.append(jnp.asarray(kept, jnp.int32))
        up_idx.append(jnp.asarray(g[loc.face_ids], jnp.int32))
        up_w.append(jnp.asarray(loc.bary, jnp.float32))
    spirals = tuple(jnp.asarray(spiral_indices(mm.faces, mm.n_verts, spiral_length, dilation))
                    for mm in meshes)
    return Hierarchy(tuple(meshes), spirals, tuple(down), tuple(up_idx), tuple(up_w), factors,
                     int(spiral_length), int(dilation))


def operators(hier: Hierarchy, level: int) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """COMA's sparse matrices of one level: down-sampling ``D (V_{l+1}, V_l)`` (one 1 per row) and
    up-sampling ``U (V_l, V_{l+1})`` (three barycentric weights per row), float64 CSR."""
    if not 0 <= level < hier.n_levels:
        raise ValueError(f"level must be in [0, {hier.n_levels}), got {level}")
    nf, nc = hier.n_verts[level], hier.n_verts[level + 1]
    kept = np.asarray(hier.down[level])
    d = sp.csr_matrix((np.ones(nc), (np.arange(nc), kept)), shape=(nc, nf))
    idx, w = np.asarray(hier.up_idx[level]), np.asarray(hier.up_w[level], np.float64)
    u = sp.csr_matrix((w.ravel(), (np.repeat(np.arange(nf), 3), idx.ravel())), shape=(nf, nc))
    return d, u


def downsample(hier: Hierarchy, level: int, x: Float[Array, "*b V_l C"]) -> Float[Array, "*b V_l1 C"]:
    """Per-vertex features at level ``level`` -> level ``level + 1`` (keep the surviving vertices)."""
    return jnp.take(x, hier.down[level], axis=-2)


def upsample(hier: Hierarchy, level: int, x: Float[Array, "*b V_l1 C"]) -> Float[Array, "*b V_l C"]:
    """Per-vertex features at level ``level + 1`` -> level ``level`` (barycentric interpolation)."""
    corners = jnp.take(x, hier.up_idx[level], axis=-2)                # (..., V_l, 3, C)
    return jnp.einsum("...vkc,vk->...vc", corners, hier.up_w[level].astype(x.dtype))


# ----------------------------------------------------------------------------------------------
# Model

def spiral_conv(params: dict, x: Float[Array, "*b V C"], spiral: Int[Array, "V L"]) -> Float[Array, "*b V O"]:
    """SpiralNet++ convolution (no activation): ``y_v = W [x_{s(v,0)}, ..., x_{s(v,L-1)}] + b``, the
    spiral neighbours' features concatenated in spiral order (slot-major) then one dense layer.
    params: ``{"w": (L * C, O), "b": (O,)}``."""
    g = jnp.take(x, spiral, axis=-2)                                  # (..., V, L, C)
    return dense.apply(params, g.reshape(*g.shape[:-2], -1))


@dataclass(frozen=True)
class Config:
    """channels: spiral-conv widths per level, fine to coarse ((32, 32, 32, 64), SpiralNet++'s COMA
    setup; one per down-sampling step of the hierarchy); code: latent size D (64); spiral_length: L,
    must match the hierarchy (9, SpiralNet++ on COMA); loss: "l1" (SpiralNet++ trains with L1) or
    "l2" (mean squared error, the Shape Transformer's training loss)."""
    channels: tuple[int, ...] = (32, 32, 32, 64)
    code: int = 64
    spiral_length: int = 9
    loss: str = "l1"

    def __post_init__(self):
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))
        if not self.channels or any(c <= 0 for c in self.channels):
            raise ValueError(f"channels must be a non-empty tuple of positive widths, got {self.channels}")
        if int(self.code) <= 0:
            raise ValueError(f"code must be positive, got {self.code}")
        if int(self.spiral_length) < 1:
            raise ValueError(f"spiral_length must be >= 1, got {self.spiral_length}")
        if self.loss not in ("l1", "l2"):
            raise ValueError(f"loss must be 'l1' or 'l2', got {self.loss!r}")


def _check_hierarchy(cfg: Config, hier: Hierarchy) -> None:
    if not isinstance(hier, Hierarchy):
        raise ValueError(f"hier must be a Hierarchy (see build_hierarchy), got {type(hier).__name__}")
    if len(cfg.channels) != hier.n_levels:
        raise ValueError(f"cfg.channels has {len(cfg.channels)} levels but the hierarchy has "
                         f"{hier.n_levels} down-sampling steps; they must match")
    if hier.spiral_length != cfg.spiral_length:
        raise ValueError(f"cfg.spiral_length={cfg.spiral_length} but the hierarchy's spirals have "
                         f"length {hier.spiral_length}")


def init(key, cfg: Config, hier: Hierarchy) -> dict:
    """Glorot-uniform weights, zero biases (SpiralNet++ uses Xavier-uniform) for every layer."""
    _check_hierarchy(cfg, hier)
    n, L, ch = hier.n_levels, cfg.spiral_length, cfg.channels
    keys = iter(jax.random.split(key, 2 * n + 3))
    enc_in = (3,) + ch[:-1]
    enc = {"convs": [dense.init(next(keys), L * enc_in[l], ch[l]) for l in range(n)],
           "code": dense.init(next(keys), hier.n_verts[n] * ch[-1], cfg.code)}
    dec_levels = range(n - 1, -1, -1)
    dec = {"code": dense.init(next(keys), cfg.code, hier.n_verts[n] * ch[-1]),
           "convs": [dense.init(next(keys), L * (ch[l + 1] if l < n - 1 else ch[-1]), ch[l])
                     for l in dec_levels],
           "out": dense.init(next(keys), L * ch[0], 3)}
    return {"encoder": enc, "decoder": dec}


def n_params(params: dict) -> int:
    """Number of scalar parameters."""
    return sum(int(np.size(p)) for p in jax.tree.leaves(params))


def _check(x, tail: tuple[int, ...], what: str, expected: str) -> Array:
    x = jnp.asarray(x)
    if x.ndim != len(tail) + 1 or tuple(x.shape[1:]) != tail:
        raise ValueError(f"{what} must be {expected}, got shape {x.shape}")
    if x.shape[0] == 0:
        raise ValueError(f"{what} is empty (shape {x.shape})")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"{what} must be floating point, got dtype {x.dtype}")
    return checks.finite(x, what)          # concrete values only: skipped inside a jit trace


def encode(params: dict, cfg: Config, hier: Hierarchy, offsets: Float[Array, "B V 3"]) -> Float[Array, "B D"]:
    """Codes (B, D) of normalised offsets (B, V_0, 3) on the hierarchy's level-0 topology."""
    _check_hierarchy(cfg, hier)
    h = _check(offsets, (hier.n_verts[0], 3), "offsets", f"(B, {hier.n_verts[0]}, 3) normalised offsets")
    for l, p in enumerate(params["encoder"]["convs"]):
        h = downsample(hier, l, jax.nn.elu(spiral_conv(p, h, hier.spirals[l])))
    return dense.apply(params["encoder"]["code"], h.reshape(h.shape[0], -1))


def decode(params: dict, cfg: Config, hier: Hierarchy, z: Float[Array, "B D"]) -> Float[Array, "B V 3"]:
    """Normalised offsets (B, V_0, 3) decoded from codes (B, D)."""
    _check_hierarchy(cfg, hier)
    z = _check(z, (cfg.code,), "z", f"(B, {cfg.code}) codes")
    n = hier.n_levels
    h = dense.apply(params["decoder"]["code"], z).reshape(z.shape[0], hier.n_verts[n], cfg.channels[-1])
    for k, p in enumerate(params["decoder"]["convs"]):
        l = n - 1 - k
        h = jax.nn.elu(spiral_conv(p, upsample(hier, l, h), hier.spirals[l]))
    return spiral_conv(params["decoder"]["out"], h, hier.spirals[0])


def apply(params: dict, cfg: Config, hier: Hierarchy, offsets: Float[Array, "B V 3"]) -> Float[Array, "B V 3"]:
    """Auto-encoded offsets ``decode(encode(offsets))``, (B, V_0, 3) normalised units."""
    return decode(params, cfg, hier, encode(params, cfg, hier, offsets))


def loss(params: dict, cfg: Config, hier: Hierarchy, batch: dict, key=None) -> tuple[Array, dict]:
    """Reconstruction loss of ``batch["offsets"]`` (B, V, 3), normalised units: mean absolute error
    over batch, vertices and coordinates for ``cfg.loss == "l1"``, mean squared error for "l2".
    ``key`` is unused (no stochastic layers). aux: ``l1``, ``mse`` and ``vertex_error`` (mean
    Euclidean per-vertex error, normalised units)."""
    del key
    if "offsets" not in batch:
        raise ValueError(f"batch must hold 'offsets' (B, V, 3), got keys {sorted(batch)}")
    target = jnp.asarray(batch["offsets"])
    d = apply(params, cfg, hier, target) - target
    l1, mse = jnp.mean(jnp.abs(d)), jnp.mean(d * d)
    err = jnp.mean(jnp.sqrt(jnp.sum(d * d, axis=-1) + 1e-12))   # eps: finite gradient at d = 0
    return (l1 if cfg.loss == "l1" else mse), {"l1": l1, "mse": mse, "vertex_error": err}


def make_loss_fn(cfg: Config, hier: Hierarchy):
    """``loss_fn(params, batch, key) -> (loss, aux)`` for :func:`facejax.train.train`, closing over
    the config and the (static) hierarchy."""
    _check_hierarchy(cfg, hier)
    return functools.partial(_loss_for_train, cfg=cfg, hier=hier)


def _loss_for_train(params, batch, key, *, cfg, hier):
    return loss(params, cfg, hier, batch, key)
