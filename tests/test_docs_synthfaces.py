"""Every ```python block of docs/synthfaces.md runs, in order, each in fresh globals."""

import re
from pathlib import Path

DOC = Path(__file__).resolve().parents[1] / "docs" / "synthfaces.md"


def test_docs_synthfaces_examples_run(tmp_path, monkeypatch):
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
    # Guards against a renamed fence silently skipping examples: the doc has seven.
    assert len(blocks) == 7
    monkeypatch.chdir(tmp_path)      # any file an example writes lands in the test's temp folder
    for i, block in enumerate(blocks):
        exec(compile(block, f"{DOC}:block{i}", "exec"), {"__name__": f"docs_block_{i}"})
