"""Closed-loop evaluation in simulation (`cloak_jax.sim`): a policy on the paper's four tasks, on any embodiments.

    # the oracle (source expert retargeted to each robot) and the floor, on all 4 robots x 4 tasks x 12 trials
    python experiments/evaluate.py --run oracle --out out/eval/oracle --workers 2
    python experiments/evaluate.py --run still --out out/eval/still --workers 2
    # a trained run (a --checkpoint-dir of experiments/train.py) on two robots
    python experiments/evaluate.py --run out/train/debug_cloak --embodiments franka_robotiq franka_umi --out out/eval/debug
    # a policy server (experiments/serve_policy.py) through the wire, on the robot it serves
    python experiments/evaluate.py --server ws://127.0.0.1:8000 --out out/eval/served
    # one table + bar figure over several evaluations
    python experiments/evaluate.py --combine out/eval/oracle out/eval/still --out out/eval/summary

Writes to --out: results.jsonl (one line per trial: trial, task, embodiment, method, prompt,
stages with the step each was first reached, highest, progression, success, steps, queries, wall
time, policy_s: the wall time of the batched policy calls it took part in, first_query_s: the
batch's first call, compiles included; the run ends by printing their medians per embodiment), table.md / table.csv (progression and success, mean +- SEM %, per task and task-averaged,
the paper's layout), bars.png (task-averaged progression per embodiment x method, SEM bars),
filmstrips/<embodiment>_<task>.png (the first trial of each: wrist above exterior, keyframes over
time), manifest.json (what was run). A killed run continues with --resume (finished trials are
kept); an --out holding results is refused unless --resume (same run) or --overwrite.

Trials: the shipped test set (`--trials test`, 12 per task, seed 0), `--trials validation` for any
tuning, or a JSON file; `--trials-per-task 50` generates more from the same seed; `--first K`
runs the first K per task. Trials run in parallel over `--workers` processes (MuJoCo releases
the GIL; each process compiles its retargeting once per embodiment, ~1-2 min on a CPU core), jobs
of one embodiment kept together; within a process `--batch B` environments run in lockstep
against one batched policy call (`cloak_jax.sim.rollout.run_batch`): for a trained run, one
`Policy.infer_batch` per control query runs the mask render, the model and the retargeting of all
B environments at once, padded to B rows (finished environments take no steps; their rows are
filled so that each piece compiles once per embodiment).

Cost (measured on the 2-core CPU, shared): a source oracle trial ~1-3 s after ~15 s of IK
compilation per process; a target's first trial ~100-150 s (retargeting compiles), then ~3-15 s;
a still trial runs all 900 steps (~6 ms of physics per step).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
import traceback
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import cloak_jax  # noqa: E402,F401  (CPU XLA flag before jax)
from cloak_jax import robots  # noqa: E402
from cloak_jax.runs import WEIGHTS_DIR, WEIGHTS_INDEX  # noqa: E402
from cloak_jax.sim import report, trials as trials_mod  # noqa: E402
from cloak_jax.sim.env import MAX_STEPS  # noqa: E402
from cloak_jax.sim.rollout import OPEN_LOOP_HORIZON  # noqa: E402
from cloak_jax.sim.tasks import TASKS, check_task  # noqa: E402

RESULTS, MANIFEST = "results.jsonl", "manifest.json"
REFERENCE = ("oracle", "still")


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", help="a training run's checkpoint dir, or 'oracle' / 'still'")
    p.add_argument("--server", help="a policy server's ws://host:port instead of --run: the trials run on the "
                   "robot it serves, one connection (one episode) per environment")
    p.add_argument("--api-key", default=os.environ.get("CLOAK_SERVE_API_KEY"), help="the --server's API key")
    p.add_argument("--combine", nargs="+", help="evaluation dirs to merge into one table + figure (no trials run)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--embodiments", nargs="+", default=None, help=f"default: all ({', '.join(robots.names())})")
    p.add_argument("--tasks", nargs="+", default=list(TASKS), help=f"default: {' '.join(TASKS)}")
    p.add_argument("--trials", default="test", help="'test' (default), 'validation' or a trials JSON file")
    p.add_argument("--trials-per-task", type=int, default=None, help="more trials per task from the same seed")
    p.add_argument("--first", type=int, default=None, help="only the first K trials of each task")
    p.add_argument("--horizon", type=int, default=OPEN_LOOP_HORIZON, help="open-loop horizon (steps per query)")
    p.add_argument("--max-steps", type=int, default=MAX_STEPS, help="steps per trial (15 Hz)")
    p.add_argument("--method", default=None, help="method label (default: 'oracle', 'still' or the run dir's name)")
    p.add_argument("--workers", type=int, default=0, help="processes running trials (0: this one)")
    p.add_argument("--batch", type=int, default=1, help="environments in lockstep per process, one batched "
                   "policy call for all (a trained run: one Policy.infer_batch, padded to this many rows)")
    p.add_argument("--no-filmstrips", action="store_true", help="skip the filmstrip PNGs")
    p.add_argument("--no-state", action="store_true", help="a trained run's prompts without the state "
                   "(Policy(state_tokens=False); only for a run trained with --state-dropout p > 0)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help="continue a killed run in --out (same run only)")
    g.add_argument("--overwrite", action="store_true", help="delete --out's results first")
    a = p.parse_args(argv)
    if sum(x is not None for x in (a.run, a.server, a.combine)) != 1:
        p.error("give exactly one of --run, --server or --combine")
    return a


def check_run(run: str) -> None:
    """A run dir must hold run.json and at least one checkpoint step, or exported evaluation weights."""
    if run in REFERENCE:
        return
    path = Path(run)
    if not path.is_dir():
        raise SystemExit(f"--run {run}: not a directory, nor one of {REFERENCE}")
    if not (path / "run.json").is_file():
        raise SystemExit(f"--run {run}: no run.json, so not a training run's checkpoint dir (pass the "
                         f"--checkpoint-dir of experiments/train.py, e.g. out/train/<config>)")
    if (path / WEIGHTS_DIR / WEIGHTS_INDEX).is_file():  # exported evaluation weights (export_weights.py)
        return
    if not any(c.is_dir() and c.name.isdigit() for c in path.iterdir()):
        raise SystemExit(f"--run {run}: a training run without any checkpoint yet (no step folder, no exported "
                         f"{WEIGHTS_DIR}/{WEIGHTS_INDEX}); train it first")


def server_metadata(a) -> dict:
    """The --server's metadata (it must answer, and be a cloak-jax policy server)."""
    import websockets

    from cloak_jax.serving.client import PolicyClient, ServerError

    try:
        with PolicyClient(a.server, api_key=a.api_key, timeout=30) as c:
            meta = dict(c.metadata)
    except (OSError, ServerError, TimeoutError, websockets.exceptions.WebSocketException) as e:
        raise SystemExit(f"--server {a.server}: no policy server answered ({type(e).__name__}: {e}); start one with "
                         f"experiments/serve_policy.py, or check the address and --api-key") from None
    if meta.get("server") != "cloak-jax" or "target" not in meta:
        raise SystemExit(f"--server {a.server}: not a cloak-jax policy server (metadata {sorted(meta)}); the "
                         f"simulator needs its qpos_actions replies")
    return meta


