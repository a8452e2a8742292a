"""Running statistics as pure pytrees.

* `RunningMeanStd`: count/mean/var merged batch by batch (Chan et al.'s parallel update), used for the
  per-pixel RND input normalization and for the intrinsic-reward scale.
* `forward_filter`: RND's discounted "forward filter" of intrinsic rewards. It runs over the TIME
  axis of each env separately (r_t <- gamma r_{t-1} + x_t, per env); the std of its outputs is what
  intrinsic rewards are divided by. Filtering across envs instead of over time is a known mistake.
* `purity_nmi`: how well a clustering (modules) matches classes (rooms, phases).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class RunningMeanStd:
    mean: jax.Array
    var: jax.Array
    count: jax.Array

    @classmethod
    def create(cls, shape: tuple[int, ...] = (), eps: float = 1e-4) -> "RunningMeanStd":
        """Start with `eps` pseudo-samples of mean 0 and variance 1 (as RND does)."""
        return cls(
            mean=jnp.zeros(shape, jnp.float32),
            var=jnp.ones(shape, jnp.float32),
            count=jnp.asarray(eps, jnp.float32),
        )

    @property
    def std(self) -> jax.Array:
        return jnp.sqrt(self.var)

    def update(self, x: jax.Array) -> "RunningMeanStd":
        """Merge a batch: every leading axis of `x` beyond the statistic's shape is a sample axis."""
        x = jnp.asarray(x, jnp.float32)
        n_sample_axes = x.ndim - self.mean.ndim
        axes = tuple(range(n_sample_axes))
        batch_mean = jnp.mean(x, axis=axes)
        batch_var = jnp.var(x, axis=axes)
        batch_count = jnp.asarray(x.size // max(self.mean.size, 1), jnp.float32)
        return self.merge(batch_mean, batch_var, batch_count)

    def merge(self, batch_mean: jax.Array, batch_var: jax.Array, batch_count: jax.Array) -> "RunningMeanStd":
        """Merge precomputed batch moments (population variance)."""
        delta = batch_mean - self.mean
        total = self.count + batch_count
        new_mean = self.mean + delta * batch_count / total
        m2 = self.var * self.count + batch_var * batch_count + delta**2 * self.count * batch_count / total
        return RunningMeanStd(mean=new_mean, var=m2 / total, count=total)

    def normalize(self, x: jax.Array, clip: float | None = None) -> jax.Array:
        y = (x - self.mean) / jnp.sqrt(self.var + 1e-8)
        return y if clip is None else jnp.clip(y, -clip, clip)


def forward_filter(state: jax.Array, rewards: jax.Array, gamma: float) -> tuple[jax.Array, jax.Array]:
    """Discounted running sum over time, per env.

    state: [N] the filter value carried from the previous rollout; rewards: [T, N].
    Returns (new state [N], filtered values [T, N]) with filtered[t] = gamma * filtered[t-1] + rewards[t].
    """

    def step(carry, r):
        carry = carry * gamma + r
        return carry, carry

    return jax.lax.scan(step, state, rewards)


def normalize_intrinsic(
    rms: RunningMeanStd, filter_state: jax.Array, errors: jax.Array, gamma: float
) -> tuple[jax.Array, RunningMeanStd, jax.Array]:
    """RND's intrinsic-reward normalization for one module over a [T, N] rollout.

    The discounted intrinsic return is filtered over TIME per env (`forward_filter` scans axis 0 and
    keeps one filter value per env), its variance merges into `rms`, and the rewards are divided by
    the updated std. Returns (normalized rewards [T, N], rms, filter state [N]). FAR's per-module
    version, pooled over the envs sharing a module, is `far.score`.
    """
    filter_state, filtered = forward_filter(filter_state, errors, gamma)
    rms = rms.update(filtered.reshape(-1))
    return errors / jnp.sqrt(rms.var + 1e-8), rms, filter_state


def purity_nmi(labels: np.ndarray, classes: np.ndarray) -> tuple[float, float]:
    """Purity and NMI (arithmetic normalization) of a clustering `labels` against `classes`."""
    _, li = np.unique(labels, return_inverse=True)
    _, ci = np.unique(classes, return_inverse=True)
    table = np.zeros((li.max() + 1, ci.max() + 1))
    np.add.at(table, (li, ci), 1.0)
    n = table.sum()
    purity = table.max(axis=1).sum() / n
    p = table / n
    pl, pc = p.sum(1), p.sum(0)
    nz = p > 0
    mi = float((p[nz] * np.log(p[nz] / (pl[:, None] * pc[None, :])[nz])).sum())
    h = lambda q: float(-(q[q > 0] * np.log(q[q > 0])).sum())  # noqa: E731
    hl, hc = h(pl), h(pc)
    nmi = 1.0 if hl + hc == 0 else 2 * mi / (hl + hc)
    return float(purity), float(nmi)
