"""A trainer run for tests: build a trainer of a config, initialize it and run some jitted calls."""

from farc_jax import trainer


def run_calls(cfg, calls: int):
    """(trainer, state, per-call metrics) after `calls` jitted calls; the caller closes the trainer."""
    tr = trainer.make_train(cfg)
    state = tr.init()
    out = []
    for _ in range(calls):
        state, m = tr.step(state)
        out.append(m)
    return tr, state, out