def load_trials(a) -> tuple[list[dict], str]:
    for flag, v in (("--trials-per-task", a.trials_per_task), ("--first", a.first)):
        if v is not None and v < 1:
            raise SystemExit(f"{flag} {v}: give a positive number (or leave it out)")
    if a.trials in ("test", "validation"):
        ts, name = trials_mod.standard(a.trials, a.trials_per_task), a.trials
    else:
        if a.trials_per_task is not None:
            raise SystemExit(f"--trials-per-task is for the standard sets (test, validation); {a.trials} is a "
                             "file and holds its own trials")
        try:
            ts = trials_mod.load(a.trials)
        except (ValueError, OSError) as e:
            raise SystemExit(f"--trials {a.trials}: {e}") from None
        name = str(Path(a.trials).resolve())
    ts = [t for t in ts if t["task"] in a.tasks]
    if a.first is not None:
        ts = [t for t in ts if t["index"] < a.first]
    return ts, name


def _policy(run: str, emb, horizon: int, batch: int = 1, state_tokens: bool = True):
    from cloak_jax.sim.env import mount_pose
    from cloak_jax.sim.policies import Oracle, Still

    if run == "oracle":
        return Oracle(emb, mount_pose(emb), horizon)
    if run == "still":
        return Still(horizon)
    import numpy as np

    from cloak_jax.policy import Policy  # deployment code; the sim never imports training

    T = mount_pose(emb)
    return Policy.load(run, emb, T_src_trg=None if np.allclose(T, np.eye(4)) else T, pad_batch=batch,
                       state_tokens=state_tokens)


