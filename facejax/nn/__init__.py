"""Pure init/apply layers. Each submodule is one layer: ``init(key, ...) -> params``, ``apply(params, x, ...)``."""
