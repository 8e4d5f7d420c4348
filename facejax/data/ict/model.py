"""The ICT-FaceKit head behind the face-model interface (:class:`facejax.data.face_model.FaceModel`).

:data:`ICT` is a real-anatomy face model built from light-stage scans: 100 identity modes with weights
drawn from N(0, 1) (as the upstream scripts do), the 53 ARKit-style expression shapes by name, and a
full head (eyes, teeth, gums, tongue, eyelashes). Mechanisms on top of the linear shapes
(:class:`Mechanisms`, each switchable for ablation):

- **(a) transfer**: expressions moved onto each identity by deformation transfer (:mod:`.rig`);
- **(b) jaw**: the jaw shapes as rigid motions about the identity's condyles, the lower teeth, gums and
  tongue rigid on the jaw, the upper teeth on the skull; the jaw moves the skin *after* the other
  expressions, so a pucker rides on an opening jaw instead of adding to it (:mod:`.anatomy`);
- **(c) eyes**: eyeballs rotating about their centres under ``eyeLook*``, and the skin around them
  sliding over the eyeball instead of cutting into it;
- **(d) lips**: the upper and the lower lip do not pass through each other: after everything else,
  each lip pair (:mod:`.anatomy`) whose upper vertex ends below its lower one is pushed apart to contact
  (each by half), the correction spread over the lip by a Gaussian; pairs apart at rest never pull;
- **(e) compose**: shapes compose as local rotations, not sums: each shape turns the skin around each
  vertex by ``R_k`` (the Kabsch rotation of the vertex's one-ring, :func:`.anatomy.local_rotations`), so
  two shapes together add the symmetric second-order term ``1/2 sum_{k != l} b_k b_l (R_k - I) D_l``
  (applying one shape in the frame the other has turned, averaged over the order): a pucker on a rolled
  lip points where the rolled lip points. Zero for any single shape;
- **(e) correctives**: where shapes interact, their sum saturates: the combined displacement of a
  vertex beyond the largest any single shape gives it (times its gain) is compressed smoothly,
  ``L (1 + tanh(2 (s - 1)) / 2)`` for ``s = |d| / L > 1`` (at most 1.5 L), as tissue stiffens when
  stretched; a single shape at full strength is unchanged. The jaw acting after the other shapes, (b),
  is the other combination corrective (a pucker on an opening jaw turns with the jaw);
- **gains**: each identity moves with its own amplitude per shape, ``exp(0.2 z)``, z ~ N(0, 1), drawn
  with the identity (people differ in how far they move, not only in the shape they move).

::

    import jax
    from facejax.data.ict.model import ICT as fm
    mesh = fm.mesh()                                             # the skin, 14,062 vertices
    ident = fm.sample_identity(jax.random.PRNGKey(0))
    verts = fm.surface(ident, mesh.uv, fm.blendweights("jawOpen"))   # (V, 3) mm
    head = fm.head(ident, fm.blendweights("smile"))               # (26719, 3): every part

Surfaces are functions of UV (the interface's convention): the skin's UV layout spans the face tile
``u`` in [0, 1] and the back of the head, neck and sockets in [1, 2]; a UV point is answered by
barycentric interpolation on the head evaluated at its 14,062 skin vertices, so the model's own
vertices come back exactly. Points in the gaps between UV islands take the nearest triangle.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from facejax.data.face_model import Mesh, prepared_on_threads
from facejax.data.ict import albedo as _albedo
from facejax.data.ict import anatomy as anat
from facejax.data.ict import facekit
from facejax.data.ict import landmarks as _landmarks
from facejax.data.ict import rig as _rig
from facejax.data.ict import rig_workers as _rig_workers
from facejax.data.ict import skull as _skull
from facejax.geometry import mesh as gmesh
from facejax.geometry import resample

__all__ = ["ICTFaceModel", "ICT", "Mechanisms", "SYNTHFACES_MAP", "REGIONS"]

GAIN_SIGMA = 0.2           # log-amplitude spread of an identity's expressions
PROCESS_MIN_IDENTITIES = 16   # fewer rigs than this are built on threads: a worker pool takes about 4 s to start
REGIONS = ("face", "narrow_face", "skin", "eyes", "mouth", "mandible")
N_IDENTITY = 100

# SynthFaceDB's 24 named expressions as ICT shapes (the upstream README's FACS table, both sides where a
# SynthFaceDB expression is symmetric). Documented in docs/ict.md.
SYNTHFACES_MAP = {
    "neutral": {},
    "jaw_open": {"jawOpen": 1.0},
    "smile": {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0, "cheekSquint_L": 0.4, "cheekSquint_R": 0.4},
    "kiss": {"mouthPucker": 1.0},
    "funnel": {"mouthFunnel": 1.0, "jawOpen": 0.15},
    "mouth_left": {"mouthLeft": 1.0},
    "mouth_right": {"mouthRight": 1.0},
    "stretch_wide": {"mouthStretch_L": 1.0, "mouthStretch_R": 1.0},
    "compress": {"mouthPress_L": 1.0, "mouthPress_R": 1.0},
    "cheek_puff": {"cheekPuff_L": 1.0, "cheekPuff_R": 1.0},
    "brows_up": {"browInnerUp_L": 1.0, "browInnerUp_R": 1.0, "browOuterUp_L": 1.0, "browOuterUp_R": 1.0},
    "brows_down": {"browDown_L": 1.0, "browDown_R": 1.0},
    "eyes_closed_left": {"eyeBlink_L": 1.0},
    "eyes_closed_right": {"eyeBlink_R": 1.0},
    "sneer": {"noseSneer_L": 1.0, "noseSneer_R": 1.0},
    "chin_raise": {"mouthShrugLower": 1.0},
    "lip_roll": {"mouthRollLower": 1.0, "mouthRollUpper": 1.0},
    "jaw_left": {"jawLeft": 1.0},
    "jaw_right": {"jawRight": 1.0},
    "jaw_forward": {"jawForward": 1.0},
    "upper_lip_raise": {"mouthUpperUp_L": 1.0, "mouthUpperUp_R": 1.0},
    "lower_lip_depress": {"mouthLowerDown_L": 1.0, "mouthLowerDown_R": 1.0},
    "frown": {"mouthFrown_L": 1.0, "mouthFrown_R": 1.0},
    "eyes_wide": {"eyeWide_L": 1.0, "eyeWide_R": 1.0},
}


@dataclass(frozen=True)
class Mechanisms:
    """Which anatomy runs on top of the linear shapes (all on by default; all off is the plain linear
    ICT model). ``transfer`` (a), ``jaw`` (b), ``eyes`` (c), ``lips`` (d), ``correctives`` (e) and
    ``gains`` (per-identity expression amplitudes), ``compose`` (the multiplicative part of (e)): see the
    module docstring."""
    transfer: bool = True
    jaw: bool = True
    eyes: bool = True
    lips: bool = True
    correctives: bool = True
    compose: bool = True
    gains: bool = True

    @classmethod
    def none(cls) -> "Mechanisms":
        """Every mechanism off: the upstream linear ICT model."""
        return cls(**{f: False for f in cls.__dataclass_fields__})


class _Data(NamedTuple):
    kit: facekit.FaceKit
    anatomy: anat.Anatomy
    static: object
    skin_faces: np.ndarray          # (Fs, 3) skin triangles (vertex ids < 14062)
    skin_uv: np.ndarray             # (Fs, 3, 2) their corner UVs
    vertex_uv: np.ndarray           # (14062, 2) one UV per skin vertex (its first corner's)
    uv_index: object                # AABB over the skin triangles laid out in UV (z = 0)
    labels: dict                    # region name -> (14062,) bool


@functools.lru_cache(maxsize=2)
def _data(source) -> _Data:
    kit, an, st = _rig.model_data(source)
    skin_ids = np.flatnonzero((kit.faces < facekit.PARTS["skin"][1]).all(1))
    faces, cuv = kit.faces[skin_ids], kit.corner_uv[skin_ids].astype(np.float64)
    n_skin = facekit.PARTS["skin"][1]
    vertex_uv = np.zeros((n_skin, 2))
    first = np.full(n_skin, -1)
    flat = faces.ravel()
    order = np.arange(flat.size)[::-1]           # the last write wins: iterate reversed = first corner
    first[flat[order]] = order
    vertex_uv = cuv.reshape(-1, 2)[first]
    tri3 = np.concatenate([cuv.reshape(-1, 2), np.zeros((flat.size, 1))], 1)
    index = gmesh.surface_index(gmesh.Mesh(tri3, np.arange(flat.size).reshape(-1, 3)))
    ids = np.arange(n_skin)
    labels = {
        "face": ids < facekit.PARTS["face"][1],
        "narrow_face": ids < facekit.PARTS["narrow_face"][1],
        "skin": ids < facekit.PARTS["mouth_socket"][0],
        "eyes": (ids >= facekit.PARTS["eye_socket_left"][0]) | an.lid[:, :n_skin].any(0),
        "mouth": (ids >= facekit.PARTS["mouth_socket"][0]) & (ids < facekit.PARTS["mouth_socket"][1]),
        "mandible": an.jaw_weight[:n_skin] > 0.5,
    }
    return _Data(kit, an, st, faces.astype(np.int32), cuv.astype(np.float32), vertex_uv.astype(np.float32),
                 index, labels)


def _bump(a, b):
    """C1 bump: 1 at (0, 0), exactly 0 outside the unit disc (numpy)."""
    return np.maximum(1.0 - a * a - b * b, 0.0) ** 2


def _hat(w):
    z = jnp.zeros_like(w[0])
    return jnp.array([[z, -w[2], w[1]], [w[2], z, -w[0]], [-w[1], w[0], z]])


def _se3_exp(xi):
    """(R, t) of the exponential of a twist (omega, v) (6,), smooth through omega = 0."""
    w, v = xi[:3], xi[3:]
    th2 = jnp.sum(w * w)
    th = jnp.sqrt(th2 + 1e-30)
    small = th2 < 1e-10
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / (th2 + 1e-30))
    c = jnp.where(small, 1.0 / 6.0 - th2 / 120.0, (th - jnp.sin(th)) / (th2 * th + 1e-30))
    wh = _hat(w)
    eye = jnp.eye(3, dtype=xi.dtype)
    return eye + a * wh + b * wh @ wh, (eye + b * wh + c * wh @ wh) @ v


def _composition(b, turn, offsets):
    """The symmetric second-order term of composing the shapes as local rotations instead of adding
    them: ``1/2 sum_{k != l} b_k b_l (R_k - I) D_l`` per skin vertex (mechanism (e)), written with sums
    over single shapes (``A_b d_b - sum_k b_k^2 (R_k - I) D_k``, ``A_b = sum_k b_k (R_k - I)``)."""
    a_b = jnp.einsum("e,esij->sij", b, turn)
    d_b = jnp.einsum("e,esc->sc", b, offsets)
    turned = _dot3(turn, offsets[:, :, None, :])        # (R_k - I) D_k: free of b, made once under vmap
    self_terms = jnp.einsum("e,esi->si", b * b, turned)
    return 0.5 * (_dot3(a_b, d_b[:, None, :]) - self_terms)


def _dot3(u, v):
    """``sum(u * v, -1)`` over a last axis of 3, written out: as an einsum (a dot batched over every
    vertex) XLA's CPU backend runs one tiny 3 x 3 product per vertex, several times slower."""
    return u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1] + u[..., 2] * v[..., 2]


