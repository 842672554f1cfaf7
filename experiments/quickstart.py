"""Quickstart: the Cloak recipe end to end on the embedded default (no data, no arguments).

    python experiments/quickstart.py            # writes out/quickstart/
    python experiments/quickstart.py --out DIR

Stages (each writes into the output folder):
  1. embodiments - every robot seen from its own wrist camera, open and closed
                   (MuJoCo's renderer): ``contact_sheet.png`` + ``embodiments.json``.
  2. masks       - our rasterized end-effector mask over MuJoCo's wrist render, every
                   embodiment, open and closed: ``masks.png``.
  3. calibration - Silhouette Calibration of synthetic episodes with a known, perturbed wrist
                   camera: ``calibration.png`` (frame | initial | pseudo-GT | optimised, true
                   pose outlined green), ``calibration.jsonl`` (the per-episode table) and the
                   pose errors in ``summary.json``.
  4. augment     - Cloak's mask augmentation on those frames, letterboxed to 224 x 224, with the
                   source mask rendered at the calibrated pose: ``augment.png``.
  5. retarget    - a source trajectory replayed on the five-fingered hand and the UMI gripper by
                   tip-pose retargeting (src2trg, then trg2src back): ``retarget.png`` (tip paths,
                   residuals), errors in ``summary.json``.
  6. data        - the small synthetic pick-and-place dataset in DROID's LeRobot layout (scripted
                   expert), split and normalized exactly as the train stage reads it (the
                   `debug_cloak` config's DataConfig: the split is stated once, here), and one
                   loader batch as the model sees it: ``data/``, ``data_batch.png``,
                   ``data_report.txt`` (its "failed" episodes are the dataset's deliberate missed
                   grasps, which the reader keeps out of training).
  7. train       - a short `debug_cloak` training run on it (masks rendered, augmented and voted
                   inside the jitted step), with validation: ``train_cloak/`` (checkpoint,
                   ``metrics.jsonl``, ``loss.png``).
  8. deploy      - that run loaded as a `cloak_jax.policy.Policy` on the unseen UMI gripper, three
                   closed-loop steps in a kinematic replay (MuJoCo wrist + exterior views ->
                   trg2src -> UMI mask -> sampled chunk -> src2trg -> executed): ``deploy.png``
                   (what the model saw: masked patches tinted blue, the prompt, each chunk's
                   retargeting: chained, or re-solved unchained when a tip is > 5 cm off), tip
                   residuals in ``summary.json``. The 30-step model is an untrained demo: its
                   chunks jump, the arm leaves the scene and the wrist view goes dark.

``summary.json`` holds each stage's figures, its wall time (``stage_seconds``, written after
every stage) and the machine's CPU count and load at the start and the end.

Runtime: 7:58 wall on the project's 2-core CPU with nothing else running (2026-12-17, load 0.37
at the start; per stage, ``stage_seconds``: embodiments 5 s, masks 69 s, calibration 84 s,
augment 16 s, retarget 75 s, data 11 s, train 121 s, deploy 87 s), most of it XLA compiling (the
calibration solver, the rasterizer per embodiment, the retargeting solves, the train step, the
deployed policy's first call); every stage over ~10 s shows a progress bar or says what it is
doing. On a loaded machine several times longer (36:48 at load 6-20).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cloak_jax  # noqa: E402  (sets the CPU XLA flag before jax starts)
import cv2  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from cloak_jax import augment, mj_render, raster, robots  # noqa: E402
from cloak_jax.calibration import calibrate_episodes, flag_outliers, pose_errors, write_table  # noqa: E402
from cloak_jax.calibration.synthetic import make_episodes  # noqa: E402
from cloak_jax.figures.augment import save_augment_grid  # noqa: E402
from cloak_jax.figures.calibration import save_calibration_figure  # noqa: E402
from cloak_jax.figures.masks import save_mask_overlays  # noqa: E402
from cloak_jax.letterbox import letterbox, letterbox_band, letterbox_intrinsics  # noqa: E402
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


def stage_masks(out: Path, embodiments: list, summary: dict) -> None:
    """Our mask (magenta) over MuJoCo's wrist render, for every loaded embodiment."""
    summary["mask_fraction_open_closed"] = save_mask_overlays(out / "masks.png", [e.name for e in embodiments],
                                                                 progress=True)
    print(f"  wrote {out / 'masks.png'}")


