"""`farc sweep SPEC`: expand a TOML sweep spec into training runs and launch them.

A spec names games, methods, seeds and `farc train` overrides; `[[groups]]` blocks add more sets of
runs that inherit the top-level keys, and `grid` tables multiply a group by every combination of the
listed values. Each run gets a stable name (`<game>_<method>[_<grid tag>]_s<seed>`) and its own run
directory `<run_dir>/<name>/`.

Backends:
- `local`: a bounded queue of subprocesses, one run per GPU slot (CUDA_VISIBLE_DEVICES) or N CPU
  runs at a time.
- `slurm`: one submitit job array (time limit, GPUs per job, requeue on preemption or timeout).
- `submitit-local`: the same submitit path on this machine (submitit's local executor), to try a
  cluster sweep without a cluster.

Finished runs (`done.json`) are skipped; interrupted runs (a non-empty `checkpoints/`) are resumed
with `--resume`; a failing run does not stop the others, and the end summary lists each failure with
its log file. `--dry-run` prints the plan and launches nothing.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, Sequence

import tyro

from ..config import METHODS  # noqa: E402  (ppo, rnd, far, count)
from ..lock import held_by

SWEEP_DIR = "_sweep"
"""Folder under a sweep's run_dir that holds its logs, summary and submitit files."""

# Keys a spec (top level or a group) may hold.
_GROUP_KEYS = {"games", "methods", "seeds", "preset", "overrides", "grid", "tag", "pack_seeds"}
_TOP_KEYS = _GROUP_KEYS | {"name", "run_dir", "description", "groups", "local", "slurm"}


class SpecError(ValueError):
    """A sweep spec that cannot be expanded; the message is one sentence for the user."""


# --------------------------------------------------------------------------------------------
# Spec -> runs
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Run:
    """One training process of a sweep (one or several packed seeds)."""

    name: str
    """Stable run name; also the run directory's name."""
    game: str
    """Atari game."""
    method: str
    """ppo, rnd or far."""
    seeds: tuple[int, ...]
    """Seeds this process trains (contiguous; several when packed with --num-seeds)."""
    preset: str
    """`farc train --preset` value."""
    overrides: tuple[tuple[str, Any], ...]
    """TrainConfig overrides as (dotted field, value), sorted by field."""
    run_dir: str
    """Parent folder of the run directory."""

    @property
    def path(self) -> Path:
        return Path(self.run_dir) / self.name

    def train_args(self) -> list[str]:
        """The `farc train` arguments of this run (without --resume)."""
        args = ["--preset", self.preset, "--method", self.method, "--env.game", self.game]
        args += ["--seed", str(self.seeds[0]), "--num-seeds", str(len(self.seeds))]
        for key, value in self.overrides:
            args += _flag(key, value)
        args += ["--run-dir", self.run_dir, "--name", self.name]
        return args

    def status(self) -> str:
        """The run directory's state.

        `done`: done.json present. `resume`: a complete checkpoint (a numbered folder in
        checkpoints/). `restart`: the directory holds a run that stopped before its first
        checkpoint (it cannot be resumed; it is moved aside and the run starts again). `new`.
        """
        from .. import run

        return run.status(self.path)

    def prepare(self) -> Path | None:
        """Before a launch: move a run directory in the `restart` state to `<run_dir>/_sweep/stale/`."""
        if self.status() != "restart":
            return None
        dest = Path(self.run_dir) / SWEEP_DIR / "stale" / f"{self.name}.{time.strftime('%Y%m%d-%H%M%S')}"
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(self.path), str(dest))
        return dest

    def command(self, prefix: Sequence[str]) -> list[str]:
        """Full command line for this run now: resumes from its checkpoints when it has some."""
        cmd = list(prefix) + self.train_args()
        if self.status() == "resume":
            cmd += ["--resume", str(self.path)]
        return cmd


@dataclass(frozen=True)
class Spec:
    """A parsed sweep spec: the expanded runs plus launcher settings."""

    name: str
    """Sweep name (spec file stem unless `name` is given)."""
    run_dir: str
    """Parent folder of all run directories of the sweep."""
    runs: tuple[Run, ...]
    """Expanded runs in spec order, duplicates removed."""
    local: dict = field(default_factory=dict)
    """`[local]` table: jobs, gpus, runs_per_gpu."""
    slurm: dict = field(default_factory=dict)
    """`[slurm]` table: partition, time_min, gpus_per_job, cpus_per_task, mem_gb, ..."""
    duplicates: tuple[tuple[str, str], ...] = ()
    """(dropped name, kept name) for runs that two groups expanded to the same configuration."""


