"""Benchmark the Cloak VLA: train-step time and MFU, masked vs unmasked attention; pi05 latency.

Launch (one H100, from the repo root; `pip install -e .[gpu]`):

  # `small` (simulation experiments): bf16 + remat (its default), masked vs unmasked
  python experiments/bench_model.py --config small --batch 64 128 256
  # same without remat (XLA's CPU memory analysis: ~127 GiB at batch 64, so try small batches)
  python experiments/bench_model.py --config small --batch 8 16 32 --no-remat
  # `pi05` (openpi pi05_droid shapes): bf16 + remat, batches up to the largest that fits
  python experiments/bench_model.py --config pi05 --batch 8 16 32 64 --remat --latency
  # pi05 action-chunk latency only (batch 1, 10 Euler steps, bf16 params, prefix KV cache)
  python experiments/bench_model.py --config pi05 --batch --latency

What is measured (per config / batch / mode):
  step_ms   median wall time of one jitted forward+backward (`jax.value_and_grad` of
            `compute_loss`; with --optimizer adamw also the AdamW update), after warmup,
            synchronised with block_until_ready.
  MFU       model FLOPs / step time / peak. Model FLOPs = 3 x analytic forward matmul FLOPs
            (ViT + both Gemma experts + attention as computed, i.e. full QK^T and PV), so remat
            recomputation is NOT counted (that would be HFU). Peak: --peak-tflops (H100 SXM bf16
            dense: 989).
  masked    Cloak: wrist patch masks (Bernoulli(--mask-prob)) bias every ViT layer and the
            backbone. unmasked: `mask_patches=False`, no ViT attention mask (openpi behaviour).
            Same params, same batch. Goal: masking costs <= 3 %.
  latency   `sample_actions` at batch 1 (bf16 params): median of --latency-iters calls, and
            the split prefix (ViT + VLM + KV cache) vs per-Euler-step cost from 1-step vs
            N-step runs. Goal <= 100 ms (openpi reports ~388 ms on an RTX 4090, 0.5-1 s end to
            end). openpi's DROID policy runs 3 image slots (the third all-zero and masked in the
            backbone); ours has 2: pass --extra-cameras right_wrist to time 3 slots like openpi.

Expected runtime: ~2-5 min per config on an H100 (mostly compiles).
CPU smoke run (tiny shapes, proves the script runs; numbers meaningless):
  JAX_PLATFORMS=cpu python experiments/bench_model.py --config debug --batch 2 --steps 2 --latency
"""

from __future__ import annotations

import os

os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.95")

import dataclasses  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from typing import Literal  # noqa: E402

import cloak_jax  # noqa: E402,F401  (XLA flags before jax starts)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402
import tyro  # noqa: E402
from flax import nnx  # noqa: E402

from cloak_jax.model import ModelConfig, get_config, param_counts  # noqa: E402
from cloak_jax.model.vla import Pi05  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Args:
    config: str = "small"  # registered model config name
    batch: tuple[int, ...] = (64,)  # batch sizes to try (an OOM is reported and skipped)
    bf16: bool = True  # compute dtype bfloat16 (params stay float32); False: float32
    remat: bool | None = None  # rematerialize layers; None: the config's default
    modes: tuple[Literal["masked", "unmasked"], ...] = ("masked", "unmasked")
    optimizer: Literal["none", "adamw"] = "none"  # none: fwd+bwd only; adamw: full train step
    steps: int = 10  # timed steps per measurement
    warmup: int = 3  # untimed steps after compile
    mask_prob: float = 0.3  # wrist patch mask density
    peak_tflops: float = 989.0  # accelerator peak for MFU
    extra_cameras: tuple[str, ...] = ()  # e.g. right_wrist: openpi DROID's 3rd (zero) image slot
    latency: bool = False  # also time sample_actions at batch 1
    latency_iters: int = 20
    seed: int = 0


