"""One writer per run directory (`lock.py`): a second writer is refused with one sentence naming
the holder; a lock left by a process that is gone, or a lease from another host that ran out, is
taken over; a fresh lease from another host is respected."""

import json
import os
import socket
import subprocess
import sys
import time

import pytest

from farc_jax.lock import RunInUse, RunLock

HOLD = """
import sys, time
from farc_jax.lock import RunLock
lock = RunLock(sys.argv[1])
lock.acquire()
print("held", flush=True)
time.sleep(float(sys.argv[2]))
"""


def test_a_second_writer_is_refused_while_the_first_holds_the_run(tmp_path):
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(tmp_path), "30"], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "held"
        with pytest.raises(RunInUse, match=rf"in use by pid {p.pid} on {socket.gethostname()} since"):
            RunLock(tmp_path).acquire()
        rec = json.loads((tmp_path / "lock").read_text())
        assert rec["pid"] == p.pid and rec["host"] == socket.gethostname() and rec["started"] <= time.time()
    finally:
        p.kill()
        p.wait()
    # The process is gone (killed, no clean-up): the kernel dropped its lock; the record is taken over.
    lock = RunLock(tmp_path)
    note = lock.acquire()
    assert note and f"pid {p.pid}" in note and "its process is gone" in note
    assert json.loads((tmp_path / "lock").read_text())["pid"] == os.getpid()
    lock.release()
    assert RunLock(tmp_path).acquire() is None  # a clean release leaves no record to take over


def test_a_writer_that_has_just_taken_the_lock_is_named_once_its_record_lands(tmp_path):
    """Between a holder's flock and its record there is an instant with an empty lock file (two
    resumes started together meet there): the refused writer reads the record again and names the
    holder instead of an anonymous "another process"."""
    import fcntl
    import threading

    fd = os.open(tmp_path / "lock", os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # held, record not yet written
    rec = {"host": "node-a", "pid": 777, "started": time.time(), "refreshed": time.time()}
    late = threading.Timer(0.3, lambda: os.pwrite(fd, json.dumps(rec).encode(), 0))
    late.start()
    try:
        with pytest.raises(RunInUse, match="in use by pid 777 on node-a since"):
            RunLock(tmp_path).acquire()
        os.ftruncate(fd, 0)  # a holder that never writes: after the patience, the anonymous sentence
        with pytest.raises(RunInUse, match="in use by another process"):
            RunLock(tmp_path, record_wait_s=0.1).acquire()
    finally:
        late.join()
        os.close(fd)


def test_a_lease_from_another_host_holds_until_it_runs_out(tmp_path):
    now = time.time()
    (tmp_path / "lock").write_text(json.dumps({"host": "other-node", "pid": 4242, "started": now - 50, "refreshed": now - 5}))
    with pytest.raises(RunInUse, match="in use by pid 4242 on other-node"):
        RunLock(tmp_path, lease_s=60).acquire()
    (tmp_path / "lock").write_text(json.dumps({"host": "other-node", "pid": 4242, "started": now - 500, "refreshed": now - 100}))
    lock = RunLock(tmp_path, lease_s=60)
    note = lock.acquire()
    assert "other-node" in note and "lease ran out" in note
    before = json.loads((tmp_path / "lock").read_text())["refreshed"]
    time.sleep(0.01)
    lock.refresh()
    assert json.loads((tmp_path / "lock").read_text())["refreshed"] > before
    lock.release()


def test_held_by_reads_without_taking_the_run(tmp_path):
    from farc_jax.lock import held_by

    assert held_by(tmp_path) is None  # no lock file
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(tmp_path), "30"], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "held"
        assert f"in use by pid {p.pid}" in held_by(tmp_path)
    finally:
        p.kill()
        p.wait()
    assert held_by(tmp_path) is None  # gone: free, and its record is left for the next writer to report
    assert json.loads((tmp_path / "lock").read_text())["pid"] == p.pid
