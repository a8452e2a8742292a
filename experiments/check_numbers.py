"""No figure or number lost: every number, table row and figure of an earlier README must still be
written somewhere in the README or docs/*.md.

    .venv/bin/python experiments/check_numbers.py [--old-ref REF] [--root .]

The earlier README is read from git (`git show REF:README.md`; default: the commit before the README
became a short front door, whose full result tables moved to docs/). Three things are checked:

* every number token of it (`1.52`, `3,823`, `0.0003`, `2185.80`; digits with inner `.` or `,`)
  appears as a whole token in the README or a doc;
* every row of its tables (a line starting with `|`, spaces normalized) appears as a row in one
  of them: a table moved whole, not in pieces;
* every figure it shows (`![...](docs/img/NAME)`) is shown by one of them.

Prints what is missing and exits 1, or prints the counts and exits 0.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

OLD_REF = "1c7fbf259a3e51368de478a799d0639439bf0622"
"""The last commit of the long README (548 lines, every result table in it)."""

NUMBER = re.compile(r"(?<![\d.,])\d+(?:[.,]\d+)*")
FIGURE = re.compile(r"!\[[^\]]*\]\(([^)\s]+)\)")


def numbers(text: str) -> set[str]:
    """The number tokens of `text` (a trailing `.` or `,` is punctuation, not part of the number)."""
    return {m.group(0) for m in NUMBER.finditer(text)}


def table_rows(text: str) -> list[str]:
    """Table rows with their spaces normalized; the `|---|` separator lines are left out."""
    rows = []
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("|") and not re.fullmatch(r"[|\-: ]+", line):
            rows.append(re.sub(r"\s+", " ", line))
    return rows


def figures(text: str) -> set[str]:
    """The file names of the images `text` shows."""
    return {Path(m.group(1)).name for m in FIGURE.finditer(text)}


def missing(old: str, new: list[str]) -> dict[str, list[str]]:
    """What of `old` none of the `new` texts holds: numbers, table rows, figures."""
    joined = "\n".join(new)
    have_rows = set(table_rows(joined))
    return {
        "numbers": sorted(numbers(old) - numbers(joined), key=lambda t: (len(t), t)),
        "table rows": [r for r in table_rows(old) if r not in have_rows],
        "figures": sorted(figures(old) - figures(joined)),
    }


def old_readme(root: Path, ref: str) -> str:
    return subprocess.run(["git", "show", f"{ref}:README.md"], cwd=root, capture_output=True, text=True,
                          check=True).stdout


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--old-ref", default=OLD_REF, help="the git commit whose README.md is the earlier one")
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1], help="the repository")
    a = ap.parse_args(argv)
    old = old_readme(a.root, a.old_ref)
    paths = [a.root / "README.md", *sorted((a.root / "docs").glob("*.md"))]
    gone = missing(old, [p.read_text() for p in paths])
    if any(gone.values()):
        for what, items in gone.items():
            for item in items:
                print(f"missing {what[:-1] if what != 'table rows' else 'table row'}: {item}")
        return 1
    print(f"every number ({len(numbers(old))}), table row ({len(table_rows(old))}) and figure ({len(figures(old))}) "
          f"of the README at {a.old_ref} is in README.md or docs/*.md ({len(paths)} files)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
