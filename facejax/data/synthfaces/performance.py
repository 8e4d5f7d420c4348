"""Performances: smooth blendweight sequences (T, 24) at 30 fps, and smooth rigid head motion.

Three kinds of :func:`performance`:

- ``"dialogue"``: speech-like mouth motion. Syllables at 3-6 Hz alternate a consonant key (jaw nearly
  closed; compress for m/b/p, upper_lip_raise for f/v, kiss for w, ...) with a vowel key (jaw_open with
  lower_lip_depress, stretch_wide, funnel or kiss), grouped into phrases with short rests; plus blinks
  (both ``eyes_closed_*`` together, 150-170 ms, every 2-6 s), occasional slow brow raises and small
  smiles.
- ``"workout"``: a facial workout through every expression at full strength (0.95-1), each eased in
  over 0.25-0.35 s and held 0.5-0.9 s, with a combination (surprise, anger, laugh, ...) after every
  third single expression and occasional rests at neutral.
- ``"keyframes"``: random sparse blendweight vectors (1-4 active expressions, or neutral) reached by
  ease-in/out transitions of 0.3-1.2 s and held 0.2-1 s.

Keys are joined by cosine ease-in/out (zero velocity at every key). Every channel changes by at most
:data:`MAX_STEP` per frame, except blinks (``eyes_closed_*`` in dialogue), which close over two frames
and change by at most :data:`BLINK_MAX_STEP`. ``b[0]`` (neutral) is always 0 and all weights are in
[0, 1].

Construction is host-side numpy: keyframe schedules have random, data-dependent lengths, which do not
fit jit. Each track draws from its own numpy generator seeded from the JAX key, so a sequence is a
deterministic function of ``(key, kind)`` and the prefix of any longer one:
``performance(key, n)[:m] == performance(key, m)``; the same holds for :func:`head_motion`.
:func:`rotation_matrix` and :func:`apply_rigid` are pure JAX (jittable, differentiable at 0).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from facejax import checks
from facejax.data.synthfaces.expressions import EXPRESSIONS, INDEX, N_EXPRESSIONS

__all__ = ["KINDS", "FPS", "MAX_STEP", "BLINK_MAX_STEP", "performance", "head_motion", "rotation_matrix",
           "apply_rigid"]

KINDS = ("dialogue", "workout", "keyframes")
FPS = 30
MAX_STEP = 0.35          # bound on |b[t + 1] - b[t]| for every channel (blinks excepted)
BLINK_MAX_STEP = 0.75    # bound for eyes_closed_* in dialogue: a blink closes over two frames
_DESIGN_STEP = 0.3       # what transitions are limited to, a margin under MAX_STEP

_MOUTH = ("jaw_open", "funnel", "kiss", "compress", "stretch_wide", "upper_lip_raise", "lower_lip_depress")
# Phoneme-like mouth shapes as weights of _MOUTH (jaw, funnel, kiss, compress, stretch, upper, lower).
_VOWELS = {  # name: (shape, probability)
    "a": ((0.65, 0.0, 0.0, 0.0, 0.05, 0.0, 0.35), 0.28),
    "e": ((0.50, 0.0, 0.0, 0.0, 0.35, 0.05, 0.20), 0.24),
    "i": ((0.38, 0.0, 0.0, 0.0, 0.60, 0.10, 0.05), 0.18),
    "o": ((0.50, 0.60, 0.10, 0.0, 0.0, 0.0, 0.10), 0.16),
    "u": ((0.38, 0.35, 0.65, 0.0, 0.0, 0.0, 0.0), 0.14),
}
_CONSONANTS = {
    "mbp": ((0.00, 0.0, 0.0, 0.65, 0.0, 0.0, 0.0), 0.22),
    "fv": ((0.05, 0.0, 0.0, 0.15, 0.0, 0.35, 0.0), 0.12),
    "w": ((0.05, 0.30, 0.70, 0.0, 0.0, 0.0, 0.0), 0.08),
    "sh": ((0.07, 0.45, 0.15, 0.0, 0.0, 0.25, 0.0), 0.10),
    "tdnslkg": ((0.06, 0.0, 0.0, 0.0, 0.12, 0.05, 0.0), 0.48),
}
# Workout combinations (name: weights); no pair of antagonists (jaw_left/right, brows up/down, ...).
_COMBOS = (
    {"jaw_open": 0.8, "brows_up": 1.0, "eyes_wide": 0.9},                                   # surprise
    {"stretch_wide": 0.8, "brows_up": 0.7, "eyes_wide": 1.0},                               # fear
    {"brows_down": 1.0, "sneer": 0.6, "compress": 0.6},                                     # anger
    {"sneer": 1.0, "upper_lip_raise": 0.7, "brows_down": 0.5},                              # disgust
    {"smile": 1.0, "jaw_open": 0.6, "eyes_closed_left": 0.5, "eyes_closed_right": 0.5},     # laugh
    {"frown": 1.0, "chin_raise": 0.7, "brows_up": 0.3},                                     # sadness
    {"smile": 0.8, "eyes_closed_left": 1.0},                                                # wink
    {"eyes_closed_right": 1.0, "mouth_right": 0.6},                                         # wink
    {"cheek_puff": 1.0, "compress": 0.5},                                                   # blowfish
    {"jaw_open": 0.7, "jaw_left": 1.0},
    {"jaw_open": 1.0, "stretch_wide": 0.8, "brows_down": 0.5},                              # scream
    {"funnel": 1.0, "eyes_wide": 0.8},
    {"kiss": 1.0, "mouth_left": 0.7},
)


def _rngs(key, n: int) -> list[np.random.Generator]:
    """``n`` independent numpy generators seeded from a JAX key, one per track, so that one track's
    length (which depends on n_frames) never shifts another's draws."""
    bits = np.asarray(jax.random.bits(key, (4,), jnp.uint32)).tolist()
    return [np.random.default_rng([*bits, stream]) for stream in range(n)]


