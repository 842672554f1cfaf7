"""How much of the first chunk does the scene determine? Fit it from the true layout, no images.

The generalization test (`overfit_first_frames.py --held-out K --own-prompts`) asks whether a model
reads a new scene from its images. Its yardstick is the blind floor (the mean chunk). This script
measures the other end: the error of a predictor that *knows* the layout the images show (the
trial each episode was generated from: the task, the target's position, the container's, the
towel's, the move's reference), regressing the same normalized first chunks (frames 0 .. F-1, H
steps, delta targets) on the same training episodes, scored on the same held-out episodes. If it
lands far below the floor, the test can tell a model that reads the images from one that does
not, and the gap is what reading is worth; if it lands near the floor, the first chunk depends on
things the layout does not give (the expert's noise, the camera) and the test is insensitive.

Predictors (fit on the training episodes, per task): k-nearest-neighbour over the layout features
(k = 1, 4, 16), and ridge regression on their quadratic features. Each episode's trial comes from
`cloak_jax.data.sim_demos.episode_trials` (which checks its prompt against the trial's).

    python docs/sim/privileged_first_chunk.py --data out/data/gen1200 --held-out 64
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def layout(trial: dict) -> np.ndarray:
    """The scene's numbers a perfect reader of the images would have: positions (x, y) in metres."""
    t = trial["task"]
    if t == "fold":
        tw = trial["towel"]
        return np.r_[tw["pos"], np.cos(tw["yaw"]), np.sin(tw["yaw"]), float(trial["fold"] == "fold")]
    obj = np.asarray(trial["objects"][0]["pos"][:2])
    cont = np.asarray(trial["container"]["pos"][:2])
    if t == "remove":
        ref = np.asarray(trial["place_at"])
    elif t == "move":
        ref = cont if trial["place_ref"] == "container" else np.asarray(trial["objects"][1]["pos"][:2])
    else:
        ref = cont
    return np.r_[obj, ref, trial["objects"][0]["half_height"]]


def knn(xtr, ytr, xte, k):
    d = ((xte[:, None] - xtr[None]) ** 2).sum(-1)
    idx = np.argsort(d, 1)[:, :k]
    return ytr[idx].mean(1)


def ridge(xtr, ytr, xte, lam=1e-3):
    def quad(x):
        i, j = np.triu_indices(x.shape[1])
        return np.c_[np.ones(len(x)), x, x[:, i] * x[:, j]]
    a, b = quad(xtr), quad(xte)
    w = np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ ytr)
    return b @ w


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="a make_dataset.py --sim dataset")
    ap.add_argument("--held-out", type=int, default=64, help="the first K validation episodes (the test's)")
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--action-horizon", type=int, default=16)
    ap.add_argument("--out", default=None, help="write the table as JSON here")
    a = ap.parse_args(argv)

    from cloak_jax.data import DataConfig, open_episodes
    from cloak_jax.data.sim_demos import episode_trials
    from cloak_jax.sim.tasks import TASKS

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from overfit_first_frames import samples  # the test's own rows: the same targets, split and order

    eps = open_episodes(DataConfig(root=a.data, val_fraction=0.25, delta_actions=True))

    def rows(split, n):
        chosen = [int(e) for e in eps.episodes(split)]
        chosen = chosen[:n] if n else chosen
        X, T = [], []
        for trial in episode_trials(a.data, chosen):
            for t in range(a.frames):
                X.append(np.r_[layout(trial), t])
                T.append(TASKS.index(trial["task"]))
        batch = samples(a.data, n, a.frames, True, 128, True, split, True)
        Y = batch["actions"][:, : a.action_horizon].reshape(len(X), -1)
        return np.asarray(X), np.asarray(Y), np.asarray(T)

    xtr, ytr, ttr = rows("train", 0)
    xte, yte, tte = rows("val", a.held_out)
    floor = float(np.mean((yte - ytr.mean(0)) ** 2))
    res = {"train_samples": len(xtr), "held_out_samples": len(xte), "mean_chunk_floor": floor}
    for name, fn in [("knn1", lambda *z: knn(*z, 1)), ("knn4", lambda *z: knn(*z, 4)),
                     ("knn16", lambda *z: knn(*z, 16)), ("ridge_quadratic", ridge), ("task_mean", None)]:
        pred = np.zeros_like(yte)
        for k in np.unique(tte):
            tr, te = ttr == k, tte == k
            if fn is None:
                pred[te] = ytr[tr].mean(0)
                continue
            mu, sd = xtr[tr].mean(0), xtr[tr].std(0) + 1e-9
            pred[te] = fn((xtr[tr] - mu) / sd, ytr[tr], (xte[te] - mu) / sd)
        res[name] = float(np.mean((yte - pred) ** 2))
    print(json.dumps(res, indent=1))
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
