"""facejax: a JAX functional library for controllable face-capture training data.

Models are pure functions ``init(key, cfg, ...) -> params`` and ``apply(params, cfg, x, ...)``
whose params are nested dicts of arrays. See README.md for the layout.
"""

__version__ = "0.1.0"