def _flag(key: str, value: Any) -> list[str]:
    """A TrainConfig override as tyro flags: `far.rho=5` -> `--far.rho 5`; bools -> `--x`/`--no-x`."""
    parts = key.replace("_", "-").split(".")
    name = ".".join(parts)
    if isinstance(value, bool):
        if value:
            return [f"--{name}"]
        return ["--" + ".".join(parts[:-1] + ["no-" + parts[-1]])]
    if isinstance(value, (list, tuple)):
        return [f"--{name}", *[_fmt(v) for v in value]]
    return [f"--{name}", _fmt(value)]


def _fmt(value: Any) -> str:
    """Compact text of a number or string (10.0 -> '10', 0.975 -> '0.975', 5e7 -> '50000000')."""
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return str(int(value))
    return str(value)


def _canon(value: Any) -> Any:
    """Value used to compare configurations (10 and 10.0 are the same run)."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, list):
        return tuple(_canon(v) for v in value)
    return value


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-")


def _tag(grid_point: dict[str, Any]) -> str:
    """Name part of one grid point: {'far.rho': 5, 'far.psi': 0.975} -> 'rho5_psi0.975'."""
    parts = []
    for key, value in grid_point.items():
        leaf = key.split(".")[-1].replace("_", "-")
        text = "-".join(_fmt(v) for v in value) if isinstance(value, (list, tuple)) else _fmt(value)
        parts.append(_safe(f"{leaf}{text}"))
    return "_".join(parts)


def _seed_chunks(seeds: Sequence[int], pack: bool | int) -> list[tuple[int, ...]]:
    """Split seeds into processes: one each, or contiguous runs (at most `pack` long when an int)."""
    seeds = sorted(dict.fromkeys(int(s) for s in seeds))
    if pack is False or (not isinstance(pack, bool) and int(pack) <= 1):
        return [(s,) for s in seeds]
    limit = len(seeds) if pack is True else int(pack)
    chunks: list[list[int]] = []
    for s in seeds:
        if chunks and s == chunks[-1][-1] + 1 and len(chunks[-1]) < limit:
            chunks[-1].append(s)
        else:
            chunks.append([s])
    return [tuple(c) for c in chunks]


def _as_list(value: Any, what: str) -> list:
    if isinstance(value, (str, int, float)):
        return [value]
    if not isinstance(value, list) or not value:
        raise SpecError(f"`{what}` must be a non-empty list, got {value!r}.")
    return value


def _check_run(run: Run) -> None:
    """The run's `farc train` config must exist and validate: a misspelt override or an impossible
    value stops the expansion (and so `--dry-run`), naming the run, not when the run starts."""
    from ..config import ConfigError, TrainConfig, override, preset, replace

    try:
        base: TrainConfig = preset(run.preset)
        cfg = replace(base, method=run.method, env=replace(base.env, game=run.game), seed=run.seeds[0],
                      num_seeds=len(run.seeds))
        for key, value in run.overrides:
            cfg = override(cfg, key, value)
        cfg.validate()
    except ConfigError as e:
        raise SpecError(f"run {run.name}: {e}") from e


def expand(data: dict, *, default_name: str = "sweep", run_dir: str | None = None) -> Spec:
    """Expand a spec dict (as parsed from TOML) into runs with stable names."""
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise SpecError(f"unknown spec key(s) {', '.join(sorted(unknown))}; known: {', '.join(sorted(_TOP_KEYS))}.")
    name = str(data.get("name", default_name))
    root = run_dir or str(data.get("run_dir", f"runs/{name}"))
    base = {k: data[k] for k in _GROUP_KEYS if k in data}
    groups = data.get("groups") or [{}]
    if not isinstance(groups, list):
        raise SpecError("`groups` must be an array of tables ([[groups]]).")

    runs: list[Run] = []
    seen_names: dict[str, Run] = {}
    seen_cfg: dict[tuple, str] = {}
    duplicates: list[tuple[str, str]] = []
    for gi, group in enumerate(groups):
        bad = set(group) - _GROUP_KEYS
        if bad:
            raise SpecError(f"group {gi} has unknown key(s) {', '.join(sorted(bad))}; known: {', '.join(sorted(_GROUP_KEYS))}.")
        g = {**base, **group}
        g["overrides"] = {**base.get("overrides", {}), **group.get("overrides", {})}
        for key in ("games", "methods", "seeds"):
            if key not in g:
                raise SpecError(f"group {gi} has no `{key}` (set it at the top level or in the group).")
        games = [str(x) for x in _as_list(g["games"], "games")]
        methods = [str(x) for x in _as_list(g["methods"], "methods")]
        for m in methods:
            if m not in METHODS:
                raise SpecError(f"unknown method {m!r}; choose from {', '.join(METHODS)}.")
        seeds = _as_list(g["seeds"], "seeds")
        if not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
            raise SpecError(f"`seeds` must be integers, got {seeds!r}.")
        preset = str(g.get("preset", "paper"))
        grid = g.get("grid", {})
        if not isinstance(grid, dict):
            raise SpecError("`grid` must be a table of field = [values].")
        grid_keys = list(grid)
        grid_values = [_as_list(grid[k], f"grid.{k}") for k in grid_keys]
        tag = _safe(str(g.get("tag", "")))
        for key in ("method", "env.game", "seed", "num_seeds", "num-seeds", "run_dir", "run-dir", "name", "resume"):
            if key in g["overrides"] or key in grid:
                raise SpecError(f"`{key}` is set by the sweep itself; use games/methods/seeds/run_dir instead.")
        for game in games:
            for method in methods:
                for point in itertools.product(*grid_values) if grid_keys else [()]:
                    gp = dict(zip(grid_keys, point))
                    ov = {**g["overrides"], **gp}
                    parts = [_safe(game), method] + [p for p in (tag, _tag(gp)) if p]
                    for chunk in _seed_chunks(seeds, g.get("pack_seeds", False)):
                        seed_part = f"s{chunk[0]}" if len(chunk) == 1 else f"s{chunk[0]}-{chunk[-1]}"
                        rname = "_".join(parts + [seed_part])
                        run = Run(
                            name=rname,
                            game=game,
                            method=method,
                            seeds=chunk,
                            preset=preset,
                            overrides=tuple(sorted(ov.items())),
                            run_dir=root,
                        )
                        _check_run(run)
                        key = (game, method, chunk, preset, tuple((k, _canon(v)) for k, v in run.overrides))
                        if key in seen_cfg:
                            duplicates.append((rname, seen_cfg[key]))
                            continue
                        if rname in seen_names:
                            raise SpecError(
                                f"two different runs are both named {rname!r}; give one of the groups a `tag`."
                            )
                        seen_cfg[key] = rname
                        seen_names[rname] = run
                        runs.append(run)
    return Spec(
        name=name,
        run_dir=root,
        runs=tuple(runs),
        local=dict(data.get("local", {})),
        slurm=dict(data.get("slurm", {})),
        duplicates=tuple(duplicates),
    )


def load_spec(path: str | os.PathLike, run_dir: str | None = None) -> Spec:
    """Read a TOML spec file and expand it."""
    path = Path(path)
    if not path.exists():
        raise SpecError(f"spec file {path} does not exist.")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"spec file {path} is not valid TOML: {e}.") from e
    return expand(data, default_name=path.stem, run_dir=run_dir)


# --------------------------------------------------------------------------------------------
# Launching
# --------------------------------------------------------------------------------------------


@dataclass
class Result:
    """Outcome of one run of a sweep."""

    name: str
    """Run name."""
    status: str
    """ok, failed, skipped (already finished), in use (another process writes the run) or submitted."""
    returncode: int | None
    """Exit status of the training process (None when it did not run here)."""
    log: str
    """Path of the run's launcher log (stdout and stderr of the process)."""
    seconds: float = 0.0
    """Wall time of the process."""
    where: str = ""
    """Where it ran: gpu slot, cpu slot or SLURM job id."""


