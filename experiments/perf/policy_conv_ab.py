"""The policy's share of an RND iteration, three ways of computing its convolutions, in one process
(docs/perf.md, issue 16).

    python experiments/perf/policy_conv_ab.py [--rounds 5]

Nature CNN policy at full size (32/8s4, 64/4s2, 64/3s1, fc 512), the bench's shapes (8 envs x 128
steps, 4 minibatches of 2 envs). Variants, all with the same parameters:
  patch   nets.PatchConv as the trainer runs it: frames -> float / 255, patches by slices, one matmul;
  uint8   the first layer's patches taken on the uint8 frames, converted after, 1/255 folded into
          the kernel (the trainer's input stays uint8 until the first layer);
  xla     lax.conv_general_dilated for every layer (XLA:CPU's own convolution).
  hybrid  XLA's convolution forward, the patch formulation's gradient (a custom VJP): the fast
          forward where nothing is differentiated, PatchConv's fast kernel gradient where it is.
Timings per variant, alternated round by round, minimum and median of the rounds:
  rollout: 128 policy steps on 8 envs (one lax.scan, forward only);
  update:  one epoch of PPO-shaped gradient steps (4 minibatches of 128 x 2 frames, value_and_grad
           of a loss on logits and values; skipped for xla unless --with-xla-update);
  forward_1024: the policy on all 1024 frames of a rollout at once (forward only, like the RND
           target's features and the predictor's scores).

Alone, XLA's convolution ran the rollout's forward passes faster (docs/perf.md section 7); inside
the trainer the same change made full-net RND 1.18x slower, so the trainer keeps the patch matmul.
"""

import json
import sys
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from farc_jax import nets


class Policy(nn.Module):
    mode: str
    hidden: int = 512
    num_actions: int = 18

    @nn.compact
    def __call__(self, obs):
        layers = ((32, 8, 4), (64, 4, 2), (64, 3, 1))
        if self.mode == "uint8":
            x = jnp.moveaxis(obs, -3, -1)  # uint8 [.., 84, 84, 4]
        else:
            x = jnp.moveaxis(obs.astype(jnp.float32) / 255.0, -3, -1)
        for i, (c, k, s) in enumerate(layers):
            if self.mode == "hybrid":
                x = HybridConv(c, k, s, name=f"PatchConv_{i}")(x)
            elif self.mode == "xla" or (self.mode == "uint8" and i == 0):
                x = AltConv(c, k, s, self.mode, i == 0, name=f"PatchConv_{i}")(x)
            else:
                x = nets.PatchConv(c, k, s, name=f"PatchConv_{i}")(x)
            x = nn.relu(x)
        x = x.reshape(x.shape[:-3] + (-1,))
        x = nn.relu(nets._dense(self.hidden)(x))
        return nets._Heads(self.num_actions)(x)


class AltConv(nn.Module):
    """PatchConv's parameters through another computation (same parameters, same result)."""

    features: int
    kernel: int
    stride: int
    mode: str
    first: bool

    @nn.compact
    def __call__(self, x):
        return conv_with(self, x)


