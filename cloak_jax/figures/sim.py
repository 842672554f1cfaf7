"""Figures of the simulator's evaluation: a trial's filmstrip and the bar chart of task-averaged progression.

Imported by experiments/evaluate.py only (no core module imports figures).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _label(img: np.ndarray, text: str, scale: float = 0.45) -> np.ndarray:
    import cv2

    out = img.copy()
    cv2.putText(out, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 0), 1, cv2.LINE_AA)
    return out


def filmstrip(rec: dict, path: str | Path, n_keys: int = 8, fps: float = 15.0) -> Path:
    """PNG of one trial: wrist images above exterior images, `n_keys` keyframes over time, each
    labelled with its time and the stages reached by then; a title row with the outcome."""
    import cv2

    frames = rec["frames"]
    keys = np.unique(np.linspace(0, len(frames) - 1, min(n_keys, len(frames))).round().astype(int))
    cols = []
    for k in keys:
        t, wrist, ext = frames[k]
        done = sum(s["step"] is not None and s["step"] <= t for s in rec["stages"])
        cols.append(np.concatenate([_label(wrist, f"t={t / fps:.1f}s stage {done}/{rec['n_stages']}"),
                                    _label(ext, "exterior" if k == keys[0] else "")], axis=0))
    strip = np.concatenate(cols, axis=1)
    title = np.full((28, strip.shape[1], 3), 255, np.uint8)
    outcome = "success" if rec["success"] else f"progression {rec['highest']}/{rec['n_stages']}"
    text = (f"{rec['embodiment']} | {rec['method']} | {rec['trial']}: \"{rec['prompt']}\" | "
            f"{outcome} in {rec['steps']} steps")
    cv2.putText(title, text, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    img = np.concatenate([title, strip], axis=0)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img[..., ::-1])
    return path


def bars(summary: dict, path: str | Path) -> Path:
    """Task-averaged progression (%) per embodiment (groups) x method (bars), SEM error bars.

    summary: {(embodiment, method): (mean %, sem %)}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    embs = list(dict.fromkeys(e for e, _ in summary))
    methods = list(dict.fromkeys(m for _, m in summary))
    width = 0.8 / max(len(methods), 1)
    fig, ax = plt.subplots(figsize=(3.4 + 1.6 * len(embs), 3.2))
    x = np.arange(len(embs))
    for j, m in enumerate(methods):
        vals = [summary.get((e, m), (np.nan, 0.0)) for e in embs]
        ax.bar(x + (j - (len(methods) - 1) / 2) * width, [v[0] for v in vals], width, yerr=[v[1] for v in vals],
               capsize=3, label=m)
    ax.set_xticks(x, embs)
    ax.set_ylim(0, 105)
    ax.set_ylabel("task-averaged progression (%)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), title="method", title_fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


__all__ = ["bars", "filmstrip"]