def forward_flops(cfg: ModelConfig, batch: int) -> float:
    """Analytic forward matmul FLOPs (2 per MAC) of one training forward pass."""
    v, g, e = cfg.vit, cfg.llm, cfg.expert
    n, cams = v.num_patches, len(cfg.cameras)
    vit_layer = 2 * n * (4 * v.width**2 + 2 * v.width * v.mlp_dim) + 4 * n * n * v.width
    vit = cams * (2 * n * v.patch_size**2 * 3 * v.width + v.depth * vit_layer + 2 * n * v.width * g.width)

    def expert_tokens(c, t):  # projections + GeGLU for t tokens of one expert, one layer
        attn = c.width * c.head_dim * (2 * c.num_heads + 2 * c.num_kv_heads)
        return 2 * t * (attn + 3 * c.width * c.mlp_dim)

    s0, H = cfg.prefix_len, cfg.action_horizon
    s = s0 + H
    layer = expert_tokens(g, s0) + expert_tokens(e, H) + 4 * s * s * g.num_heads * g.head_dim
    ada = 2 * 2 * e.width * 3 * e.width  # two adaRMSNorm Dense per layer per example
    backbone = g.depth * (layer + ada) + 2 * H * cfg.action_dim * e.width * 2 + 2 * 2 * e.width**2
    return float(batch * (vit + backbone))


def _device_batch(cfg: ModelConfig, batch: int, mask_prob: float, seed: int):
    return jax.device_put(cfg.fake_batch(batch, seed=seed, mask_prob=mask_prob))


def _graphdef(cfg: ModelConfig):
    return nnx.split(nnx.eval_shape(lambda: Pi05(cfg, rngs=nnx.Rngs(params=jax.random.key(0)))))[0]


def _is_oom(e: Exception) -> bool:
    s = str(e)
    return "RESOURCE_EXHAUSTED" in s or "Out of memory" in s or "out of memory" in s


def _time(fn, steps: int, warmup: int) -> float:
    """Median ms of fn() over `steps` calls (each synchronised) after `warmup` calls."""
    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(1e3 * (time.perf_counter() - t))
    return statistics.median(times)


def _peak_gib() -> float | None:
    stats = jax.devices()[0].memory_stats() or {}
    b = stats.get("peak_bytes_in_use")
    return None if b is None else b / 2**30


def bench_train(args: Args, base: ModelConfig, state) -> list[dict]:
    rows = []
    for batch in args.batch:
        data = _device_batch(base, batch, args.mask_prob, args.seed)
        flops = 3 * forward_flops(base, batch)
        for mode in args.modes:
            cfg = base.replace(mask_patches=(mode == "masked"))
            graphdef = _graphdef(cfg)

            def loss_fn(st, rng, b, graphdef=graphdef):
                return nnx.merge(graphdef, st).compute_loss(rng, b)

            rng = jax.random.key(args.seed)
            try:
                if args.optimizer == "adamw":
                    tx = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(2.5e-5, b2=0.95, weight_decay=1e-10))
                    opt_state = tx.init(state)

                    @jax.jit
                    def train_step(st, os_, rng, b):
                        loss, grads = jax.value_and_grad(loss_fn)(st, rng, b)
                        upd, os_ = tx.update(grads, os_, st)
                        return optax.apply_updates(st, upd), os_, loss

                    holder = {"st": state, "os": opt_state}

                    def run():
                        # Not donated, so `state` stays valid for the next mode.
                        holder["st"], holder["os"], loss = train_step(holder["st"], holder["os"], rng, data)
                        return loss
                else:
                    grad_fn = jax.jit(jax.value_and_grad(loss_fn))

                    def run():
                        return grad_fn(state, rng, data)

                t = time.perf_counter()
                jax.block_until_ready(run())
                compile_s = time.perf_counter() - t
                ms = _time(run, args.steps, args.warmup)
            except Exception as e:  # noqa: BLE001
                if not _is_oom(e):
                    raise
                rows.append(dict(config=base.name, batch=batch, mode=mode, error="OOM"))
                print(f"{base.name:6s} batch {batch:4d} {mode:8s}  OOM", flush=True)
                continue
            row = dict(
                config=base.name, batch=batch, mode=mode, dtype=base.compute_dtype, remat=base.remat,
                optimizer=args.optimizer, step_ms=round(ms, 2), samples_per_s=round(1e3 * batch / ms, 1),
                model_tflop_per_step=round(flops / 1e12, 3), mfu=round(flops / (ms * 1e-3) / (args.peak_tflops * 1e12), 4),
                compile_s=round(compile_s, 1), peak_gib=_peak_gib(),
            )  # fmt: skip
            rows.append(row)
            print(
                f"{base.name:6s} batch {batch:4d} {mode:8s}  step {ms:8.2f} ms  {row['samples_per_s']:8.1f} samples/s  "
                f"MFU {100 * row['mfu']:5.1f} %  (compile {compile_s:.0f} s, peak {row['peak_gib']} GiB)",
                flush=True,
            )
        done = {r["mode"]: r for r in rows if r["batch"] == batch and "step_ms" in r}
        if {"masked", "unmasked"} <= set(done):
            cost = done["masked"]["step_ms"] / done["unmasked"]["step_ms"] - 1
            print(f"{base.name:6s} batch {batch:4d} masking cost {100 * cost:+.2f} % (goal <= 3 %)", flush=True)
    return rows


