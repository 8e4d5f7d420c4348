"""SynthFaceDB: a procedural 3-D face database with exact ground truth at any resolution and topology.

Quick start::

    import jax
    from facejax.data import synthfaces as sf
    top = sf.topology.grid_for("5k")                      # UV samples + triangles
    ident = sf.sample_identity(jax.random.PRNGKey(0))
    verts = sf.face(ident, top.uv, sf.one_hot("smile"))   # (V, 3) mm
    lms = sf.landmarks(ident, sf.one_hot("smile"))        # (68, 3) mm, exact

Everything is pure JAX: ``face`` and friends are jittable and vmappable over identities and
blendweights. See docs/synthfaces.md for the parameters, units and how to add an expression.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from facejax.data.synthfaces import albedo as _albedo_mod
from facejax.data.synthfaces import expressions, identity, landmarks as _lm, layout, surface, topology
from facejax.data.synthfaces.albedo import albedo, albedo_texture
from facejax.data.synthfaces.expressions import EXPRESSIONS, INDEX, N_EXPRESSIONS, one_hot, rig
from facejax.data.synthfaces.identity import mean_identity, sample_identities, sample_identity
from facejax.data.synthfaces.surface import skin_thickness, skull as _skull

__all__ = ["EXPRESSIONS", "N_EXPRESSIONS", "INDEX", "one_hot", "sample_identity", "sample_identities",
           "mean_identity", "face", "faces_for", "faces_in_chunks",
           "landmarks", "albedo", "albedo_texture", "skull", "skin_thickness", "rig",
           "topology", "layout", "expressions", "surface", "identity", "GENERATOR_VERSION"]

GENERATOR_VERSION = "1.0"


def _check_b(b):
    b = jnp.asarray(b, jnp.float32)
    if b.shape[-1:] != (N_EXPRESSIONS,):
        raise ValueError(f"blendweights must have a last axis of {N_EXPRESSIONS}, got shape {b.shape}")
    return b


def _check_uv(uv):
    uv = jnp.asarray(uv, jnp.float32)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv must be (V, 2), got shape {uv.shape}")
    return uv


def face(ident: dict, uv: Float[Array, "V 2"], b: Float[Array, "24"] | None = None) -> Float[Array, "V 3"]:
    """Face surface of ``ident`` at UV points ``uv`` (V, 2) for blendweights ``b`` (24,); (V, 3) mm.
    ``b=None`` is the neutral."""
    uv = _check_uv(uv)
    nt = surface.neutral(ident, uv)
    if b is None:
        return nt.points
    return expressions.deform(ident, nt, _check_b(b))


@jax.jit
def _faces_for(idents, uv, bs):
    def one_identity(ident):
        nt = surface.neutral(ident, uv)      # the neutral is shared by all expressions of an identity
        r = rig(ident)
        return jax.vmap(lambda b: expressions.deform(ident, nt, b, r))(bs)
    return jax.lax.map(one_identity, idents)


def faces_for(idents: dict, uv: Float[Array, "V 2"], bs: Float[Array, "E 24"]) -> Float[Array, "I E V 3"]:
    """Every identity of a batch (leading axis I) under every blendweight vector of ``bs`` (E, 24):
    (I, E, V, 3) mm. Jitted; identities run sequentially (``lax.map``) to bound memory."""
    return _faces_for(idents, _check_uv(uv), _check_b(bs).reshape(-1, N_EXPRESSIONS))


def faces_in_chunks(idents: dict, uv: Float[Array, "V 2"], bs: Float[Array, "T 24"], chunk: int = 24
                    ) -> np.ndarray:
    """:func:`faces_for` over many blendweight rows (T, 24) in zero-padded chunks of ``chunk`` rows, so
    sequences of every length reuse one compilation: (I, T, V, 3) mm numpy."""
    bs = np.asarray(bs, np.float32).reshape(-1, N_EXPRESSIONS)
    n = len(bs)
    padded = np.concatenate([bs, np.zeros((-n % chunk, N_EXPRESSIONS), np.float32)])
    return np.concatenate([np.asarray(faces_for(idents, uv, jnp.asarray(c)))
                           for c in np.split(padded, len(padded) // chunk)], axis=1)[:, :n]


def landmarks(ident: dict, b: Float[Array, "24"] | None = None, layout: str = "ibug68") -> Float[Array, "N 3"]:
    """Exact 3-D landmarks (N, 3) mm of a layout (``"ibug68"`` or ``"studio89"``) for blendweights ``b``."""
    return face(ident, _lm.landmark_uv(layout), b)


def skull(ident: dict, uv: Float[Array, "V 2"], b: Float[Array, "24"] | None = None) -> Float[Array, "V 3"]:
    """Skull surface (V, 3) mm under the face. With ``b`` the mandible (the bone under the skin that
    the jaw skinning moves more than half-way) moves rigidly with the jaw; the cranium stays put."""
    uv = _check_uv(uv)
    s = _skull(ident, uv)
    if b is None:
        return s
    fx, fy = layout.uv_to_face(uv)
    mandible = (expressions.jaw_weight(fx, fy) > 0.5).astype(s.dtype)
    return expressions.move_jaw(s, rig(ident), expressions.jaw_pose(ident, _check_b(b)), mandible)