def _batched(run: str, emb, horizon: int, n: int, batch: int, cache: dict, state_tokens: bool = True,
             api_key: str | None = None):
    """A policy with the batched protocol (`cloak_jax.sim.rollout`) for n <= batch environments of
    `emb`: the reference policies as independent copies (cheap), a trained run as one `Policy`
    (built once per embodiment, its batched calls padded to `batch` rows: one compile)."""
    from cloak_jax.sim.rollout import Batch

    key = emb.name
    if run.startswith(("ws://", "wss://")):  # a server: one connection per environment (its own episode)
        from cloak_jax.serving.client import RemotePolicy

        pool = cache.setdefault(key, [])
        while len(pool) < n:
            pool.append(RemotePolicy(run, api_key=api_key))
        return Batch(pool[:n])
    if run in REFERENCE:
        pool = cache.setdefault(key, [])
        while len(pool) < n:
            pool.append(_policy(run, emb, horizon))
        return Batch(pool[:n])
    if key not in cache:
        cache[key] = _policy(run, emb, horizon, batch, state_tokens)
    return cache[key]


def time_split(recs: list[dict]) -> str:
    """Where the trials' wall time went, per embodiment (medians over trials): the batched policy
    calls (the first one, which compiles, apart) and the rest (simulation, rendering, stages)."""
    import numpy as np

    lines = ["time split (median per trial): embodiment, wall s, policy calls s (first call s), rest s"]
    for emb in sorted({r["embodiment"] for r in recs if "policy_s" in r}):
        rs = [r for r in recs if r["embodiment"] == emb and "policy_s" in r]
        wall, pol, first = (float(np.median([r[k] for r in rs])) for k in ("wall_s", "policy_s", "first_query_s"))
        lines.append(f"  {emb}: {wall:.1f}, {pol:.1f} ({first:.1f}), {wall - pol:.1f}")
    return "\n".join(lines)


def groups(jobs: list, batch: int) -> list[list]:
    """Consecutive jobs of one embodiment, at most `batch` per group (filmstrip jobs included:
    keyframes are kept per environment)."""
    out: list[list] = []
    for j in jobs:
        g = out[-1] if out else None
        if g and len(g) < batch and g[0][0] == j[0]:
            g.append(j)
        else:
            out.append([j])
    return out


def run_jobs(jobs: list[tuple[str, dict, bool]], spec: dict, out: Path, put) -> None:
    """Run (embodiment, trial, filmstrip?) jobs, `spec["batch"]` environments in lockstep at a
    time, `put(record)` after each group."""
    cache: dict = {}
    try:
        _run_groups(jobs, spec, out, put, cache)
    finally:  # a server's connections (RemotePolicy) end with the jobs, not with the process
        for pool in cache.values():
            for p in pool if isinstance(pool, list) else ():
                if hasattr(p, "close"):
                    p.close()


def _run_groups(jobs: list, spec: dict, out: Path, put, cache: dict) -> None:
    from cloak_jax.sim.env import SimEnv
    from cloak_jax.sim.rollout import run_batch

    for group in groups(jobs, spec["batch"]):
        name = group[0][0]
        emb = robots.load(name)
        policy = _batched(spec["run"], emb, spec["horizon"], len(group), spec["batch"], cache,
                          spec.get("state_tokens", True), spec.get("api_key"))
        envs = [SimEnv(emb, trial) for _, trial, _ in group]
        try:
            recs = run_batch(envs, policy, spec["horizon"], spec["max_steps"], keyframes=[f for *_, f in group])
        finally:
            for env in envs:
                env.close()
        for rec, (_, _, film) in zip(recs, group):
            rec["method"] = spec["method"]
            if film:
                from cloak_jax.figures import sim as figure

                figure.filmstrip(rec, out / "filmstrips" / f"{name}_{rec['task']}.png")
                del rec["frames"]
            put(rec)


