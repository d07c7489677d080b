"""The demo's table in the README, regenerated from what the demo wrote: the generalisation
table of the last ``sim-quick`` run in a store (``data/store`` unless given).

    python -m benchmarks.readme_tables [STORE]   # rewrite the README's demo table in place

The README and docs/results.md hold the table between the markers ``<!-- demo-table -->`` and
``<!-- /demo-table -->``; ``tests/test_readme.py`` runs the demo and checks that they agree.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
RESULTS = ROOT / "docs" / "results.md"
BEGIN, END = "<!-- demo-table -->", "<!-- /demo-table -->"
_ROW = re.compile(r"^\|\s*(?P<label>[^|]+?)\s*\|\s*(?P<a>[^|]+?)\s*\|\s*(?P<b>[^|]+?)\s*\|$")


def table_rows(markdown: str) -> list[tuple[str, str, str]]:
    """The (model, bandage, lift) rows of a generalisation table, as printed."""
    rows = []
    for line in markdown.splitlines():
        m = _ROW.match(line.strip())
        if m and not set(m["a"]) <= set("-:") and m["label"] != "Model":
            rows.append((m["label"], m["a"], m["b"]))
    return rows


def render(rows: list[tuple[str, str, str]]) -> str:
    """The README's compact form of the rows."""
    lines = ["| Model | bandage | lift |", "|---|---:|---:|"]
    lines += [f"| {label} | {a} | {b} |" for label, a, b in rows]
    return "\n".join(lines)


def readme_rows(text: str) -> list[tuple[str, str, str]]:
    """The rows of the README's demo table."""
    start, end = text.index(BEGIN), text.index(END)
    return table_rows(text[start:end])


def demo_markdown(store: Path) -> str:
    """The generalisation table of the last sim-quick run recorded in ``store``."""
    ref = json.loads((store / "refs" / "sim-quick.json").read_text())
    evaluate = next(s for s in ref["stages"] if s["stage"] == "evaluate")
    return (store / evaluate["path"] / "generalisation.md").read_text()


def main(argv: list[str]) -> int:
    store = Path(argv[0]) if argv else ROOT / "data" / "store"
    rows = table_rows(demo_markdown(store))
    for doc in (README, RESULTS):
        text = doc.read_text(encoding="utf-8")
        start, end = text.index(BEGIN) + len(BEGIN), text.index(END)
        doc.write_text(text[:start] + "\n" + render(rows) + "\n" + text[end:], encoding="utf-8")
        print(f"{doc.relative_to(ROOT)}: the demo table, {len(rows)} rows, from {store}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
