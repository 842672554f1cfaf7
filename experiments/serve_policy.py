"""Serve a trained Cloak run on a target robot over websockets, with openpi's protocol.

    python experiments/serve_policy.py --run out/train/debug_cloak --target franka_umi
    python experiments/serve_policy.py --run RUN_DIR --target franka_umi --T-ee-cam calib.json \\
        --host 0.0.0.0 --port 8000 --api-key "$KEY" --action-space joint_velocity --record out/serve_rec

The robot side is openpi's client, unchanged (`pip install --no-deps openpi-client==0.1.2`):

    from openpi_client import image_tools, websocket_client_policy
    client = websocket_client_policy.WebsocketClientPolicy("gpu-host", 8000, api_key=KEY)
    obs = {"observation/exterior_image_1_left": image_tools.resize_with_pad(ext, 224, 224),
           "observation/wrist_image_left": image_tools.resize_with_pad(wrist, 224, 224),
           "observation/joint_position": arm_q, "observation/gripper_position": [g], "prompt": "..."}
    reply = client.infer(obs)   # reply["actions"] [H, 7 + 1]; check reply["chunk_tip_err"] first

Loads the run as `cloak_jax.policy.Policy` for `--target` (its latest checkpoint, EMA params if
kept), runs one warm-up step per wrist-image form (the compile: minutes on CPU, expected), then
serves until Ctrl-C. Keys, replies, episodes, errors: `cloak_jax.serving` (server docstring).
`--T-ee-cam`: the target's calibrated wrist camera in its flange frame: a 4 x 4 matrix as .npy,
.txt or .json (a list, or {"T_ee_cam": ...}), or a calibration table row (.json/.jsonl with
T_ee_cam_xyz and T_ee_cam_quat_wxyz, `experiments/calibrate.py`'s; one row). `--T-src-trg`: a
target on another arm (the YAM), its base pose in the source's base frame, the same file forms
(`{"T_src_trg": ...}`); the simulator's YAM stands at `cloak_jax.sim.env.mount_pose(yam)`.
`--api-key` defaults to $CLOAK_SERVE_API_KEY (keeps the key out of the process list).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cloak_jax  # noqa: E402,F401  (sets the CPU XLA flag before jax starts)
import numpy as np  # noqa: E402


def read_pose(path: str | Path, key: str = "T_ee_cam") -> np.ndarray:
    """A 4 x 4 pose from .npy / .txt / .json / .jsonl (module docstring; a dict's `key` entry)."""
    from cloak_jax import transforms as tf

    p = Path(path)
    if p.suffix == ".npy":
        T = np.load(p)
    elif p.suffix in (".json", ".jsonl"):
        rows = [json.loads(line) for line in p.read_text().splitlines() if line.strip()] if p.suffix == ".jsonl" \
            else [json.loads(p.read_text())]
        if len(rows) != 1:
            raise ValueError(f"{p} has {len(rows)} rows; give one calibration (one episode's row, or their mean)")
        d = rows[0]
        if key == "T_ee_cam" and isinstance(d, dict) and "T_ee_cam_xyz" in d:  # a calibrate.py row
            T = tf.make_T(tf.quat_wxyz_to_matrix(d["T_ee_cam_quat_wxyz"]), d["T_ee_cam_xyz"])
        else:
            if isinstance(d, dict) and key not in d:
                raise ValueError(f"{p}: no {key!r} entry (it has {sorted(d)}); give a file holding the {key} pose")
            T = d[key] if isinstance(d, dict) else d
    else:
        T = np.loadtxt(p)
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{p}: {key} is {T.shape}; expected a 4 x 4 matrix")
    return T


def warm_up(policy, spec) -> float:
    """One step per wrist-image form at the target's home pose (compiles), then reset; s taken."""
    from cloak_jax.serving import policy_observation
    from cloak_jax.serving.client import droid_observation

    t = spec.target
    h, w = spec.wrist_native_hw
    S = spec.image_size
    pad, rows = spec.band
    lb = np.zeros((S, S, 3), np.uint8)
    lb[pad:pad + rows] = 128
    t0 = time.perf_counter()
    native = np.full((h, w, 3), 128, np.uint8)
    for wrist, exterior in ((native, native), (lb, lb)):  # both forms, the exterior at both sizes too
        msg = droid_observation(wrist, exterior, t.arm_home(), 0.0, "warm up")
        policy.infer(policy_observation(msg, spec)[0])
    policy.reset()
    return time.perf_counter() - t0


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="a --checkpoint-dir of experiments/train.py")
    ap.add_argument("--target", default="franka_umi", help="cloak_jax.robots name of the robot served")
    ap.add_argument("--T-ee-cam", dest="T_ee_cam", help="the target's calibrated wrist-camera pose (file)")
    ap.add_argument("--T-src-trg", dest="T_src_trg", help="a target on another arm: its base in the source's base "
                    "frame (file, as --T-ee-cam's forms), e.g. the simulator's cloak_jax.sim.env.mount_pose(yam)")
    ap.add_argument("--mount-at-home", action="store_true",
                    help="a target on another arm (the YAM): its base where its grasp frame meets the source's at "
                         "home (cloak_jax.retarget.mount_at_home)")
    ap.add_argument("--host", default="127.0.0.1", help="bind address (loopback by default)")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--api-key", default=os.environ.get("CLOAK_SERVE_API_KEY"),
                    help="require the header Authorization: Api-Key KEY (default $CLOAK_SERVE_API_KEY)")
    ap.add_argument("--action-space", default="joint_position", choices=["joint_position", "joint_velocity"],
                    help="joint_position (the paper's) or joint_velocity (DROID's, for openpi's stock DROID client)")
    ap.add_argument("--chunk-len", type=int, default=None,
                    help="steps per reply: the model's first N, or its last target held for the extra steps "
                         "(default: 10 with --action-space joint_velocity, the chunk openpi's stock DROID client "
                         "asserts; the model's horizon otherwise)")
    ap.add_argument("--wrist-hw", type=int, nargs=2, metavar=("H", "W"),
                    help="the wrist camera's frame size (default: the description's native size)")
    ap.add_argument("--max-request-mb", type=float, default=None, help="refuse larger requests (default: no limit)")
    ap.add_argument("--record", help="save every request and reply under this directory")
    ap.add_argument("--step", type=int, help="checkpoint step (default: the latest)")
    ap.add_argument("--no-ema", action="store_true", help="the raw params, not the EMA ones")
    ap.add_argument("--num-steps", type=int, help="Euler steps of the sampler (default: the model's)")
    ap.add_argument("--seed", type=int, default=0, help="noise seed of each episode")
    ap.add_argument("--retarget-device", default=None,
                    help="where retargeting runs, e.g. 'cpu' (the host) while the model runs on a GPU (default: JAX's default)")
    ap.add_argument("--no-chain", action="store_true", help="src2trg solves the chunk's steps in parallel from the "
                    "current pose instead of each from the last (retarget_options chain=False; faster on a GPU)")
    ap.add_argument("--src2trg-iters", type=int, default=None, help="LM iterations per chunk step (default 60, "
                    "retarget.SRC2TRG.n_iters); with --no-chain 240 was more accurate than the chained default "
                    "(docs/benchmarks.md, 'Policy server')")
    ap.add_argument("--no-warmup", action="store_true", help="skip the warm-up steps (the first request compiles)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    for name in ("cloak_jax.serving", "serve_policy"):  # ours at INFO; the libraries' (orbax, absl) quieter
        logging.getLogger(name).setLevel(logging.INFO)
    log = logging.getLogger("serve_policy")
    from cloak_jax.serving import non_loopback_warning

    if args.chunk_len is not None and args.chunk_len < 1:  # refused now, not after minutes of loading
        raise SystemExit(f"--chunk-len {args.chunk_len}: give a positive number of steps per reply")
    if args.record and any(Path(args.record).glob("conn*")):
        raise SystemExit(f"--record {args.record} already holds a recording: give another folder or empty it")

    early = non_loopback_warning(args.host, args.api_key)
    if early:  # now, not minutes later after loading and warm-up (the server repeats it when it binds)
        log.warning(early)

    from cloak_jax import retarget, robots
    from cloak_jax.policy import Policy
    from cloak_jax.serving import PolicyServer, spec_from_policy

    target = robots.load(args.target)
    if args.T_src_trg and args.mount_at_home:
        raise SystemExit("give --T-src-trg FILE or --mount-at-home, not both")
    kw = {"T_ee_cam": None if args.T_ee_cam is None else read_pose(args.T_ee_cam), "seed": args.seed,
          "num_steps": args.num_steps, "step": args.step, "ema": not args.no_ema,
          "retarget_options": {"device": args.retarget_device, **({"chain": False} if args.no_chain else {}),
                               **({} if args.src2trg_iters is None else {"src2trg_iters": args.src2trg_iters})}}
    if args.T_src_trg:
        kw["T_src_trg"] = read_pose(args.T_src_trg, "T_src_trg")
    if args.mount_at_home:
        from cloak_jax.runs import read_run  # the run's own record (deployment never imports training)

        kw["T_src_trg"] = retarget.mount_at_home(robots.load(read_run(args.run).source_embodiment), target)
    t0 = time.perf_counter()
    policy = Policy.load(args.run, target, **kw)
    chunk_len = args.chunk_len if args.chunk_len is not None else (10 if args.action_space == "joint_velocity" else None)
    spec = spec_from_policy(policy, action_space=args.action_space, chunk_len=chunk_len,
                            wrist_hw=None if args.wrist_hw is None else tuple(args.wrist_hw))
    log.info("loaded %s on %s in %.1f s", args.run, target.name, time.perf_counter() - t0)
    if not args.no_warmup:
        log.info("warm-up (compiles) ...")
        log.info("warm-up took %.1f s", warm_up(policy, spec))
    limit = None if args.max_request_mb is None else int(args.max_request_mb * 2**20)
    PolicyServer(policy, spec, host=args.host, port=args.port, api_key=args.api_key, max_request_bytes=limit,
                 record_dir=args.record).serve_forever()


if __name__ == "__main__":
    main()
