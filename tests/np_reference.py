"""Plain NumPy statements of the trainer's scans and statistics, the references tests hold the jitted
code to (tests/far_reference.py holds the LTM and the decision scan)."""

import numpy as np


def gae_loop(rewards, values, last_value, dones, gamma, lam, terminals=None):
    """Plain-Python GAE, step by step backwards: (advantages, returns = advantages + values).
    `terminals` (default `dones`) zero the next value; `dones` stop the sum."""
    T, N = rewards.shape
    terminals = dones if terminals is None else terminals
    adv = np.zeros((T, N))
    for n in range(N):
        running = 0.0
        for t in reversed(range(T)):
            next_v = 0.0 if terminals[t, n] else (last_value[n] if t == T - 1 else values[t + 1, n])
            nd = 1.0 - float(dones[t, n])
            delta = rewards[t, n] + gamma * next_v - values[t, n]
            running = delta + gamma * lam * nd * running
            adv[t, n] = running
    return adv, adv + values


def forward_filter(state, values, gamma):
    """RND's discounted forward filter over time, per env, in float64: (last state [N], filtered [T, N])."""
    state = np.asarray(state, np.float64).copy()
    out = np.zeros(values.shape, np.float64)
    for t in range(values.shape[0]):
        state = gamma * state + values[t]
        out[t] = state
    return state, out


def merge(mean, var, count, batch):
    """Chan et al.'s merge of a batch of scalars into (mean, var, count), in float64."""
    batch = np.asarray(batch, np.float64).reshape(-1)
    bm, bv, bn = batch.mean(), batch.var(), batch.size
    delta, tot = bm - mean, count + bn
    m2 = var * count + bv * bn + delta**2 * count * bn / tot
    return mean + delta * bn / tot, m2 / tot, tot