def log_path(run: Run) -> Path:
    return Path(run.run_dir) / SWEEP_DIR / "logs" / f"{run.name}.log"


def default_prefix() -> list[str]:
    """`farc train` through this Python interpreter."""
    return [sys.executable, "-m", "farc_jax.cli", "train"]


def detect_gpus() -> list[str]:
    """GPU ids this process may use: CUDA_VISIBLE_DEVICES if set, else `nvidia-smi -L`, else none."""
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        return [g.strip() for g in env.split(",") if g.strip() and g.strip() != "-1"]
    if shutil.which("nvidia-smi") is None:
        return []
    try:
        out = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=20).stdout
    except (OSError, subprocess.SubprocessError):
        return []
    return [str(i) for i, line in enumerate(out.splitlines()) if line.startswith("GPU ")]


def local_slots(gpus: list[str], runs_per_gpu: int, jobs: int) -> list[dict[str, str]]:
    """Environment additions of each worker slot of the local queue."""
    if gpus:
        slots = []
        for _ in range(max(1, runs_per_gpu)):
            for g in gpus:
                env = {"CUDA_VISIBLE_DEVICES": g}
                if runs_per_gpu > 1:
                    env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
                slots.append(env)
        return slots
    return [{"CUDA_VISIBLE_DEVICES": "", "JAX_PLATFORMS": "cpu"} for _ in range(max(1, jobs))]