def _worker(args) -> None:
    jobs, spec, out, queue = args
    try:
        run_jobs(jobs, spec, Path(out), queue.put)
    except Exception:  # noqa: BLE001 - reported to the parent, which stops
        queue.put({"error": traceback.format_exc()})


def chunks(jobs: list, workers: int) -> list[list]:
    """Split jobs into about `workers` lists, each of one embodiment (its compiles reused)."""
    by_emb: dict = {}
    for j in jobs:
        by_emb.setdefault(j[0], []).append(j)
    per = max(1, -(-workers // max(len(by_emb), 1)))  # lists per embodiment
    out = []
    for js in by_emb.values():
        k = min(per, len(js))
        out += [js[i::k] for i in range(k)]
    return out


def prepare_out(out: Path, manifest: dict, a) -> list[dict]:
    """Check --out against this run (nothing written yet); returns the records to keep."""
    old = json.loads((out / MANIFEST).read_text()) if (out / MANIFEST).is_file() else None
    records = report.read_jsonl(out / RESULTS) if (out / RESULTS).is_file() else []
    if a.overwrite:
        return []
    if records or old is not None:
        if not a.resume:
            raise SystemExit(f"{out} holds results ({len(records)} trials) of a run: pass --resume to continue "
                             f"it or --overwrite to replace them, or pick another --out")
        if old is not None and old != manifest:
            diff = {k: (old.get(k), manifest.get(k)) for k in manifest if old.get(k) != manifest.get(k)}
            raise SystemExit(f"--resume: {out} holds another run's results (differs in {diff}); use --overwrite "
                             f"or another --out")
    return records


def write_summary(records: list[dict], out: Path) -> None:
    from cloak_jax.figures import sim as figure

    s = report.summarize(records)
    (out / "table.md").write_text(report.markdown(s))
    (out / "table.csv").write_text(report.csv(s))
    figure.bars({k: row["progression"]["average"][:2] for k, row in s.items()}, out / "bars.png")


def main(argv=None) -> None:
    a = parse(argv)
    out = Path(a.out)
    if a.combine:
        records, seen = [], {}
        if (out / RESULTS).is_file() or (out / MANIFEST).is_file():
            raise SystemExit(f"--combine: {out} is an evaluation's own folder (it holds {RESULTS} / {MANIFEST}); "
                             f"write the combined table to another --out")
        if (out / "table.md").is_file() and not a.overwrite:
            raise SystemExit(f"--combine: {out} already holds a table; pass --overwrite to replace it")
        for d in a.combine:
            rs = report.read_jsonl(Path(d) / RESULTS)
            if not rs:
                raise SystemExit(f"--combine {d}: no {RESULTS} there")
            for r in rs:
                key = (r["embodiment"], r["method"], r["trial"])
                if key in seen:
                    raise SystemExit(f"--combine: trial {key[2]} of {key[1]} on {key[0]} is in both {seen[key]} and "
                                     f"{d}; combine each evaluation once (or give one of them another --method)")
                seen[key] = d
            records += rs
        out.mkdir(parents=True, exist_ok=True)
        write_summary(records, out)
        print(report.markdown(report.summarize(records)))
        return
    # ---- validate everything before writing anything
    served = server_metadata(a) if a.server else None
    embs = a.embodiments or ([served["target"]] if served else robots.names())
    try:
        for e in embs:
            robots.description_path(e)
        for t in a.tasks:
            check_task(t)
    except (ValueError, OSError) as e:
        raise SystemExit(str(e)) from None
    if served and embs != [served["target"]]:
        raise SystemExit(f"--server {a.server} serves {served['target']}, so it runs on that robot only; drop "
                         f"--embodiments {' '.join(embs)} (or start a server for each robot)")
    if served:
        a.server = a.server if a.server.startswith(("ws://", "wss://")) else f"ws://{a.server}"  # as PolicyClient
        a.run = a.server
    else:
        check_run(a.run)
    if a.no_state:
        if a.run in REFERENCE or served:
            raise SystemExit(f"--no-state is for a trained run, not {a.run!r} (a server sets it when it starts)")
        from cloak_jax.policy.runtime import check_state_tokens
        from cloak_jax.runs import read_run

        try:
            check_state_tokens(read_run(a.run), False)
        except ValueError as e:
            raise SystemExit(f"--no-state: {a.run}: {e}") from None
    if a.horizon < 1 or a.max_steps < 1 or a.batch < 1:
        raise SystemExit("--horizon, --max-steps and --batch must be >= 1")
    trials, trials_name = load_trials(a)
    if served:
        method = a.method or f"server_{served.get('variant') or 'policy'}"
        run_id = a.server
    else:
        method = a.method or (a.run if a.run in REFERENCE else Path(a.run).resolve().name)
        run_id = a.run if a.run in REFERENCE else str(Path(a.run).resolve())
    manifest = {"method": method, "run": run_id,
                "trials": trials_name, "trial_version": trials_mod.VERSION, "trials_per_task": a.trials_per_task,
                "horizon": a.horizon, "max_steps": a.max_steps}
    if a.no_state:  # (absent otherwise: earlier manifests still match on --resume)
        manifest["state_tokens"] = False
    if served:  # what the server said it serves (no key)
        manifest["server"] = {k: served.get(k) for k in ("target", "source", "variant", "action_horizon")}
    records = prepare_out(out, manifest, a)
    t_start = time.time()

    def start_out():
        """--out is written when the first trial has finished (a policy that fails to load or run leaves
        it as it was): the old results go (--overwrite), then the manifest and the records kept."""
        if a.overwrite and out.exists():
            for name in (RESULTS, MANIFEST, "table.md", "table.csv", "bars.png"):
                (out / name).unlink(missing_ok=True)
            for png in (out / "filmstrips").glob("*.png"):  # the old run's (this run's may already be there)
                if png.stat().st_mtime < t_start:
                    png.unlink()
        out.mkdir(parents=True, exist_ok=True)
        (out / MANIFEST).write_text(json.dumps(manifest, indent=1))
        (out / RESULTS).write_text("".join(json.dumps(r) + "\n" for r in records))  # drops a torn last line

    done = {(r["embodiment"], r["trial"]) for r in records}
    first = {}
    for t in trials:
        first.setdefault(t["task"], t["id"])
    jobs = [(e, t, not a.no_filmstrips and t["id"] == first[t["task"]]) for e in embs for t in trials
            if (e, t["id"]) not in done]
    spec = {"run": a.run, "horizon": a.horizon, "max_steps": a.max_steps, "method": method, "batch": a.batch,
            "state_tokens": not a.no_state, "api_key": a.api_key}
    print(f"{method}: {len(jobs)} trials to run ({len(done)} done) on {', '.join(embs)}; results in {out}")

    from tqdm import tqdm

    bar = tqdm(total=len(jobs), desc=f"evaluate {method}")
    t0 = time.perf_counter()
    if not jobs:
        start_out()
    f = None
    try:
        def put(rec):
            nonlocal f
            if "error" in rec:
                raise RuntimeError("a worker failed:\n" + rec["error"])
            if f is None:
                start_out()
                f = open(out / RESULTS, "a")
            f.write(json.dumps(rec) + "\n")
            f.flush()
            records.append(rec)
            bar.set_postfix_str(f"{rec['embodiment']} {rec['trial']} {rec['highest']}/{rec['n_stages']}")
            bar.update()

        if a.workers > 0 and jobs:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")
            with ctx.Manager() as mgr:
                q = mgr.Queue()
                parts = chunks(jobs, a.workers)
                with ctx.Pool(min(a.workers, len(parts))) as pool:
                    res = pool.map_async(_worker, [(p, spec, str(out), q) for p in parts])
                    for _ in range(len(jobs)):
                        put(q.get())
                    res.get()
        else:
            run_jobs(jobs, spec, out, put)
    finally:
        if f is not None:
            f.close()
        bar.close()
    write_summary(records, out)
    print(f"{len(jobs)} trials in {time.perf_counter() - t0:.0f} s")
    print(time_split(records[len(done):]))
    print(report.markdown(report.summarize(records)))


if __name__ == "__main__":
    sys.exit(main())
