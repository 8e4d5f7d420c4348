"""facejax: a JAX functional library for controllable face-capture training data.

Models are pairs of pure functions ``init(key, ...) -> params`` and ``apply(params, x, ...)``
whose params are nested dicts of arrays. See README.md for the layout.
"""

__version__ = "0.1.0"
