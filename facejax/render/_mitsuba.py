"""The one place facejax chooses a Mitsuba 3 variant.

Mitsuba's ``llvm_ad_rgb`` variant JIT-compiles through the system's libLLVM. With LLVM 14/15 it
aborts the whole process ("Cannot select ... fminimum"); with Debian's ``libllvm19`` it works. An abort
cannot be caught, so :func:`variant` first renders a tiny scene with ``llvm_ad_rgb`` in a subprocess
and only then switches this process to it; otherwise it falls back to ``scalar_rgb`` (slow, but
correct) with one warning. The probe runs once per process (about 2 s); ``FACEJAX_MITSUBA_VARIANT``
skips it and forces a variant.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys
import warnings

__all__ = ["PREFERRED", "FALLBACK", "probe", "variant", "mi"]

PREFERRED = "llvm_ad_rgb"
FALLBACK = "scalar_rgb"
_PROBE = ("import mitsuba as mi, sys; mi.set_variant(sys.argv[1]); "
          "scene = mi.load_dict({'type': 'scene', 'sphere': {'type': 'sphere'}, 'light': {'type': 'constant'},"
          " 'integrator': {'type': 'path'},"
          " 'sensor': {'type': 'perspective', 'film': {'type': 'hdrfilm', 'width': 8, 'height': 8}}});"
          " mi.render(scene, spp=1)")


def probe(name: str, timeout: float = 120.0) -> bool:
    """True if variant ``name`` renders a tiny scene in a fresh process (a crash there is contained)."""
    try:
        r = subprocess.run([sys.executable, "-c", _PROBE, name], capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return False
    return r.returncode == 0


@functools.lru_cache(maxsize=1)
def variant() -> str:
    """Set and return the Mitsuba variant this process renders with (``llvm_ad_rgb`` when it works)."""
    import mitsuba

    forced = os.environ.get("FACEJAX_MITSUBA_VARIANT")
    if forced:
        if forced not in mitsuba.variants():
            raise ValueError(f"FACEJAX_MITSUBA_VARIANT={forced!r} is not one of {mitsuba.variants()}")
        mitsuba.set_variant(forced)
        return forced
    if mitsuba.variant() == PREFERRED:       # already switched (e.g. by the caller): nothing to probe
        return PREFERRED
    if PREFERRED in mitsuba.variants() and probe(PREFERRED):
        mitsuba.set_variant(PREFERRED)
        return PREFERRED
    warnings.warn(f"Mitsuba's {PREFERRED} variant does not run here (it needs LLVM >= 16, e.g. Debian's "
                  f"libllvm19; `make test` installs it); rendering falls back to the much slower {FALLBACK}",
                  RuntimeWarning, stacklevel=2)
    mitsuba.set_variant(FALLBACK)
    return FALLBACK


def mi():
    """The ``mitsuba`` module with :func:`variant` applied."""
    import mitsuba

    variant()
    return mitsuba
