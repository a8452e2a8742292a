"""Two profiles of `profile_iteration.py` side by side (docs/perf.md section 13).

    python experiments/perf/profile_diff.py results/perf_profile/far results/perf_profile/far_start
        [--by by_source|by_group|by_kind] [--top 15] [--only-a]

Prints each profile's wall seconds per call, then the rows (source lines, layer groups or kinds of
operation) whose milliseconds per call differ most, A minus B. `--only-a` keeps the rows that B does
not have at all: the instructions only A's program runs (for FAR against far-start: what the
rescoring path adds when no event fires), with their sum.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def load(d: Path) -> dict:
    return json.loads((d / "profile.json").read_text())


def ms(row) -> float:
    return row["ms_per_call"] if isinstance(row, dict) else float(row)


def diff_rows(a: dict, b: dict, by: str, only_a: bool) -> list[tuple[str, float, float]]:
    A, B = a[by], b[by]
    keys = [k for k in A if k not in B] if only_a else set(A) | set(B)
    rows = [(k, ms(A[k]) if k in A else 0.0, ms(B[k]) if k in B else 0.0) for k in keys]
    return sorted(rows, key=lambda r: -abs(r[1] - r[2]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--by", default="by_source", choices=("by_source", "by_group", "by_kind"))
    ap.add_argument("--top", type=int, default=15)
    ap.add_argument("--only-a", action="store_true")
    args = ap.parse_args()
    a, b = load(args.a), load(args.b)
    for name, p in ((args.a, a), (args.b, b)):
        print(f"{name}: wall s per call {p['wall_s_per_call']}, attributed {p['attributed_ms_per_call']:.0f} ms, "
              f"load {[round(x, 2) for x in p['load_avg']]}")
    rows = diff_rows(a, b, args.by, args.only_a)
    print(f"\n| {args.by[3:]} | A ms/call | B ms/call | A - B |\n|---|---|---|---|")
    for k, x, y in rows[: args.top]:
        print(f"| {k} | {x:.1f} | {y:.1f} | {x - y:+.1f} |")
    if args.only_a:
        total = sum(x for _, x, _ in rows)
        print(f"\nonly in A: {len(rows)} rows, {total:.1f} ms per call "
              f"({total / (1e3 * sum(a['wall_s_per_call']) / len(a['wall_s_per_call'])):.1%} of A's wall time)")


if __name__ == "__main__":
    main()
