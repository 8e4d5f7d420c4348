"""Set-up shared by several test files, built lazily.

With pytest-xdist every worker imports every test module, so work done at import time is paid by every
worker, even for the files it never runs; eager JAX calls (an XLA compile per primitive and shape) are
the costly kind. Build such inputs in fixtures (here when several files share them, else in the test
module) or in ``functools.cache``d helpers, never as module-level constants. This file imports nothing
heavy itself, so files that do not use JAX stay quick to run alone.

Session and module fixtures are shared by every test that asks for them: they hand out immutable values
only (JAX arrays, dicts of them that no test modifies, numpy arrays with ``flags.writeable = False``).
"""

import pytest


@pytest.fixture(scope="session")
def ident0() -> dict:
    """The SynthFaceDB identity of ``PRNGKey(0)``: a dict of JAX arrays (do not modify it; copy it)."""
    import jax

    from facejax.data import synthfaces as sf
    return sf.sample_identity(jax.random.PRNGKey(0))
