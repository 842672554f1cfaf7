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


def target_xy(trial: dict) -> np.ndarray:
    return np.asarray(trial["towel"]["pos"][:2] if trial["task"] == "fold" else trial["objects"][0]["pos"][:2])


def name_code(trial: dict, colors: list[str], kinds: list[str], tasks: list[str]) -> np.ndarray:
    """One-hot task, colour and kind of the prompt's object (the towel: its task only)."""
    v = np.zeros(len(tasks) + len(colors) + len(kinds), np.float32)
    v[tasks.index(trial["task"])] = 1
    if trial["task"] != "fold":
        o = trial["objects"][0]
        v[len(tasks) + colors.index(o["color"])] = 1
        v[len(tasks) + len(colors) + kinds.index(o["kind"])] = 1
    return v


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
    from cloak_jax.sim.tasks import TASKS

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
    colors = sorted({o["color"] for t in tr_trials + te_trials for o in t["objects"][:1]})
    kinds = sorted({o["kind"] for t in tr_trials + te_trials for o in t["objects"][:1]})
    rep = lambda v, f: np.repeat(np.asarray(v), f, axis=0)  # noqa: E731  frames 0..F-1 of each episode
    ytr, yte = rep([target_xy(t) for t in tr_trials], ftr), rep([target_xy(t) for t in te_trials], fte)
    ctr = rep([name_code(t, colors, kinds, list(TASKS)) for t in tr_trials], ftr)
    cte = rep([name_code(t, colors, kinds, list(TASKS)) for t in te_trials], fte)
    ktr = rep([TASKS.index(t["task"]) for t in tr_trials], ftr)
    kte = rep([TASKS.index(t["task"]) for t in te_trials], fte)
    mu, sd = ytr.mean(0), ytr.std(0)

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
            self.query = nnx.Linear(ctr.shape[1], a.width, rngs=rngs)
            self.value = nnx.Linear(ctr.shape[1], a.width, rngs=rngs)
            self.head = nnx.Sequential(nnx.Linear(2 * a.width, a.width, rngs=rngs), nnx.gelu,
                                       nnx.Linear(a.width, 2, rngs=rngs))

        def __call__(self, img, code):
            if a.encoder == "vit":
                tok = self.vit(img, None)  # [b, p, w]
            else:
                x = img
                for c in self.convs:
                    x = nnx.gelu(c(x))
                tok = x.reshape(x.shape[0], -1, x.shape[-1]) + self.pos[...]
            q = self.query(code)  # which object to look for
            att = jax.nn.softmax(jnp.einsum("bpw,bw->bp", tok, q) / np.sqrt(a.width), -1)
            if a.readout == "softargmax":  # the expected (row, col) in [-1, 1], padded to the pooled width
                g = self.grid
                rc = np.stack(np.meshgrid(np.arange(g), np.arange(g), indexing="ij"), -1).reshape(-1, 2) / (g - 1) * 2 - 1
                pooled = jnp.einsum("bp,pk->bk", att, jnp.asarray(rc, jnp.float32))
                pooled = jnp.pad(pooled, ((0, 0), (0, a.width - 2)))
            else:
                pooled = jnp.einsum("bp,bpw->bw", att, tok)
            return self.head(jnp.concatenate([pooled, self.value(code)], -1))

    model = Probe(nnx.Rngs(0))
    opt = nnx.Optimizer(model, optax.adamw(optax.cosine_decay_schedule(a.learning_rate, a.steps)), wrt=nnx.Param)
    to_in = lambda im: jnp.asarray(im, jnp.float32) / 127.5 - 1.0  # noqa: E731

    @nnx.jit
    def step(model, opt, img, code, y):
        def loss_fn(m):
            return jnp.mean((m(img, code) - y) ** 2)
        loss, g = nnx.value_and_grad(loss_fn)(model)
        opt.update(model, g)
        return loss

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
        loss = step(model, opt, to_in(tr_img[i]), jnp.asarray(ctr[i]), jnp.asarray((ytr[i] - mu) / sd))
        if s % max(a.steps // 5, 1) == 0 or s == a.steps:
            hist.append({"step": s, "loss": float(loss), "held_out_rmse_m": rmse(evaluate(te_img, cte), yte)})
            tqdm.write(json.dumps(hist[-1]))
    sub = rs.choice(len(tr_img), min(256, len(tr_img)), replace=False)
    res = {"args": {k: v for k, v in vars(a).items() if k != "out"}, "train_samples": len(tr_img),
           "held_out_samples": len(te_img), "held_out_task_mean_rmse_m": rmse(base, yte),
           "held_out_rmse_m": hist[-1]["held_out_rmse_m"], "train_rmse_m": rmse(evaluate(tr_img[sub], ctr[sub]), ytr[sub]),
           "wall_s": round(time.perf_counter() - t0, 1), "history": hist}
    print(json.dumps({k: v for k, v in res.items() if k != "history"}, indent=1))
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