def _saturation(norm, reach):
    """Factor on a displacement of length ``norm`` whose single-shape reach is ``reach`` (see (e))."""
    s = norm / jnp.maximum(reach, 1e-6)
    capped = (1.0 + 0.5 * jnp.tanh(2.0 * (s - 1.0))) / jnp.maximum(s, 1e-6)
    return jnp.where((s > 1.0) & (reach > 1e-6), capped, 1.0)


def _lip_contact(x, neutral, an):
    """Push lip pairs that passed through each other apart to contact (mechanism (d))."""
    up, lo = jnp.asarray(an.lip_pairs[:, 0]), jnp.asarray(an.lip_pairs[:, 1])
    allowed = jnp.minimum(neutral[up, 1] - neutral[lo, 1], 0.0)          # pairs overlapping at rest keep it
    depth = jnp.maximum(allowed - (x[up, 1] - x[lo, 1]), 0.0)               # how far each pair passed through
    local = np.full(len(neutral), -1, np.int64)
    local[an.lip_vertices] = np.arange(len(an.lip_vertices))
    per = jnp.zeros(len(an.lip_vertices)).at[local[an.lip_pairs[:, 0]]].max(0.5 * depth)
    per = per.at[local[an.lip_pairs[:, 1]]].max(0.5 * depth)
    per = jnp.maximum(per, jnp.asarray(an.lip_spread) @ per)
    return x.at[jnp.asarray(an.lip_vertices), 1].add(jnp.asarray(an.lip_side) * per)