def _slot_label(env: dict[str, str], i: int) -> str:
    gpu = env.get("CUDA_VISIBLE_DEVICES", "")
    return f"gpu {gpu}" if gpu else f"cpu slot {i}"


TIMEOUT_STATUS = 124
"""Exit status recorded for a run that the sweep stopped at its time limit (as `timeout` does)."""

HANG_STATUS = 75
"""Exit status of a run that `farc train`'s hang watchdog ended (`run.HANG_EXIT`; this module does
not import the trainer). The sweep resumes such a run at once, up to `MAX_HANG_RESUMES` times."""

MAX_HANG_RESUMES = 3


def _launch(run: "Run", prefix: Sequence[str], extra_env: dict[str, str], where: str, timeout_s: float | None = None,
            echo=print) -> tuple[int, float]:
    """Start (or resume) `run` and resume it after each hang exit; returns (last exit status, seconds)."""
    total, hangs = 0.0, 0
    while True:
        stale = run.prepare()
        if stale is not None:
            echo(f"[restart] {run.name}: it stopped before its first checkpoint; old directory moved to {stale}")
        rc, secs = _run_process(run.command(prefix), log_path(run), extra_env, where, timeout_s)
        total += secs
        if rc != HANG_STATUS or hangs >= MAX_HANG_RESUMES:
            return rc, total
        hangs += 1
        echo(f"[hang] {run.name}: the watchdog ended a wedged call; resuming ({hangs}/{MAX_HANG_RESUMES})")


def _run_process(cmd: list[str], log: Path, extra_env: dict[str, str], where: str, timeout_s: float | None = None) -> tuple[int, float]:
    """Run one training process with its output in `log`; returns (exit status, seconds).

    With `timeout_s`, a process still running then is stopped (SIGTERM, SIGKILL 30 s later) and
    reported with status 124.
    """
    log.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, **extra_env}
    t0 = time.time()
    with open(log, "a") as f:
        f.write(f"# {time.strftime('%Y-%m-%d %H:%M:%S')} on {where}: {shlex.join(cmd)}\n")
        f.flush()
        try:
            proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        except OSError as e:
            f.write(f"# could not start: {e}\n")
            return 127, time.time() - t0
        _CHILDREN.add(proc)
        try:
            try:
                rc = proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                _kill_group(proc, signal.SIGTERM)
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    _kill_group(proc, signal.SIGKILL)
                    proc.wait()
                f.write(f"# stopped by the sweep at its time limit of {timeout_s:g} s\n")
                rc = TIMEOUT_STATUS
        finally:
            _CHILDREN.discard(proc)
        f.write(f"# exit status {rc} after {time.time() - t0:.1f} s\n")
    return rc, time.time() - t0


_CHILDREN: set[subprocess.Popen] = set()


def _kill_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _stop_children(sig: int = signal.SIGTERM) -> None:
    for proc in list(_CHILDREN):
        _kill_group(proc, sig)


