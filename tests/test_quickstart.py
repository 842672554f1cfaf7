"""The quickstart's bookkeeping and its figures' legends: stage wall times in summary.json, one
data split for the data and train stages, legends where a figure can be checked cheaply.

The quickstart itself (~15+ min on 2 cores) is not run here: its stages are built from the
functions tested here and in the modules' own tests.
"""

from __future__ import annotations

import importlib.util
import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def quickstart():
    spec = importlib.util.spec_from_file_location("_script_quickstart", REPO / "experiments" / "quickstart.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_summary_records_each_stage_wall_time_and_the_load_as_it_goes(quickstart, tmp_path, capsys):
    def fail():
        raise RuntimeError("stage 3 broke")

    stages = [("first", lambda: time.sleep(0.2)), ("second", lambda: time.sleep(0.4)), ("third", fail)]
    with pytest.raises(RuntimeError, match="stage 3 broke"):
        quickstart.run_stages(tmp_path, stages, {"kept": 1})
    summary = json.loads((tmp_path / "summary.json").read_text())  # written after every stage
    assert list(summary["stage_seconds"]) == ["first", "second"]  # in order; the failed one not timed
    assert 0.2 <= summary["stage_seconds"]["first"] < 5 and 0.4 <= summary["stage_seconds"]["second"] < 5
    assert summary["total_seconds"] >= summary["stage_seconds"]["first"] + summary["stage_seconds"]["second"] - 0.1
    assert summary["kept"] == 1 and summary["machine"]["cpus"] >= 1
    assert {"load_1min_start", "load_1min_end"} <= set(summary["machine"])
    out = capsys.readouterr().out
    assert "[1] first" in out and "[2] second" in out and "[3] third" in out


def test_the_data_stage_prepares_the_split_the_train_stage_reads(quickstart, tmp_path, capsys):
    from cloak_jax import train
    from cloak_jax.data import normalization, pipeline, synthetic

    cfg = train.get_config("debug_cloak").replace(dataset_dir=str(tmp_path / "data"),
                                                  checkpoint_dir=str(tmp_path / "run"))
    summary: dict = {}
    quickstart.stage_data(tmp_path, cfg, summary)
    out = capsys.readouterr().out
    d = summary["data"]
    # the fixture's own statistics are of the data package's default split; the stage rewrote them
    assert cfg.val_fraction != pipeline.DataConfig(root="x").val_fraction
    assert d["val_fraction"] == cfg.val_fraction and d["config"] == "debug_cloak"
    assert d["episodes"] == synthetic.FIXTURE["n_episodes"]
    assert d["episodes"] - d["failed"] == d["train_episodes"] + d["val_episodes"] and d["val_episodes"] >= 1
    dc = train.data_config(cfg)
    src = normalization.norm_stats_source(pipeline.norm_stats_path(dc))
    assert src["episodes"] == d["train_episodes"] and src["val_fraction"] == cfg.val_fraction
    assert pipeline.ensure_norm_stats(dc) is None  # the train stage finds them current: no second split
    # one split, stated once, and why episodes failed
    assert out.count("val_fraction") == 1 and f"val_fraction {cfg.val_fraction}" in out
    assert f"{d['train_episodes']} train" in out and f"{d['val_episodes']} val" in out
    assert f"{d['failed']} failed" in out and "misses on purpose" in out
    assert "recomputed" not in out
    assert (tmp_path / "data_batch.png").is_file() and "misses on purpose" in (tmp_path / "data_report.txt").read_text()


def test_data_config_is_the_loops_and_refuses_the_toy_source():
    from cloak_jax import train

    cfg = train.get_config("debug_cloak")
    dc = train.data_config(cfg)
    assert (dc.root, dc.val_fraction, dc.batch_size, dc.seed, dc.tokenizer) == (
        cfg.dataset_dir, cfg.val_fraction, cfg.batch_size, cfg.seed, cfg.tokenizer)
    assert dc.max_token_len == cfg.model_config().max_token_len
    with pytest.raises(ValueError, match="dataset_dir is None"):
        train.data_config(cfg.replace(dataset_dir=None))


def test_legend_strip_draws_every_swatch_and_wraps():
    from cloak_jax.figures.masks import legend_strip

    items = [("alpha", (255, 0, 255), "fill"), ("beta", (0, 255, 0), "outline"), ("gamma", (255, 255, 0), "box"),
             ("delta", (230, 40, 40), "line")]
    wide = legend_strip(1200, items, "a caption")
    narrow = legend_strip(160, items, "a caption long enough to need more than one line at this width")
    assert wide.dtype == np.uint8 and wide.shape[1] == 1200 and narrow.shape[1] == 160
    assert narrow.shape[0] > wide.shape[0]  # wrapped onto more rows
    for _, color, _ in items:  # each colour is drawn (solid outlines are exact)
        assert (wide == np.array(color, np.uint8)).all(-1).any(), color
    assert (wide < 100).all(-1).sum() > 50  # black text
    with pytest.raises(ValueError, match="kind"):
        legend_strip(300, [("x", (0, 0, 0), "hatch")])


def test_calibration_legend_names_every_colour_its_panels_use():
    from cloak_jax.figures import calibration as cf

    used = {cf._ORANGE, cf._CYAN, cf._MAGENTA, cf._GREEN, cf._YELLOW}
    assert {c for _, c, _ in cf.LEGEND} == used
    assert "q a/b" in cf.LEGEND_CAPTION


@pytest.mark.parametrize("span", [(0.6, 1.4), (0.01, 3.0)])
def test_loss_figure_labels_its_y_ticks_and_says_what_train_and_val_are(span):
    import matplotlib.pyplot as plt

    from cloak_jax.figures.loss import TRAIN_LABEL, VAL_LABEL, loss_figure

    lo, hi = span
    rows = [{"step": 0, "val_loss": hi}] + [{"step": s, "loss": hi * (lo / hi) ** (s / 30)} for s in range(1, 31)]
    rows.append({"step": 30, "val_loss": lo * 1.1})
    fig = loss_figure(rows, "run")
    ax = fig.axes[0]
    fig.canvas.draw()
    lo_y, hi_y = ax.get_ylim()
    labels = [t.get_text() for t in ax.get_yticklabels() if t.get_text() and lo_y <= t.get_position()[1] <= hi_y]
    assert len(labels) >= 3, labels  # readable: several labelled ticks inside the axis
    assert [t.get_text() for t in ax.get_legend().get_texts()] == [TRAIN_LABEL, VAL_LABEL]
    plt.close(fig)


def test_augment_grid_shows_every_source_and_names_each_samples_source():
    import jax
    import matplotlib.pyplot as plt

    from cloak_jax.figures.augment import render_augment_grid, synthetic_gripper_mask, synthetic_scene

    masks = np.stack([synthetic_gripper_mask(56, 56, o) for o in (0.2, 0.6, 1.0)])
    images = np.stack([synthetic_scene(i, 56, 56, gripper=m) for i, m in enumerate(masks)])
    fig = render_augment_grid(jax.random.key(0), images, masks, n_samples=4, patch_size=14)
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert titles[:3] == [t for t in titles if t.startswith("source")] and len(titles) == 3 + 4
    assert [t.split(":")[0] for t in titles[3:]] == [f"sample {i} of source {i % 3}" for i in range(4)]
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert any(t.startswith("M: source") for t in legend) and any(t.startswith("M~") for t in legend)
    assert any("masked patch" in t for t in legend)
    plt.close(fig)


def test_deploy_figure_says_how_each_chunk_was_retargeted():
    from cloak_jax.figures.policy import _solve_text

    row = {"chunk_solve": "chained", "chunk_resolved": False, "chunk_tip_err_mm_max": 12.0}
    assert _solve_text(row, 50.0) == "chunk: chained, worst tip within 50 mm"
    row = {"chunk_solve": "unchained", "chunk_resolved": True, "chunk_tip_err_mm_max": 75.8}
    assert _solve_text(row, 50.0) == "chunk: chained > 50 mm -> unchained kept (still over)"
    row = {"chunk_solve": "unchained", "chunk_resolved": True, "chunk_tip_err_mm_max": 8.0}
    assert _solve_text(row, 50.0) == "chunk: chained > 50 mm -> unchained kept"
    row = {"chunk_solve": "chained", "chunk_resolved": True, "chunk_tip_err_mm_max": 80.0}
    assert "unchained no better" in _solve_text(row, 50.0)


def test_a_first_train_run_on_a_fresh_fixture_says_what_it_made_not_that_stats_were_stale(tmp_path, capsys):
    """`train.py --config debug_cloak` on a new machine makes the fixture, then the stats of its own split:
    one plain sentence, not a stale-statistics notice about a split the user never chose."""
    from cloak_jax import train
    from cloak_jax.train.loop import _loader_data

    cfg = train.get_config("debug_cloak").replace(dataset_dir=str(tmp_path / "data"))
    assert cfg.make_fixture
    _loader_data(cfg, cfg.model_config())
    out = capsys.readouterr().out
    assert f"made the synthetic fixture at {tmp_path / 'data'}" in out and f"val_fraction {cfg.val_fraction}" in out
    assert "recomputed" not in out
    _loader_data(cfg, cfg.model_config())  # the second run finds everything current and says nothing
    assert "norm stats" not in capsys.readouterr().out
