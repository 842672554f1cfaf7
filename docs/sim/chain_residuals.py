"""What `src2trg(chain=False)` costs in accuracy: tip residuals of chained vs unchained solves.

Serving's `--no-chain` (`retarget_options={"chain": False}`) solves every step of a chunk from
the target's current qpos in parallel instead of warm-starting each step from the previous one
(issue 23: it cuts src2trg on the GPU from ~49 to ~6 ms). A step far from the current pose then
gets the same LM iteration budget from a farther start. This measures the price on the expert's
own chunks: recorded source demonstrations (a `make_dataset.py --sim` dataset), every `--every`-th
frame, its 16-step action chunk turned into source qpos, retargeted onto each target from the
target's qpos matching the frame's source state. The residual is `retarget.tip_residuals` of the
solved target qpos against the source's tips, per step; a chunk's figure is its worst step over
the first `--steps` (8: what the harness executes between queries).

    python docs/sim/chain_residuals.py --data out/data/diag_s1 --every 3
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def chunks(data: str, every: int) -> tuple[np.ndarray, np.ndarray]:
    """(source states [N, 8], absolute action chunks [N, H, 8]) of every `every`-th frame."""
    from cloak_jax.data import DataConfig, open_episodes

    eps = open_episodes(DataConfig(root=data, val_fraction=0.0))
    states, acts = [], []
    for e in eps.episodes("train"):
        ep = eps.episode(int(e))
        t = np.arange(0, ep["length"], every)
        states.append(ep["state"][t])
        acts.append(eps.action_chunk(int(e), t))
    return np.concatenate(states).astype(np.float64), np.concatenate(acts).astype(np.float64)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="a make_dataset.py --sim dataset (absolute actions)")
    ap.add_argument("--every", type=int, default=3, help="every k-th frame of each episode")
    ap.add_argument("--steps", type=int, default=8, help="a chunk's figure: its worst step over the first k")
    ap.add_argument("--targets", nargs="+", default=["franka_umi", "franka_hand", "yam"])
    ap.add_argument("--unchained-iters", type=int, nargs="*", default=[], help="also unchained solves with this "
                    "many LM iterations per step (the default budget: retarget.SRC2TRG.n_iters)")
    a = ap.parse_args(argv)

    import dataclasses

    from cloak_jax import retarget, robots
    from cloak_jax.sim.env import mount_pose

    src = robots.load(robots.SOURCE)
    states, acts = chunks(a.data, a.every)
    na = len(src.arm_joints)
    q_now = np.asarray(src.qpos(states[:, :na], states[:, na]), np.float64)  # [N, nq_s]
    q_chunk = np.asarray(src.qpos(acts[..., :na], acts[..., na]), np.float64)  # [N, H, nq_s]
    print(f"{len(states)} chunks of {acts.shape[1]} steps from {a.data} (every {a.every}th frame); "
          f"figure: the worst tip of the worst step over steps 1-{a.steps}, mm")
    solves = [("chained", True, retarget.SRC2TRG.n_iters), ("unchained", False, retarget.SRC2TRG.n_iters)]
    solves += [(f"unchained x{n}", False, n) for n in a.unchained_iters]
    print(f"{'target':12s} {'start':>14s} " + " ".join(f"{n + ' (' + str(i) + ' it)':>24s}" for n, _, i in solves)
          + "   chunks > 1 mm worse than chained")
    print(f"{'':12s} {'median / max':>14s} " + " ".join(f"{'median / p95 / max':>24s}" for _ in solves))
    for name in a.targets:
        trg = robots.load(name)
        T = mount_pose(trg)
        T = None if np.allclose(T, np.eye(4)) else T
        home = np.asarray(trg.qpos(trg.arm_home(), 0.0), np.float64)
        # the target's qpos matching each frame's source state: the state held for 4 chained steps
        # from the target's home (4 x the iteration budget; where a closed loop would have got to)
        q_trg = np.asarray(retarget.src2trg(src, trg, np.repeat(q_now[:, None], 4, 1),
                                            np.repeat(home[None], len(q_now), 0), T_src_trg=T), np.float64)[:, -1]
        start = np.max(np.asarray(retarget.tip_residuals(src, q_now, trg, q_trg, T_a_b=T).pos), -1) * 1e3
        worst, wall = [], []
        for _, chain, iters in solves:
            w = dataclasses.replace(retarget.SRC2TRG, n_iters=iters)
            t0 = time.perf_counter()
            q = np.asarray(retarget.src2trg(src, trg, q_chunk, q_trg, chain=chain, weights=w, T_src_trg=T), np.float64)
            wall.append(time.perf_counter() - t0)
            r = np.max(np.asarray(retarget.tip_residuals(src, q_chunk, trg, q, T_a_b=T).pos), -1) * 1e3  # [N, H]
            worst.append(r[:, : a.steps].max(-1))
        q3 = lambda x: f"{np.median(x):6.2f} / {np.quantile(x, 0.95):6.2f} / {x.max():6.2f}"  # noqa: E731
        worse = [f"{100 * float(np.mean(x > worst[0] + 1.0)):.1f} %" for x in worst[1:]]
        print(f"{name:12s} {np.median(start):6.2f} / {start.max():5.2f} " + " ".join(f"{q3(x):>24s}" for x in worst)
              + "   " + ", ".join(worse) + f"   (CPU wall incl. compile: {' / '.join(f'{t:.0f}' for t in wall)} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
