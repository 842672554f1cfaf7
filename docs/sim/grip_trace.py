"""Gripper behaviour of a trained run on validation trials of the source: how often it shuts on
nothing and whether it reopens. usage: grip_trace.py RUN N_PER_TASK OUT.txt"""
import sys, json
import numpy as np
from cloak_jax import robots
from cloak_jax.policy import Policy
from cloak_jax.sim import trials as T
from cloak_jax.sim.env import SimEnv
from cloak_jax.sim.rollout import run_episode

run, n, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
src = robots.load(robots.SOURCE)
pol = Policy.load(run, src)
lines, stats = [], []
for tr in [t for t in T.standard("validation") if t["index"] < n]:
    env = SimEnv(src, tr)
    rows = []
    def on_step(env, executed):
        rows.append((env.g_cmd, env.g, env.held))
    pol.reset()
    rec = run_episode(env, pol, on_step=on_step)
    env.close()
    g = np.array([r[1] for r in rows]); held = np.array([r[2] for r in rows]); gc = np.array([r[0] for r in rows])
    empty = (g > 0.95) & (held < 0)  # fingers shut on nothing
    # reopen after an empty close: a later step with g < 0.3
    first_empty = int(np.argmax(empty)) if empty.any() else None
    reopened = bool(first_empty is not None and (g[first_empty:] < 0.3).any())
    st = {"trial": f"{tr['task']}/{tr['index']:03d}", "steps": len(rows), "success": rec["success"],
          "highest": sum(s["step"] is not None for s in rec["stages"]), "first_empty_close": first_empty,
          "empty_steps": int(empty.sum()), "reopened_after_empty": reopened, "ever_held": bool((held >= 0).any())}
    stats.append(st)
    lines.append(json.dumps(st))
    lines.append("   t gcmd g held (every 3rd step, first 120): " + " ".join(
        f"{t}:{gc[t]:.2f}/{g[t]:.2f}/{held[t]}" for t in range(0, min(len(rows), 120), 3)))
    print(lines[-2], flush=True)
emp = [s for s in stats if s["first_empty_close"] is not None]
summary = {"trials": len(stats), "with_empty_close": len(emp), "reopened": sum(s["reopened_after_empty"] for s in emp),
           "ever_held": sum(s["ever_held"] for s in stats), "success": sum(s["success"] for s in stats),
           "median_empty_steps": float(np.median([s["empty_steps"] for s in stats]))}
lines.insert(0, "# summary " + json.dumps(summary))
open(out, "w").write("\n".join(lines) + "\n")
print(summary)
