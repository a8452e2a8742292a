"""The faults a long run meets, each through a real `farc train` process on a real filesystem: two
writers on one run directory, a process killed without clean-up (its lock is taken over), a damaged
newest checkpoint, every checkpoint damaged, and a full disk (a small tmpfs)."""

import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from farc_jax import faults, run
from farc_jax.config import replace
from farc_jax.presets import preset
from farc_jax.log import read_jsonl

pytestmark = pytest.mark.slow  # trainers, commands or subprocesses: not in `make test-fast`

CALL_FRAMES = 8 * 4 * 4  # the test preset's frames per jitted call
CALLS = 6


def farc(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "farc_jax.cli", *args], capture_output=True, text=True, timeout=timeout)


def train_args(run_dir: Path, name: str, calls: int = CALLS) -> list[str]:
    return ["train", "--preset", "test", "--method", "ppo", "--total-frames", str(calls * CALL_FRAMES),
            "--checkpoint-every", "1", "--hang-factor", "0", "--run-dir", str(run_dir), "--name", name]


def iterations(d: Path) -> list[int]:
    return [r["iteration"] for r in read_jsonl(d / "metrics.jsonl")]


def checkpoints(d: Path) -> list[int]:
    return sorted(int(p.name) for p in (d / "checkpoints").iterdir() if p.name.isdigit())


def one_sentence(stderr: str) -> str:
    err = stderr.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err[-3000:]
    return err


def interrupted_run(tmp_path: Path, name: str, calls: int) -> Path:
    """A run cut after `calls` of its 6 calls (set-up: written in this process)."""
    cfg = replace(preset("test"), method="ppo", total_frames=CALLS * CALL_FRAMES, checkpoint_every=1,
                  run_dir=str(tmp_path), name=name, hang_factor=0.0)
    return run.train(cfg, progress=False, stop_after_calls=calls)


def test_two_concurrent_resumes_one_proceeds_the_other_exits_2(tmp_path):
    """Two `farc train --resume` of one run started together: the lock lets exactly one write (the
    other stops before compiling, with one sentence naming the holder, exit 2), and the metrics hold
    every iteration once."""
    d = interrupted_run(tmp_path, "two", 2)
    cmd = [sys.executable, "-m", "farc_jax.cli", "train", "--resume", str(d)]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    out = [p.communicate(timeout=600) for p in procs]
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 2], [o[1][-1500:] for o in out]
    loser = one_sentence(next(o for p, o in zip(procs, out) if p.returncode == 2)[1])
    assert loser.startswith(f"farc train: {d} is in use by pid"), loser
    assert iterations(d) == [1, 2, 3, 4, 5, 6]
    assert (d / "done.json").exists() and (d / "lock").read_text() == ""


def test_a_killed_writer_leaves_a_lock_the_resume_takes_over(tmp_path):
    """`farc train` killed with SIGKILL mid-run (no clean-up: its record stays in the lock file):
    --resume takes the run over, events.log names the dead pid, and every iteration's line is there
    once."""
    cmd = [sys.executable, "-m", "farc_jax.cli", *train_args(tmp_path, "k", calls=40)]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    d = tmp_path / "k"
    deadline = time.time() + 300
    while time.time() < deadline and p.poll() is None:
        if (d / "metrics.jsonl").exists() and len((d / "metrics.jsonl").read_text().splitlines()) >= 3:
            break
        time.sleep(0.05)
    assert p.poll() is None, p.stderr.read()[-2000:]
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert f'"pid": {p.pid}' in (d / "lock").read_text()  # the dead writer's record
    r = farc("train", "--resume", str(d), "--total-frames", str(CALLS * 2 * CALL_FRAMES))
    assert r.returncode == 0, r.stderr[-2000:]
    events = (d / "events.log").read_text()
    assert f"took over the lock of pid {p.pid}" in events and "its process is gone" in events
    assert iterations(d) == list(range(1, 13))