def _limit(times: np.ndarray, values: np.ndarray, step: float) -> np.ndarray:
    """Clamp each key's change from the previous key so the cosine ease between them moves at most
    ``step`` per frame: its peak slope is (pi / 2) |dv| / (dt * FPS), and by the mean-value theorem a
    frame-to-frame difference never exceeds the peak slope."""
    out = values.copy()
    for k in range(1, len(times)):
        room = step * (times[k] - times[k - 1]) * FPS * 2.0 / np.pi
        out[k] = out[k - 1] + np.clip(out[k] - out[k - 1], -room, room)
    return out


def _sample(times: np.ndarray, values: np.ndarray, n_frames: int) -> np.ndarray:
    """Cosine ease between keys (``times`` (K,) s strictly increasing, ``values`` (K, C)) at the frame
    times; constant after the last key. Equal consecutive keys give exactly constant frames (holds)."""
    t = np.arange(n_frames) / FPS
    k = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    s = np.clip((t - times[k]) / (times[k + 1] - times[k]), 0.0, 1.0)
    w = (0.5 - 0.5 * np.cos(np.pi * s))[:, None]
    return values[k] + (values[k + 1] - values[k]) * w


def _events(rng, duration, n_channels, gap, rise, hold, fall, amplitude, first=(0.5, 3.0)):
    """Isolated bumps (rise, hold, fall back to 0) separated by random gaps; ranges are (lo, hi) s.
    Returns key times (K,) and values (K, n_channels) covering [0, duration]."""
    times, values = [0.0], [0.0]
    t = rng.uniform(*first)
    while times[-1] <= duration:
        a = rng.uniform(*amplitude)
        r, h, f = rng.uniform(*rise), rng.uniform(*hold), rng.uniform(*fall)
        times += [t, t + r, t + r + h, t + r + h + f]
        values += [0.0, a, a, 0.0]
        t = t + r + h + f + rng.uniform(*gap)
    return np.asarray(times), np.repeat(np.asarray(values)[:, None], n_channels, 1)


