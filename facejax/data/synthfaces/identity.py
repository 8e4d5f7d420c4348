"""Identities: named head proportions and features, sampled from a few latent traits plus noise.

An identity is a flat dict of arrays (a pytree), so batches of identities are the same dict with a
leading axis and every generator function can be ``jax.vmap``-ed over it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from facejax.data.synthfaces.expressions import N_EXPRESSIONS

__all__ = ["PARAMETERS", "sample_identity", "sample_identities", "mean_identity", "N_RESIDUAL", "N_FRECKLES", "N_MOLES"]

N_RESIDUAL, N_FRECKLES, N_MOLES = 16, 96, 5

# name: (mean, spread, how the latent traits (masculinity, age, weight) shift it, meaning). Units mm unless
# noted. value = mean + spread * (0.6 * noise + sum(trait_coeff * (trait - 0.5) * 2)).
PARAMETERS = {
    "head_width":      (75.0, 4.0, (0.6, 0.0, 0.6), "half-width of the cranium"),
    "head_depth":      (95.0, 4.0, (0.5, 0.0, 0.3), "front-to-centre depth of the head"),
    "head_height":     (130.0, 6.0, (0.4, 0.0, 0.0), "cranial ellipse half-height"),
    "height_scale":    (1.0, 0.035, (0.5, 0.0, 0.0), "vertical scale of the whole face (ratio)"),
    "jaw_width":       (0.84, 0.035, (0.7, 0.0, 0.7), "jaw width relative to the cranium (ratio)"),
    "neck_radius":     (52.0, 3.0, (0.7, 0.0, 0.8), "neck half-width"),
    "eye_spacing":     (0.0, 2.5, (0.0, 0.0, 0.0), "extra half-distance between the eyes"),
    "eye_depth":       (11.0, 1.8, (0.3, 0.5, -0.7), "depth of the eye sockets"),
    "brow_ridge":      (3.5, 1.2, (0.9, 0.0, 0.0), "height of the brow ridge"),
    "nose_length":     (0.0, 3.5, (0.4, 0.3, 0.0), "extra nose length (tip moves down)"),
    "nose_width":      (1.0, 0.12, (0.3, 0.2, 0.4), "nose width (ratio)"),
    "nose_projection": (22.0, 3.0, (0.5, 0.2, 0.0), "how far the nose tip stands out"),
    "nose_bridge":     (1.0, 0.3, (0.4, 0.0, -0.3), "bridge height (ratio)"),
    "mouth_width":     (0.0, 3.0, (0.3, 0.0, 0.2), "extra half-width of the mouth"),
    "lip_thickness":   (1.0, 0.2, (-0.4, -0.4, 0.2), "lip fullness (ratio)"),
    "lower_face":      (0.0, 3.5, (0.6, 0.0, 0.0), "extra lower-face height (mouth and chin move down)"),
    "chin":            (8.0, 2.5, (0.6, 0.0, -0.3), "chin prominence"),
    "cheekbones":      (5.0, 1.5, (0.0, -0.3, -0.6), "cheekbone height"),
    "cheek_fat":       (2.0, 1.5, (0.0, -0.2, 1.0), "soft-tissue fullness of the cheeks and jowls"),
    "wrinkle_depth":   (0.9, 0.3, (0.2, 1.0, -0.3), "depth of expression wrinkles (age-like)"),
    "skin_tone":       (0.5, 0.3, (0.0, 0.0, 0.0), "0 light .. 1 dark (unitless)"),
    "redness":         (0.5, 0.2, (0.1, 0.2, 0.0), "skin undertone redness (unitless)"),
    "freckles":        (0.3, 0.3, (0.0, -0.3, 0.0), "freckle density (unitless)"),
    "iris":            (0.5, 0.4, (0.0, 0.0, 0.0), "iris colour, 0 dark brown .. 1 blue (unitless)"),
}
_CLIP = {"skin_tone": (0.0, 1.0), "redness": (0.0, 1.0), "freckles": (0.0, 1.0), "iris": (0.0, 1.0)}


def sample_identity(key) -> dict:
    """Draw one identity. Returns a dict: every name of :data:`PARAMETERS` as a scalar, plus

    - ``traits`` (3,): masculinity, age, weight in [0, 1];
    - ``residual_xy`` (16, 2), ``residual_sigma`` (16,), ``residual_amp`` (16,): a smooth random depth
      field (Gaussian bumps in canonical mm), so identities differ beyond the named parameters;
    - ``freckle_xy`` (96, 2), ``freckle_r`` (96,), ``mole_xy`` (5, 2), ``mole_r`` (5,): skin marks;
    - ``expr_gain`` (N_EXPRESSIONS,): identity-specific strength of each expression (0.7 .. 1.3);
    - ``expr_asym`` (N_EXPRESSIONS,): left/right imbalance of each expression (-0.25 .. 0.25, + favours the left);
    - ``expr_style`` (N_EXPRESSIONS,): how an identity performs each expression (0 .. 1), e.g. how much a smile
      lifts the cheeks versus the mouth corners, or how much the jaw slides versus rotates;
    - ``hinge`` (3,): jaw-hinge offset (mm); ``hinge_tilt`` (2,): hinge axis tilt (radians).
    """
    k = jax.random.split(key, 12)
    traits = jax.random.uniform(k[0], (3,))
    names = list(PARAMETERS)
    noise = jax.random.normal(k[1], (len(names),))
    out = {"traits": traits}
    for i, name in enumerate(names):
        mean, spread, coeff, _ = PARAMETERS[name]
        shift = sum(c * (traits[j] - 0.5) * 2.0 for j, c in enumerate(coeff))
        value = mean + spread * (0.6 * noise[i] + 0.6 * shift)
        if name in _CLIP:
            value = jnp.clip(value, *_CLIP[name])
        out[name] = value
    out["residual_xy"] = jax.random.uniform(k[2], (N_RESIDUAL, 2), minval=jnp.array([-90.0, -100.0]),
                                            maxval=jnp.array([90.0, 80.0]))
    out["residual_sigma"] = jax.random.uniform(k[3], (N_RESIDUAL,), minval=12.0, maxval=35.0)
    out["residual_amp"] = 1.2 * jax.random.normal(k[4], (N_RESIDUAL,))
    out["freckle_xy"] = jax.random.uniform(k[5], (N_FRECKLES, 2), minval=jnp.array([-60.0, -30.0]),
                                           maxval=jnp.array([60.0, 50.0]))
    out["freckle_r"] = jax.random.uniform(k[6], (N_FRECKLES,), minval=0.6, maxval=1.8)
    out["mole_xy"] = jax.random.uniform(k[7], (N_MOLES, 2), minval=jnp.array([-70.0, -90.0]),
                                        maxval=jnp.array([70.0, 70.0]))
    out["mole_r"] = jax.random.uniform(k[8], (N_MOLES,), minval=0.8, maxval=2.2) * (
        jax.random.uniform(k[9], (N_MOLES,)) < 0.5)   # about half the mole slots are empty
    kg = jax.random.split(k[10], 3)
    out["expr_gain"] = jax.random.uniform(kg[0], (N_EXPRESSIONS,), minval=0.7, maxval=1.3)
    out["expr_asym"] = jax.random.uniform(kg[1], (N_EXPRESSIONS,), minval=-0.25, maxval=0.25)
    out["expr_style"] = jax.random.uniform(kg[2], (N_EXPRESSIONS,))
    kh = jax.random.split(k[11])
    out["hinge"] = jnp.array([0.0, 1.0, 1.0]) * 4.0 * jax.random.normal(kh[0], (3,))
    out["hinge_tilt"] = 0.05 * jax.random.normal(kh[1], (2,))
    return out


def sample_identities(key, n: int) -> dict:
    """``n`` identities as one dict with a leading axis of size n (vmapped :func:`sample_identity`)."""
    return jax.vmap(sample_identity)(jax.random.split(key, n))


def mean_identity() -> dict:
    """The average identity: every parameter at its mean, no residual field, no marks, unit gains."""
    ident = sample_identity(jax.random.PRNGKey(0))
    for name, (mean, *_rest) in PARAMETERS.items():
        ident[name] = jnp.asarray(mean, jnp.float32)
    ident["traits"] = jnp.full((3,), 0.5)
    ident["residual_amp"] = jnp.zeros_like(ident["residual_amp"])
    ident["mole_r"] = jnp.zeros_like(ident["mole_r"])
    ident["freckles"] = jnp.asarray(0.0)
    ident["expr_gain"] = jnp.ones_like(ident["expr_gain"])
    ident["expr_asym"] = jnp.zeros_like(ident["expr_asym"])
    ident["expr_style"] = jnp.full_like(ident["expr_style"], 0.5)
    ident["hinge"] = jnp.zeros(3)
    ident["hinge_tilt"] = jnp.zeros(2)
    return ident
