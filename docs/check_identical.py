"""Check that two results folders hold the same numbers, provenance aside.

Used before and after a refactor that must not change behaviour::

    .venv/bin/python docs/check_identical.py RESULTS_BEFORE RESULTS_AFTER

It compares tracks (``tracks/*.csv``), states (``states/*.csv`` and their ``.json``
summaries), identified parameters (``identification/params.json``), table 5
(``validation/table5.csv``) and the gap diagnosis (``gap/diagnosis.json``):

* CSV files line by line, with the ``# key: value`` provenance lines left out;
* JSON files as parsed objects, with the keys that record how and when a file was made
  left out at any depth (``provenance``, wall-clock times, timings, memory, versions).

Exit status 0 when every file present in either folder is identical in both, 1 otherwise
(each difference is listed, one line per file).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

PATTERNS = (
    "tracks/*.csv",
    "states/*.csv",
    "states/*.json",
    "identification/params.json",
    "validation/table5.csv",
    "gap/diagnosis.json",
)
#: keys that describe the run, not its result (dropped at any depth of a JSON file).
VOLATILE_KEYS = {
    "provenance", "git_revision", "package", "wall_time_s", "wall_seconds", "elapsed_s",
    "seconds", "timing", "timings", "peak_memory_gb", "peak_rss_gb", "created",
}  # fmt: skip


def _strip(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in VOLATILE_KEYS
                and not k.endswith("_seconds") and not k.endswith("_time_s")}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def _csv_body(path: Path) -> list[str]:
    return [ln for ln in path.read_text(encoding="utf-8").splitlines() if not ln.startswith("# ")]


def _first_difference(a: Any, b: Any, where: str = "") -> str:
    if type(a) is not type(b):
        return f"{where or '<root>'}: {type(a).__name__} vs {type(b).__name__}"
    if isinstance(a, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return f"{where}.{k}: only in {'after' if k not in a else 'before'}"
            d = _first_difference(a[k], b[k], f"{where}.{k}")
            if d:
                return d
        return ""
    if isinstance(a, list):
        if len(a) != len(b):
            return f"{where}: length {len(a)} vs {len(b)}"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            d = _first_difference(x, y, f"{where}[{i}]")
            if d:
                return d
        return ""
    return "" if a == b else f"{where or '<root>'}: {a!r} vs {b!r}"


def compare(before: Path, after: Path) -> list[str]:
    """One line per differing or missing file; empty when the folders agree."""
    problems: list[str] = []
    rel = sorted({p.relative_to(root) for root in (before, after) for pat in PATTERNS
                  for p in root.glob(pat)})
    for r in rel:
        a, b = before / r, after / r
        if not a.is_file() or not b.is_file():
            problems.append(f"{r}: only in {'after' if not a.is_file() else 'before'}")
            continue
        if r.suffix == ".csv":
            la, lb = _csv_body(a), _csv_body(b)
            if la != lb:
                n = next((i for i, (x, y) in enumerate(zip(la, lb, strict=False)) if x != y),
                         min(len(la), len(lb)))
                problems.append(f"{r}: differs from data line {n} ({len(la)} vs {len(lb)} lines)")
        else:
            d = _first_difference(_strip(json.loads(a.read_text())),
                                  _strip(json.loads(b.read_text())))
            if d:
                problems.append(f"{r}: {d[:200]}")
    if not rel:
        problems.append(f"{before}, {after}: no result files found")
    return problems


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    args = ap.parse_args(argv)
    problems = compare(args.before, args.after)
    for line in problems:
        print(line)
    n = len({p.relative_to(root) for root in (args.before, args.after) for pat in PATTERNS
             for p in root.glob(pat)})
    print(f"{n} files compared: {'identical' if not problems else f'{len(problems)} differ'}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
