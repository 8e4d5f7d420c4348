"""The docs examples that train something make claims that hold across seeds, not only for the seed
the docs run (tests/test_docs.py runs each example once, with its `seed = 0`).

For seeds 0..4 the test reruns each training example with its `seed = 0` line changed, plus the blocks
after it that use what it trained, in one child process with test_docs.py's XLA flags. Each block's own
asserts check its claims; each claim `assert a < b` is also measured as the margin b / a (1 means the
claim fails; 1.2 means 20% to spare), and the worst margin of every claim over the seeds is printed.
Run with `pytest -m slow tests/test_docs_margins.py` (a few minutes on 2 CPU cores)."""

import ast
import json
import re
import subprocess
import sys

import pytest

from test_docs import DOCS, docs_env

SEEDS = range(5)
# doc -> python blocks (0-based) to run per seed: the training block (its `seed = 0` line is replaced)
# first, then the blocks that use what it trained
TRAINING = {"sdfm.md": (1, 2), "shape_transformer.md": (1,)}
MIN_MARGIN = 1.2        # thinner than 20% is one unlucky seed or processor away from failing

_RUNNER = r"""
import ast, json, re, sys, traceback
from pathlib import Path
doc, seeds, picks = Path(sys.argv[1]), json.loads(sys.argv[2]), json.loads(sys.argv[3])
blocks = re.findall(r"```python\n(.*?)```", doc.read_text(), re.S)

def claims(block):
    # every `assert a < b` statement of the block, as the source of a and of b
    for node in ast.walk(ast.parse(block)):
        t = getattr(node, "test", None)
        if isinstance(node, ast.Assert) and isinstance(t, ast.Compare) and len(t.ops) == 1 \
                and isinstance(t.ops[0], ast.Lt):
            yield ast.get_source_segment(block, t.left), ast.get_source_segment(block, t.comparators[0])

for seed in seeds:
    for k, i in enumerate(picks):
        src = blocks[i]
        if k == 0:
            src, n = re.subn(r"(?m)^seed = 0\b", f"seed = {seed}", src)
            assert n == 1, f"block {i} of {doc.name} must set `seed = 0` once, on a line of its own"
        g = {"__name__": f"docs_block_{i}"}
        try:
            exec(compile(src, f"{doc} (python block {i}, seed {seed})", "exec"), g)
        except Exception:
            traceback.print_exc()
            sys.exit(f"python block {i} of {doc.name} failed with seed {seed}")
        for a, b in claims(blocks[i]):
            va, vb = float(eval(a, g)), float(eval(b, g))
            print("CLAIM " + json.dumps({"block": i, "seed": seed, "claim": f"{a} < {b}", "a": va, "b": vb}),
                  flush=True)
"""


@pytest.mark.slow
def test_docs_training_claims_hold_across_seeds(tmp_path):
    worst = {}
    for name, picks in sorted(TRAINING.items()):
        blocks = re.findall(r"```python\n(.*?)```", (DOCS / name).read_text(), re.S)
        n_claims = sum(isinstance(nd, ast.Assert) and isinstance(nd.test, ast.Compare) and len(nd.test.ops) == 1
                       and isinstance(nd.test.ops[0], ast.Lt) for i in picks for nd in ast.walk(ast.parse(blocks[i])))
        assert n_claims, f"{name}: the training example has no `assert a < b` claim to measure"
        cwd = tmp_path / name
        cwd.mkdir()
        res = subprocess.run([sys.executable, "-c", _RUNNER, str(DOCS / name), json.dumps(list(SEEDS)),
                              json.dumps(list(picks))], cwd=cwd, env=docs_env(), capture_output=True, text=True,
                             timeout=1800)
        assert res.returncode == 0, res.stdout[-5000:] + res.stderr[-5000:]
        recs = [json.loads(ln[6:]) for ln in res.stdout.splitlines() if ln.startswith("CLAIM ")]
        assert len(recs) == n_claims * len(SEEDS)
        for r in recs:
            margin = r["b"] / r["a"] if r["a"] > 0 else float("inf")
            key = (name, r["block"], r["claim"])
            print(f"{name} block {r['block']} seed {r['seed']}: {r['claim']}: {r['a']:.4g} < {r['b']:.4g}, "
                  f"margin {margin:.2f}")
            if key not in worst or margin < worst[key][0]:
                worst[key] = (margin, r["seed"])
    print("\nworst margin over seeds " + ", ".join(map(str, SEEDS)) + " (b / a of `assert a < b`):")
    for (name, block, claim), (margin, seed) in sorted(worst.items()):
        print(f"  {name} block {block}: {claim}: {margin:.2f} (seed {seed})")
    thin = {k: v for k, v in worst.items() if v[0] < MIN_MARGIN}
    assert not thin, f"claims with less than {MIN_MARGIN - 1:.0%} to spare: {thin}"