def _pick(rng, table):
    names = list(table)
    p = np.array([table[n][1] for n in names])
    return np.asarray(table[names[rng.choice(len(names), p=p / p.sum())]][0])


def _speech(rng, duration):
    """Mouth keys: consonant at each syllable start, vowel mid-syllable, phrases separated by rests."""
    times, values = [0.0], [np.zeros(len(_MOUTH))]
    t = rng.uniform(0.1, 0.5)
    while times[-1] <= duration:
        rate = rng.uniform(3.0, 6.0)                       # syllables per second, per phrase
        for _ in range(rng.integers(8, 21)):
            syllable = 1.0 / (rate * rng.uniform(0.85, 1.15))
            emphasis = rng.uniform(0.85, 1.05)
            vowel = np.clip(_pick(rng, _VOWELS) * emphasis + rng.normal(0.0, 0.03, len(_MOUTH)), 0.0, 1.0)
            consonant = np.clip(_pick(rng, _CONSONANTS) * rng.uniform(0.7, 1.1), 0.0, 1.0)
            times += [t, t + syllable * rng.uniform(0.4, 0.6)]
            values += [consonant, vowel]
            t += syllable
        rest = np.zeros(len(_MOUTH))
        rest[_MOUTH.index("compress")] = rng.uniform(0.0, 0.15)
        rest[_MOUTH.index("jaw_open")] = rng.uniform(0.05, 0.15)      # lips relaxed, slightly parted
        pause = rng.uniform(0.2, 0.45)
        times += [t, t + pause]
        values += [rest, rest]
        t += pause + rng.uniform(0.1, 0.2)
    times, values = np.asarray(times), np.stack(values)
    return times, _limit(times, values, _DESIGN_STEP)


def _dialogue(rngs, n_frames):
    duration = n_frames / FPS
    out = np.zeros((n_frames, N_EXPRESSIONS))
    mouth = _sample(*_speech(rngs[0], duration), n_frames)
    out[:, [INDEX[n] for n in _MOUTH]] = mouth
    # Blinks: 150-170 ms from start to end; closing takes exactly two frames, so one frame moves at most
    # sin(pi / 4) < BLINK_MAX_STEP (see _limit for the slope bound).
    blink = _events(rngs[1], duration, 2, gap=(2.0, 6.0), rise=(2 / FPS, 2 / FPS), hold=(0.005, 0.5 / FPS),
                    fall=(2.5 / FPS, 2.5 / FPS), amplitude=(0.85, 1.0))
    out[:, [INDEX["eyes_closed_left"], INDEX["eyes_closed_right"]]] = _sample(*blink, n_frames)
    brows = _events(rngs[2], duration, 1, gap=(3.0, 9.0), rise=(0.3, 0.5), hold=(0.2, 1.0), fall=(0.4, 0.7),
                    amplitude=(0.2, 0.6), first=(1.0, 5.0))
    out[:, INDEX["brows_up"]] = _sample(*brows, n_frames)[:, 0]
    smile = _events(rngs[3], duration, 1, gap=(2.0, 6.0), rise=(0.4, 0.8), hold=(0.5, 2.0), fall=(0.5, 1.0),
                    amplitude=(0.1, 0.35), first=(0.5, 4.0))
    out[:, INDEX["smile"]] = _sample(*smile, n_frames)[:, 0]
    return out


