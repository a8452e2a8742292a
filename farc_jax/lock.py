"""One writer per run directory: `RunLock(run_dir)`.

Two processes writing one run directory (two `farc train --resume` of a run, a sweep launched
twice, a requeued job whose predecessor still writes) duplicate metrics lines and fight over
checkpoints. A writer therefore holds `<run_dir>/lock`:

* an OS lock (`fcntl.flock`, exclusive, non-blocking) on the file: the kernel drops it when the
  process ends, however it ends, so a lock left by a dead process on this host is free at once;
* in the file, JSON naming the holder: host, pid, start time and a lease (`refreshed`, renewed
  every `lease_s / 6` seconds by a thread of the holder while it holds the run). Where the run directory sits on a shared filesystem that
  does not carry flock between hosts, the record decides: a holder on another host whose lease is
  younger than `lease_s` holds the run; one whose lease ran out is taken over.

`acquire()` raises `RunInUse` (a `ConfigError`: one sentence, exit 2) when another process holds the
run, and returns a note when it took over a stale record (the caller writes it to events.log).
Readers (`farc report`, `farc shift --gather-only`) take no lock.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import threading
import time
from pathlib import Path

from .config import ConfigError

LEASE_S = 900.0
"""A lease older than this (seconds) no longer holds a run from another host."""


class RunInUse(ConfigError):
    """Another process writes this run directory."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    return True


def _when(t: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t))


class RunLock:
    def __init__(self, run_dir: str | os.PathLike, lease_s: float = LEASE_S, record_wait_s: float = 2.0):
        self.path = Path(run_dir) / "lock"
        self.lease_s = lease_s
        self.record_wait_s = record_wait_s
        self.fd: int | None = None
        self.record: dict | None = None
        self._mutex = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def holder(self) -> dict | None:
        """The record in the lock file (None when empty or unreadable)."""
        try:
            return json.loads(self.path.read_text() or "null")
        except (OSError, json.JSONDecodeError):
            return None

    def acquire(self) -> str | None:
        """Take the run, or raise `RunInUse` naming who holds it since when. Returns a note when a
        stale record (a process that is gone, or an expired lease) was taken over, else None."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise RunInUse(self._in_use(self._wait_for_record())) from None
        old, host, now = self.holder(), socket.gethostname(), time.time()
        note = None
        if old:
            if old.get("host") == host and old.get("pid") != os.getpid() and _alive(int(old.get("pid", -1))) \
                    and now - float(old.get("refreshed", 0)) < self.lease_s:
                # The same host, a live pid, a fresh lease, and yet the OS lock was free: the holder
                # opened another file (the run directory was moved or copied). Still one writer.
                os.close(fd)
                raise RunInUse(self._in_use(old))
            if old.get("host") != host and now - float(old.get("refreshed", 0)) < self.lease_s:
                os.close(fd)
                raise RunInUse(self._in_use(old))
            note = (f"took over the lock of pid {old.get('pid')} on {old.get('host')} (started "
                    f"{_when(float(old.get('started', 0)))}): "
                    + ("its process is gone" if old.get("host") == host else
                       f"its lease ran out {now - float(old.get('refreshed', 0)):.0f} s ago"))
        self.fd = fd
        self.record = {"host": host, "pid": os.getpid(), "started": now, "refreshed": now}
        self._write()
        self._stop.clear()
        self._thread = threading.Thread(target=self._renew, name="farc-run-lock", daemon=True)
        self._thread.start()
        return note

    def _wait_for_record(self) -> dict | None:
        """The holder's record; a holder that has just taken the OS lock writes it a moment later,
        so an empty file is read again for up to `record_wait_s` seconds."""
        deadline = time.monotonic() + self.record_wait_s
        while (rec := self.holder()) is None and time.monotonic() < deadline:
            time.sleep(0.05)
        return rec

    def _renew(self) -> None:
        while not self._stop.wait(self.lease_s / 6):
            try:
                self.refresh()
            except OSError:  # a full or failing disk: the OS lock still holds; try again next time
                pass

    def _in_use(self, rec: dict | None) -> str:
        if not rec:
            return f"{self.path.parent} is in use by another process (its lock {self.path} is held)."
        age = time.time() - float(rec.get("refreshed", 0))
        return (f"{self.path.parent} is in use by pid {rec.get('pid')} on {rec.get('host')} since "
                f"{_when(float(rec.get('started', 0)))} (lease refreshed {age:.0f} s ago); wait for it to end or stop it.")

    def _write(self) -> None:
        data = json.dumps(self.record).encode()
        os.pwrite(self.fd, data, 0)  # over the old record's blocks, then cut: no new block on a full disk
        os.ftruncate(self.fd, len(data))
        os.fsync(self.fd)

    def refresh(self) -> None:
        """Renew the lease (a no-op unless held)."""
        with self._mutex:
            if self.fd is not None:
                self.record["refreshed"] = time.time()
                self._write()

    def release(self) -> None:
        self._stop.set()
        with self._mutex:
            if self.fd is None:
                return
            try:
                os.ftruncate(self.fd, 0)
            finally:
                fcntl.flock(self.fd, fcntl.LOCK_UN)
                os.close(self.fd)
                self.fd = None

    def __enter__(self) -> "RunLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def held_by(run_dir: str | os.PathLike, lease_s: float = LEASE_S) -> str | None:
    """A sentence naming who writes `run_dir` now, or None when nobody does. Reads only: the OS lock
    is tried and let go at once, the record is not changed (for launchers that skip runs in use)."""
    lock = RunLock(run_dir, lease_s)
    try:
        fd = os.open(lock.path, os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return lock._in_use(lock.holder())
    try:
        rec = lock.holder()
        if rec and rec.get("host") != socket.gethostname() and time.time() - float(rec.get("refreshed", 0)) < lease_s:
            return lock._in_use(rec)
        return None
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


__all__ = ["LEASE_S", "RunInUse", "RunLock", "held_by"]
