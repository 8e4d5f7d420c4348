"""Pure init/apply layers. Each submodule is one layer: ``init(key, ...) -> params``, ``apply(params, x, ...)``.

``from facejax import nn`` then ``nn.dense.init(...)``, ``nn.xca.apply(...)`` and so on.
"""

from facejax.nn import (activations, attention, conv, dense, initializers, mlp, modulation, norm, pool, resmlp,
                        siren, transformer, upsample, xca, xcit)

__all__ = ["activations", "attention", "conv", "dense", "initializers", "mlp", "modulation", "norm", "pool",
           "resmlp", "siren", "transformer", "upsample", "xca", "xcit"]
