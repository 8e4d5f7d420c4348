"""Benchmarks: facejax functions timed against peers in the same process, written as JSON records.

Run ``python -m benchmarks NAME [options]`` or ``python -m benchmarks all [--quick] [--out DIR]``.
A benchmark is a module here whose name does not start with ``_`` and that defines
``main(argv: list[str] | None = None) -> pathlib.Path`` (the record it wrote), accepting at least
``--quick`` and ``--out DIR`` (see :func:`benchmarks._harness.parser`). Records go to
``benchmarks/results/NAME.json`` by default.
"""