def stage_calibration(out: Path, n_episodes: int, summary: dict) -> list:
    """Calibrate synthetic episodes (known truth) and report the pose errors."""
    src = robots.load("franka_robotiq")
    eps = make_episodes(src, n_episodes, seed=0, n_frames=48)
    print("  solving (its first call compiles the solver) ...", flush=True)
    res = calibrate_episodes(src, [(e.frames, e.gripper) for e in eps], eps[0].K,
                             np.stack([e.T_ee_cam_init for e in eps]), max_iter=150, restarts=1)
    flag_outliers(res, src.wrist_camera.T_ee_cam, fraction=0.01)
    write_table(out / "calibration.jsonl", res)
    truth = [e.T_ee_cam_true for e in eps]
    save_calibration_figure(out / "calibration.png", src, eps, res, truth)
    et0, er0 = pose_errors(np.stack([e.T_ee_cam_init for e in eps]), np.stack(truth))
    et, er = pose_errors(np.stack([r.T_ee_cam for r in res]), np.stack(truth))
    summary["calibration"] = dict(
        episodes=n_episodes,
        initial_error_mm=np.round(et0 * 1e3, 2).tolist(), initial_error_deg=np.round(er0, 2).tolist(),
        calibrated_error_mm=np.round(et * 1e3, 2).tolist(), calibrated_error_deg=np.round(er, 2).tolist(),
        loss=[round(r.loss, 4) for r in res], status=[r.status for r in res])
    print(f"  pose error {np.median(et0) * 1e3:.1f} mm / {np.median(er0):.1f} deg -> "
          f"{np.median(et) * 1e3:.1f} mm / {np.median(er):.1f} deg (median of {n_episodes} episodes)")
    print(f"  wrote {out / 'calibration.png'} and {out / 'calibration.jsonl'}")
    return [(e, r) for e, r in zip(eps, res)]


def stage_augment(out: Path, calibrated: list) -> None:
    """Augmentation grid on calibrated frames: image and mask letterboxed to 224 x 224."""
    src = robots.load("franka_robotiq")
    images, masks = [], []
    for e, r in tqdm(calibrated, desc="augment: source masks"):
        H, W = e.frames.shape[1:3]
        K224 = np.asarray(letterbox_intrinsics(jnp.asarray(e.K), H, W, 224, 224))
        i = int(np.argmin(e.gripper))
        images.append(np.asarray(letterbox(jnp.asarray(e.frames[i]), 224, 224)))
        m = np.asarray(raster.render_mask(src, e.qpos[i], r.T_ee_cam, K224, 224, 224, dilate_px=1))
        masks.append(m & np.asarray(letterbox_band(H, W, 224, 224)))  # the padding rows hold no gripper
    save_augment_grid(out / "augment.png", jax.random.key(0), np.stack(images), np.stack(masks), n_samples=7,
                      pad_rows=augment.letterbox_pad_rows((H, W)))  # augment the image band, as in training
    print(f"  wrote {out / 'augment.png'}")


def stage_retarget(out: Path, summary: dict) -> None:
    """Tip-pose retargeting of a source trajectory onto the hand and the UMI gripper."""
    from cloak_jax.figures.retarget import retarget_figure

    summary["retarget"] = res = retarget_figure(out / "retarget.png", progress=True)
    for t, r in res.items():
        print(f"  {t}: src2trg tip error median {r['src2trg_tip_err_mm_median']:.2f} mm, round trip "
              f"median {r['round_trip_tip_err_mm_median']:.2f} mm")
    print(f"  wrote {out / 'retarget.png'}")


FAILED_WHY = ("failed = episodes whose scripted grasp misses on purpose (grasp 6-8 cm off; the fixture's fail_prob "
              "{p:.2f}), labelled is_episode_successful = False as DROID's failures are: the reader keeps them out of "
              "training and validation")


def stage_data(out: Path, cfg, summary: dict) -> Path:
    """The synthetic fixture dataset, its split and statistics as the train stage will read them
    (the train config's `DataConfig`: one split, stated here once), and one loader batch."""
    import dataclasses

    from cloak_jax import train
    from cloak_jax.data import make_loader, open_episodes, pipeline, synthetic
    from cloak_jax.figures.data import batch_sheet

    root = Path(cfg.dataset_dir)
    if not (root / "meta" / "info.json").is_file():  # generate with a progress bar (fixture() is silent)
        synthetic.generate(root, progress=True, **synthetic.FIXTURE)
    synthetic.fixture(root)  # checks that a dataset already there is the fixture
    dc = train.data_config(cfg)
    episodes = open_episodes(dc)
    pipeline.ensure_norm_stats(dc, episodes)  # the train split's statistics (the fixture wrote its own default split's)
    loader = make_loader(dataclasses.replace(dc, batch_size=8), "train", episodes=episodes)
    batch_sheet(next(iter(loader)), out / "data_batch.png")
    report = episodes.report
    why = FAILED_WHY.format(p=synthetic.FIXTURE["fail_prob"])
    (out / "data_report.txt").write_text(f"{report.summary()}\nsplit: val_fraction {dc.val_fraction}, split_seed "
                                         f"{dc.split_seed} (config {cfg.name})\n{why}\n")
    summary["data"] = dict(episodes=report.total, failed=report.failed, train_episodes=report.train,
                           val_episodes=report.val, train_frames=report.train_frames, val_frames=report.val_frames,
                           val_fraction=dc.val_fraction, split_seed=dc.split_seed, config=cfg.name,
                           norm_stats=str(pipeline.norm_stats_path(dc)))
    print(f"  {report.summary()} (val_fraction {dc.val_fraction}, the {cfg.name} config's split)")
    print(f"  {why}")
    print(f"  wrote {root}/ (statistics of that train split: {pipeline.norm_stats_path(dc).name}), "
          f"{out / 'data_batch.png'}, {out / 'data_report.txt'}")
    return root


