"""`farc sweep SPEC`: expand a TOML sweep spec into training runs and launch them (`farc_jax.sweep`).

Backends:
- `local`: a bounded queue of subprocesses, one run per GPU slot (CUDA_VISIBLE_DEVICES) or N CPU
  runs at a time.
- `slurm`: one submitit job array (time limit, GPUs per job, requeue on preemption or timeout).
- `submitit-local`: the same submitit path on this machine (submitit's local executor), to try a
  cluster sweep without a cluster.

Finished runs are skipped, interrupted ones resumed, runs in use by another process listed and left
alone; a failing run does not stop the others. `--dry-run` prints the plan and launches nothing;
`--status` shows where each run stands (queued, running, requeued, done, failed, ...).
"""

from __future__ import annotations

import re
import shlex
import sys
from dataclasses import dataclass
from typing import Annotated, Literal, Sequence

import tyro

from ..sweep import (
    SpecError, default_prefix, detect_gpus, load_spec, local_slots, plan, run_local, run_submitit, status_lines, summarize,
)


@dataclass(frozen=True)
class SweepArgs:
    """`farc sweep SPEC`: launch every run of a sweep spec (see docs/sweep.md)."""

    spec: Annotated[str, tyro.conf.arg(metavar="SPEC")]
    """Path of the TOML sweep spec (e.g. experiments/sweeps/smoke.toml)."""
    dry_run: bool = False
    """Print each run's name, status, destination and command; launch nothing."""
    status: bool = False
    """Print each run's state (queued, running, requeued, done, failed, stopped, new) from the run
    directories and the SLURM queue; launch nothing."""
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

    if args.status:
        for line in status_lines(spec, runs):
            print(line)
        return 0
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
            results = run_submitit(runs, prefix, spec=spec, cluster=cluster, wait=args.wait or cluster == "local",
                                   grace_s=float(spec.slurm.get("result_grace_s", 60)))
        except KeyboardInterrupt:
            if cluster == "slurm":
                print(f"farc sweep: stopped waiting; the jobs go on. See them with: farc sweep {args.spec} --status",
                      file=sys.stderr)
            else:
                print("farc sweep: interrupted. Run the same command to resume.", file=sys.stderr)
            return 130
        except (RuntimeError, ValueError, OSError) as e:
            print(f"farc sweep: cannot submit with submitit ({args.backend}): {e}", file=sys.stderr)
            return 2
    summarize(results, spec)
    return 1 if any(r.status == "failed" for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
