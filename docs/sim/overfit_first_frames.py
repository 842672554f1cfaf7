"""Can the model learn a target that only its images give? Overfit the first frames of N episodes.

At an episode's first frames the arm is at one start pose in every episode, so the state says
nothing there. The expert's first chunk depends on where the objects are, that is on the images.
This trains a model on those frames of N episodes with one fixed prompt and no state tokens, then
measures the fit on the same samples (`val_action_mse`, normalized units) against the floor a
blind model reaches: the measured chunks' error against the training chunks' mean (`blind floor`;
a blind flow-matching sampler, drawing from the training chunks' marginal, scores that plus their
spread: twice the floor when measured on the training samples themselves). The control
(`--blank`) sets every image to one constant frame: it must stay at or above the floor.
The default variant is `nomask`: with masks, the masked patches differ per episode (each has its
own T_ee_cam) and tell the samples apart even with blank images. A run with its
images far below the floor learned to read them; one at the floor did not.

    python docs/sim/overfit_first_frames.py --data out/data/sim_cpu19 --out out/overfit/images
    python docs/sim/overfit_first_frames.py --data out/data/sim_cpu19 --out out/overfit/blank --blank

Generalization (`--held-out K --own-prompts --episodes 0`): train on the first frames of every
training episode with their own instructions, measure on K unseen validation episodes. Below the
floor with images and at it when blank: the model reads the scene in a way that transfers.

The training itself is `cloak_jax.train.train` (the `<model>_<variant>` config's model, masks and step)
on an in-memory batch source; nothing here is on the training path.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def samples(data: str, episodes: int, frames: int, blank: bool, max_token_len: int,
            delta: bool = True, split: str = "train", own_prompts: bool = False,
            prompt_match: str | None = None) -> dict[str, np.ndarray]:
    """The contract batch rows of frames 0 .. frames-1 of the first `episodes` episodes of `split`
    (0: all of them; only those whose instruction contains `prompt_match`, case-insensitive, if
    given), with one fixed prompt or (`own_prompts`) each episode's own instruction."""
    from cloak_jax.data import DataConfig, open_episodes
    from cloak_jax.data import normalization as nrm
    from cloak_jax.data.pipeline import LetterboxImages, ToModelInputs, make_tokenizer, norm_stats_path, write_norm_stats

    dc = DataConfig(root=data, max_token_len=max_token_len, val_fraction=0.25, delta_actions=delta)
    eps = open_episodes(dc)
    if not norm_stats_path(dc).is_file():  # a fresh dataset (an existing file is used as it is)
        write_norm_stats(dc, eps)
    stats = nrm.load_norm_stats(norm_stats_path(dc))
    to_inputs = ToModelInputs(stats, make_tokenizer(dc), delta)
    rows = []
    chosen = eps.episodes(split)
    if prompt_match:
        chosen = [e for e in chosen if prompt_match.lower() in eps.episode(int(e))["prompts"][0].lower()]
        if not chosen:
            raise SystemExit(f"--prompt-match {prompt_match!r}: no {split} episode's instruction contains it")
    for e in chosen[:episodes] if episodes else chosen:
        for t in range(frames):
            s = eps.sample(int(e), t)
            s = {**s, "drop_state": True, **({} if own_prompts else {"prompt": "do the task"})}  # no state
            if blank:
                s["wrist"] = np.full_like(s["wrist"], 128)
                s["exterior"] = np.full_like(s["exterior"], 128)
            rows.append(to_inputs.map(s))
    batch = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
    return LetterboxImages(224).map(batch)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="a make_dataset.py --sim dataset")
    ap.add_argument("--out", required=True, help="the run's checkpoint dir")
    ap.add_argument("--episodes", type=int, default=32, help="the first N training episodes (0: all)")
    ap.add_argument("--own-prompts", action="store_true", help="each episode's own instruction instead of one "
                    "fixed prompt (the model must then ground the named object in the images)")
    ap.add_argument("--augment", action="store_true", help="openpi's image augmentation, as training uses it "
                    "(default off: the test asks what the images alone carry)")
    ap.add_argument("--prompt-match", default=None, help="only episodes whose instruction contains this text, "
                    "e.g. 'fold' (the towel task: one salient object, nothing to ground by name)")
    ap.add_argument("--held-out", type=int, default=0, help="measure the fit on the first frames of this many "
                    "validation episodes (the data's 25 %% split) instead of on the training samples: does the "
                    "image reading generalize to unseen scenes?")
    ap.add_argument("--frames", type=int, default=4, help="frames 0 .. F-1 of each episode")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--model", default="debug", help="the model config: debug (CPU) or sim (the GPU machine)")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--learning-rate", type=float, default=1e-3)
    ap.add_argument("--action-horizon", type=int, default=16, help="the model's chunk length (the debug model's own "
                    "is 4, over which the first frames' chunks barely differ: 4 % of the 16-step spread)")
    ap.add_argument("--posemb", default=None, choices=["learn", "sincos2d"], help="the ViT's position embeddings "
                    "(TrainConfig.vit_posemb; default: the model's, learned)")
    ap.add_argument("--blank", action="store_true", help="control: every image one constant frame")
    ap.add_argument("--variant", default="nomask", help="the debug config's variant (default nomask: the cloak "
                    "variant's wrist mask differs per episode with its T_ee_cam, so a model can tell the samples "
                    "apart by the masked patches alone, even with blank images)")
    ap.add_argument("--absolute", action="store_true", help="absolute targets (default: delta actions, whose "
                    "spread at the start pose is the motion itself; absolute ones differ there by little)")
    ap.add_argument("--init-vision", default=None, help="start from experiments/pretrain_vision.py weights "
                    "(TrainConfig.init_vision: the ViT, and the backbone of a --backbone file)")
    a = ap.parse_args(argv)

    from cloak_jax.train import get_config, train
    from cloak_jax.train.loop import Data
    from cloak_jax.train.source import ArrayIterator
    from cloak_jax.data import normalization as nrm

    B = a.batch_size
    config = get_config(f"{a.model}_{a.variant}").replace(
        dataset_dir=None, make_fixture=False, checkpoint_dir=a.out, overwrite=True, batch_size=B,
        num_train_steps=a.steps, learning_rate=a.learning_rate, warmup_steps=min(50, a.steps - 1), decay_steps=a.steps, ema_decay=None,
        val_interval=max(a.steps // 4, 1), save_interval=a.steps,
        image_augment=a.augment, log_interval=50, progress=True, action_horizon=a.action_horizon,
        vit_posemb=a.posemb, init_vision=a.init_vision)
    make = lambda split, n_eps: samples(a.data, n_eps, a.frames, a.blank, config.model_config().max_token_len,  # noqa: E731
                                        not a.absolute, split, a.own_prompts, a.prompt_match)
    rows = make("train", a.episodes)
    held = make("val", a.held_out) if a.held_out else rows
    n, m = len(rows["actions"]), (len(held["actions"]) // B) * B
    if m == 0:
        raise SystemExit(f"--held-out {a.held_out}: {len(held['actions'])} samples, fewer than one batch of {B}")
    config = config.replace(num_val_batches=m // B)
    val = ArrayIterator(held, B, shuffle=False)
    data = Data(ArrayIterator(rows, B, seed=0), [next(val) for _ in range(m // B)],
                extra={"norm_stats": json.loads(nrm.default_path(Path(a.data), not a.absolute).read_text())})
    fit = lambda r: r["actions"][:, : a.action_horizon]  # noqa: E731  what the model fits (fit_actions)
    # the blind floor: predicting the training samples' mean chunk for every measured sample
    floor = float(np.mean(np.square(fit(held)[:m] - fit(rows).mean(0))))
    # a blind flow-matching model samples from the chunks' marginal: E|x - y|^2 = spread + floor
    spread = float(np.mean(np.square(fit(rows) - fit(rows).mean(0))))
    hist = train(config, data)
    vals = [(r["step"], r["val_action_mse"]) for r in hist if "val_action_mse" in r]
    where = f"{m} held-out samples ({a.held_out} validation episodes)" if a.held_out else "the same samples"
    print(f"{'blank images' if a.blank else 'own images'}, {'own prompts' if a.own_prompts else 'one prompt'}: "
          f"{n} training samples ({len(rows['actions']) // a.frames} episodes x {a.frames} frames); blind floor "
          f"{floor:.4f} (the mean chunk; a blind sampler {floor + spread:.4f}); val_action_mse on {where} by step "
          + ", ".join(f"{s}: {v:.4f}" for s, v in vals))
    return 0


if __name__ == "__main__":
    sys.exit(main())
