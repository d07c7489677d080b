"""Run every benchmark module (benchmarks/bench_*.py) and print one table of ratios.

Run it from the repository root (``make bench`` does): the package's name, ``benchmarks``, is
also taken by a package that dash (an open3d dependency) installs into site-packages, and the
working directory, first on ``sys.path``, is what makes ``python -m benchmarks`` find this one.
The modules are imported through this package's own name (``__package__``), never a fixed one.

``--write`` also puts each module's rows into benchmarks/README.md, between
``<!-- bench:MODULE -->`` and ``<!-- /bench:MODULE -->`` where the README has that block, so that
its figures are the script's own.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
import traceback
from pathlib import Path

from edopipe.runtime.allocator import tune_allocator

from .common import BENCH_README, Row, write_block


def table(rows: list[Row]) -> str:
    """The Markdown table of ``rows``: ours, the reference, their ratio and the target."""
    w = max((len(r.name) for r in rows), default=10)
    lines = [
        f"| {'benchmark':<{w}} | {'ours':>12} | {'reference':>12} | unit | ratio | target |",
        f"|{'-' * (w + 2)}|{'-' * 14}|{'-' * 14}|------|-------|--------|",
    ]
    for r in rows:
        lines.append(
            f"| {r.name:<{w}} | {r.ours:>12.4g} | {r.reference:>12.4g} | {r.unit} | "
            f"{r.ratio:.2f}x | {r.target} |" + (f" {r.note}" if r.note else "")
        )
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("only", nargs="*", help="module names to run, e.g. bench_episodes")
    parser.add_argument(
        "--write", action="store_true", help="write each module's rows into benchmarks/README.md"
    )
    args = parser.parse_args()
    tune_allocator()  # as the edopipe CLI and its workers do; ours and the references alike
    here = Path(__file__).parent
    names = sorted(m.name for m in pkgutil.iter_modules([str(here)]) if m.name.startswith("bench_"))
    if args.only:
        names = [n for n in names if n in args.only]
    rows: list[tuple[str, Row]] = []
    failed: list[str] = []
    for name in names:
        print(f"running {name} ...", file=sys.stderr, flush=True)
        mod = importlib.import_module(f"{__package__}.{name}")
        try:
            got = list(mod.run())
        except Exception:  # one broken benchmark never loses the others' figures
            traceback.print_exc()
            failed.append(name)
            continue
        rows.extend((name, r) for r in got)
        # written as each module finishes: a later failure or interruption keeps it
        if args.write and f"<!-- bench:{name} -->" in BENCH_README.read_text(encoding="utf-8"):
            write_block(BENCH_README, f"bench:{name}", table(got))
            print(f"benchmarks/README.md: bench:{name} written", file=sys.stderr)
    print("\n" + table([r for _, r in rows]))
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
