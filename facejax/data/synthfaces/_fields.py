"""Small smooth scalar fields used to place features and masks in canonical millimetres."""

import jax
import jax.numpy as jnp


def gauss(x):
    return jnp.exp(-0.5 * x * x)


def gauss2(a, b):
    return jnp.exp(-0.5 * (a * a + b * b))


def smoothstep(e0, e1, x):
    """0 at e0, 1 at e1 (either order), C1 in between."""
    t = jnp.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def sigmoid(x):
    return jax.nn.sigmoid(x)


def segment_distance(px, py, ax, ay, bx, by):
    """Distance from points (px, py) to the segment a-b, and the clamped position t along it."""
    dx, dy = bx - ax, by - ay
    t = jnp.clip(((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy), 0.0, 1.0)
    return jnp.hypot(px - (ax + t * dx), py - (ay + t * dy)), t


def rotate(points, pivot, axis, angle):
    """Rodrigues rotation of (..., 3) points about the line (pivot, unit axis) by per-point ``angle``."""
    p = points - pivot
    c, s = jnp.cos(angle)[..., None], jnp.sin(angle)[..., None]
    axis = jnp.broadcast_to(axis, p.shape)
    dot = jnp.sum(p * axis, -1, keepdims=True)
    return pivot + p * c + jnp.cross(axis, p) * s + axis * dot * (1.0 - c)
