"""The README became a short front door and its full result tables moved to docs/: nothing was
lost on the way. `experiments/check_numbers.py` holds every number token, table row and figure
of the long README (read from git) against today's README.md and docs/*.md, and it can fail."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent
sys.path.insert(0, str(ROOT / "experiments"))
import check_numbers  # noqa: E402

README_MAX_LINES = 200


def _old_readme() -> str:
    """The long README from git; a skip only where the history cannot hold it (no git checkout, or
    a shallow clone), a failure in a full clone (a wrong commit)."""
    try:
        return check_numbers.old_readme(ROOT, check_numbers.OLD_REF)
    except (OSError, subprocess.CalledProcessError):
        shallow = subprocess.run(["git", "rev-parse", "--is-shallow-repository"], cwd=ROOT, capture_output=True, text=True)
        if shallow.returncode == 0 and shallow.stdout.strip() == "false":
            raise
        pytest.skip(f"no full git history here to read the README of {check_numbers.OLD_REF} from")


def test_every_number_table_row_and_figure_of_the_long_readme_is_still_written_down(capsys):
    _old_readme()
    assert check_numbers.main(["--root", str(ROOT)]) == 0, capsys.readouterr().out
    assert "every number (338), table row (47) and figure (9)" in capsys.readouterr().out


def test_the_check_finds_a_lost_number_row_and_figure():
    old = "It took 61 s and 1,657.26 s.\n\n| a | b |\n|---|---|\n| 1.52 | 0.710 |\n\n![fig](docs/img/fig_b.png)\n"
    assert check_numbers.missing(old, [old.replace("docs/img/", "img/")]) == {"numbers": [], "table rows": [], "figures": []}
    gone = check_numbers.missing(old, ["It took 61 s (1657.26 s on 11.52 cores).\n\n| 1.52 | 0.71 |\n| a | b |\n"])
    assert gone == {"numbers": ["0.710", "1,657.26"], "table rows": ["| 1.52 | 0.710 |"], "figures": ["fig_b.png"]}
    assert check_numbers.numbers("at 3M, 0.5. then 2,203,296 params; 1.39x") == {"3", "0.5", "2,203,296", "1.39"}


def test_the_readme_is_a_front_door():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= README_MAX_LINES
    first = text[text.index("```bash"):].splitlines()[1:3]
    assert first[0].startswith("make install && make atari GAME=Riverraid") and first[1].startswith("make test ")
    for doc in ("atari", "minigrid", "shift", "perf", "analysis", "sweep", "tests", "toys", "far", "CONTRACTS"):
        assert f"(docs/{doc}.md)" in text and (ROOT / "docs" / f"{doc}.md").exists(), doc