def run_local(
    runs: Sequence[Run],
    prefix: Sequence[str],
    *,
    gpus: list[str],
    jobs: int = 1,
    runs_per_gpu: int = 1,
    timeout_min: float = 0,
    echo=print,
) -> list[Result]:
    """Run `runs` on a bounded pool of worker slots; a failure never stops the other runs.

    `timeout_min` > 0 stops a run that takes longer (it counts as failed, exit status 124).
    """
    results: list[Result | None] = [None] * len(runs)
    todo: list[int] = []
    for i, run in enumerate(runs):
        if run.status() == "done":
            results[i] = Result(run.name, "skipped", None, str(log_path(run)))
        elif held_by(run.path):
            results[i] = Result(run.name, "in use", None, str(log_path(run)), where=held_by(run.path) or "")
            echo(f"[in use] {run.name}: {results[i].where}")
        else:
            todo.append(i)
    slots = local_slots(gpus, runs_per_gpu, jobs)
    lock = threading.Lock()
    queue = list(todo)

    finished = [threading.Event() for _ in slots]

    def worker(slot_i: int, slot_env: dict[str, str]) -> None:
        try:
            work(slot_i, slot_env)
        finally:
            finished[slot_i].set()

    def work(slot_i: int, slot_env: dict[str, str]) -> None:
        where = _slot_label(slot_env, slot_i)
        while True:
            with lock:
                if not queue:
                    return
                i = queue.pop(0)
            run = runs[i]
            echo(f"[start] {run.name} on {where}")
            rc, secs = _launch(run, prefix, slot_env, where, timeout_min * 60 if timeout_min > 0 else None, echo)
            ok = rc == 0
            res = Result(run.name, "ok" if ok else "failed", rc, str(log_path(run)), secs, where)
            results[i] = res
            echo(f"[{'done' if ok else 'FAIL'}] {run.name} (exit {rc}, {secs:.0f} s) log: {res.log}")

    threads = [threading.Thread(target=worker, args=(i, env), daemon=True) for i, env in enumerate(slots)]
    previous = {}
    if threading.current_thread() is threading.main_thread():
        # SIGTERM / SIGHUP end the sweep like Ctrl-C: the training processes (in their own sessions)
        # are stopped too, and a later sweep resumes them from their checkpoints.
        for sig in (signal.SIGTERM, signal.SIGHUP):
            previous[sig] = signal.signal(sig, _interrupt)
    for t in threads:
        t.start()
    # Wait with sleep, not Thread.join: a signal that interrupts join can leave the thread marked
    # as stopped while it still runs.
    try:
        while not all(e.is_set() for e in finished):
            time.sleep(0.2)
    except KeyboardInterrupt:
        with lock:
            queue.clear()
        _stop_children()
        for e in finished:
            e.wait(60)
        raise
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return [r for r in results if r is not None]


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


class TrainJob:
    """A submitit job body: run one sweep run as a subprocess; requeued (resuming) on preemption.

    submitit calls `checkpoint` when SLURM signals a preemption or the time limit; it stops the
    training process and asks for the same job again. The requeued job recomputes its command, so
    it resumes from the run's newest checkpoint (or does nothing when the run finished meanwhile).
    """

    def __init__(self, run: Run, prefix: Sequence[str], env: dict[str, str] | None = None):
        self.run = run
        self.prefix = list(prefix)
        self.env = dict(env or {})

    def __call__(self) -> dict:
        run = self.run
        if run.status() == "done":
            return {"name": run.name, "status": "skipped", "returncode": None, "log": str(log_path(run))}
        if "SLURM_JOB_ID" in os.environ:
            where = f"slurm job {os.environ.get('SLURM_ARRAY_JOB_ID', os.environ['SLURM_JOB_ID'])}_{os.environ.get('SLURM_ARRAY_TASK_ID', '0')}"
        else:
            where = f"submitit local job {os.environ.get('SUBMITIT_LOCAL_JOB_ID', '?')}"
        rc, secs = _launch(run, self.prefix, self.env, where)
        if rc != 0:
            raise RuntimeError(f"run {run.name} exited with status {rc}; log: {log_path(run)}")
        return {"name": run.name, "status": "ok", "returncode": rc, "log": str(log_path(run)), "seconds": secs}

    def checkpoint(self, *args: Any, **kwargs: Any):
        import submitit

        _stop_children(signal.SIGTERM)
        return submitit.helpers.DelayedSubmission(TrainJob(self.run, self.prefix, self.env))


