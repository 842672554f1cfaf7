"""Quickstart: the Cloak recipe end to end on the embedded default (no data, no arguments).

    python experiments/quickstart.py            # writes out/quickstart/
    python experiments/quickstart.py --out DIR

Stages (each writes into the output folder):
  1. embodiments - every robot seen from its own wrist camera, open and closed
                   (MuJoCo's renderer): ``contact_sheet.png`` + ``embodiments.json``.
Later stages (masks, augmentation, retargeting, calibration, training) are added as they land.

Runtime: ~30 s on a 2-core CPU (most of it loading meshes and MuJoCo's software renderer).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cloak_jax  # noqa: E402  (sets the CPU XLA flag before jax starts)
import cv2  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from cloak_jax import mj_render, robots  # noqa: E402
from cloak_jax.robots import MissingAssetWheel  # noqa: E402
from cloak_jax.robots.camera_fit import tip_pixels  # noqa: E402


def _label(img: np.ndarray, text: str) -> np.ndarray:
    img = img.copy()
    cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def stage_embodiments(out: Path) -> list:
    """Contact sheet: one row per embodiment, wrist view at g = 0 (open) and g = 1 (closed)."""
    rows, summary, loaded = [], {}, []
    h, w = 180, 320
    for name in tqdm(robots.names(), desc="embodiments"):
        try:
            emb = robots.load(name)
        except MissingAssetWheel as err:
            print(f"  skipping {name}: {err}")
            continue
        loaded.append(emb)
        cells = []
        for g in (0.0, 1.0):
            q = np.asarray(emb.qpos(emb.arm_home(), g), dtype=np.float64)
            rgb = mj_render.render_wrist_rgb(emb, q, h, w)
            for u, v in tip_pixels(emb, g, height=h, width=w):
                cv2.circle(rgb, (int(round(u)), int(round(v))), 3, (255, 40, 40), -1)
            cells.append(_label(rgb, f"{name}  g={g:.0f} ({'open' if g == 0 else 'closed'})"))
        rows.append(np.concatenate(cells, axis=1))
        m = emb.mj_model
        summary[name] = dict(
            role=emb.role,
            summary=emb.summary,
            nq=emb.nq,
            arm_joints=list(emb.arm_joints),
            gripper_joints=list(emb.gripper_joints),
            tip_sites=list(emb.tip_sites),
            n_ee_geoms=len(emb.ee_geoms),
            ee_faces=int(sum(m.mesh_facenum[m.geom_dataid[g]] for g in emb.ee_geoms if m.geom_dataid[g] >= 0)),
            wrist_camera_body=emb.wrist_camera.body,
            T_ee_cam=np.round(emb.wrist_camera.T_ee_cam, 5).tolist(),
            K_180x320=np.round(emb.wrist_camera.K(h, w), 3).tolist(),
            tip_pixels_open=np.round(tip_pixels(emb, 0.0, height=h, width=w), 1).tolist(),
        )
    sheet = np.concatenate(rows, axis=0)
    cv2.imwrite(str(out / "contact_sheet.png"), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    (out / "embodiments.json").write_text(json.dumps(summary, indent=2))
    print(f"  wrote {out / 'contact_sheet.png'} and {out / 'embodiments.json'}")
    return loaded


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("out/quickstart"), help="output folder")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    print("[1] embodiments")
    stage_embodiments(args.out)
    print(f"done: results in {args.out}/")


if __name__ == "__main__":
    main()
