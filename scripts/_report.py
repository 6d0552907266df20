"""Shared output of the benchmark and validation scripts: a Markdown table and its JSON.

Not a script itself. Python puts the running script's folder first on ``sys.path``, so ``python
scripts/bench.py`` finds this module without any path tricks.
"""

from __future__ import annotations

from pathlib import Path


def write_report(out: Path, stem: str, text: str, doc) -> None:
    """``out/stem.md`` holding ``text`` and ``out/stem.json`` holding ``doc`` (indented JSON, numpy
    values converted), each written atomically; ``out`` is created if missing.

    deftransfer is imported here, not with this module, so that a script that chooses which copy of
    the package to import (``bench_compare.py``'s workers) has chosen before."""
    from deftransfer.io import atomic_write, write_json

    out.mkdir(parents=True, exist_ok=True)
    with atomic_write(out / f"{stem}.md") as fh:
        fh.write(text)
    write_json(out / f"{stem}.json", doc)
