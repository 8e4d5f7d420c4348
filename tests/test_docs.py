"""Every ```python block of docs/synthfaces.md, docs/sdfm.md, docs/shape_transformer.md, docs/ict.md, docs/solvers.md and
docs/registration.md runs, in order, each with fresh globals."""

import os
import re

import pytest
import subprocess
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1] / "docs"
BLOCKS = {"synthfaces.md": 6, "sdfm.md": 3, "shape_transformer.md": 2, "ict.md": 2, "registration.md": 9, "solvers.md": 7}

# Runs the blocks in a child process: it gets its own XLA flags (below) and none of the examples'
# state (compiled functions, scan's topology cache) leaks into the rest of the test session.
_RUNNER = r"""
import re, sys, traceback
from pathlib import Path
doc = Path(sys.argv[1])
blocks = re.findall(r"```python\n(.*?)```", doc.read_text(), re.S)
for i, block in enumerate(blocks):
    try:
        exec(compile(block, f"{doc} (python block {i})", "exec"), {"__name__": f"docs_block_{i}"})
    except Exception:
        print(f"python block {i} of {doc.name} failed:\n{block}", file=sys.stderr)
        traceback.print_exc()
        sys.exit(1)
print(f"ran {len(blocks)} blocks")
"""


def docs_env() -> dict:
    """The child's environment. The examples are dominated by XLA compiling the generator (the database
    build alone compiles for ~20 s); a lower backend optimisation level roughly halves that and does
    not change what the examples check (tests/test_docs_margins.py runs them with the same flags)."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()
    return env


# registration.md's nine blocks register five scans (about a minute) and solvers.md's seven compile every
# optimistix problem (about two minutes; the problems themselves are tested in tests/geometry/test_problems.py
# and tests/retarget/test_fit_problems.py): long end-to-end runs, in `make test-slow`
SLOW = {"registration.md", "solvers.md"}


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in sorted(BLOCKS)])
def test_docs_examples_run(tmp_path, name):
    doc = DOCS / name
    blocks = re.findall(r"```python\n(.*?)```", doc.read_text(), re.S)
    # Guards against a renamed fence silently dropping examples.
    assert len(blocks) == BLOCKS[name]
    res = subprocess.run([sys.executable, "-c", _RUNNER, str(doc)], cwd=tmp_path, env=docs_env(),
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"ran {len(blocks)} blocks" in res.stdout