def _gaze_rotation(yaw, pitch):
    """Turn the eye's forward axis (+z) by ``yaw`` toward +x, then by ``pitch`` up (+y)."""
    cy, sy, cp, sp = jnp.cos(yaw), jnp.sin(yaw), jnp.cos(pitch), jnp.sin(pitch)
    ry = jnp.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    rx = jnp.array([[1.0, 0.0, 0.0], [0.0, cp, sp], [0.0, -sp, cp]])      # +pitch takes +z toward +y
    return ry @ rx


@dataclass(frozen=True, eq=False)
class ICTFaceModel:
    """The ICT-FaceKit head as a face model. ``source``: None (the shipped compact model), a compact
    ``.npz`` or an ICT ``FaceXModel`` folder; ``mechanisms``: the anatomy on top of the linear shapes;
    ``rig_cache``: identity rigs kept (23 MB each); ``rig_processes``: whether :meth:`prepare_many` may
    build rigs in worker processes."""

    source: str | None = None
    mechanisms: Mechanisms = field(default_factory=Mechanisms)
    name: str = "ict"
    version: str = "ict-1"
    landmark_layouts: tuple[str, ...] = _landmarks.LAYOUTS
    regions: tuple[str, ...] = REGIONS
    uv_domain: tuple = ((0.0, 0.0), (2.0, 1.0))
    has_skull: bool = True
    rig_cache: int = 16
    rig_processes: bool = True

    # ---------------------------------------------------------------------------- data and rigs
    @property
    def _source_key(self) -> str | None:
        return None if self.source is None else str(self.source)

    @property
    def data(self) -> _Data:
        return _data(self._source_key)

    @property
    def expressions(self) -> tuple[str, ...]:
        return self.data.kit.expression_names

    @functools.cached_property
    def _host_rig(self):
        d, mech = self.data, self.mechanisms

        @functools.lru_cache(maxsize=self.rig_cache)
        def build(key: bytes):
            ready = self._ready.pop(key, None)
            if ready is not None:
                return ready
            w = np.frombuffer(key, np.float32)
            return tuple(_rig.build(d.kit, d.anatomy, d.static, w, transfer=mech.transfer, jaw=mech.jaw))
        return build

    @functools.cached_property
    def _ready(self) -> dict:
        # rigs built by worker processes, each waiting for its first _host_rig call to enter the cache
        return {}

    def prepare(self, ident) -> None:
        """Build one (unbatched) identity's rig into the cache, on the host (thread-safe): the face-model
        interface's optional hook."""
        self._host_rig(np.asarray(ident["shape"], np.float32).tobytes())

    def start_rig_workers(self) -> None:
        """Start :meth:`prepare_many`'s worker processes now (about 4 s on an idle machine) instead of on
        its first large call; they stay up for the life of the process."""
        _rig_workers.start(self._source_key, self.mechanisms.transfer, self.mechanisms.jaw)

    def prepare_many(self, idents) -> Iterator[None]:
        """Build the rigs of (unbatched) identities into the cache, yielding once per identity, in order,
        when its rig is there (the face-model interface's optional hook, called by
        :func:`facejax.data.face_model.prepared`). From :data:`PROCESS_MIN_IDENTITIES` identities on, with
        ``rig_processes`` and more than one core, worker processes build them
        (:mod:`facejax.data.ict.rig_workers`: the build holds the GIL, so threads do not overlap it);
        otherwise :meth:`prepare` on threads. The cache holds ``rig_cache`` rigs: evaluate each identity
        when its turn is yielded."""
        idents = list(idents)
        if not (self.rig_processes and len(idents) >= PROCESS_MIN_IDENTITIES and _rig_workers.worker_count() > 1):
            yield from prepared_on_threads(self.prepare, idents)
            return
        keys = [np.asarray(i["shape"], np.float32).tobytes() for i in idents]
        weights = [np.frombuffer(k, np.float32) for k in keys]
        mech = self.mechanisms
        for key, rig in zip(keys, _rig_workers.build_all(self._source_key, mech.transfer, mech.jaw, weights)):
            if rig is not None:
                self._ready[key] = rig
            self._host_rig(key)
            self._ready.pop(key, None)      # already cached: the worker's copy is not needed
            yield

    @functools.cached_property
    def _turns(self):
        # the shapes' local rotations (53, S, 3, 3), 27 MB, put on the device once and closed over: JAX
        # passes a closed-over array above jax_embedded_constants_max_bytes to the compiled function as an
        # argument (it is not embedded as a constant), where a callback copied it into a fresh buffer on
        # every call (page faults and a 27 MB copy, about a third of a 24-expression surface evaluation).
        # Made eagerly even when first asked for inside a trace, so that no tracer is cached
        with jax.ensure_compile_time_eval():
            return jnp.asarray(self.data.anatomy.turn)

    def rig(self, ident) -> _rig.Rig:
        """The identity's :class:`facejax.data.ict.rig.Rig` (host work, cached per identity), usable under
        ``jit`` and ``vmap`` (a ``jax.pure_callback``)."""
        return self._rig_of(ident, len(self.data.kit.neutral))

    def _rig_of(self, ident, n: int) -> _rig.Rig:
        """:meth:`rig` with its per-vertex fields cut to the first ``n`` vertices (on the host, so that
        only those are copied in)."""
        kit = self.data.kit
        n_v, n_e = len(kit.neutral), len(kit.expression_names)
        shapes = _rig.Rig(jax.ShapeDtypeStruct((n, 3), jnp.float32), jax.ShapeDtypeStruct((n_e, n, 3), jnp.float32),
                          jax.ShapeDtypeStruct((len(anat.JAW_SHAPES), 6), jnp.float32),
                          jax.ShapeDtypeStruct((2, 3), jnp.float32), jax.ShapeDtypeStruct((n_e, n), jnp.float32))
        w = jnp.asarray(ident["shape"], jnp.float32)
        if w.shape[-1:] != (len(kit.identity),):
            raise ValueError(f"ident['shape'] must have {len(kit.identity)} identity weights, got {w.shape}")

        def host(x):
            r = _rig.Rig(*self._host_rig(np.asarray(x, np.float32).tobytes()))
            if n < n_v:
                r = r._replace(neutral=r.neutral[:n], offsets=r.offsets[:, :n], lengths=r.lengths[:, :n])
            return tuple(r)
        return _rig.Rig(*jax.pure_callback(host, tuple(shapes), w, vmap_method="sequential"))

    # ---------------------------------------------------------------------------- the interface
    def sample_identity(self, key) -> dict:
        """``{"shape": (100,) N(0, 1) identity weights, "gain": (53,) N(0, 1) expression-amplitude
        draws, "albedo": the painted albedo's parameters (:func:`facejax.data.ict.albedo.sample_params`)}``;
        deterministic for the key."""
        k_shape, k_gain, k_albedo = jax.random.split(key, 3)
        return {"shape": jax.random.normal(k_shape, (len(self.data.kit.identity),), jnp.float32),
                "gain": jax.random.normal(k_gain, (len(self.data.kit.expression_names),), jnp.float32),
                "albedo": _albedo.sample_params(k_albedo)}

    def blendweights(self, expression: str) -> np.ndarray:
        """One ICT shape at full strength, or one of SynthFaceDB's 24 names through :data:`SYNTHFACES_MAP`."""
        names = self.expressions
        out = np.zeros(len(names), np.float32)
        if expression in names:
            out[names.index(expression)] = 1.0
        elif expression in SYNTHFACES_MAP:
            for k, v in SYNTHFACES_MAP[expression].items():
                out[names.index(k)] = v
        else:
            raise ValueError(f"unknown expression {expression!r}; the ICT model has {names} and SynthFaceDB's "
                             f"names {tuple(SYNTHFACES_MAP)}")
        return out

    def from_synthfaces(self, b24) -> jnp.ndarray:
        """SynthFaceDB blendweights (..., 24) as ICT blendweights (..., 53) (linear, :data:`SYNTHFACES_MAP`)."""
        m = np.stack([self.blendweights(e) for e in SYNTHFACES_MAP])
        return jnp.asarray(b24) @ m

    def head(self, ident, b=None) -> jnp.ndarray:
        """Every vertex of the head (26719, 3) mm for blendweights ``b`` (53,) (None: neutral)."""
        return self._head(ident, b, len(self.data.kit.neutral))

    def _head(self, ident, b, n: int) -> jnp.ndarray:
        """The first ``n`` vertices of :meth:`head`. Each vertex moves by its own rig entries and the
        shared jaw twists and eye centres only (the lip pairs lie in the skin), so the skin alone (the
        first 14,062, all that surface queries read) is computed on a rig cut to it, at half the work."""
        d, mech = self.data, self.mechanisms
        an = d.anatomy
        neutral, offsets, twists, centres, lengths = self._rig_of(ident, n)
        n_e = len(self.expressions)
        b = jnp.zeros(n_e, jnp.float32) if b is None else jnp.asarray(b, jnp.float32)
        if b.shape != (n_e,):
            raise ValueError(f"b must be None or ({n_e},) blendweights over ICTFaceModel.expressions, got {b.shape}")
        jaw_ids = np.array([self.expressions.index(s) for s in anat.JAW_SHAPES])
        gain = jnp.exp(GAIN_SIGMA * jnp.asarray(ident["gain"], jnp.float32)) if mech.gains else jnp.ones(n_e)
        bg = b * gain
        b_jaw = bg[jaw_ids]
        b_rest = bg.at[jaw_ids].set(0.0) if mech.jaw else bg
        d = jnp.einsum("e,evc->vc", b_rest, offsets)
        if mech.correctives:
            # the largest single-shape displacement, as a running maximum over the shapes (XLA's
            # max-reduction over the shape axis runs about 10x slower on the CPU)
            active = gain * (b_rest != 0)
            reach = functools.reduce(jnp.maximum, [lengths[e] * active[e] for e in range(n_e)])
            d = d * _saturation(jnp.linalg.norm(d, axis=-1), reach)[:, None]
        if mech.compose:
            n_skin = an.turn.shape[1]
            d = d.at[:n_skin].add(_composition(b_rest, self._turns, offsets[:, :n_skin]))
        x = neutral + d
        if mech.eyes:
            x = self._eyes(x, neutral, centres, bg)
        if mech.jaw:
            r, t = _se3_exp(jnp.einsum("k,kj->j", b_jaw, twists))
            w = jnp.asarray(an.jaw_weight[:n], jnp.float32)[:, None]
            x = x + w * (x @ r.T + t - x) + jnp.einsum("k,kvc->vc", b_jaw, offsets[jaw_ids])
        if mech.lips:
            x = _lip_contact(x, neutral, an)
        return x

    def _eyes(self, x, neutral, centres, b):
        an = self.data.anatomy
        yaw_pitch = jnp.einsum("e,kec->kc", b, jnp.asarray(an.gaze, jnp.float32))       # (2 eyes, 2)
        radius = jnp.asarray(an.eye_radius, jnp.float32)
        n = len(neutral)                      # the head's first n vertices (see _head)
        for k in range(2):
            c = centres[k]
            if an.eyeball[k, :n].any():
                r = _gaze_rotation(yaw_pitch[k, 0], yaw_pitch[k, 1])
                x = jnp.where(jnp.asarray(an.eyeball[k, :n])[:, None], (x - c) @ r.T + c, x)
            # the skin in front of the eyeball keeps at least min(its rest distance, radius + 0.3 mm)
            # from the centre: it slides over the eyeball instead of cutting through it
            rest = jnp.linalg.norm(neutral - c, axis=1)
            keep = jnp.minimum(rest, radius[k] + 0.3)
            front = jnp.asarray(an.lid[k, :n]) & ((neutral - c)[:, 2] > 0.0)
            d = x - c
            dist = jnp.linalg.norm(d, axis=1)
            scale = jnp.where(front, jnp.maximum(1.0, keep / jnp.maximum(dist, 1e-6)), 1.0)
            x = c + d * scale[:, None]
        return x

    def mesh(self, vertices=None) -> Mesh:
        """The skin as a mesh over the UV layout. ``vertices``: None or ``"native"`` (all 14,062 skin
        vertices, the model's own triangles), ``"face"`` (the face part, 9,409 vertices), an int vertex
        count (the skin decimated, or midpoint-subdivided above the native count; each vertex is a UV point
        of the surface, so every resolution is in exact correspondence), or a :class:`Mesh`, returned as given."""
        d = self.data
        if vertices is None or vertices == "native":
            return Mesh(d.vertex_uv, d.skin_faces)
        if isinstance(vertices, Mesh):
            return vertices
        if vertices == "face":
            keep = (d.skin_faces < facekit.PARTS["face"][1]).all(1)
            used = np.unique(d.skin_faces[keep])
            remap = np.full(len(d.vertex_uv), -1, np.int32)
            remap[used] = np.arange(len(used))
            return Mesh(d.vertex_uv[used], remap[d.skin_faces[keep]])
        if isinstance(vertices, (int, np.integer)) and not isinstance(vertices, bool) and vertices >= 100:
            return self._resampled(int(vertices))
        raise ValueError(f"vertices must be None, 'native', 'face', a vertex count >= 100 or a Mesh, got {vertices!r}")

    @functools.lru_cache(maxsize=8)
    def _resampled(self, n: int) -> Mesh:
        d = self.data
        x = d.kit.neutral[: len(d.vertex_uv)]
        verts, faces = x, d.skin_faces
        while len(verts) < n:           # midpoint subdivision until above the count, then decimate down
            verts, faces = resample.subdivide(verts, faces, "midpoint")
        if len(verts) > n:
            verts, faces = resample.decimate(verts, faces, int(round(len(faces) * n / len(verts))))
        # each vertex back onto the neutral skin: its UV is its closest point's, in that triangle's corners
        loc = gmesh.locate(verts, gmesh.surface_index(gmesh.Mesh(x, d.skin_faces)))
        uv = np.einsum("kc,kcd->kd", loc.bary, d.skin_uv[loc.face_ids])
        return Mesh(uv.astype(np.float32), faces.astype(np.int32))

    @functools.cached_property
    def _locate_host(self):
        d = self.data

        @functools.lru_cache(maxsize=16)
        def locate(key: bytes):
            uv = np.frombuffer(key, np.float32).reshape(-1, 2).astype(np.float64)
            loc = gmesh.locate(np.c_[uv, np.zeros(len(uv))], d.uv_index)
            return loc.face_ids.astype(np.int32), loc.bary.astype(np.float32)
        return locate

    def locate_uv(self, uv):
        """Skin triangle (K,) and barycentrics (K, 3) of UV points (K, 2); usable under ``jit``."""
        uv = jnp.asarray(uv, jnp.float32)
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise ValueError(f"uv must have shape (V, 2), got {uv.shape}")
        shapes = (jax.ShapeDtypeStruct(uv.shape[:1], jnp.int32), jax.ShapeDtypeStruct(uv.shape[:1] + (3,), jnp.float32))
        return jax.pure_callback(lambda u: self._locate_host(np.asarray(u, np.float32).tobytes()), shapes, uv,
                                 vmap_method="sequential")

    def _at_uv(self, values, uv):
        tri, bary = self.locate_uv(uv)
        corners = values[jnp.asarray(self.data.skin_faces)[tri]]               # (K, 3, C)
        return jnp.einsum("kc,kcd->kd", bary, corners)

    def surface(self, ident, uv, b=None):
        return self._at_uv(self._head(ident, b, len(self.data.vertex_uv)), uv)

    def landmark_uv(self, layout: str = "ibug68") -> np.ndarray:
        if layout not in self.landmark_layouts:
            raise ValueError(f"unknown landmark layout {layout!r}; the ICT model has {self.landmark_layouts}")
        kit = self.data.kit
        return _landmarks.uv_of(kit, *_landmarks.layout(kit, layout)).astype(np.float32)

    def region(self, name: str, uv) -> np.ndarray:
        if name not in REGIONS:
            raise ValueError(f"unknown region {name!r}; the ICT model has {REGIONS}")
        tri, bary = (np.asarray(a) for a in self.locate_uv(uv))
        corner = self.data.skin_faces[tri, np.argmax(bary, 1)]
        return self.data.labels[name][corner]

    @functools.cached_property
    def fields(self) -> _albedo.Fields:
        """The albedo's per-vertex fields of the whole head (:func:`facejax.data.ict.albedo.fields`)."""
        return _albedo.fields(self.data.kit)

    def albedo(self, ident, uv, b=None):
        """The painted albedo (:mod:`facejax.data.ict.albedo`) at UV points of the skin, (V, 3) linear RGB."""
        tri, bary = self.locate_uv(uv)
        corners = jnp.asarray(self.data.skin_faces)[tri]
        at = _albedo.Fields(*(jnp.einsum("kc,kc...->k...", bary, jnp.asarray(a)[corners]) for a in self.fields))
        return _albedo.albedo(ident["albedo"], at, b, self.expressions)

    @functools.cached_property
    def tissue_depth(self) -> np.ndarray:
        """Soft-tissue depth (14062,) mm of every skin vertex (:func:`facejax.data.ict.skull.tissue_depth`
        on the generic neutral; the mouth and eye sockets, which line cavities, at its minimum)."""
        kit, n = self.data.kit, len(self.data.vertex_uv)
        lm = _landmarks.xyz_of(kit, *_landmarks.layout(kit, "ibug68"))
        t = _skull.tissue_depth(kit.neutral[:n], lm)
        t[facekit.PARTS["mouth_socket"][0]:n] = _skull.MIN_MM
        return t.astype(np.float32)

    @functools.cached_property
    def _stable_parts(self) -> dict:
        """The four :meth:`stable_weights` terms per skin vertex, each (14062,) in [0, 1]: a zone on the
        generic neutral times the vertex's stillness (see :meth:`stable_weights`)."""
        d = self.data
        kit, n = d.kit, len(d.vertex_uv)
        x, y, z = kit.neutral[:n].astype(np.float64).T
        ax = np.abs(x)                                                  # +x is the subject's left
        lm = _landmarks.xyz_of(kit, *_landmarks.layout(kit, "ibug68"))
        eye_y = lm[[36, 39, 42, 45], 1].mean()                          # the eye corners' height
        outer = np.abs(lm[[36, 45], 0]).mean()                          # the outer corners' |x|
        brow_y = lm[17:27, 1].mean()
        ear_z = lm[[0, 16], 2].mean()                                   # the jaw line's top, by the ear
        nasion = lm[27]
        # how far the 53 upstream shapes move each vertex (RMS over the shapes, mm): the mechanisms move
        # an identity's skin where its generic shapes do, so this ranks the skin by how still it stays
        rms = np.sqrt(np.mean(np.sum(kit.expression[:, :n].astype(np.float64) ** 2, -1), 0))
        # a vertex moving as much as the face's median vertex weighs half: the weights fall off with the
        # variance of the non-rigid motion, as inverse-variance weights of a rigid fit would
        r0 = np.median(rms[d.labels["face"]])
        still = r0 ** 2 / (r0 ** 2 + rms ** 2)
        side = _albedo.smoothstep(outer + 10.0, outer + 25.0, ax)      # lateral to the orbit's rim
        zones = {
            # the temples and the side of the cranium above the eye line, in front of the ear
            "temples": (side * _albedo.smoothstep(eye_y - 10.0, eye_y + 5.0, y)
                        * _albedo.smoothstep(ear_z - 35.0, ear_z - 15.0, z)),
            # the upper forehead, well above the brows, up to the face part's edge at the hairline (it
            # slides with the frontalis: low default weight)
            "forehead": (1.0 - side) * _albedo.smoothstep(brow_y + 8.0, brow_y + 18.0, y) * d.labels["face"],
            # the nasion between the eyes
            "nose_bridge": _bump(x / 8.0, (y - nasion[1]) / 8.0),
            # the upper zygoma, below and lateral to the outer eye corner
            "cheekbones": _bump((ax - outer - 12.0) / 12.0, (y - eye_y + 20.0) / 10.0),
        }
        # exactly zero off the outer skin (sockets) and on the eyelids, the mouth and the jaw
        keep = d.labels["skin"] & ~d.labels["eyes"] & ~d.labels["mouth"] & ~d.labels["mandible"]
        return {k: (v * still * keep).astype(np.float32) for k, v in zones.items()}

    def stable_weights(self, uv, *, temples: float = 1.0, forehead: float = 0.1, nose_bridge: float = 0.3,
                       cheekbones: float = 0.1):
        """Per-point weights (V,) >= 0 toward skin that expressions barely move, at UV points (V, 2), for
        rigid stabilisation (:func:`facejax.geometry.stabilization.stabilize`, the retargeting baselines'
        ``rigid_weights``); the keywords and defaults are SynthFaceDB's
        (:func:`facejax.data.synthfaces.layout.stable_weights`), so ``temples=1`` with the others 0 is
        temples only. Each term is a zone of the generic neutral, placed by its iBUG-68 landmarks,
        times the skin's stillness:

        - ``temples``: lateral to the orbit (outer eye corners + 10..25 mm), above the eye line, in front
          of the ear;
        - ``forehead``: above the brows (their landmarks + 8..18 mm), inside the temples, up to the face
          part's edge (the hairline);
        - ``nose_bridge``: a bump of 8 mm radius at the nasion (landmark 27);
        - ``cheekbones``: a 12 x 10 mm bump 12 mm lateral to and 20 mm below the outer eye corners.

        Stillness is ``r0^2 / (r0^2 + r^2)``: ``r`` is the RMS over the 53 upstream shapes of how far each
        moves the vertex, ``r0`` its median over the ``"face"`` region (about 1 mm), so the weights
        follow the inverse variance of the expression motion (the temples move about 0.3 mm RMS, the
        brows' shapes moving them most). The socket, eyelid (``"eyes"``), ``"mouth"`` and
        ``"mandible"`` vertices are exactly zero. Weights at UV points are interpolated barycentrically
        from the skin vertices. ``tests/data/test_ict.py`` checks that the weighted skin moves less than
        the same weights placed at random."""
        for name, value in (("temples", temples), ("forehead", forehead), ("nose_bridge", nose_bridge),
                            ("cheekbones", cheekbones)):
            if isinstance(value, bool) or not (isinstance(value, (int, float, np.integer, np.floating))
                                               and np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        parts = self._stable_parts
        w = (temples * parts["temples"] + forehead * parts["forehead"] + nose_bridge * parts["nose_bridge"]
             + cheekbones * parts["cheekbones"])
        return self._at_uv(jnp.asarray(w, jnp.float32)[:, None], uv)[:, 0]

    def skull(self, ident, uv, b=None):
        """Bone (V, 3) mm under the skin at UV points: the identity's neutral skin moved inward along its
        vertex normals by :attr:`tissue_depth`; with ``b`` the mandible (the ``"mandible"`` region, where
        the jaw moves the skin more than half-way) turns rigidly with the jaw of ``b`` and the cranium
        stays put, as in SynthFaceDB."""
        d, n = self.data, len(self.data.vertex_uv)
        neutral = self._head(ident, None, n)
        faces = jnp.asarray(d.skin_faces)
        bone = neutral - jnp.asarray(self.tissue_depth)[:, None] * _skull.vertex_normals(neutral, faces, jnp)
        if b is not None and self.mechanisms.jaw:
            n_e = len(self.expressions)
            b = jnp.asarray(b, jnp.float32)
            if b.shape != (n_e,):
                raise ValueError(f"b must be None or ({n_e},) blendweights over ICTFaceModel.expressions, got {b.shape}")
            twists = self.rig(ident)[2]
            jaw_ids = np.array([self.expressions.index(s) for s in anat.JAW_SHAPES])
            gain = jnp.exp(GAIN_SIGMA * jnp.asarray(ident["gain"], jnp.float32)) if self.mechanisms.gains else 1.0
            r, t = _se3_exp(jnp.einsum("k,kj->j", (b * gain)[jaw_ids], twists))
            bone = jnp.where(jnp.asarray(d.labels["mandible"])[:, None], bone @ r.T + t, bone)
        return self._at_uv(bone, uv)


ICT = ICTFaceModel()