def make_executor(folder: Path, cluster: str | None, slurm: dict, job_name: str):
    """A submitit AutoExecutor with the spec's `[slurm]` settings."""
    import submitit

    ex = submitit.AutoExecutor(folder=str(folder), cluster=cluster, slurm_max_num_timeout=int(slurm.get("max_requeue", 10)))
    params: dict[str, Any] = {
        "name": job_name,
        "timeout_min": int(slurm.get("time_min", 60 * 24)),
        "gpus_per_node": int(slurm.get("gpus_per_job", 1)),
        "cpus_per_task": int(slurm.get("cpus_per_task", 8)),
        "nodes": 1,
        "tasks_per_node": 1,
    }
    if "mem_gb" in slurm:
        params["mem_gb"] = float(slurm["mem_gb"])
    if ex.cluster == "slurm":
        for key in ("partition", "account", "qos", "constraint", "exclude"):
            if key in slurm:
                params[f"slurm_{key}"] = str(slurm[key])
        params["slurm_array_parallelism"] = int(slurm.get("array_parallelism", 64))
        params["slurm_signal_delay_s"] = int(slurm.get("signal_delay_s", 120))
        if "setup" in slurm:
            params["slurm_setup"] = list(slurm["setup"])
        if "additional_parameters" in slurm:
            params["slurm_additional_parameters"] = dict(slurm["additional_parameters"])
    else:
        params["gpus_per_node"] = 0 if not detect_gpus() else params["gpus_per_node"]
    ex.update_parameters(**params)
    return ex


def run_submitit(
    runs: Sequence[Run],
    prefix: Sequence[str],
    *,
    spec: Spec,
    cluster: str | None,
    wait: bool,
    echo=print,
) -> list[Result]:
    """Submit the unfinished runs as one submitit job array; with `wait`, collect their outcomes."""
    results: list[Result] = []
    todo = []
    for run in runs:
        if run.status() == "done":
            results.append(Result(run.name, "skipped", None, str(log_path(run))))
        elif held_by(run.path):
            results.append(Result(run.name, "in use", None, str(log_path(run)), where=held_by(run.path) or ""))
            echo(f"[in use] {run.name}: {results[-1].where}")
        else:
            todo.append(run)
    if not todo:
        return results
    folder = Path(spec.run_dir) / SWEEP_DIR / "submitit"
    ex = make_executor(folder, cluster, spec.slurm, f"farc-{spec.name}")
    env = {} if ex.cluster == "slurm" else {"JAX_PLATFORMS": "cpu"} if not detect_gpus() else {}
    jobs = []
    with ex.batch():
        for run in todo:
            jobs.append(ex.submit(TrainJob(run, prefix, env)))
    for run, job in zip(todo, jobs):
        echo(f"[submitted] {run.name} as job {job.job_id} (submitit log: {job.paths.stdout})")
    if not wait:
        return results + [Result(r.name, "submitted", None, str(log_path(r)), where=f"job {j.job_id}") for r, j in zip(todo, jobs)]
    for run, job in zip(todo, jobs):
        try:
            out = job.result()
            results.append(Result(run.name, "ok", out.get("returncode"), str(log_path(run)), out.get("seconds", 0.0), f"job {job.job_id}"))
            echo(f"[done] {run.name} (job {job.job_id})")
        except Exception as e:  # noqa: BLE001 - any job failure is recorded, the others go on
            results.append(Result(run.name, "failed", None, str(log_path(run)), where=f"job {job.job_id} ({job.paths.stderr})"))
            echo(f"[FAIL] {run.name} (job {job.job_id}): {str(e).strip().splitlines()[-1] if str(e).strip() else e!r}")
    return results


