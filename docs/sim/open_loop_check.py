"""Open-loop check of a trained run through the deployment path (`cloak_jax.policy.Policy` on the
source): on recorded expert frames, how far is the sampled source chunk from the expert's chunk?

    python experiments/make_dataset.py --sim 2 --seed 0 --out out/data/diag_s0   # training seeds
    python experiments/make_dataset.py --sim 2 --seed 1 --out out/data/diag_s1   # held out
    python docs/sim/open_loop_check.py --run out/export/sim_cloak --data out/data/diag_s0 out/data/diag_s1

Per dataset, errors are split by the frame's time in its episode: the first frames (the arm still at
its start pose, so only the images say where the object is) against later ones (where the arm's own
state already points at the target). Arm: mean |joint error| over the chunk (rad); gripper: mean
|g error|. A run whose deployment path matched training would show its validation error here.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import cloak_jax  # noqa: F401  (CPU XLA flag before jax)
from cloak_jax import robots
from cloak_jax.data import DataConfig, open_episodes
from cloak_jax.policy import factory
from cloak_jax.runs import read_run

BUCKETS = ((0, 8), (8, 24), (24, 10_000))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True)
    p.add_argument("--data", nargs="+", required=True)
    p.add_argument("--every", type=int, default=3, help="every k-th frame of each episode")
    p.add_argument("--horizon", type=int, default=8, help="compare the first k actions of each chunk (executed)")
    p.add_argument("--swap", action="store_true",
                   help="feed each frame with the images of the next episode (same t): does the chunk depend on them?")
    p.add_argument("--no-state", action="store_true",
                   help="prompts without the state (a run trained with --state-dropout p > 0)")
    a = p.parse_args()
    spec = read_run(a.run)
    source = robots.load("franka_robotiq")
    policy = factory.load(a.run, source, state_tokens=not a.no_state)
    H = spec.model_config().action_horizon
    for root in a.data:
        eps = open_episodes(DataConfig(root=str(root), action_horizon=H))
        rows = []  # (t, arm err, grip err)
        kept = sorted(int(e) for split in ("train", "val") for e in eps.episodes(split))
        for e in kept:
            n = eps.episode(e)["length"]
            policy.reset(seed=e)
            # --swap: the next kept episode of the same task (make_dataset --sim interleaves the tasks)
            other = next((o for o in kept[kept.index(e) + 1:] + kept if o != e and o % 4 == e % 4), None)
            if a.swap and other is None:
                raise SystemExit(f"{root}: episode {e} is its task's only kept episode; --swap needs two per task")
            other = other if a.swap else None
            for t in range(0, n, a.every):
                s = eps.sample(e, t)
                if other is not None:
                    s |= {k: v for k, v in eps.sample(other, min(t, eps.episode(other)["length"] - 1)).items()
                          if k in ("wrist", "exterior")}
                q = np.asarray(source.qpos(s["state"][:7], float(np.clip(s["state"][7], 0, 1))))
                out = policy.infer({"wrist": s["wrist"], "exterior": s["exterior"], "qpos": q, "prompt": s["prompt"]})
                err = np.abs(out.source_actions[: a.horizon] - s["actions"][: a.horizon])
                rows.append((t, float(err[:, :7].mean()), float(err[:, 7].mean())))
        r = np.asarray(rows)
        print(f"{root}: {len(r)} frames of {eps.report.summary()}{' (images of another episode)' if a.swap else ''}"
              f"{' (no state tokens)' if a.no_state else ''}")
        for lo, hi in BUCKETS:
            m = (r[:, 0] >= lo) & (r[:, 0] < hi)
            if m.any():
                print(f"  frames {lo:3d}-{min(hi, 999):3d}: n {m.sum():3d}  arm |err| {r[m, 1].mean():.4f} rad"
                      f"  gripper |err| {r[m, 2].mean():.3f}")


if __name__ == "__main__":
    main()
