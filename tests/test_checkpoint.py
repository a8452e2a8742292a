"""Checkpoints that cannot be read: the newest intact one is used, a checkpoint of another config is
told apart from damaged data, and a damaged one is moved aside so that its number can be reused."""

import gc
import os
import warnings
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from farc_jax.checkpoint import CheckpointDamaged, CheckpointMismatch, Checkpointer, quiet_unawaited_reads

pytestmark = pytest.mark.slow  # trainers, commands or subprocesses: not in `make test-fast`


def _tree(v):
    return {"a": jnp.arange(1000.0) + v, "b": jnp.full((3, 4), v)}


def _damage(folder: Path) -> None:
    """Truncate the largest data file of a checkpoint (what a crash or a full disk leaves)."""
    files = [p for p in folder.rglob("*") if p.is_file() and "/d/" in str(p)]
    big = max(files, key=lambda p: p.stat().st_size)
    with open(big, "r+b") as f:
        f.truncate(big.stat().st_size // 3)


def test_the_newest_intact_checkpoint_is_restored(tmp_path):
    ck = Checkpointer(tmp_path / "ck")
    for call in (1, 2, 3):
        ck.save(call, _tree(call), {"call": call})
    ck.wait()
    _damage(tmp_path / "ck" / "3")
    call, state, meta, skipped = ck.restore_intact(_tree(0))
    assert call == 2 and meta["call"] == 2 and float(state["b"][0, 0]) == 2.0
    assert [c for c, _ in skipped] == [3] and "checkpoint 3" in skipped[0][1] and "cannot be read" in skipped[0][1]
    # Set aside, its number is free again.
    dest = ck.set_aside(3, tmp_path / "damaged")
    assert dest.parent == tmp_path / "damaged" and ck.steps() == [2]  # the newest two are kept: 1 went
    ck.save(3, _tree(30), {"call": 3})
    ck.wait()
    assert ck.restore(_tree(0))[0] == 3
    ck.close()


def test_another_config_is_a_mismatch_and_all_damaged_says_so(tmp_path):
    ck = Checkpointer(tmp_path / "ck")
    for call in (1, 2):
        ck.save(call, _tree(call), {"call": call})
    ck.wait()
    other = {"a": jnp.arange(999.0), "b": jnp.ones((3, 4))}  # another config's shapes
    with pytest.raises(CheckpointMismatch, match="does not match this config's train state"):
        ck.restore_intact(other)
    for call in (1, 2):
        _damage(tmp_path / "ck" / str(call))
    with pytest.raises(CheckpointDamaged, match=r"no checkpoint in .* can be read \(found: 2, 1"):
        ck.restore_intact(_tree(0))
    ck.close()


def test_read_coroutines_left_unawaited_by_a_failed_read_are_not_reported():
    """Such a coroutine, collected after the command's one sentence, printed three more lines to
    stderr; with the module's filter it says nothing (and without it, it does: the control)."""

    async def _read_array_index_and_device_put():
        return None

    def collect_one() -> list[str]:
        c = _read_array_index_and_device_put()
        del c
        gc.collect()
        return [str(w.message) for w in said if issubclass(w.category, RuntimeWarning)]

    with warnings.catch_warnings(record=True) as said:
        warnings.resetwarnings()
        warnings.simplefilter("default")
        assert collect_one(), "the control: an un-awaited coroutine is reported"
        said.clear()
        quiet_unawaited_reads()
        assert collect_one() == []
