"""Weights & Biases as one more sink of a run's metric lines (opt-in: `farc train --wandb`).

`WandbSink(cfg, run_dir)` sits in `run.train`'s sink list beside the JSONL and TensorBoard sinks:
it starts (or, on `--resume`, continues) one W&B run per run directory, named after it, with the
run's config (and config.json as a file), and logs every metrics line under its JSONL keys with the
line's `step` as the x axis. With several packed seeds each key is logged once per seed as
`s<seed>/<key>`. `log_files(run_dir, paths)` adds files made later (a video's) to the W&B run of
a run directory; `log_report` puts a report's files in a W&B run of their own (`farc report --wandb`). `--wandb-mode offline` writes everything under `<run_dir>/wandb/` for
`wandb sync`. The package is the `wandb` extra (pip install -e '.[wandb]').
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

from .config import ConfigError, TrainConfig, to_dict
from .log import saved_config


def check_available() -> None:
    """A `ConfigError` (one sentence, before anything compiles) when the wandb package is missing."""
    try:
        import wandb  # noqa: F401
    except ImportError:
        raise ConfigError("--wandb needs the wandb package: pip install -e '.[wandb]' (or pip install wandb).") from None


def has_login() -> bool:
    """Whether W&B finds credentials for its server (WANDB_API_KEY, an identity token file, the
    .netrc entry `wandb login` writes, or its settings file), without prompting, changing the
    session or going on the network."""
    try:
        from wandb.sdk import wandb_setup
        from wandb.sdk.lib import wbauth
    except ImportError:  # a wandb without the module: its public login, which with prompt=False only looks
        import wandb

        return bool(wandb.login(prompt=False, verify=False))
    settings = wandb_setup.singleton().settings
    host = wbauth.HostUrl(settings.base_url, app_url=settings.app_url)
    return wbauth.authenticate_session(host=host, source="farc", prompt=False, update_session=False) is not None


def check_ready(cfg: TrainConfig) -> None:
    """A `ConfigError` (one sentence, before the run directory is written) when a `--wandb` run
    could not start its W&B run: the package missing, or no login where `wandb_mode` is online
    (wandb.init would stop with a traceback, or wait at a prompt)."""
    check_available()
    if cfg.wandb_mode == "offline":
        return
    try:
        ok = has_login()
    except Exception as e:  # noqa: BLE001 - credentials found but unusable (a malformed key)
        raise ConfigError(f"--wandb cannot use the W&B credentials it found: {str(e).rstrip('.')}.") from None
    if not ok:
        raise ConfigError("--wandb needs a W&B login: run `wandb login` or set WANDB_API_KEY, or pass --wandb-mode "
                          "offline to keep the W&B run under the run directory for `wandb sync` later.")


def run_id(run_dir: Path) -> str:
    """The W&B run id of a run directory: the same across resumes of it."""
    return "farc-" + hashlib.sha1(str(Path(run_dir).resolve()).encode()).hexdigest()[:12]


def _numbers(row: dict) -> dict[str, float]:
    out = {}
    for k, v in row.items():
        if isinstance(v, bool):
            out[k] = float(v)
        elif isinstance(v, (int, float)) and math.isfinite(v):
            out[k] = v
    return out


class WandbSink:
    def __init__(self, cfg: TrainConfig, run_dir: Path):
        import wandb

        self.run_dir = Path(run_dir)
        self.seeds = cfg.num_seeds
        self.run = wandb.init(
            project=cfg.wandb_project, entity=cfg.wandb_entity or None, group=cfg.wandb_group or None,
            mode=cfg.wandb_mode, name=self.run_dir.name, id=run_id(self.run_dir), resume="allow",
            dir=str(self.run_dir), config=to_dict(cfg), settings=wandb.Settings(silent=True, console="off"),
        )
        self.run.define_metric("step")
        self.run.define_metric("*", step_metric="step")
        log_files(self.run_dir, [self.run_dir / "config.json"], run=self.run)

    def write(self, rows: list[dict]) -> None:
        if self.seeds == 1:
            for r in rows:
                self.run.log(_numbers(r))
            return
        merged: dict[str, float] = {}
        for r in rows:
            merged.update({f"s{r.get('seed', 0)}/{k}": v for k, v in _numbers(r).items() if k != "step"})
            merged["step"] = r.get("step", merged.get("step", 0))
        self.run.log(merged)

    def close(self) -> None:
        self.run.finish()


def log_files(run_dir: Path, paths: list[Path], run=None) -> None:
    """Add `paths` (files under `run_dir`) to the W&B run of `run_dir`: the open `run`, or the run
    directory's own W&B run (continued) when its config asks for W&B; nothing otherwise."""
    run_dir = Path(run_dir)
    finish = False
    if run is None:
        cfg, _ = saved_config(run_dir)
        if not cfg.wandb:
            return
        check_available()
        import wandb

        run = wandb.init(project=cfg.wandb_project, entity=cfg.wandb_entity or None, group=cfg.wandb_group or None,
                         mode=cfg.wandb_mode, name=run_dir.name, id=run_id(run_dir), resume="allow", dir=str(run_dir),
                         settings=wandb.Settings(silent=True, console="off"))
        finish = True
    for p in paths:
        run.save(str(Path(p).resolve()), base_path=str(run_dir.resolve()), policy="now")
    if finish:
        run.finish()


def log_report(out: Path, files: list[Path], project: str, entity: str = "", mode: str = "online", group: str = "") -> Path:
    """A W&B run named `report` (in `group`, e.g. a sweep's) holding a report's files (report.md,
    scores.csv, the PNGs), written under `out/wandb/`; returns that folder."""
    check_available()
    import wandb

    out = Path(out)
    run = wandb.init(project=project, entity=entity or None, group=group or None, mode=mode, name="report",
                     job_type="report", dir=str(out), settings=wandb.Settings(silent=True, console="off"))
    for p in files:
        run.save(str(Path(p).resolve()), base_path=str(out.resolve()), policy="now")
    run.finish()
    return out / "wandb"


__all__ = ["WandbSink", "check_available", "check_ready", "has_login", "log_files", "log_report", "run_id"]
