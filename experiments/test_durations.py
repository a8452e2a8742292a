"""Each test file's seconds in a `pytest --durations=0` run's output (setup, call and teardown of
all its tests summed), written as tests/file_seconds.json: the order in which `make test` hands
the files to its workers, longest first (tests/conftest.py).

    make test ARGS=--durations=0 | tee /tmp/durations.log
    python experiments/test_durations.py /tmp/durations.log [--out tests/file_seconds.json] [--top 20]

Also prints the files and the slowest tests, longest first, and what the longest file is of the
whole (a file runs on one worker: the suite cannot end before its longest file does).
"""

from __future__ import annotations

import argparse
import json
import re
from collections import defaultdict
from pathlib import Path

LINE = re.compile(r"^\s*([0-9.]+)s (setup|call|teardown)\s+(tests/[^:\s]+)(::\S.*)?$")


def parse(text: str) -> tuple[dict[str, float], list[tuple[float, str]]]:
    files, tests = defaultdict(float), []
    for line in text.splitlines():
        m = LINE.match(line)
        if m:
            s, phase, path, name = float(m.group(1)), m.group(2), m.group(3), m.group(4) or ""
            files[Path(path).name] += s
            tests.append((s, f"{phase} {path}{name}"))
    return dict(files), sorted(tests, reverse=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "tests" / "file_seconds.json")
    ap.add_argument("--top", type=int, default=20)
    a = ap.parse_args(argv)
    files, tests = parse(a.log.read_text())
    if not files:
        raise SystemExit(f"test_durations: no duration lines in {a.log} (run pytest with --durations=0).")
    ranked = dict(sorted(((k, round(v, 1)) for k, v in files.items()), key=lambda kv: -kv[1]))
    a.out.write_text(json.dumps(ranked, indent=1) + "\n")
    total = sum(ranked.values())
    print(f"{len(ranked)} files, {total:.0f} s in all (two workers: at best {total / 2:.0f} s); longest "
          f"{next(iter(ranked))} {next(iter(ranked.values())):.0f} s")
    for k, v in list(ranked.items())[: a.top]:
        print(f"  {v:7.1f}  {k}")
    print("slowest tests:")
    for s, name in tests[: a.top]:
        print(f"  {s:7.1f}  {name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
