"""The README's Python examples run as written."""

import pathlib
import subprocess
import sys

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def test_readme_examples_run(tmp_path):
    text = README.read_text()
    blocks = [b.split("```")[0] for b in text.split("```python")[1:]]
    assert blocks, "README has no python examples"
    script = tmp_path / "readme_examples.py"
    script.write_text("\n".join(blocks) + "\nassert y.shape == (8, 68 * 3) and verts.shape == (5016, 3) and ict_verts.shape == (14062, 3)\n"
                      "assert r.srgb.shape == (128, 128, 3) and r.mask[64, 64] > 0.5\n")
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=1200)   # a hang guard only
    assert r.returncode == 0, r.stderr[-2000:]