def _patch_conv(x, kernel, s):
    k = kernel.shape[0]
    *lead, h, w, c = x.shape
    ho, wo = (h - k) // s + 1, (w - k) // s + 1
    hb, wb = ho - 1 + k // s, wo - 1 + k // s
    xb = x[..., : hb * s, : wb * s, :].reshape(tuple(lead) + (hb, s, wb, s, c))
    xb = jnp.moveaxis(xb, -4, -3)
    blocks = [xb[..., i : i + ho, j : j + wo, :, :, :] for i in range(k // s) for j in range(k // s)]
    patches = jnp.stack(blocks, axis=-4).reshape(tuple(lead) + (ho, wo, k // s, k // s, s, s, c))
    patches = jnp.moveaxis(patches, -3, -4).reshape(tuple(lead) + (ho, wo, k * k * c))
    return patches.astype(kernel.dtype) @ kernel.reshape(k * k * c, -1)


def _xla_conv(x, kernel, s):
    *lead, h, w, c = x.shape
    y = jax.lax.conv_general_dilated(x.reshape((-1, h, w, c)), kernel, (s, s), "VALID",
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return y.reshape(tuple(lead) + y.shape[1:])


from functools import partial


@partial(jax.custom_vjp, nondiff_argnums=(2,))
def hybrid_conv(x, kernel, s):
    return _xla_conv(x, kernel, s)


def _hybrid_fwd(x, kernel, s):
    return _xla_conv(x, kernel, s), (x, kernel)


def _hybrid_bwd(s, res, g):
    x, kernel = res
    _, vjp = jax.vjp(lambda a, b: _patch_conv(a, b, s), x, kernel)
    return vjp(g)


hybrid_conv.defvjp(_hybrid_fwd, _hybrid_bwd)


class HybridConv(nn.Module):
    features: int
    kernel: int
    stride: int

    @nn.compact
    def __call__(self, x):
        k, c = self.kernel, x.shape[-1]
        kernel = self.param("kernel", nets._ORTHO, (k, k, c, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        return hybrid_conv(x, kernel, self.stride) + bias


def conv_with(conv, x):
    k, s, mode, first = conv.kernel, conv.stride, conv.mode, conv.first
    kernel = conv.param("kernel", nets._ORTHO, (k, k, x.shape[-1], conv.features))
    bias = conv.param("bias", nn.initializers.zeros, (conv.features,))
    if mode == "xla":
        xf = x.astype(jnp.float32) / (255.0 if first and x.dtype == jnp.uint8 else 1.0)
        return _xla_conv(xf, kernel, s) + bias
    # uint8 patches, as PatchConv takes them, converted to float only as the matmul's input.
    return _patch_conv(x, kernel / 255.0, s) + bias


def main() -> None:
    rounds = int(sys.argv[sys.argv.index("--rounds") + 1]) if "--rounds" in sys.argv else 5
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.integers(0, 256, (128, 8, 4, 84, 84)), jnp.uint8)
    adv = jnp.asarray(rng.standard_normal((128, 8)), jnp.float32)
    mods = {m: Policy(m) for m in ("patch", "uint8", "xla", "hybrid")}
    params = mods["patch"].init(jax.random.PRNGKey(0), obs[:1, :1])
    fns = {}
    for m, mod in mods.items():
        def rollout(p, o, mod=mod):
            def step(c, x):
                logits, v, _ = mod.apply(p, x)
                return c + logits.sum() + v.sum(), None
            return jax.lax.scan(step, 0.0, o)[0]

        def update(p, o, a, mod=mod):
            def loss(p, ob, ab):
                logits, v, w = mod.apply(p, ob)
                return jnp.mean(jax.nn.log_softmax(logits)[..., 0] * ab) + jnp.mean(jnp.square(v - ab)) + jnp.mean(w)

            def mb(p, i):
                g = jax.grad(loss)(p, jax.lax.dynamic_slice_in_dim(o, i * 2, 2, 1), jax.lax.dynamic_slice_in_dim(a, i * 2, 2, 1))
                return jax.tree.map(lambda x, y: x - 1e-4 * y, p, g), None
            return jax.lax.scan(mb, p, jnp.arange(4))[0]
        def big(p, o, mod=mod):
            return mod.apply(p, o)[0].sum()
        fns[m] = (jax.jit(rollout), jax.jit(update), jax.jit(big))
    # Same results (first check the variants compute the same policy).
    ref = mods["patch"].apply(params, obs[:2, :2])[0]
    for m in ("uint8", "xla", "hybrid"):
        np.testing.assert_allclose(mods[m].apply(params, obs[:2, :2])[0], ref, rtol=2e-3, atol=2e-4)
    skip = {"xla": ("update",)} if "--with-xla-update" not in sys.argv else {}  # ~50x slower: see PatchConv
    calls = {"rollout": lambda f: f[0](params, obs), "update": lambda f: f[1](params, obs, adv),
             "forward_1024": lambda f: f[2](params, obs)}
    times = {m: {k: [] for k in calls if k not in skip.get(m, ())} for m in mods}
    for m, f in fns.items():  # compile
        for k in times[m]:
            jax.block_until_ready(calls[k](f))
    for _ in range(rounds):
        for m, f in fns.items():
            for k in times[m]:
                t = time.perf_counter(); jax.block_until_ready(calls[k](f)); times[m][k].append(time.perf_counter() - t)
    import os
    out = {m: {k: {"min": min(v), "median": float(np.median(v))} for k, v in d.items()} for m, d in times.items()}
    print(json.dumps({"load_average": os.getloadavg()[0], "rounds": rounds, **out}, indent=1))


if __name__ == "__main__":
    main()