def stage_train(out: Path, cfg, summary: dict) -> None:
    """A short Cloak training run of the debug model on the fixture."""
    from cloak_jax import train
    from cloak_jax.figures.loss import save_run_losses

    rows = train.train(cfg)
    save_run_losses(cfg, rows)
    val = [(r["step"], round(r["val_loss"], 4)) for r in rows if "val_loss" in r]
    summary["train"] = dict(config=cfg.name, steps=cfg.num_train_steps, val_loss=val,
                            final_train_loss=round(float(rows[-1].get("loss", float("nan"))), 4))
    print(f"  validation loss {val}; wrote {out / 'train_cloak'}/ (loss.png, metrics.jsonl, checkpoint)")


def stage_deploy(out: Path, steps: int, summary: dict) -> None:
    """The trained run deployed zero-shot on the UMI gripper (cloak_jax.policy)."""
    from cloak_jax.figures.policy import deploy_figure

    note = (f"UNTRAINED DEMO MODEL: the tiny debug model after {steps} training steps on 6 synthetic episodes. "
            "Its actions are noise; this shows the deployment pipeline (masks, retargeting), not a policy.")
    summary["deploy"] = res = deploy_figure(out / "train_cloak", out / "deploy.png", "franka_umi", note=note,
                                            progress=True)
    for r in res["steps"]:
        fallback = f" (chained over {res['max_chunk_tip_err_mm']:.0f} mm: re-solved)" if r["chunk_resolved"] else ""
        print(f"  step {r['step']}: {r['masked_patches']} wrist patches masked, tips off by "
              f"{r['state_tip_err_mm_max']:.2f} mm (state) / {r['chunk_tip_err_mm_max']:.2f} mm (chunk, "
              f"{r['chunk_solve']}{fallback}), {r['seconds']:.2f} s")
    print("  (an untrained demo model: its chunks jump, the arm leaves the scene and the wrist view goes dark)")
    print(f"  wrote {out / 'deploy.png'}")


def run_stages(out: Path, stages, summary: dict) -> dict:
    """Run `stages` [(name, fn)] in order, each `fn()` timed; after each one `summary.json` is
    written with `stage_seconds` {name: wall s} so far, the total and the machine's load (what
    a measured time means on a shared CPU). Returns the summary."""
    summary.setdefault("stage_seconds", {})
    cpus = os.cpu_count()
    summary["machine"] = dict(cpus=cpus, load_1min_start=round(os.getloadavg()[0], 2))
    t_start = time.perf_counter()
    for k, (name, fn) in enumerate(stages, 1):
        print(f"[{k}] {name}", flush=True)
        t0 = time.perf_counter()
        fn()
        dt = time.perf_counter() - t0
        summary["stage_seconds"][name] = round(dt, 1)
        summary["total_seconds"] = round(time.perf_counter() - t_start, 1)
        summary["machine"]["load_1min_end"] = round(os.getloadavg()[0], 2)
        print(f"  [{name}: {dt:.0f} s]", flush=True)
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("out/quickstart"), help="output folder")
    parser.add_argument("--episodes", type=int, default=4, help="synthetic episodes to calibrate")
    parser.add_argument("--train-steps", type=int, default=30, help="steps of the short training run")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    from cloak_jax import train

    cfg = train.get_config("debug_cloak").replace(  # the data stage prepares the split this run reads
        num_train_steps=args.train_steps, val_interval=max(1, args.train_steps // 2), save_interval=args.train_steps,
        overwrite=True, progress=True, dataset_dir=str(args.out / "data"), checkpoint_dir=str(args.out / "train_cloak"))
    summary: dict = {}
    state: dict = {}
    stages = [
        ("embodiments", lambda: state.update(loaded=stage_embodiments(args.out))),
        ("masks", lambda: stage_masks(args.out, state["loaded"], summary)),
        ("calibration", lambda: state.update(calibrated=stage_calibration(args.out, args.episodes, summary))),
        ("augment", lambda: stage_augment(args.out, state["calibrated"])),
        ("retarget", lambda: stage_retarget(args.out, summary)),
        ("data", lambda: stage_data(args.out, cfg, summary)),
        ("train", lambda: stage_train(args.out, cfg, summary)),
        ("deploy", lambda: stage_deploy(args.out, args.train_steps, summary)),
    ]
    run_stages(args.out, stages, summary)
    t = summary["stage_seconds"]
    print(f"done in {summary['total_seconds'] / 60:.1f} min ({', '.join(f'{k} {v:.0f} s' for k, v in t.items())}; "
          f"{summary['machine']['cpus']} CPUs, load {summary['machine']['load_1min_start']} -> "
          f"{summary['machine']['load_1min_end']}): results in {args.out}/")


if __name__ == "__main__":
    main()
