"""experiments/evaluate.py: clear refusals before anything is written, results, tables, resume."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from cloak_jax.sim import trials

_spec = importlib.util.spec_from_file_location("evaluate", Path(__file__).parents[2] / "experiments" / "evaluate.py")
evaluate = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(evaluate)

QUICK = ["--run", "still", "--embodiments", "franka_robotiq", "--tasks", "pick_place", "move", "--first", "1",
         "--batch", "2",
         "--max-steps", "16"]


@pytest.mark.parametrize("args, message", [
    (["--run", "still", "--tasks", "folding"], "unknown task 'folding'"),
    (["--run", "still", "--embodiments", "franka_umii"], "Did you mean 'franka_umi'"),
    (["--run", "RUN"], "no run.json"),
    (["--run", "still", "--trials", "OLD"], "version"),
    (["--run", "still", "--no-state"], "for a trained run"),
    (["--run", "still", "--trials", "MISSING"], "--trials .*missing.json: .*No such file"),
    (["--run", "still", "--trials-per-task", "0"], "--trials-per-task 0: give a positive number"),
    (["--run", "still", "--first", "0"], "--first 0: give a positive number"),
    (["--run", "still", "--trials", "OLD", "--trials-per-task", "5"], "for the standard sets"),
    (["--server", "ws://127.0.0.1:9"], "no policy server answered"),
])
def test_bad_input_is_refused_before_writing(tmp_path, args, message):
    run = tmp_path / "run"
    run.mkdir()
    old = trials.save(tmp_path / "old.json", trials.make_trials(3, 1), 3, 1)
    doc = json.loads(old.read_text())
    doc["version"] = 0
    old.write_text(json.dumps(doc))
    args = [str(run) if a == "RUN" else str(old) if a == "OLD" else str(tmp_path / "missing.json") if a == "MISSING"
            else a for a in args]
    out = tmp_path / "out"
    with pytest.raises(SystemExit, match=message):
        evaluate.main(args + ["--out", str(out)])
    assert not out.exists()
    (run / "run.json").write_text("{}")
    if "RUN" in args or str(run) in args:
        with pytest.raises(SystemExit, match="without any checkpoint"):
            evaluate.main(args + ["--out", str(out)])
        (run / "weights").mkdir()  # exported evaluation weights (export_weights.py) are a run too
        (run / "weights" / "index.json").write_text("{}")
        evaluate.check_run(str(run))


def test_no_state_is_refused_for_a_run_trained_with_its_state_always(tmp_path):
    from cloak_jax.train import get_config
    from cloak_jax.train.checkpoint import prepare_dir

    run = tmp_path / "run"
    prepare_dir(get_config("debug_cloak").replace(checkpoint_dir=str(run)))  # state_dropout = 0
    (run / "weights").mkdir()
    (run / "weights" / "index.json").write_text("{}")
    out = tmp_path / "out"
    with pytest.raises(SystemExit, match="trained with state_dropout = 0"):
        evaluate.main(["--run", str(run), "--no-state", "--out", str(out)])
    assert not out.exists()


def test_results_tables_resume_and_refusal(tmp_path):
    out = tmp_path / "eval"
    evaluate.main(QUICK + ["--out", str(out)])
    recs = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert [(r["trial"], r["method"], r["highest"], r["steps"]) for r in recs] == [
        ("pick_place/000", "still", 0, 16), ("move/000", "still", 0, 16)]
    assert {"stages", "success", "wall_s", "embodiment", "task"} <= set(recs[0])
    for f in ("table.md", "table.csv", "bars.png", "filmstrips/franka_robotiq_pick_place.png"):
        assert (out / f).is_file()
    assert "| franka_robotiq | still | 0.0 ± 0.0 | 0.0 ± 0.0 | 0.0 ± 0.0 |" in (out / "table.md").read_text()
    with pytest.raises(SystemExit, match="--resume"):  # results there: refused without a flag
        evaluate.main(QUICK + ["--out", str(out)])
    with pytest.raises(SystemExit, match="another run"):  # another run's results: not resumable
        evaluate.main(QUICK[:-1] + ["20", "--out", str(out), "--resume"])
    # a killed run: one record lost and a torn line; --resume redoes only the missing trial
    lines = (out / "results.jsonl").read_text().splitlines()
    (out / "results.jsonl").write_text(lines[0] + "\n" + lines[1][:20])
    evaluate.main(QUICK + ["--out", str(out), "--resume"])
    again = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert [r["trial"] for r in again] == ["pick_place/000", "move/000"] and again[0] == recs[0]
    evaluate.main(QUICK + ["--out", str(out), "--overwrite"])  # this run's filmstrips kept, the old ones replaced
    assert len((out / "results.jsonl").read_text().splitlines()) == 2
    assert (out / "filmstrips" / "franka_robotiq_pick_place.png").is_file()


def test_a_run_that_fails_to_load_leaves_out_untouched(tmp_path):
    """check_run passes (run.json, a step folder) but the policy cannot load: --out is not created, so a
    plain re-run after fixing the run is not refused; --overwrite keeps the old results until a trial ends."""
    run = tmp_path / "run"
    (run / "3").mkdir(parents=True)
    (run / "run.json").write_text("{}")
    out = tmp_path / "out"
    args = ["--run", str(run), "--embodiments", "franka_robotiq", "--tasks", "move", "--first", "1", "--max-steps", "8"]
    with pytest.raises(Exception):  # noqa: B017  (whatever loading an empty run raises)
        evaluate.main(args + ["--out", str(out)])
    assert not out.exists()
    evaluate.main(QUICK + ["--out", str(out)])
    before = (out / "results.jsonl").read_text()
    with pytest.raises(Exception):  # noqa: B017
        evaluate.main(args + ["--out", str(out), "--overwrite"])
    assert (out / "results.jsonl").read_text() == before


def test_combine_refuses_an_evaluation_folder_and_duplicate_trials(tmp_path):
    a = tmp_path / "a"
    evaluate.main(QUICK + ["--out", str(a), "--no-filmstrips"])
    with pytest.raises(SystemExit, match="evaluation's own folder"):
        evaluate.main(["--combine", str(a), "--out", str(a)])
    with pytest.raises(SystemExit, match="is in both"):
        evaluate.main(["--combine", str(a), str(a), "--out", str(tmp_path / "t")])
    evaluate.main(["--combine", str(a), "--out", str(tmp_path / "t")])
    with pytest.raises(SystemExit, match="--overwrite"):
        evaluate.main(["--combine", str(a), "--out", str(tmp_path / "t")])
    evaluate.main(["--combine", str(a), "--out", str(tmp_path / "t"), "--overwrite"])
