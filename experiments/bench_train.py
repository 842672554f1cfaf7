"""Benchmark the training step: steps/s per variant, the share spent on masks, loader throughput.

Launch (one H100, repo root; `pip install -e .[gpu]` plus the mujoco/mujoco-mjx wheels, which
the mask renderer's MJX kinematics needs; grain for --dataset-dir):

  python experiments/bench_train.py --model small --batch 64 --steps 20
  python experiments/bench_train.py --model small --batch 64 --steps 20 --dataset-dir out/data/fixture
  python experiments/bench_train.py --model debug --batch 4 --steps 3 --variants cloak nomask   # CPU smoke

For each variant (cloak, noaug, overlap, nomask) it builds the real jitted train step
(`cloak_jax.train.make_train_step`: render + augment + roll-fill + vote + loss + AdamW) on
`--batch` toy frames with the Robotiq in view (`cloak_jax.train.source`), and times:

  step_ms       one full train step (median of --steps after 3 warm-up steps)
  mask_ms       the mask pipeline alone (`MaskPipeline`, train=True), jitted on its own
  mask_share    mask_ms / step_ms (goal <= 5 %); also step_ms - step_ms(nomask)
  steps/s, samples/s

With --dataset-dir, it also times `cloak_jax.data.make_loader` over that dataset (batches/s and
samples/s over --loader-batches after one warm-up batch) against the cloak step's samples/s:
the accelerator never waits when loader samples/s >= step samples/s.

Prints one line per variant and a final JSON line ("RESULT {...}"). Runtime on an H100 for
`small`, batch 64: ~1 min compile per variant + seconds of timing, ~5 min in all.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import cloak_jax  # noqa: E402,F401

import jax  # noqa: E402
import numpy as np  # noqa: E402

from cloak_jax.train import MaskPipeline, get_config, init_state, make_optimizer, make_train_step  # noqa: E402
from cloak_jax.train.source import toy_frames  # noqa: E402
from cloak_jax.train.step import STEP_KEYS  # noqa: E402


def median_ms(fn, n: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        jax.block_until_ready(fn())
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(1e3 * (time.perf_counter() - t))
    return float(np.median(ts))


def bench_variant(variant: str, model: str, frames: dict, steps: int) -> dict:
    cfg = get_config(f"debug_{variant}").replace(model=model, batch_size=len(frames["wrist"]))
    mcfg = cfg.model_config()
    tx = make_optimizer(cfg)
    graphdef, state = init_state(cfg, mcfg, tx)
    pipeline = MaskPipeline(cfg, mcfg.vit.image_size, mcfg.vit.patch_size)
    batch = {k: jax.device_put(frames[k]) for k in STEP_KEYS}
    step = make_train_step(cfg, mcfg, graphdef, tx, pipeline)
    box = {"state": state}

    def one_step():
        box["state"], m = step(box["state"], batch)
        return m["loss"]

    t = time.perf_counter()
    jax.block_until_ready(one_step())
    compile_s = time.perf_counter() - t
    step_ms = median_ms(one_step, steps)
    masks = jax.jit(lambda k, w, q, T: pipeline(k, w, q, T, train=True).patch_mask)
    key = jax.random.key(0)
    mask_ms = median_ms(lambda: masks(key, batch["wrist"], batch["qpos_src"], batch["T_ee_cam"]), steps)
    b = len(frames["wrist"])
    return {"variant": variant, "model": model, "batch": b, "step_ms": step_ms, "mask_ms": mask_ms,
            "mask_share": mask_ms / step_ms, "steps_per_s": 1e3 / step_ms, "samples_per_s": 1e3 * b / step_ms,
            "compile_s": compile_s}


def bench_loader(dataset_dir: str, batch: int, max_token_len: int, n: int) -> dict:
    from cloak_jax import data as cdata

    dc = cdata.DataConfig(root=dataset_dir, batch_size=batch, max_token_len=max_token_len)
    it = iter(cdata.make_loader(dc, "train"))
    next(it)
    t = time.perf_counter()
    for _ in range(n):
        next(it)
    dt = time.perf_counter() - t
    return {"loader_batches_per_s": n / dt, "loader_samples_per_s": n * batch / dt}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="small")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--variants", nargs="+", default=["cloak", "noaug", "overlap", "nomask"])
    ap.add_argument("--dataset-dir", default=None)
    ap.add_argument("--loader-batches", type=int, default=20)
    args = ap.parse_args()
    mcfg = get_config("debug_cloak").replace(model=args.model).model_config()
    frames = toy_frames(max(1, args.batch // 16), 16, max_token_len=mcfg.max_token_len, seed=0)
    frames = {k: v[: args.batch] for k, v in frames.items()}
    if len(frames["wrist"]) < args.batch:
        raise SystemExit(f"--batch {args.batch}: too few toy frames (internal error)")
    print(f"device: {jax.devices()[0].device_kind} x {jax.device_count()}; model {args.model}, batch {args.batch}")
    rows = []
    for v in args.variants:
        r = bench_variant(v, args.model, frames, args.steps)
        rows.append(r)
        print(f"{v:8s} step {r['step_ms']:8.2f} ms  ({r['steps_per_s']:6.2f} steps/s, {r['samples_per_s']:8.1f} "
              f"samples/s)  masks {r['mask_ms']:7.2f} ms = {100 * r['mask_share']:5.1f} %  compile {r['compile_s']:.0f} s",
              flush=True)
    base = {r["variant"]: r["step_ms"] for r in rows}
    if "nomask" in base:
        for r in rows:
            r["step_minus_nomask_ms"] = r["step_ms"] - base["nomask"]
    out = {"device": jax.devices()[0].device_kind, "variants": rows}
    if args.dataset_dir:
        lo = bench_loader(args.dataset_dir, args.batch, mcfg.max_token_len, args.loader_batches)
        step_sps = base.get("cloak", rows[0]["step_ms"])
        lo["step_samples_per_s"] = 1e3 * args.batch / step_sps
        lo["loader_over_step"] = lo["loader_samples_per_s"] / lo["step_samples_per_s"]
        out["loader"] = lo
        print(f"loader {lo['loader_samples_per_s']:.1f} samples/s vs step {lo['step_samples_per_s']:.1f} samples/s "
              f"(ratio {lo['loader_over_step']:.2f}; >= 1: the accelerator never waits)")
    print("RESULT " + json.dumps(out))


if __name__ == "__main__":
    main()