def summarize(results: Sequence[Result], spec: Spec, echo=print) -> Path:
    """Print the end summary (failures with their logs) and write `_sweep/summary.json`."""
    counts: dict[str, int] = {}
    for r in results:
        counts[r.status] = counts.get(r.status, 0) + 1
    echo("")
    echo(f"sweep {spec.name}: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())) + f" ({len(results)} runs)")
    failed = [r for r in results if r.status == "failed"]
    if failed:
        echo("failures:")
        for r in failed:
            echo(f"  {r.name}: exit {r.returncode}, log {r.log}" + (f" [{r.where}]" if r.where else ""))
    path = Path(spec.run_dir) / SWEEP_DIR / "summary.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"sweep": spec.name, "counts": counts, "runs": [dataclasses.asdict(r) for r in results]}, indent=2) + "\n")
    return path


def plan(spec: Spec, runs: Sequence[Run], prefix: Sequence[str], backend: str, slots: list[dict[str, str]]) -> list[str]:
    """Dry-run lines: one per run with its status, where it would go and its command."""
    lines = [f"sweep {spec.name}: {len(runs)} runs under {spec.run_dir} ({backend})"]
    for dropped, kept in spec.duplicates:
        lines.append(f"  (same configuration as {kept}, not repeated: {dropped})")
    active = 0
    for run in runs:
        st = run.status()
        if st == "done":
            where = "skip (finished)"
        elif held_by(run.path):
            st, where = "in use", "skip (another process writes it)"
        elif backend == "local":
            where = f"{_slot_label(slots[active % len(slots)], active % len(slots))} queue"
            active += 1
        else:
            where = f"{backend} array task {active}"
            active += 1
        lines.append(f"{run.name}\t[{st}]\t-> {where}\t{shlex.join(run.command(prefix))}")
    return lines


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepArgs:
    """`farc sweep SPEC`: launch every run of a sweep spec (see docs/sweep.md)."""

    spec: Annotated[str, tyro.conf.arg(metavar="SPEC")]
    """Path of the TOML sweep spec (e.g. experiments/sweeps/smoke.toml)."""
    dry_run: bool = False
    """Print each run's name, status, destination and command; launch nothing."""
    backend: Literal["local", "slurm", "submitit-local"] = "local"
    """local: subprocess queue here; slurm: submitit job array; submitit-local: submitit on this machine."""
    jobs: int = 0
    """CPU runs at a time when no GPU is used (0: the spec's [local] jobs, else 1)."""
    gpus: str = "auto"
    """GPU ids for the local queue, comma separated; 'auto' detects them, 'none' forces CPU runs."""
    runs_per_gpu: int = 0
    """Runs sharing one GPU (0: the spec's [local] runs_per_gpu, else 1)."""
    timeout_min: float = -1
    """Local backend: stop a run after this many minutes (0: never; -1: the spec's [local] timeout_min, else never)."""
    command: str = ""
    """Command prefix that trains one run (default: this Python's `-m farc_jax.cli train`)."""
    run_dir: str = ""
    """Parent folder of the run directories (default: the spec's run_dir)."""
    only: str = ""
    """Regular expression: launch only runs whose name matches."""
    wait: bool = False
    """With slurm: stay until every job ended and print the summary (submitit-local always waits)."""


def parse_args(argv: Sequence[str]) -> SweepArgs:
    return tyro.cli(SweepArgs, args=list(argv), prog="farc sweep", config=(tyro.conf.PositionalRequiredArgs,))


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        spec = load_spec(args.spec, run_dir=args.run_dir or None)
    except SpecError as e:
        print(f"farc sweep: {e}", file=sys.stderr)
        return 2
    runs = list(spec.runs)
    if args.only:
        pattern = re.compile(args.only)
        runs = [r for r in runs if pattern.search(r.name)]
    prefix = shlex.split(args.command) if args.command else default_prefix()

    local = spec.local
    if args.gpus == "none":
        gpus: list[str] = []
    elif args.gpus == "auto":
        gpus = [str(g) for g in local["gpus"]] if "gpus" in local else detect_gpus()
    else:
        gpus = [g.strip() for g in args.gpus.split(",") if g.strip()]
    jobs = args.jobs or int(local.get("jobs", 1))
    runs_per_gpu = args.runs_per_gpu or int(local.get("runs_per_gpu", 1))
    slots = local_slots(gpus, runs_per_gpu, jobs)

    if args.dry_run:
        for line in plan(spec, runs, prefix, args.backend, slots):
            print(line)
        return 0

    if args.backend == "local":
        timeout_min = args.timeout_min if args.timeout_min >= 0 else float(local.get("timeout_min", 0))
        try:
            results = run_local(runs, prefix, gpus=gpus, jobs=jobs, runs_per_gpu=runs_per_gpu, timeout_min=timeout_min)
        except KeyboardInterrupt:
            print("farc sweep: interrupted; the running trainings were stopped. Run the same command to resume.", file=sys.stderr)
            return 130
    else:
        cluster = "slurm" if args.backend == "slurm" else "local"
        try:
            results = run_submitit(runs, prefix, spec=spec, cluster=cluster, wait=args.wait or cluster == "local")
        except (RuntimeError, ValueError, OSError) as e:
            print(f"farc sweep: cannot submit with submitit ({args.backend}): {e}", file=sys.stderr)
            return 2
    summarize(results, spec)
    return 1 if any(r.status == "failed" for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
