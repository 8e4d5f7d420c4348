"""``python -m benchmarks NAME [options]`` runs one benchmark; ``all`` runs every one in turn."""

from __future__ import annotations

import importlib
import pkgutil
import sys
from pathlib import Path


def available() -> list[str]:
    """Names of the benchmark modules in this package (those not starting with ``_``)."""
    return sorted(m.name for m in pkgutil.iter_modules([str(Path(__file__).parent)]) if not m.name.startswith("_"))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    names = available()
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: python -m benchmarks {all," + ",".join(names) + "} [--quick] [--out DIR] [options]")
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name == "all":
        for n in names:
            print(f"== {n}", flush=True)
            path = importlib.import_module(f"benchmarks.{n}").main(rest)
            print(f"   wrote {path}", flush=True)
        return 0
    if name not in names:
        print(f"unknown benchmark {name!r}; expected 'all' or one of {names}", file=sys.stderr)
        return 2
    path = importlib.import_module(f"benchmarks.{name}").main(rest)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