def damage(d: Path, call: int) -> None:
    files = [p for p in (d / "checkpoints" / str(call)).rglob("*") if p.is_file() and "/d/" in str(p)]
    big = max(files, key=lambda p: p.stat().st_size)
    with open(big, "r+b") as f:
        f.truncate(big.stat().st_size // 3)


def test_a_damaged_newest_checkpoint_resumes_from_the_one_before(tmp_path):
    """A truncated data file in the newest checkpoint: --resume names it and why, sets it aside, and
    continues from the checkpoint before, with every iteration's line once; when every checkpoint
    is damaged, one sentence and exit 2."""
    d = interrupted_run(tmp_path, "dmg", 4)
    damage(d, 4)
    r = farc("train", "--resume", str(d))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "skipped checkpoint 4: checkpoint 4 in" in r.stdout
    assert iterations(d) == [1, 2, 3, 4, 5, 6]
    events = (d / "events.log").read_text()
    assert "skipped checkpoint 4: checkpoint 4 in" in events and "cannot be read" in events
    assert "resuming from checkpoint 3" in events and "resumed at iteration 3" in events
    assert len(list((d / "damaged_checkpoints").iterdir())) == 1
    # Every checkpoint damaged: exit 2, one sentence naming them.
    (d / "done.json").unlink()
    for call in checkpoints(d):
        damage(call=call, d=d)
    r = farc("train", "--resume", str(d))
    assert r.returncode == 2
    err = one_sentence(r.stderr)
    assert err.startswith(f"farc train: cannot resume {d}: no checkpoint in") and "found: 6, 5" in err
    assert "start again" in err


@pytest.fixture
def small_disk():
    """A 4 MiB tmpfs (two of the test preset's 1.6 MB checkpoints fit, a third does not); needs root."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("a full disk needs a tmpfs mount, which needs root")
    where = Path("/tmp") / f"farc-small-disk-{uuid.uuid4().hex[:8]}"
    where.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(where)], capture_output=True, text=True)
    if r.returncode != 0:
        where.rmdir()
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", str(where)], check=False)
        where.rmdir()


def test_a_full_disk_ends_in_one_sentence_and_keeps_what_was_written(small_disk):
    """A run on a disk that fills up: exit 1 with one sentence (no traceback; it is in events.log),
    the metrics lines and the complete checkpoints written before are intact, and once there is
    room again --resume removes the unfinished save and finishes the run without gap or duplicate."""
    d = small_disk / "full"
    r = farc(*train_args(small_disk, "full", calls=8))
    assert r.returncode == 1, r.stderr[-3000:]
    err = one_sentence(r.stderr)
    assert err.startswith("farc train: checkpoint ") and "No space left on device" in err, err
    assert "MiB free)" in err and f"continue with --resume {d}" in err
    assert "warning:" in r.stdout and "may run out of space" in r.stdout  # said at the start
    kept = checkpoints(d)
    assert kept and iterations(d) == list(range(1, len(iterations(d)) + 1)) and len(iterations(d)) >= kept[-1]
    assert f"checkpoint{'s' if len(kept) > 1 else ''} {', '.join(map(str, kept))}" in err
    # The failed save's folder is gone, which left room for the traceback in events.log.
    assert "the traceback is in events.log" in err
    events = (d / "events.log").read_text()
    assert "write failed: checkpoint" in events and "Traceback" in events
    assert "orbax-checkpoint-tmp: a save that did not complete" in events
    assert not [p for p in (d / "checkpoints").iterdir() if "orbax-checkpoint-tmp" in p.name]
    # Room again: the run resumes from the newest complete checkpoint.
    subprocess.run(["mount", "-o", "remount,size=64m", str(small_disk)], check=True)
    r = farc("train", "--resume", str(d))
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"from the checkpoint at iteration {kept[-1]}" in r.stdout
    assert iterations(d) == list(range(1, 9)) and (d / "done.json").exists()


def test_an_unfinished_save_left_by_a_crash_is_removed_at_the_next_start(tmp_path):
    """A process that died during a save leaves `N.orbax-checkpoint-tmp`: the run's next writer
    removes it when it opens the checkpoint folder and names it (`run.train` writes the name to events.log); the complete
    checkpoints are untouched."""
    from farc_jax import checkpoint

    d = tmp_path / "c"
    (d / "checkpoints" / "7.orbax-checkpoint-tmp" / "state").mkdir(parents=True)
    (d / "checkpoints" / "7.orbax-checkpoint-tmp" / "state" / "x").write_bytes(b"half")
    (d / "checkpoints" / "6").mkdir()
    reader = checkpoint.Checkpointer(d / "checkpoints")  # a reader leaves it: it may be a live save
    assert reader.removed == [] and (d / "checkpoints" / "7.orbax-checkpoint-tmp").exists()
    reader.close()
    c = checkpoint.Checkpointer(d / "checkpoints", writer=True)
    assert c.removed == ["7.orbax-checkpoint-tmp"]
    c.close()
    assert sorted(p.name for p in (d / "checkpoints").iterdir()) == ["6"]


def test_the_stderr_filter_diverts_only_orbax_s_closed_loop_tracebacks():
    """During a run, the tracebacks orbax's threads print after a failed save ("Event loop is
    closed") go to events.log; any other text and any other traceback reach the terminal whole."""
    import io

    real, diverted = io.StringIO(), []
    f = faults.StderrFilter(real, diverted.append)
    benign = "Traceback (most recent call last):\n  File \"x.py\", line 1, in f\n    g()\nRuntimeError: Event loop is closed\n"
    other = "Traceback (most recent call last):\n  File \"y.py\", line 2, in h\nValueError: bad\n"
    f.write("a warning\n")
    for chunk in (benign[:30], benign[30:]):  # written in pieces, as print does
        f.write(chunk)
    f.write(other)
    a, b = benign.splitlines(keepends=True), benign.replace("x.py", "z.py").splitlines(keepends=True)
    for pair in zip(a, b):  # two threads printing at once, line by line
        f.write("".join(pair))
    f.write("no newline yet")
    f.flush()
    assert len(diverted) == 2 and diverted[0] == benign and diverted[1].count("Event loop is closed") == 2
    assert real.getvalue() == "a warning\n" + other + "no newline yet"


def test_orbax_errors_go_to_events_log_and_its_warnings_to_the_terminal(tmp_path):
    """While a run trains, absl's error records (orbax's failed-save threads) go to events.log only;
    its warnings still reach the terminal, and events.log keeps to the run's own events."""
    import io
    import logging

    buf = io.StringIO()
    handler = logging.StreamHandler(buf)
    logging.getLogger().addHandler(handler)
    try:
        with faults.LibraryNoise(tmp_path):
            logging.getLogger("absl").warning("a warning")
            logging.getLogger("absl").warning('Item "state" was found in the checkpoint, but could not be restored.')
            logging.getLogger("absl").error("a failed save")
        logging.getLogger("absl").error("after the run")
    finally:
        logging.getLogger().removeHandler(handler)
    assert buf.getvalue() == "a warning\nafter the run\n"
    assert "absl ERROR: a failed save" in (tmp_path / "events.log").read_text()
    assert "warning" not in (tmp_path / "events.log").read_text()


def test_a_run_directory_that_cannot_be_written_stops_before_anything_is(tmp_path, monkeypatch, capsys):
    """Before the run directory is written: a file in its path, a file where TensorBoard's folder
    goes and a full disk each end `farc train` with one sentence and exit 2, creating nothing."""
    from farc_jax.commands import train as train_cmd

    (tmp_path / "afile").write_text("")
    cases = [(tmp_path / "afile" / "runs", "afile is a file, not a directory")]
    (tmp_path / "t" / "r" / "tb").parent.mkdir(parents=True)
    (tmp_path / "t" / "r" / "tb").write_text("")
    cases.append((tmp_path / "t", "tb is a file, but TensorBoard writes a folder there"))
    for runs, said in cases:
        assert train_cmd.main(["--preset", "test", "--run-dir", str(runs), "--name", "r"]) == 2
        err = capsys.readouterr().err
        assert said in err and err.count("\n") == 1
    assert sorted(p.name for p in (tmp_path / "t" / "r").iterdir()) == ["tb"]

    real = shutil.disk_usage
    monkeypatch.setattr(faults.shutil, "disk_usage", lambda p: real(p)._replace(free=4096))
    assert train_cmd.main(["--preset", "test", "--run-dir", str(tmp_path / "full"), "--name", "r"]) == 2
    err = capsys.readouterr().err
    assert "its disk has 0.00 MiB free, less than the 1 MiB a start needs" in err and err.count("\n") == 1
    assert not (tmp_path / "full").exists()
    monkeypatch.setattr(faults.shutil, "disk_usage", real)
    faults.check_writable(tmp_path / "full" / "r")  # the same place with room: no objection
