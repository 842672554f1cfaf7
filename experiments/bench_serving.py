"""Benchmark: one action chunk through the policy server, end to end, and its parts.

    python experiments/bench_serving.py                           # debug model, UMI target, CPU
    python experiments/bench_serving.py --run out/train/debug_cloak --iters 30
    python experiments/bench_serving.py --model pi05 --iters 30   # one GPU (pi05 shapes, random params)

A `PolicyServer` on loopback (background thread, this process) serves the policy; openpi's own
client (`openpi-client`, else `cloak_jax.serving.client.PolicyClient`) sends DROID-shaped requests
(180 x 320 frames, or their 224 x 224 resize_with_pad: `--form`). Without `--run` the policy is
`--model` with random parameters (timings do not depend on trained values), toy normalization and
byte tokens. After warm-up calls (the compiles, reported apart), each figure is the median over
`--iters` requests:

  end to end      the client's `infer` call: encode, send, server, receive, decode
  client encode   packing the request (openpi's msgpack_numpy; part of end to end)
  server decode   unpacking it (server_timing.decode_ms)
  adapter         the DROID keys -> Policy observation (server_timing.adapt_ms)
  Policy.infer    policy_timing.infer_ms, and inside it the policy's own per-step laps of the
                    same requests (policy_timing.<part>_ms, `Policy.last_timing`): check,
                    trg2src (the state), tokens, target mask (render + vote), model (exterior
                    letterbox + the sampler), src2trg (the chunk, its tip-residual checks and
                    any re-solve), outputs
  reply encode    packing the reply (timed apart on a reply; part of end to end)
  transport+rest  end to end minus the parts above (loopback, queueing, client decode)
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import argparse  # noqa: E402

import cloak_jax  # noqa: E402,F401  (sets the CPU XLA flag before jax starts)
import jax  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_policy import _median_ms  # noqa: E402  (the same timing of a part as bench_policy's)


def _policy(args):
    from flax import nnx

    from cloak_jax import retarget, robots
    from cloak_jax.policy import Policy

    source = None
    if args.run:
        from cloak_jax.train import run_config

        source = run_config(args.run).source_embodiment
    else:
        from cloak_jax.train import TrainConfig

        config = TrainConfig(variant="cloak", model=args.model)
        source = config.source_embodiment
    T = None  # another arm (the YAM) stands where its grasp frame meets the source's at home
    if args.target == "yam":
        T = retarget.mount_at_home(robots.load(source), robots.load(args.target))
    opts = {"device": args.retarget_device}
    if args.no_chain:  # every chunk step solved from the current pose in parallel (src2trg chain=False)
        opts["chain"] = False
    if args.src2trg_iters is not None:
        opts["src2trg_iters"] = args.src2trg_iters
    if args.run:
        return Policy.load(args.run, args.target, T_src_trg=T, retarget_options=opts)
    from cloak_jax.train.source import toy_norm_stats

    graphdef, params = nnx.split(config.model_config().create(jax.random.key(0)), nnx.Param)
    return Policy(config, graphdef, params, toy_norm_stats(source), args.target, T_src_trg=T, retarget_options=opts)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", help="a trained run to serve (default: --model with random parameters)")
    ap.add_argument("--model", default="debug", help="cloak_jax.model config without --run: debug | tiny | small | pi05")
    ap.add_argument("--target", default="franka_umi", help="cloak_jax.robots name of the target")
    ap.add_argument("--form", default="both", choices=["native", "224", "both"], help="the wrist/exterior frames sent")
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--retarget-device", default=None, help="where retargeting runs, e.g. 'cpu' (default: JAX's default)")
    ap.add_argument("--no-chain", action="store_true", help="src2trg solves the chunk's steps in parallel from the "
                    "current pose instead of each from the last (retarget_options chain=False)")
    ap.add_argument("--src2trg-iters", type=int, default=None, help="LM iterations per chunk step (retarget_options "
                    "src2trg_iters; default: retarget.SRC2TRG.n_iters)")
    args = ap.parse_args(argv)

    from cloak_jax.serving import PolicyServer, packb, spec_from_policy, unpackb
    from cloak_jax.serving.client import PolicyClient, droid_observation

    try:
        from openpi_client import image_tools
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        def connect(port):
            return WebsocketClientPolicy("127.0.0.1", port)
        client_name = "openpi-client"
    except ImportError:
        image_tools = None

        def connect(port):
            return PolicyClient(f"127.0.0.1:{port}")
        client_name = "cloak_jax.serving.client (openpi-client not installed)"

    t0 = time.perf_counter()
    policy = _policy(args)
    t_build = time.perf_counter() - t0
    trg = policy.target
    hw = (180, 320)
    spec = spec_from_policy(policy, wrist_hw=hw)
    rs = np.random.default_rng(0)
    arm = trg.arm_home()
    wrist = rs.integers(0, 256, hw + (3,), dtype=np.uint8)
    exterior = rs.integers(0, 256, hw + (3,), dtype=np.uint8)
    forms = ["native", "224"] if args.form == "both" else [args.form]
    if "224" in forms and image_tools is None:
        raise SystemExit("--form 224 needs openpi-client's resize_with_pad: pip install --no-deps openpi-client==0.1.2")
    requests = {"native": droid_observation(wrist, exterior, arm, 0.3, "pick up the red cube")}
    if "224" in forms:
        requests["224"] = droid_observation(image_tools.resize_with_pad(wrist, 224, 224),
                                            image_tools.resize_with_pad(exterior, 224, 224), arm, 0.3,
                                            "pick up the red cube")

    rows = []
    with PolicyServer(policy, spec, port=0) as server:
        client = connect(server.port)
        for form in forms:
            req = requests[form]
            t0 = time.perf_counter()
            client.infer(req)  # the compiles for this image size
            t_first = time.perf_counter() - t0
            client.infer(req)
            e2e, dec, adapt, inf, queue, laps = [], [], [], [], [], []
            for _ in range(args.iters):
                t0 = time.perf_counter()
                rep = client.infer(req)
                e2e.append(1e3 * (time.perf_counter() - t0))
                st = rep["server_timing"]
                dec.append(st["decode_ms"])
                adapt.append(st["adapt_ms"])
                queue.append(st["queue_ms"])
                inf.append(rep["policy_timing"]["infer_ms"])
                laps.append({k[:-3]: v for k, v in rep["policy_timing"].items() if k != "infer_ms"})
            data = packb(req)
            reply = {k: v for k, v in rep.items()}
            enc_req = _median_ms(lambda: packb(req), args.iters)
            enc_rep = _median_ms(lambda: packb(reply), args.iters)
            rows.append((form, len(data), t_first, {"end to end": np.median(e2e), "client encode": enc_req,
                                                    "server decode": np.median(dec), "adapter": np.median(adapt),
                                                    "queue": np.median(queue), "Policy.infer": np.median(inf),
                                                    "reply encode": enc_rep},
                         {k: float(np.median([lp[k] for lp in laps])) for k in laps[0]}))
            assert np.array_equal(unpackb(data)["prompt"], req["prompt"])

    dev = jax.devices()[0]
    print(f"bench_serving: model {args.model if not args.run else args.run}, target {trg.name}, "
          f"{dev.platform} ({dev.device_kind}), client {client_name}, {args.iters} requests per form, "
          f"policy built in {t_build:.1f} s, retargeting on {policy.options['device'] or 'the default device'}"
          f"{', src2trg unchained' if args.no_chain else ''}, {policy.src2trg_weights.n_iters} src2trg iterations")
    names = {"check": "check", "trg2src": "trg2src (state)", "tokens": "tokens",
             "mask": "target mask (render + vote)", "model": "model (letterbox + sampler)",
             "src2trg": "src2trg (chunk + residual checks)", "outputs": "outputs"}
    for form, nbytes, t_first, ms, inner in rows:
        print(f"\n### wrist/exterior frames: {form} ({nbytes / 1e3:.0f} kB request); first request "
              f"(compiles) {t_first:.1f} s")
        print("| part | ms (median) |\n|---|---|")
        known = ms["client encode"] + ms["server decode"] + ms["adapter"] + ms["Policy.infer"] + ms["reply encode"]
        for k in ("end to end", "client encode", "server decode", "adapter", "queue", "Policy.infer"):
            print(f"| {k} | {ms[k]:.2f} |")
        for k, v in inner.items():
            print(f"|   {names.get(k, k)} | {v:.2f} |")
        print(f"| reply encode | {ms['reply encode']:.2f} |")
        print(f"| transport + rest | {ms['end to end'] - known:.2f} |")


if __name__ == "__main__":
    main()
