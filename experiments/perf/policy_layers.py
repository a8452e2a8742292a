"""Where one PPO gradient step of the full-size Nature CNN goes, layer by layer (docs/perf.md, issue 16).

    python experiments/perf/policy_layers.py [--frames 256] [--reps 7]

One PPO minibatch of the bench's full-net setting is 256 frames (2 envs x 128 steps). For each
layer of `nets.NatureCNNPolicy` (three `PatchConv`s as the CPU runs them, the fc 512 layer, the
heads) this times, at that layer's input shape:

  fwd        the layer alone, forward;
  fwd+bwd    value_and_grad of sum(layer(x) * g) with respect to its params and, for every layer
             but the first (whose input is data), its input: what the PPO step pays for the layer;
  patches    for a convolution, the patch formulation's patch extraction alone (forward) and its
             transpose (the input gradient's scatter of patch gradients back to the image);
  matmul     the patch formulation's matrix products alone on an already-extracted patch matrix:
             forward, kernel gradient (patches^T @ dy) and input-patch gradient (dy @ kernel^T).

and the whole policy's fwd+bwd for reference. FLOPs are counted by hand (2 M K N per product).
Minimum over `--reps` calls after a warm-up; run it with nothing else on the machine.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from farc_jax import nets

LAYERS = (("conv1", 32, 8, 4, (84, 84, 4)), ("conv2", 64, 4, 2, (20, 20, 32)), ("conv3", 64, 3, 1, (9, 9, 64)))


def timed(f, *args, reps: int) -> float:
    jax.block_until_ready(f(*args))
    best = np.inf
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t)
    return best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=256)
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--out", default="")
    a = ap.parse_args()
    B, reps = a.frames, a.reps
    rng = np.random.default_rng(0)
    rows = []

    for name, c, k, s, shape in LAYERS:
        layer = nets.PatchConv(c, k, s)
        x = jnp.asarray(rng.random((B,) + shape), jnp.float32)
        params = layer.init(jax.random.PRNGKey(0), x)
        y = layer.apply(params, x)
        g = jnp.asarray(rng.normal(size=y.shape), jnp.float32)
        ho, wo = y.shape[1], y.shape[2]
        M, K, N = B * ho * wo, k * k * shape[2], c
        mm = 2.0 * M * K * N
        first = name == "conv1"

        def loss(p, xi):
            return jnp.sum(layer.apply(p, xi) * g)

        fwd = jax.jit(layer.apply)
        grad = jax.jit(jax.value_and_grad(loss, argnums=0 if first else (0, 1)))
        extract = jax.jit(lambda xi: nets.patches(xi, k, s))
        pt = extract(x)
        gp = jnp.asarray(rng.normal(size=pt.shape), jnp.float32)
        scatter = jax.jit(lambda gpi: jax.vjp(lambda xi: nets.patches(xi, k, s), x)[1](gpi)[0])
        kern = params["params"]["kernel"].reshape(K, N)
        P = pt.reshape(M, K)
        G = g.reshape(M, N)
        mm_fwd = jax.jit(lambda P, W: P @ W)
        mm_kgrad = jax.jit(lambda P, G: P.T @ G)
        mm_igrad = jax.jit(lambda G, W: G @ W.T)
        r = {
            "layer": name, "M": M, "K": K, "N": N,
            "fwd_s": timed(fwd, params, x, reps=reps),
            "fwd_bwd_s": timed(grad, params, x, reps=reps),
            "patches_s": timed(extract, x, reps=reps),
            "patches_transpose_s": None if first else timed(scatter, gp, reps=reps),
            "matmul_fwd_s": timed(mm_fwd, P, kern, reps=reps),
            "matmul_kernel_grad_s": timed(mm_kgrad, P, G, reps=reps),
            "matmul_input_grad_s": None if first else timed(mm_igrad, G, kern, reps=reps),
            "gflop_fwd": mm / 1e9,
            "gflop_fwd_bwd": mm * (2 if first else 3) / 1e9,
        }
        rows.append(r)

    # fc 3136 -> 512 and the heads (18 + 1 + 1).
    for name, fan_in, fan_out in (("fc", 3136, 512), ("heads", 512, 20)):
        x = jnp.asarray(rng.random((B, fan_in)), jnp.float32)
        W = jnp.asarray(rng.normal(size=(fan_in, fan_out)) / np.sqrt(fan_in), jnp.float32)
        g = jnp.asarray(rng.normal(size=(B, fan_out)), jnp.float32)
        grad = jax.jit(jax.value_and_grad(lambda W, x: jnp.sum(jax.nn.relu(x @ W) * g), argnums=(0, 1)))
        mm = 2.0 * B * fan_in * fan_out
        rows.append({"layer": name, "M": B, "K": fan_in, "N": fan_out,
                     "fwd_s": timed(jax.jit(lambda W, x: x @ W), W, x, reps=reps),
                     "fwd_bwd_s": timed(grad, W, x, reps=reps), "gflop_fwd": mm / 1e9, "gflop_fwd_bwd": 3 * mm / 1e9})

    # The whole policy, as the PPO step differentiates it (frames uint8 -> logits, values).
    pol = nets.NatureCNNPolicy(18)
    obs = jnp.asarray(rng.integers(0, 255, (B // 2, 2, 4, 84, 84)), jnp.uint8)
    first = jnp.zeros((B // 2, 2), bool)
    carry = pol.initial_carry(2)
    pp = pol.init(jax.random.PRNGKey(0), carry, obs, first)

    def pol_loss(p, obs):
        _, logits, ve, vi = pol.apply(p, carry, obs, first)
        return jnp.sum(logits) + jnp.sum(ve) + jnp.sum(vi)

    whole = timed(jax.jit(jax.value_and_grad(pol_loss)), pp, obs, reps=reps)
    total_flop = sum(r["gflop_fwd_bwd"] for r in rows)
    a_mm = jnp.asarray(rng.normal(size=(2048, 2048)), jnp.float32)
    peak_s = timed(jax.jit(lambda a: a @ a), a_mm, reps=reps)
    peak = 2 * 2048**3 / peak_s / 1e9

    print(f"{B} frames per gradient step; matmul peak (2048^2 float32) {peak:.0f} GFLOP/s")
    print(f"{'layer':6} {'M x K x N':>20} {'fwd ms':>8} {'fwd+bwd ms':>11} {'GFLOP/s':>8} {'patches':>8} {'patch^T':>8} "
          f"{'mm fwd':>7} {'mm dW':>7} {'mm dX':>7}")
    fmt = lambda v: "" if v is None else f"{1e3 * v:.1f}"  # noqa: E731
    for r in rows:
        print(f"{r['layer']:6} {r['M']:>8} x {r['K']:>4} x {r['N']:>3} {fmt(r['fwd_s']):>8} {fmt(r['fwd_bwd_s']):>11} "
              f"{r['gflop_fwd_bwd'] / r['fwd_bwd_s']:>8.1f} {fmt(r.get('patches_s')):>8} {fmt(r.get('patches_transpose_s')):>8} "
              f"{fmt(r.get('matmul_fwd_s')):>7} {fmt(r.get('matmul_kernel_grad_s')):>7} {fmt(r.get('matmul_input_grad_s')):>7}")
    layers_sum = sum(r["fwd_bwd_s"] for r in rows)
    print(f"sum of layers {1e3 * layers_sum:.1f} ms ({total_flop / layers_sum:.1f} GFLOP/s); whole policy fwd+bwd "
          f"{1e3 * whole:.1f} ms ({total_flop / whole:.1f} GFLOP/s, {total_flop:.1f} GFLOP)")
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"frames": B, "peak_gflops": peak, "layers": rows, "whole_fwd_bwd_s": whole,
                       "gflop_fwd_bwd": total_flop}, f, indent=1)


if __name__ == "__main__":
    main()
