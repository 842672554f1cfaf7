"""Render the first frames of many simulator scenes, with their layouts, for perception probes.

A demonstration costs the expert's whole episode (~70 steps, two renders each); a scene's first
frame costs one model build and two renders. So a probe of "does perception transfer with more
scenes" (`localize_probe.py --train-scenes`) can see ten times the scenes of a dataset for the
same CPU time. Scene n of task T is `sim.trials.make_trial(T, DATA_SEED_BASE + seed, n)`, the
trial a `make_dataset.py --sim --seed seed` demonstration of that index starts from (the
test and validation trial sets stay disjoint: their seeds are below DATA_SEED_BASE). Written: one
.npz with `exterior` and `wrist` [N, 224, 224, 3] uint8 (letterboxed as training does), and
`trials` (JSON of each scene's trial).

    python docs/sim/render_scenes.py --per-task 250 --seed 7 --workers 2 --out out/scenes/s7_1000.npz
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def render_one(job: tuple[str, int, int, bool]) -> tuple[dict, np.ndarray, np.ndarray]:
    task, seed, index, fixed_look = job
    from cloak_jax import robots
    from cloak_jax.sim import trials
    from cloak_jax.sim.env import SimEnv

    trial = trials.make_trial(task, trials.DATA_SEED_BASE + seed, index)
    if fixed_look:  # one table texture, lighting and exterior camera pose for every scene (the control)
        trial = {**trial, "scene_seed": 0}
    env = SimEnv(robots.load(robots.SOURCE), trial)
    try:
        obs = env.observe()
    finally:
        env.close()
    return trial, obs["exterior"], obs["wrist"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--per-task", type=int, required=True, help="scenes per task")
    ap.add_argument("--seed", type=int, required=True, help="the make_dataset.py --seed whose scenes these are")
    ap.add_argument("--first", type=int, default=0, help="start at scene index FIRST of each task")
    ap.add_argument("--workers", type=int, default=0, help="processes (0: this one)")
    ap.add_argument("--fixed-look", action="store_true", help="control: every scene with scene_seed 0 (the same "
                    "table texture, lights and exterior camera), so only the objects tell scenes apart")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    if a.per_task < 1 or a.seed < 0:
        raise SystemExit("--per-task must be >= 1 and --seed >= 0 (trial seeds stay clear of the test set)")

    import cloak_jax  # noqa: F401  (its XLA flags before jax starts)
    from tqdm import tqdm

    from cloak_jax.data.pipeline import LetterboxImages
    from cloak_jax.sim.tasks import TASKS

    jobs = [(t, a.seed, a.first + i, a.fixed_look) for i in range(a.per_task) for t in TASKS]  # as sim_demos
    if a.workers > 0:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(a.workers) as pool:
            out = list(tqdm(pool.imap(render_one, jobs, chunksize=4), total=len(jobs), desc="scenes"))
    else:
        out = [render_one(j) for j in tqdm(jobs, desc="scenes")]
    batch = LetterboxImages(224).map({"exterior": np.stack([o[1] for o in out]), "wrist": np.stack([o[2] for o in out])})
    path = Path(a.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part.npz")  # written whole, then renamed: a killed run leaves no .npz
    np.savez(tmp, exterior=batch["exterior"], wrist=batch["wrist"], trials=json.dumps([o[0] for o in out]))
    tmp.replace(path)
    print(f"{len(out)} scenes -> {path} ({path.stat().st_size / 1e6:.0f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
