"""Can a from-scratch ViT find the named object in a new scene? Regress its table position directly.

The policy's failure to generalize (`overfit_first_frames.py`: images no better than blank on
unseen scenes, while `privileged_first_chunk.py` shows the layout would cut the error 3x) is either
perception (finding the object) or the policy's training signal (flow matching on chunks is a weak
teacher of perception). This probe takes the training signal away: a ViT of the policy's kind
(`cloak_jax.model.vit.ViT`, patch 14 at 224 x 224, the exterior camera's letterboxed first frames)
is trained by plain regression to output the target's (x, y) on the table, told *which* object by
a perfect parse of the prompt (one-hot task, colour and kind: no language to learn). Scored on
unseen validation scenes against the per-task mean position. If it localizes on unseen scenes, a
perception objective would help the policy; if not, from-scratch perception at this data scale is
the limit.

    python docs/sim/localize_probe.py --data out/data/gen1200 --steps 1500
    python docs/sim/localize_probe.py --data out/data/gen1200 --steps 1500 --posemb sincos2d
    python docs/sim/localize_probe.py --data out/data/gen1200 --steps 1500 --blank   # control
    # more scenes than demonstrations (render_scenes.py: one frame each, no expert)
    python docs/sim/localize_probe.py --train-scenes out/scenes/s7.npz --held-out-scenes out/scenes/s8.npz
    # every object's attention told which patch it sits on (dense simulator labels; rendered scenes only)
    python docs/sim/localize_probe.py --train-scenes out/scenes/s7.npz --held-out-scenes out/scenes/s8.npz --aux attend
    # the inductive-bias control: a small CNN to a 14 x 14 grid instead of the ViT, same readout
    python docs/sim/localize_probe.py --data out/data/gen1200 --camera wrist --encoder cnn
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None, help="a make_dataset.py --sim dataset: its training episodes' first "
                    "frames train the probe, its first --held-out validation episodes score it")
    ap.add_argument("--train-scenes", nargs="+", default=None, help="render_scenes.py outputs to train on instead "
                    "of --data's episodes (one frame per scene; several files are joined in order)")
    ap.add_argument("--held-out-scenes", default=None, help="render_scenes.py output to score on instead")
    ap.add_argument("--train-limit", type=int, default=0, help="only the first N training scenes (0: all; tasks "
                    "are interleaved, so any prefix is balanced)")
    ap.add_argument("--held-out", type=int, default=64)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--learning-rate", type=float, default=1e-3)
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--depth", type=int, default=2)
    ap.add_argument("--posemb", default="learn", choices=["learn", "sincos2d"])
    ap.add_argument("--camera", default="exterior", choices=["exterior", "wrist"])
    ap.add_argument("--readout", default="pool", choices=["pool", "softargmax"],
                    help="pool: the attention-pooled token (where the object is must be in its value, from the "
                    "position embeddings); softargmax: the attention's expected patch row and column (a spatial "
                    "soft-argmax, as visuomotor policies' spatial softmax)")
    ap.add_argument("--encoder", default="vit", choices=["vit", "cnn"],
                    help="vit: the policy's kind (patch 14, attention); cnn: the inductive-bias control, four "
                    "3x3 stride-2 convolutions to a 14 x 14 grid of --width features (the ViT's: 16 x 16) (no attention)")
    ap.add_argument("--aux", default="none", choices=["none", "attend"],
                    help="attend: also supervise the name query's attention with where each of the scene's objects "
                    "is (cross-entropy over patches against the patch its centre projects to, every object with its "
                    "own name code): dense, privileged labels from the simulator. Rendered scenes only (--train-scenes)")
    ap.add_argument("--aux-weight", type=float, default=1.0)
    ap.add_argument("--blank", action="store_true", help="control: every image one constant frame")
    ap.add_argument("--out", default=None, help="write the result as JSON here")
    a = ap.parse_args(argv)

    import cloak_jax  # noqa: F401  (its XLA flags before jax starts)
    import jax
    import jax.numpy as jnp
    import optax
    from flax import nnx
    from tqdm import tqdm

    from cloak_jax.model import ViTConfig
    from cloak_jax.model.vit import ViT
    from cloak_jax.sim.labels import name_code, scene_labels, target_xy, vocab
    from cloak_jax.sim.tasks import TASKS
    from cloak_jax.train.vision import LocateHead, attend_ce, locate_loss, near_rate, to_input

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from overfit_first_frames import samples

    def scenes(paths):  # (trials, images, frames per trial) of one or more render_scenes.py files
        zs = [np.load(p) for p in ([paths] if isinstance(paths, str) else paths)]
        return sum((json.loads(str(z["trials"])) for z in zs), []), np.concatenate([z[a.camera] for z in zs]), 1

    def rows(split, n):
        from cloak_jax.data import DataConfig, open_episodes
        from cloak_jax.data.sim_demos import episode_trials

        if a.data is None:
            raise SystemExit("pass --data (a dataset), or both --train-scenes and --held-out-scenes")
        eps = open_episodes(DataConfig(root=a.data, val_fraction=0.25, delta_actions=True))
        chosen = [int(e) for e in eps.episodes(split)]
        tr = episode_trials(a.data, chosen[:n] if n else chosen)
        return tr, samples(a.data, n, a.frames, False, 128, True, split, True)[a.camera], a.frames

    tr_trials, tr_img, ftr = scenes(a.train_scenes) if a.train_scenes else rows("train", 0)
    te_trials, te_img, fte = scenes(a.held_out_scenes) if a.held_out_scenes else rows("val", a.held_out)
    if a.train_limit:
        tr_trials, tr_img = tr_trials[: a.train_limit], tr_img[: a.train_limit * ftr]
    if a.blank:  # one place for both sources (dataset frames and rendered scenes)
        tr_img, te_img = np.full_like(tr_img, 128), np.full_like(te_img, 128)
    colors, kinds = vocab(tr_trials + te_trials)
    rep = lambda v, f: np.repeat(np.asarray(v), f, axis=0)  # noqa: E731  frames 0..F-1 of each episode
    ytr, yte = rep([target_xy(t) for t in tr_trials], ftr), rep([target_xy(t) for t in te_trials], fte)
    ctr = rep([name_code(t, colors, kinds, list(TASKS)) for t in tr_trials], ftr)
    cte = rep([name_code(t, colors, kinds, list(TASKS)) for t in te_trials], fte)
    ktr = rep([TASKS.index(t["task"]) for t in tr_trials], ftr)
    kte = rep([TASKS.index(t["task"]) for t in te_trials], fte)
    mu, sd = ytr.mean(0), ytr.std(0)

    # where each object is, as a patch of the 224 frame (the attention's supervision and the hit-rate metric)
    if a.aux != "none" and not a.train_scenes:
        raise SystemExit("--aux needs rendered scenes (--train-scenes / --held-out-scenes): a dataset's frames have "
                         "perturbed wrist cameras and a moving arm, so their projections are not known here")
    grid_p = 224 // 14
    if a.train_scenes:
        otr = scene_labels(tr_trials, a.camera, colors, kinds, list(TASKS))
        ote = scene_labels(te_trials, a.camera, colors, kinds, list(TASKS))
        otr_code, otr_patch, ote_patch = otr["object_codes"], otr["object_patch"], ote["object_patch"]
        print(f"objects in frame: train {np.mean(otr_patch[:, 0] >= 0):.3f} of targets, "
              f"{np.mean(otr_patch >= 0):.3f} of slots")

    # the floor: each task's mean target position (what a model that ignores the image can do)
    base = np.stack([ytr[ktr == k].mean(0) for k in kte])
    rmse = lambda p, y: float(np.sqrt(np.mean(np.sum((p - y) ** 2, -1))))  # noqa: E731  metres

    class Probe(nnx.Module):
        def __init__(self, rngs):
            cfg = ViTConfig(width=a.width, depth=a.depth, mlp_dim=2 * a.width, num_heads=2, posemb=a.posemb)
            self.grid = cfg.grid if a.encoder == "vit" else 14
            if a.encoder == "vit":
                self.vit = ViT(cfg, a.width, dtype=jnp.float32, remat=False, rngs=rngs)
            else:  # 224 -> 112 -> 56 -> 28 -> 14, each conv with GELU; +learned position embedding per cell
                ch = [3, a.width // 2, a.width // 2, a.width, a.width]
                self.convs = nnx.List([nnx.Conv(ch[i], ch[i + 1], (3, 3), strides=2, rngs=rngs) for i in range(4)])
                self.pos = nnx.Param(0.02 * jax.random.normal(rngs.params(), (14 * 14, a.width)))
            self.locate = LocateHead(a.width, ctr.shape[1], rngs=rngs)

        def tokens(self, img):
            if a.encoder == "vit":
                return self.vit(img, None)  # [b, p, w]
            x = img
            for c in self.convs:
                x = nnx.gelu(c(x))
            return x.reshape(x.shape[0], -1, x.shape[-1]) + self.pos[...]

        def logits(self, tok, code):  # [b, ..., p]: where the query of each name code looks
            return self.locate.logits(tok, code)

        def __call__(self, img, code, tok=None):
            tok = self.tokens(img) if tok is None else tok
            if a.readout == "pool":
                return self.locate(tok, code)
            # softargmax: the attention's expected (row, col) in [-1, 1], padded to the pooled width
            att = jax.nn.softmax(self.logits(tok, code), -1)
            g = self.grid
            rc = np.stack(np.meshgrid(np.arange(g), np.arange(g), indexing="ij"), -1).reshape(-1, 2) / (g - 1) * 2 - 1
            pooled = jnp.pad(jnp.einsum("bp,pk->bk", att, jnp.asarray(rc, jnp.float32)), ((0, 0), (0, a.width - 2)))
            return self.locate.out(jnp.concatenate([pooled, self.locate.value(code)], -1))

    model = Probe(nnx.Rngs(0))
    opt = nnx.Optimizer(model, optax.adamw(optax.cosine_decay_schedule(a.learning_rate, a.steps)), wrt=nnx.Param)
    to_in = to_input

    @nnx.jit
    def step(model, opt, img, code, y, ocode, opatch):
        def loss_fn(m):
            tok = m.tokens(img)
            if a.readout == "pool":  # the library's objective (cloak_jax.train.vision.locate_loss)
                return locate_loss(m.locate, tok, code, y, ocode, opatch, a.aux_weight if a.aux == "attend" else 0.0)
            loss = jnp.mean((m(img, code, tok) - y) ** 2)
            return loss + a.aux_weight * attend_ce(m.locate, tok, ocode, opatch) if a.aux == "attend" else loss
        loss, g = nnx.value_and_grad(loss_fn)(model)
        opt.update(model, g)
        return loss

    @nnx.jit
    def look(model, img, code):  # the target query's most attended patch
        return jnp.argmax(model.logits(model.tokens(img), code), -1)

    def hit_rate(img, code, patch):  # the target query's most attended patch
        got = np.concatenate([np.asarray(look(model, to_in(img[i:i + 64]), jnp.asarray(code[i:i + 64])))
                              for i in range(0, len(img), 64)])
        return near_rate(got, patch, grid_p)

    @nnx.jit
    def predict(model, img, code):
        return model(img, code)

    def evaluate(img, code):
        out = [np.asarray(predict(model, to_in(img[i:i + 64]), jnp.asarray(code[i:i + 64])))
               for i in range(0, len(img), 64)]
        return np.concatenate(out) * sd + mu

    rs = np.random.default_rng(0)
    t0, hist = time.perf_counter(), []
    for s in tqdm(range(1, a.steps + 1), desc="probe"):
        i = rs.integers(0, len(tr_img), a.batch_size)
        aux = ((jnp.asarray(otr_code[i // ftr]), jnp.asarray(otr_patch[i // ftr])) if a.train_scenes else
               (jnp.zeros((len(i), 1, ctr.shape[1])), -jnp.ones((len(i), 1), jnp.int32)))
        loss = step(model, opt, to_in(tr_img[i]), jnp.asarray(ctr[i]), jnp.asarray((ytr[i] - mu) / sd), *aux)
        if s % max(a.steps // 5, 1) == 0 or s == a.steps:
            hist.append({"step": s, "loss": float(loss), "held_out_rmse_m": rmse(evaluate(te_img, cte), yte)})
            if a.train_scenes:
                hist[-1]["held_out_hit_rate"] = hit_rate(te_img, cte, ote_patch[:, 0])
            tqdm.write(json.dumps(hist[-1]))
    sub = rs.choice(len(tr_img), min(256, len(tr_img)), replace=False)
    res = {"args": {k: v for k, v in vars(a).items() if k != "out"}, "train_samples": len(tr_img),
           "held_out_samples": len(te_img), "held_out_task_mean_rmse_m": rmse(base, yte),
           "held_out_rmse_m": hist[-1]["held_out_rmse_m"], "train_rmse_m": rmse(evaluate(tr_img[sub], ctr[sub]), ytr[sub]),
           "wall_s": round(time.perf_counter() - t0, 1), "history": hist}
    if a.train_scenes:  # the target query's attention: on the target's patch (or a neighbour) in how many scenes
        def best_patch(k):  # the floor: per task, the patch whose neighbourhood holds most training targets
            tp = otr_patch[ktr[::ftr] == k, 0]
            tp = tp[tp >= 0]
            return max(range(grid_p * grid_p), key=lambda q: near_rate(np.full(len(tp), q), tp)) if len(tp) else 0
        guess = {k: best_patch(k) for k in set(kte[::fte].tolist())}
        res["held_out_hit_floor"] = near_rate(np.array([guess[k] for k in kte[::fte]]), ote_patch[:, 0])
        res["held_out_hit_rate"] = hist[-1]["held_out_hit_rate"]
        res["train_hit_rate"] = hit_rate(tr_img[sub], ctr[sub], otr_patch[sub, 0])
    print(json.dumps({k: v for k, v in res.items() if k != "history"}, indent=1))
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
