"""What does a trained policy's ViT still encode? The localization head on its frozen tokens.

Attempt 7 (`docs/sim_benchmark.md`) trains the policy from a ViT pre-trained to find the named
object (`experiments/pretrain_vision.py`), and then fine-tunes everything through the chunk loss.
This probe asks whether that ViT still carries "where is each object" after imitation: it freezes a
run's `Pi05.img`, computes its tokens for rendered first frames once, and trains only a fresh
`LocateHead` on them (the pre-training's objective, `cloak_jax.train.vision.pretrain(freeze_vit=True)`),
scored on unseen scenes. A random-init ViT of the same config (`--random MODEL`) is the floor.

    python docs/sim/probe_policy_vit.py --run out/export/sim_cloak_iv --run out/export/sim_cloak --random sim \\
        --train-scenes out/scenes/train_0.npz out/scenes/train_625.npz --held-out-scenes out/scenes/held.npz \\
        --train-limit 2000 --out docs/sim/probe_policy_vit.json

The frames are unmasked home-pose wrist frames (the probe's labels need the home camera), so a
`cloak` run's ViT sees its gripper's patches, which training masked.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", action="append", default=[], help="a training run or exported-weights folder (repeat)")
    ap.add_argument("--random", action="append", default=[], help="a model config whose random-init ViT is probed too")
    ap.add_argument("--train-scenes", nargs="+", required=True, help="render_scenes.py outputs (joined in order)")
    ap.add_argument("--held-out-scenes", required=True)
    ap.add_argument("--train-limit", type=int, default=0, help="only the first N training scenes (0: all)")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--learning-rate", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="JSON of the results (default: printed only)")
    a = ap.parse_args(argv)
    if not a.run and not a.random:
        raise SystemExit("nothing to probe: give --run DIR and/or --random MODEL")

    import cloak_jax  # noqa: F401  (its XLA flags before jax starts)
    import jax
    from flax import nnx
    from pretrain_vision import read_scenes

    from cloak_jax.model import get_config
    from cloak_jax.runs import load_checkpoint, read_run
    from cloak_jax.sim.labels import scene_labels, task_mean_rmse, vocab
    from cloak_jax.sim.tasks import TASKS
    from cloak_jax.train.vision import pretrain

    tr, tr_img = read_scenes(a.train_scenes, "wrist")
    te, te_img = read_scenes([a.held_out_scenes], "wrist")
    if a.train_limit:
        tr, tr_img = tr[: a.train_limit], tr_img[: a.train_limit]
    colors, kinds = vocab(tr + te)
    lab_tr = scene_labels(tr, "wrist", colors, kinds, list(TASKS))
    lab_te = scene_labels(te, "wrist", colors, kinds, list(TASKS))
    floor = task_mean_rmse(lab_tr, lab_te)

    encoders = []
    for run in a.run:
        spec = read_run(run)
        graphdef, params, _, step = load_checkpoint(run)
        encoders.append((f"{run} (step {step})", spec.model_config(), nnx.merge(graphdef, params).img))
    for m in a.random:
        mc = get_config(m)
        encoders.append((f"random-init {m}", mc, mc.create(jax.random.key(a.seed)).img))

    results = []
    for name, mc, vit in encoders:
        t0 = time.perf_counter()
        _, _, hist = pretrain(mc, tr_img, lab_tr, te_img, lab_te, steps=a.steps, batch_size=a.batch_size,
                              learning_rate=a.learning_rate, seed=a.seed, vit=vit, freeze_vit=True, progress=True)
        results.append({"encoder": name, "train_scenes": len(tr), "held_out_scenes": len(te), "steps": a.steps,
                        "held_out_task_mean_rmse_m": floor, "held_out_rmse_m": hist[-1]["held_out_rmse_m"],
                        "held_out_hit_rate": hist[-1]["held_out_hit_rate"], "history": hist,
                        "wall_s": round(time.perf_counter() - t0, 1)})
        print(json.dumps({k: v for k, v in results[-1].items() if k != "history"}), flush=True)
    if a.out:
        Path(a.out).write_text(json.dumps(results, indent=1) + "\n")
    return results


if __name__ == "__main__":
    main()