def bench_latency(args: Args, base: ModelConfig, state) -> dict:
    cfg = base
    graphdef = _graphdef(cfg)
    obs = _device_batch(cfg, 1, args.mask_prob, args.seed).observation
    # Inference weights in bf16 (openpi restores pi05 with dtype=bfloat16): half the bytes read.
    st = jax.tree.map(lambda x: x.astype(jnp.bfloat16) if x.dtype == jnp.float32 else x, state)

    def make(num_steps):
        return jax.jit(lambda s, r, o: nnx.merge(graphdef, s).sample_actions(r, o, num_steps=num_steps))

    rng = jax.random.key(args.seed)
    res = {}
    for k in (1, cfg.num_sample_steps):
        f = make(k)
        t = time.perf_counter()
        jax.block_until_ready(f(st, rng, obs))
        comp = time.perf_counter() - t
        res[k] = _time(lambda f=f: f(st, rng, obs), args.latency_iters, 3)
        print(f"{cfg.name}: sample_actions batch 1, {k:2d} Euler steps: {res[k]:.2f} ms (compile {comp:.0f} s)", flush=True)
    n = cfg.num_sample_steps
    per_step = (res[n] - res[1]) / (n - 1) if n > 1 else float("nan")
    out = dict(config=cfg.name, latency_ms=round(res[n], 2), num_steps=n, per_euler_step_ms=round(per_step, 3),
               prefix_ms=round(res[1] - per_step, 2), horizon=cfg.action_horizon)  # fmt: skip
    print(
        f"{cfg.name}: action chunk (H={cfg.action_horizon}, {n} steps) {res[n]:.2f} ms = prefix ~{out['prefix_ms']} ms "
        f"+ {n} x {per_step:.2f} ms (goal <= 100 ms)",
        flush=True,
    )
    return out


def main(args: Args) -> None:
    base = get_config(args.config).replace(compute_dtype="bfloat16" if args.bf16 else "float32")
    if args.remat is not None:
        base = base.replace(remat=args.remat)
    if args.extra_cameras:
        base = base.replace(cameras=base.cameras + tuple(args.extra_cameras))
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind}; config {base.name}: "
          f"{param_counts(nnx.eval_shape(lambda: Pi05(base, rngs=nnx.Rngs(params=jax.random.key(0)))))['total']:,} params, "
          f"prefix {base.prefix_len} tokens, H={base.action_horizon}, {base.compute_dtype}, remat={base.remat}", flush=True)  # fmt: skip
    state = nnx.state(base.create(jax.random.key(args.seed)))
    results = {"train": bench_train(args, base, state) if args.batch else []}
    if args.latency:
        results["latency"] = bench_latency(args, base, state)
    print("RESULTS " + json.dumps(results))


if __name__ == "__main__":
    main(tyro.cli(Args))
