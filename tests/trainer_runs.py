"""A trainer run for tests: build a trainer of a config, initialize it and run some jitted calls."""

from farc_jax import trainer


def run_calls(cfg, calls: int, on_init=None):
    """(trainer, state, per-call metrics) after `calls` jitted calls; the caller closes the trainer.
    `on_init(state)`, if given, sees the initial state before the first call donates it."""
    tr = trainer.make_train(cfg)
    state = tr.init()
    if on_init is not None:
        on_init(state)
    out = []
    for _ in range(calls):
        state, m = tr.step(state)
        out.append(m)
    return tr, state, out
