"""Benchmark: one deployment control step (`cloak_jax.policy.Policy.infer`) and its parts.

    python experiments/bench_policy.py                         # debug model, UMI target, CPU
    python experiments/bench_policy.py --model pi05 --target franka_hand --iters 20   # one GPU

The policy is built from randomly initialized parameters of `--model` (the timing does not
depend on trained values), the toy normalization and byte tokens. Timed after one warm-up call
(compiles reported apart): trg2src (state), the target's wrist mask (render + vote), src2trg (the
chunk), and the whole `infer`; "rest" = infer minus those parts: the sampler, letterboxing,
tokenizing and the two tip-residual checks. Each figure is the median over `--iters` calls.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cloak_jax  # noqa: E402,F401  (sets the CPU XLA flag before jax starts)
import argparse  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402


def _median_ms(f, iters: int) -> float:
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        jax.block_until_ready(f())
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="debug", help="cloak_jax.model config: debug | tiny | small | pi05")
    ap.add_argument("--target", default="franka_umi", help="cloak_jax.robots name of the target")
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--retarget-device", default=None, help="where retargeting runs, e.g. 'cpu' (default: JAX's default)")
    args = ap.parse_args(argv)

    from cloak_jax import retarget, robots
    from cloak_jax.model import Pi05
    from cloak_jax.policy import Policy
    from cloak_jax.train import TrainConfig
    from cloak_jax.train.source import toy_norm_stats

    config = TrainConfig(variant="cloak", model=args.model)
    t0 = time.perf_counter()
    graphdef, params = nnx.split(Pi05(config.model_config(), rngs=nnx.Rngs(params=jax.random.key(0))), nnx.Param)
    t_init = time.perf_counter() - t0
    T = None  # a target on another arm (the YAM) stands where its grasp frame meets the source's at home
    if args.target == "yam":
        T = retarget.mount_at_home(robots.load(config.source_embodiment), robots.load(args.target))
    policy = Policy(config, graphdef, params, toy_norm_stats(config.source_embodiment), args.target, T_src_trg=T,
                    retarget_options={"device": args.retarget_device})
    trg, src = policy.target, policy.source
    rs = np.random.default_rng(0)
    q = np.asarray(trg.qpos(trg.arm_home(), 0.3))
    obs = {"wrist": rs.integers(0, 256, (180, 320, 3), dtype=np.uint8),
           "exterior": rs.integers(0, 256, (180, 320, 3), dtype=np.uint8), "qpos": q, "prompt": "pick up the red cube"}
    t0 = time.perf_counter()
    out = policy.infer(obs)
    t_first = time.perf_counter() - t0
    chunk = np.asarray(src.qpos(out.source_actions[:, :-1], out.source_actions[:, -1]))[None]

    def s2t():
        return retarget.src2trg(src, trg, chunk, q[None], T_src_trg=T, device=policy.options["device"])

    parts = {"trg2src (state)": lambda: policy.source_qpos(q),
             "wrist mask (render + vote)": lambda: policy.wrist_masks(obs["wrist"], q).patch_mask,
             "src2trg (chunk)": s2t,
             "infer (whole step)": lambda: policy.infer(obs).actions}
    if policy.same:  # on the source itself infer retargets nothing
        del parts["trg2src (state)"], parts["src2trg (chunk)"]
    ms = {k: _median_ms(f, args.iters) for k, f in parts.items()}
    ms["rest (infer - parts)"] = ms["infer (whole step)"] - sum(v for k, v in ms.items() if k != "infer (whole step)")
    dev = jax.devices()[0]
    mc = config.model_config()
    print(f"jax {jax.__version__} | {dev.platform} | {getattr(dev, 'device_kind', '')} | model {args.model} "
          f"(H = {mc.action_horizon}, {mc.num_sample_steps} Euler steps) | target {trg.name} | iters {args.iters}")
    print(f"init params {t_init:.1f} s; first infer (compiles) {t_first:.1f} s")
    for k, v in ms.items():
        print(f"  {k:28s} {v:9.2f} ms")


if __name__ == "__main__":
    main()