def _workout(rngs, n_frames):
    rng, duration = rngs[0], n_frames / FPS
    singles = [n for n in EXPRESSIONS if n != "neutral"]
    times, values = [0.0, rng.uniform(0.2, 0.5)], [np.zeros(N_EXPRESSIONS)] * 2
    order: list[str] = []
    count = 0

    def pose(v, hold):
        t_in = rng.uniform(0.25, 0.35)
        times.extend([times[-1] + t_in, times[-1] + t_in + hold])
        values.extend([v, v])

    while times[-1] <= duration:
        if not order:
            order = [singles[i] for i in rng.permutation(len(singles))]
        v = np.zeros(N_EXPRESSIONS)
        v[INDEX[order.pop()]] = rng.uniform(0.95, 1.0)
        pose(v, rng.uniform(0.5, 0.9))
        count += 1
        if count % 3 == 0:
            v = np.zeros(N_EXPRESSIONS)
            for name, w in _COMBOS[rng.integers(len(_COMBOS))].items():
                v[INDEX[name]] = min(1.0, w * rng.uniform(0.9, 1.05))
            pose(v, rng.uniform(0.5, 0.9))
            if rng.random() < 0.5:
                pose(np.zeros(N_EXPRESSIONS), rng.uniform(0.2, 0.4))
    times, values = np.asarray(times), np.stack(values)
    return _sample(times, _limit(times, values, _DESIGN_STEP), n_frames)


def _keyframes(rngs, n_frames):
    rng, duration = rngs[0], n_frames / FPS
    times, values = [0.0], [np.zeros(N_EXPRESSIONS)]
    while times[-1] <= duration:
        v = np.zeros(N_EXPRESSIONS)
        if rng.random() >= 0.15:                            # else: back to neutral
            active = rng.choice(np.arange(1, N_EXPRESSIONS), rng.choice([1, 2, 3, 4], p=[0.3, 0.35, 0.25, 0.1]),
                                replace=False)
            v[active] = rng.uniform(0.2, 1.0, len(active))
        t_move, hold = rng.uniform(0.3, 1.2), rng.uniform(0.2, 1.0)
        times.extend([times[-1] + t_move, times[-1] + t_move + hold])
        values.extend([v, v])
    times, values = np.asarray(times), np.stack(values)
    return _sample(times, _limit(times, values, _DESIGN_STEP), n_frames)


def performance(key, n_frames: int, kind: str) -> Float[Array, "T 24"]:
    """A blendweight performance: (n_frames, 24) float32 in [0, 1] at :data:`FPS` frames per second.

    ``kind`` is one of :data:`KINDS` (see the module docstring). Deterministic for ``key``; the first
    m frames do not depend on ``n_frames``. Host-side construction (not jittable).
    """
    checks.prng_key(key)
    n_frames = checks.integer(n_frames, "n_frames", 0)
    builders = {"dialogue": _dialogue, "workout": _workout, "keyframes": _keyframes}
    if kind not in builders:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    out = builders[kind](_rngs(key, 4), n_frames) if n_frames else np.zeros((0, N_EXPRESSIONS))
    out = np.clip(out, 0.0, 1.0)
    out[:, INDEX["neutral"]] = 0.0
    return jnp.asarray(out, jnp.float32)


