"""Figure: does from-scratch perception transfer with more scenes? The localization probe's held-out error
against the number of training scenes, per camera and encoder, beside the per-task-mean floor.

Reads what the runs wrote: `localize_probe.py --out` JSON files, and GPU-kit logs (`bench_localize`
prints each probe's header line `localize_probe --train-limit N ...` and its result keys). Each point is
a run's *final* held-out RMSE (the step count was fixed in advance; the best step in between would be a
choice made on the held-out scenes).

    python docs/sim/plot_localize_scaling.py --out docs/sim/localize_scaling.png \\
        docs/sim/localize_probe_{learn,wrist_learn,wrist_cnn,2500_wrist,5000_*}.json docs/gpu/*localize*.txt
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path


def from_json(path: Path) -> dict:
    r = json.loads(path.read_text())
    a = r["args"]
    frames = a["frames"] if a.get("data") else 1  # a dataset's episodes give `frames` samples each
    return {"scenes": r["train_samples"] // frames, "camera": a["camera"], "encoder": a.get("encoder", "vit"),
            "look": "fixed" if "fixed" in str(a.get("train_scenes")) else "random", "aux": a.get("aux", "none"),
            "rmse": r["held_out_rmse_m"],
            "floor": r["held_out_task_mean_rmse_m"], "steps": a["steps"], "source": path.name}


def from_kit_log(path: Path) -> list[dict]:
    """Every probe in a kit log: its header's arguments, then the keys it printed."""
    out, cur = [], None
    for line in path.read_text().splitlines():
        m = re.search(r"localize_probe --train-limit (\d+) (.*)$", line)
        if m:
            args = m.group(2)
            cam = re.search(r"--camera (\w+)", args)
            enc = re.search(r"--encoder (\w+)", args)
            steps = re.search(r"--steps (\d+)", args)
            aux = re.search(r"--aux (\w+)", args)
            cur = {"limit": int(m.group(1)), "camera": cam.group(1) if cam else "exterior", "aux": aux.group(1) if aux else "none",
                   "encoder": enc.group(1) if enc else "vit", "look": "random", "steps": int(steps.group(1)) if steps
                   else 1500, "source": path.name}
            continue
        if cur is None:
            continue
        for key, name in (("train_samples", "scenes"), ("held_out_task_mean_rmse_m", "floor"),
                          ("held_out_rmse_m", "rmse")):
            k = re.match(rf'\s*"{key}": ([0-9.]+)', line)
            if k:
                cur[name] = float(k.group(1))
        if {"scenes", "floor", "rmse"} <= cur.keys():
            cur["scenes"] = int(cur.pop("scenes"))
            cur.pop("limit")
            out.append(cur)
            cur = None
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("inputs", nargs="+", help="localize_probe.py JSON outputs and GPU-kit logs")
    ap.add_argument("--out", required=True, help="the PNG to write")
    a = ap.parse_args(argv)
    pts = []
    for p in map(Path, a.inputs):
        if not p.is_file():
            raise SystemExit(f"{p}: no such file (pass localize_probe.py --out JSON files or kit logs)")
        pts += [from_json(p)] if p.suffix == ".json" else from_kit_log(p)
    if not pts:
        raise SystemExit("no probe results found in the inputs")
    seen, uniq = set(), []  # a kit run's JSON and its log are one run: keep it once
    for p in pts:
        k = (p["camera"], p["encoder"], p["look"], p["aux"], p["scenes"], round(p["rmse"], 9))
        if k not in seen:
            seen.add(k)
            uniq.append(p)
    pts = uniq

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.6), dpi=120)
    style = {("wrist", "vit"): ("tab:blue", "o", "wrist camera, ViT (the policy's kind)"),
             ("exterior", "vit"): ("tab:orange", "s", "exterior camera, ViT"),
             ("wrist", "cnn"): ("tab:green", "^", "wrist camera, CNN (inductive-bias control)"),
             ("exterior", "cnn"): ("tab:olive", "v", "exterior camera, CNN")}
    for key, (color, marker, label) in style.items():
        sel = sorted((p for p in pts if (p["camera"], p["encoder"]) == key and p["look"] == "random" and p["aux"] == "none"),
                     key=lambda p: p["scenes"])
        if sel:  # repeated runs of one setting: each a point, the line through their mean
            xs = sorted({p["scenes"] for p in sel})
            mean = [100 * sum(p["rmse"] for p in sel if p["scenes"] == x) / sum(p["scenes"] == x for p in sel) for x in xs]
            ax.plot(xs, mean, color=color, lw=1.2, alpha=0.9, label=label)
            ax.scatter([p["scenes"] for p in sel], [100 * p["rmse"] for p in sel], marker=marker, color=color, zorder=3)
    fixed = [p for p in pts if p["look"] == "fixed"]
    if fixed:
        ax.scatter([p["scenes"] for p in fixed], [100 * p["rmse"] for p in fixed], marker="*", s=120,
                   color="tab:purple", zorder=3, label="wrist ViT, one fixed look for every scene (control)")
    attend = [p for p in pts if p["aux"] == "attend"]
    if attend:
        ax.scatter([p["scenes"] for p in attend], [100 * p["rmse"] for p in attend], marker="D", s=70, color="tab:red",
                   zorder=3, label="wrist ViT + attention told where every object is (--aux attend)")
    floor = 100 * sum(p["floor"] for p in pts) / len(pts)
    ax.axhline(floor, color="k", ls="--", lw=1, label=f"floor: each task's mean position ({floor:.1f} cm)")
    ax.set_xscale("log")
    ax.set_ylim(0, max(100 * p["rmse"] for p in pts) + 1.5)  # from 0: how far from finding it the probe is
    ax.set_xlabel("training scenes (one first frame each; log scale)")
    ax.set_ylabel("held-out RMSE of the named object's (x, y), cm")
    ax.set_title("Can a from-scratch encoder find the named object in a new scene?\n"
                 "localization probe, final error after a fixed number of steps (lower is better)", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out)
    for p in sorted(pts, key=lambda p: (p["camera"], p["encoder"], p["look"], p["scenes"])):
        print(f"{p['camera']:8s} {p['encoder']:3s} {p['look']:6s} {p['aux']:6s} {p['scenes']:6d} scenes  {100 * p['rmse']:5.1f} cm "
              f"(floor {100 * p['floor']:.1f}, {p['steps']} steps)  {p['source']}")
    print(f"-> {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
