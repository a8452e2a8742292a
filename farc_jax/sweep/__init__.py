"""Sweeps as a library: what `farc sweep` is made of.

* `spec`: a TOML spec -> `Spec` of `Run`s (names, run directories, `farc train` commands);
* `launch`: what both backends share (a run's process and log, GPU/CPU slots, `Result`, the dry-run
  `plan`, the end `summarize`);
* `local`: the local queue (`run_local`);
* `slurm`: submitit job arrays on SLURM or submitit's local executor (`run_submitit`, `TrainJob`),
  and the bounded wait for their outcomes (`collect`);
* `queue`: what squeue and sacct say about the jobs;
* `status`: each run's state for `farc sweep --status`.

Finished runs (`done.json`) are skipped; interrupted runs (a non-empty `checkpoints/`) are resumed
with `--resume`; a run another process writes is listed as in use; a failing run does not stop the
others, and the end summary lists each failure with its log file.
"""

from .launch import (
    HANG_STATUS, MAX_HANG_RESUMES, TIMEOUT_STATUS, Result, default_prefix, detect_gpus, local_slots, log_path, plan,
    summarize,
)
from .local import run_local
from .slurm import TrainJob, collect, make_executor, run_submitit, timed_out
from .status import status_lines
from .spec import SWEEP_DIR, Run, Spec, SpecError, expand, load_spec

__all__ = ["HANG_STATUS", "MAX_HANG_RESUMES", "SWEEP_DIR", "TIMEOUT_STATUS", "Result", "Run", "Spec", "SpecError", "TrainJob",
           "default_prefix", "detect_gpus", "expand", "load_spec", "local_slots", "log_path", "make_executor", "plan", "run_local",
           "collect", "run_submitit", "status_lines", "summarize", "timed_out"]
