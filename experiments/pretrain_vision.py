"""Pre-train a model config's vision encoder on rendered simulator scenes, for `train.py --init-vision`.

    # scenes: first frames + layouts (docs/sim/render_scenes.py; training seeds apart from the held-out's)
    python docs/sim/render_scenes.py --per-task 1250 --seed 7 --workers 16 --out out/scenes/train.npz
    python docs/sim/render_scenes.py --per-task 128 --seed 8 --workers 16 --out out/scenes/held.npz
    python experiments/pretrain_vision.py --model sim --train-scenes out/scenes/train.npz \\
        --held-out-scenes out/scenes/held.npz --steps 3000 --out out/vision/sim_wrist.npz
    python experiments/train.py --config sim_cloak --init-vision out/vision/sim_wrist.npz

With --backbone the backbone is pre-trained too, to ground the trials' own prompts
(`cloak_jax.train.grounding`: the prompt's pooled backbone output regresses the named object's and
the container's position and classifies its wrist patch), and --out holds both.

The ViT's objective (`cloak_jax.train.vision`): every object's name-code query attends to the patch its
centre projects to, and the prompt's object's (x, y) is regressed from its pooled token, with the
simulator's privileged layout as labels (`cloak_jax.sim.labels`). The wrist camera by default: the
one Cloak masks, and whose ViT the policy shares with the exterior camera. Writes the ViT's params
(+ the run's settings and held-out history as metadata) to --out, and a JSON summary beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cloak_jax  # noqa: E402,F401  (its XLA flags before jax starts)
import numpy as np  # noqa: E402


def read_scenes(paths: list[str], cameras: tuple[str, ...]) -> tuple[list[dict], dict[str, np.ndarray]]:
    trials, images = [], {c: [] for c in cameras}
    for p in paths:
        if not Path(p).is_file():
            raise SystemExit(f"{p}: no such scenes file (docs/sim/render_scenes.py writes them)")
        with np.load(p) as z:
            trials += json.loads(str(z["trials"]))
            for c in cameras:
                images[c].append(z[c])
    return trials, {c: np.concatenate(v) for c, v in images.items()}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="sim", help="the cloak_jax.model config whose ViT is trained (the run's --model)")
    ap.add_argument("--train-scenes", nargs="+", required=True, help="render_scenes.py outputs (joined in order)")
    ap.add_argument("--held-out-scenes", required=True, help="render_scenes.py output of unseen scenes (scored)")
    ap.add_argument("--train-limit", type=int, default=0, help="only the first N training scenes (0: all)")
    ap.add_argument("--vit-posemb", default=None, choices=["learn", "sincos2d"], help="as the run's --vit-posemb")
    ap.add_argument("--camera", default="wrist", choices=["wrist", "exterior"], help="the ViT's camera (without --backbone)")
    ap.add_argument("--backbone", action="store_true", help="also pre-train the backbone to ground the prompt's text "
                    "(cloak_jax.train.grounding: both cameras, the trials' own prompts); --out then holds ViT + backbone")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--learning-rate", type=float, default=1e-3)
    ap.add_argument("--attend-weight", type=float, default=1.0, help="weight of the attention cross-entropy "
                    "(0: the position regression alone, the plain probe)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True, help="the .npz of ViT params to write")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    if a.steps < 1 or a.batch_size < 1 or a.train_limit < 0:
        raise SystemExit("--steps and --batch-size must be >= 1, --train-limit >= 0")
    if a.backbone and (a.attend_weight != 1.0 or a.camera != "wrist"):
        raise SystemExit("--backbone trains on both cameras with the attention term at weight 1: drop --camera / "
                         "--attend-weight")

    import dataclasses

    from cloak_jax.model import get_config as get_model_config
    from cloak_jax.sim.labels import scene_labels, task_mean_rmse, vocab
    from cloak_jax.sim.tasks import TASKS
    from cloak_jax.train.vision import pretrain, save_vit

    try:
        mc = get_model_config(a.model)
    except (KeyError, ValueError) as e:
        raise SystemExit(f"--model {a.model}: {e}") from None
    if a.vit_posemb:  # as the run's --vit-posemb (the weights must fit its ViT)
        mc = dataclasses.replace(mc, vit=dataclasses.replace(mc.vit, posemb=a.vit_posemb))
    cams = ("wrist", "exterior") if a.backbone else (a.camera,)
    tr, tr_img = read_scenes(a.train_scenes, cams)
    te, te_img = read_scenes([a.held_out_scenes], cams)
    if a.train_limit:
        tr, tr_img = tr[: a.train_limit], {c: v[: a.train_limit] for c, v in tr_img.items()}
    if {t["id"] + str(t["seed"]) for t in tr} & {t["id"] + str(t["seed"]) for t in te}:
        raise SystemExit("the held-out scenes overlap the training scenes: render them from another --seed")
    colors, kinds = vocab(tr + te)
    lab_tr = {c: scene_labels(tr, c, colors, kinds, list(TASKS)) for c in cams}
    lab_te = {c: scene_labels(te, c, colors, kinds, list(TASKS)) for c in cams}
    floor = task_mean_rmse(lab_tr[cams[0]], lab_te[cams[0]])
    t0 = time.perf_counter()
    if a.backbone:
        from cloak_jax.train.grounding import pretrain_vlm
        from cloak_jax.train.vision import save_vlm

        model, hist = pretrain_vlm(mc, tr_img, [t["prompt"] for t in tr], lab_tr, te_img, [t["prompt"] for t in te],
                                   lab_te, steps=a.steps, batch_size=a.batch_size, learning_rate=a.learning_rate,
                                   seed=a.seed, progress=not a.no_progress)
    else:
        vit, _, hist = pretrain(mc, tr_img[a.camera], lab_tr[a.camera], te_img[a.camera], lab_te[a.camera], steps=a.steps,
                                batch_size=a.batch_size, learning_rate=a.learning_rate, attend_weight=a.attend_weight,
                                seed=a.seed, progress=not a.no_progress)
    summary = {"model": a.model, "vit_posemb": mc.vit.posemb, "camera": "+".join(cams), "backbone": a.backbone,
               "train_scenes": len(tr), "held_out_scenes": len(te),
               "steps": a.steps, "batch_size": a.batch_size, "learning_rate": a.learning_rate,
               "attend_weight": a.attend_weight, "seed": a.seed, "held_out_task_mean_rmse_m": floor,
               "held_out_rmse_m": hist[-1]["held_out_rmse_m"], "held_out_hit_rate": hist[-1]["held_out_hit_rate"],
               "wall_s": round(time.perf_counter() - t0, 1), "vocab": {"colors": colors, "kinds": kinds},
               "history": hist}
    out = save_vlm(model, a.out, summary) if a.backbone else save_vit(vit, a.out, summary)
    Path(str(out) + ".json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps({k: v for k, v in summary.items() if k not in ("history", "vocab")}, indent=1))
    print(f"-> {out} (train.py --init-vision {out})")
    return summary


if __name__ == "__main__":
    main()
