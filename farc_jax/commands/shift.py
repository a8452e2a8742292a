"""`farc shift`: the phase-shift benchmark. The env changes at fixed step counts (A -> B -> A), so
the curiosity goes a long stretch without A's observations; probe sets frozen at the end of each
phase show whether it forgets A, and the return to A whether FAR recalls the module that learned A.

Every configuration (ppo, rnd, far, far at other rhos) is one `farc train` run with its seeds
packed in one process and `shift.phases` set (`shift.py`). MiniGrid (`--suite minigrid`, the
default): MultiRoom-N4-S5 on 20,000 levels of MiniGrid's generator, B = the same levels with every
floor painted (`env.floor_colour`), the `minigrid` preset with intrinsic advantage weight 1, 5
seeds. Atari (`--suite atari`): Riverraid -> Jamesbond -> Riverraid with 18 actions in both
(`env.full_action_space`), the `small` preset, 1 seed. MinAtar (`--suite minatar`): Breakout ->
SpaceInvaders -> Breakout with all 6 of MinAtar's actions, both games padded to 6 channels, the
`minatar` preset at a constant learning rate, 5 seeds (`shift_bench.minatar_config`). Runs live in `<out>/runs/<label>/`; a
finished run is reused, an interrupted one resumes. After every command the results of all runs
found are gathered into

* `<out>/curves.csv`: one row per metric line and seed: label, method, rho, seed, step, phase, the
  return, the intrinsic reward, FAR's events and its test's gates, and every `probe_<set>_<field>` value;
* `<out>/summary.csv`, `<out>/summary.md`: P(FAR's forgetting < RND's) over seeds with a 95% CI
  (rliable's probability of improvement), then per configuration and seed, and as the IQM over seeds
  with a 95% bootstrap CI (rliable), the forgetting ratio (probe-A1 error at the end of B over at the end of A1,
  frozen statistics), the reward the policy would get on A1's probe on its return over when it
  left, the rollouts' intrinsic reward at the start of A2 over the end of A1, the steps A2 takes to
  regain A1's final return, the return per phase, and for FAR the fragmentations within `--window`
  steps after each switch, the recalls early in A2 and whether A's module is active again;
* `<out>/shift.png`: probe errors (relative to their value when saved) and the return over steps,
  phases shaded, one column per configuration (the paper's Fig. 5 form);
* `<out>/config.json`: the arguments and every run's trainer config and wall time.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path

import tyro

from .. import experiment, shift
from ..config import ConfigError
from ..shift_bench import ShiftArgs, configurations, gather, resolved, run_config


def main(argv: list[str] | None = None) -> int:
    from .. import envs

    argv = sys.argv[1:] if argv is None else list(argv)
    args = tyro.cli(ShiftArgs, args=argv, prog="farc shift", description=__doc__.split("\n\n")[0])
    if sys.stdout.isatty():
        args = dataclasses.replace(args, progress=True)
    try:
        args = resolved(args)
        if "JAX_COMPILATION_CACHE_DIR" not in os.environ:  # phase B's step is A's program: compile it once
            import jax

            jax.config.update("jax_compilation_cache_dir", str(Path(args.out) / ".xla-cache"))
        cfgs = [(name, run_config(args, m, rho)) for name, m, rho in configurations(args.methods, args.rhos)]  # all checked first
        for cfg in {shift.phase_env(cfgs[0][1], p.name) for p in shift.schedule(cfgs[0][1])}:
            envs.check(cfg)
        if not args.gather_only:
            for name, cfg in cfgs:
                experiment.train_or_reuse(cfg, name, args.restart, args.progress,
                                        f"{args.seeds} seed(s), {' '.join(args.phases)}, B = {', '.join(args.b)}",
                                        preset_name={"minigrid": "minigrid", "minatar": "minatar"}.get(args.suite, "small"))
        gather(args)
    except ConfigError as e:
        print(f"farc shift: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