def head_motion(key, n_frames: int, *, max_rotation_deg: float = 15.0, max_translation_mm: float = 20.0
                ) -> tuple[Float[Array, "T 3"], Float[Array, "T 3"]]:
    """Smooth random rigid head motion at :data:`FPS`: ``(rotvec (T, 3) radians axis-angle, translation
    (T, 3) mm)``.

    Each component is a sum of three sinusoids of 0.05-0.8 Hz with random phases. Amplitudes are set so
    the bounds hold for all time, not just for the frames drawn: the rotation angle ``|rotvec|`` never
    exceeds ``max_rotation_deg`` (axis x is a nod, y a turn, z a tilt; turns are largest) and each
    translation component stays within ``+-max_translation_mm``. Deterministic for ``key``; a shorter
    sequence is a prefix of a longer one.
    """
    checks.prng_key(key)
    n_frames = checks.integer(n_frames, "n_frames", 0)
    for name, value in (("max_rotation_deg", max_rotation_deg), ("max_translation_mm", max_translation_mm)):
        if not np.isfinite(value) or value < 0:
            raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    if max_rotation_deg > 180.0:
        raise ValueError(f"max_rotation_deg must be <= 180, got {max_rotation_deg!r}")
    rng = _rngs(key, 1)[0]
    t = np.arange(n_frames) / FPS

    def channel(budget):  # sum of |amplitudes| == budget bounds the channel by budget
        f, phase = rng.uniform(0.05, 0.8, 3), rng.uniform(0.0, 2 * np.pi, 3)
        a = rng.dirichlet(np.ones(3)) * budget
        return np.sum(a * np.sin(2 * np.pi * f * t[:, None] + phase), -1)

    share = np.abs(rng.normal(size=3)) * np.array([1.0, 1.5, 0.6]) + 1e-3
    share /= np.linalg.norm(share)          # per-axis budgets with unit norm bound |rotvec|
    rot_budget = np.deg2rad(max_rotation_deg) * rng.uniform(0.6, 1.0)
    rotvec = np.stack([channel(rot_budget * s) for s in share], -1)
    translation = np.stack([channel(max_translation_mm * rng.uniform(0.3, 1.0)) for _ in range(3)], -1)
    return jnp.asarray(rotvec.reshape(n_frames, 3), jnp.float32), \
        jnp.asarray(translation.reshape(n_frames, 3), jnp.float32)


def rotation_matrix(rotvec: Float[Array, "... 3"]) -> Float[Array, "... 3 3"]:
    """Rotation matrices (..., 3, 3) of axis-angle vectors (..., 3) in radians (Rodrigues' formula).
    Jittable; exact and differentiable at and near zero angle (Taylor branch)."""
    rotvec = jnp.asarray(rotvec)
    if rotvec.shape[-1:] != (3,):
        raise ValueError(f"rotvec must have a last axis of 3, got shape {rotvec.shape}")
    if not jnp.issubdtype(rotvec.dtype, jnp.floating):
        rotvec = rotvec.astype(jnp.float32)
    th2 = jnp.sum(rotvec * rotvec, -1)
    small = th2 < 1e-6
    th = jnp.sqrt(jnp.where(small, 1.0, th2))          # the where keeps gradients finite at 0
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    # (1 - cos th) / th^2 written as 2 sin^2(th / 2) / th^2, which does not cancel in float32.
    b = jnp.where(small, 0.5 - th2 / 24.0, 2.0 * jnp.sin(0.5 * th) ** 2 / jnp.where(small, 1.0, th2))
    x, y, z = rotvec[..., 0], rotvec[..., 1], rotvec[..., 2]
    zero = jnp.zeros_like(x)
    k = jnp.stack([jnp.stack([zero, -z, y], -1), jnp.stack([z, zero, -x], -1),
                   jnp.stack([-y, x, zero], -1)], -2)
    eye = jnp.eye(3, dtype=rotvec.dtype)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def apply_rigid(verts: Float[Array, "... V 3"], rotvec: Float[Array, "... 3"],
                translation: Float[Array, "... 3"]) -> Float[Array, "... V 3"]:
    """Rotate points (..., V, 3) mm about the origin by ``rotvec`` (radians) and then translate by
    ``translation`` (mm): ``verts @ R.T + t``. Leading axes of ``rotvec``/``translation`` broadcast
    against those of ``verts`` (e.g. (T, V, 3) points with (T, 3) per-frame motion)."""
    verts, rotvec, translation = jnp.asarray(verts), jnp.asarray(rotvec), jnp.asarray(translation)
    if verts.ndim < 2 or verts.shape[-1] != 3:
        raise ValueError(f"verts must be (..., V, 3), got shape {verts.shape}")
    if rotvec.shape[-1:] != (3,) or translation.shape[-1:] != (3,):
        raise ValueError(f"rotvec and translation must have a last axis of 3, got shapes {rotvec.shape} "
                         f"and {translation.shape}")
    r = rotation_matrix(rotvec)
    return verts @ jnp.swapaxes(r, -1, -2) + translation[..., None, :]
