"""Ways to compute the policy's first convolution (32 x 8x8/4 on 4 x 84 x 84 uint8 frames) and its
kernel gradient on XLA:CPU, at one PPO minibatch (256 frames), plus the four layouts of the kernel
gradient's matrix product (docs/perf.md section 11).

    python experiments/perf/conv1_variants.py [--rounds 5] [--out results/perf_conv1]

Variants (same parameters, same result up to float rounding; checked against `patch`):
  patch      nets.PatchConv's patches by slices (HWIO order) from frames -> float, one matrix
             product, autodiff's gradient (the trainer before `nets.patch_matmul`);
  patch_vjp  the same forward through `nets.patch_matmul` (a custom VJP: dkernel = (dy^T @ patches)^T);
  phases     the 8x8/4 patches of each of the 4 output parities (even/odd row, even/odd column) are
             non-overlapping 8x8 blocks: 4 transposes of the frames, 4 products, outputs interleaved;
  kmajor     the patch matrix built K-major ([256, M]), so that the kernel gradient is an NN product;
  xla_conv   lax.conv_general_dilated on the frames as they come (NCHW), XLA's own convolution;
  taken      patches built once for a whole rollout (8 envs x 128 steps); the minibatch takes its 2
             envs' rows (what building patches once per iteration instead of per minibatch would cost
             per minibatch, the one-off build not counted).
Each: `fwd` (the layer's output) and `grad` (the kernel gradient of sum(relu(y) * g)), minimum over
rounds, alternated. Then the kernel gradient's product alone, [M=102400, K=256] patches with
[M, 32] output gradients, in the four operand layouts (TN is what autodiff's gradient is).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from farc_jax import nets

B, C, K, S, F, HO = 256, 4, 8, 4, 32, 20
lax = jax.lax


def patch(obs, w):
    return nets.patches(nets._frames(obs), K, S) @ w.reshape(-1, F)


def patch_vjp(obs, w):
    return nets.patch_matmul(nets.patches(nets._frames(obs), K, S), w.reshape(-1, F))


def phases(obs, w):
    x = obs.astype(jnp.float32) / 255.0
    m, na = K // S, HO // (K // S)
    wc = w.transpose(2, 0, 1, 3).reshape(C * K * K, F)  # (c, kh, kw) rows
    rows = []
    for p in range(m):
        cols = []
        for q in range(m):
            xp = x[:, :, S * p: S * p + K * na, S * q: S * q + K * na]
            xp = xp.reshape(B, C, na, K, na, K).transpose(0, 2, 4, 1, 3, 5).reshape(B * na * na, C * K * K)
            cols.append((xp @ wc).reshape(B, na, na, F))
        rows.append(jnp.stack(cols, axis=3))
    return jnp.stack(rows, axis=2).reshape(B, HO, HO, F)


def kmajor(obs, w):
    x = obs.astype(jnp.float32) / 255.0
    p = jnp.stack([x[:, :, i: i + S * (HO - 1) + 1: S, j: j + S * (HO - 1) + 1: S] for i in range(K) for j in range(K)])
    pt = p.reshape(K, K, B, C, HO, HO).transpose(0, 1, 3, 2, 4, 5).reshape(K * K * C, B * HO * HO)
    return lax.dot_general(pt, w.reshape(-1, F), (((0,), (0,)), ((), ()))).reshape(B, HO, HO, F)


def xla_conv(obs, w):
    return lax.conv_general_dilated(obs.astype(jnp.float32) / 255.0, w, (S, S), "VALID",
                                    dimension_numbers=("NCHW", "HWIO", "NHWC"))


def main() -> None:
    args = sys.argv[1:]
    rounds = int(args[args.index("--rounds") + 1]) if "--rounds" in args else 5
    out = Path(args[args.index("--out") + 1]) if "--out" in args else Path("results/perf_conv1")
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.integers(0, 256, (B, C, 84, 84), dtype=np.uint8))
    w = jnp.asarray(rng.normal(size=(K, K, C, F)).astype(np.float32) * 0.05)
    g = jnp.asarray(rng.normal(size=(B, HO, HO, F)).astype(np.float32))
    rollout = jnp.asarray(rng.integers(0, 256, (128, 8, C, 84, 84), dtype=np.uint8))
    built = jax.jit(lambda o: nets.patches(nets._frames(o), K, S))(rollout)  # [128, 8, 20, 20, 256]
    envs = jnp.array([3, 5])

    def taken(p_all, w):
        return jnp.take(p_all, envs, axis=1).reshape(-1, K * K * C) @ w.reshape(-1, F)

    variants = {"patch": (patch, obs), "patch_vjp": (patch_vjp, obs), "phases": (phases, obs), "kmajor": (kmajor, obs),
                "xla_conv": (xla_conv, obs), "taken": (taken, built)}
    ref_y = np.asarray(jax.jit(patch)(obs, w)).reshape(-1, F)
    calls = {}
    for name, (f, x) in variants.items():
        fwd = jax.jit(f)
        grad = jax.jit(jax.grad(lambda w, x, f=f: (jax.nn.relu(f(x, w).reshape(-1, F)) * g.reshape(-1, F)).sum()))
        y = np.asarray(fwd(x, w)).reshape(-1, F)
        if name != "taken":  # taken uses other frames
            err = float(np.abs(y - ref_y).max())
            assert err < 1e-3, (name, err)
        jax.block_until_ready(grad(w, x))
        calls[name] = (fwd, grad, x)
    times = {(n, k): [] for n in variants for k in ("fwd", "grad")}
    for r in range(rounds):
        names = list(variants) if r % 2 == 0 else list(variants)[::-1]
        for n in names:
            fwd, grad, x = calls[n]
            for kind, fn in (("fwd", lambda: fwd(x, w)), ("grad", lambda: grad(w, x))):
                t = time.perf_counter()
                jax.block_until_ready(fn())
                times[(n, kind)].append(time.perf_counter() - t)

    m, kk = B * HO * HO, K * K * C
    p2 = jnp.asarray(rng.normal(size=(m, kk)).astype(np.float32))
    d2 = jnp.asarray(rng.normal(size=(m, F)).astype(np.float32))
    p2t, d2t = jnp.asarray(np.asarray(p2).T.copy()), jnp.asarray(np.asarray(d2).T.copy())
    forms = {"TN: patches [M,K] x dy [M,F], contract M (autodiff's)": (p2, d2, 0, 0),
             "NN: patches^T [K,M] x dy [M,F]": (p2t, d2, 1, 0),
             "NT: patches^T [K,M] x dy^T [F,M]": (p2t, d2t, 1, 1),
             "NN: dy^T [F,M] x patches [M,K]": (d2t, p2, 1, 0)}
    form_times = {}
    for name, (a, b, ca, cb) in forms.items():
        f = jax.jit(lambda a, b, ca=ca, cb=cb: lax.dot_general(a, b, (((ca,), (cb,)), ((), ()))))
        jax.block_until_ready(f(a, b))
        ts = []
        for _ in range(rounds):
            t = time.perf_counter()
            jax.block_until_ready(f(a, b))
            ts.append(time.perf_counter() - t)
        form_times[name] = {"ms": 1e3 * min(ts), "gflop_per_s": 2 * m * kk * F / min(ts) / 1e9}

    result = {"command": "python experiments/perf/conv1_variants.py " + " ".join(args), "load_avg": os.getloadavg(),
              "ms_min": {f"{n} {k}": 1e3 * min(v) for (n, k), v in times.items()},
              "ms_median": {f"{n} {k}": 1e3 * float(np.median(v)) for (n, k), v in times.items()},
              "kernel_gradient_product": form_times}
    out.mkdir(parents=True, exist_ok=True)
    (out / "conv1.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"load {np.round(os.getloadavg(), 2).tolist()}")
    print("| variant | fwd ms | fwd+kernel grad ms |\n|---|---|---|")
    for n in variants:
        print(f"| {n} | {1e3 * min(times[(n, 'fwd')]):.1f} | {1e3 * min(times[(n, 'grad')]):.1f} |")
    print("| kernel gradient product | ms | GFLOP/s |\n|---|---|---|")
    for n, v in form_times.items():
        print(f"| {n} | {v['ms']:.1f} | {v['gflop_per_s']:.1f} |")


if __name__ == "__main__":
    main()
