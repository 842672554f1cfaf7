"""Source-robot demonstrations of the simulator's four tasks, in DROID's LeRobot layout.

Each episode is one trial of `cloak_jax.sim` (the scenes, physics, holding rule and cameras the
evaluation uses: a policy trained on these is in distribution on the source), generated from
trial seed `sim.trials.DATA_SEED_BASE + seed` (disjoint from the test and validation trials) and
executed closed loop by the scripted expert (`sim.policies.Oracle` on the source), recorded at
every 15 Hz step until the task's final stage (or 900 steps):

  * state  `observation.state`  the executed arm joints + gripper g (0 = open), [8]
  * action `action`             the joint-position target sent at that step (clipped to the
                                joint limits) + the commanded g, [8]
  * images the wrist camera (at this episode's true T_ee_cam: the nominal pose perturbed as in
           `synthetic.perturbed_camera`) and the exterior camera, 180 x 320
  * `camera_extrinsics.wrist_left` / `observation.state.cartesian_position`: the camera and the
           flange poses in the base frame (DROID's), `is_episode_successful` from the stage detector.

Corrections (DART-style noise injection): in a share `noise_prob` of the episodes the arm
executes the expert's targets plus Gaussian noise (`noise_rad` per joint, fresh every step, arm
joints only), while the recorded action stays the expert's clean target. The policy so sees
states off the expert's path labelled with the way back to it. Episodes whose task then fails are
labelled failed (and skipped by the reader), as are any the expert itself fails.

Gripper slips (recovery from an early close): in a share `slip_prob` of the episodes (fewer
where the approach is too short for one; the episode's "slip" says which) the gripper is
commanded closed for `SLIP_STEPS` steps of the approach, starting at least `SLIP_START` steps in
and ending at least `SLIP_CLEARANCE` steps before the expert's own close, so the fingers close
on nothing and have time to reopen; the recorded gripper action stays the expert's (open). The
slip is drawn from its own random stream, so an episode's arm noise is the same with or without
one. The policy so sees the state a premature close produces (fingers fully shut, g = 1,
holding nothing), which the expert alone never reaches, labelled with the way out of it: open
again. A policy trained without it closed early and never reopened (docs/sim_benchmark.md,
attempt 2).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from cloak_jax import robots, transforms as tf
from cloak_jax.data.lerobot import Layout
from cloak_jax.data.synthetic import perturbed_camera, write_dataset


NOISE_PROB = 0.5  # share of the episodes executed with noise
NOISE_RAD = 0.02  # per-joint standard deviation of that noise, rad
SLIP_PROB = 0.5  # share of the episodes with one gripper slip
SLIP_STEPS = (6, 12)  # its length in steps, uniform over this closed range
SLIP_START = 4  # the earliest step it starts at
SLIP_CLEARANCE = 12  # steps between its end and the expert's own close (the fingers reopen in 5)


class _Perturbed:
    """The expert executed with arm noise and an optional gripper slip; `clean` holds what it meant.

    sigma: the arm noise's per-joint std (0: none), drawn from `rng`; slip_rng: None (no slip) or
    the stream a slip window (module docstring) is drawn from at the first query, once the
    expert's plan (and so its first close) is known. The two streams are separate, so an
    episode's arm noise is the same with and without a slip. horizon: the steps the rollout
    executes of each chunk (its open-loop horizon); the window is counted in executed steps.
    """

    needs_images = False

    def __init__(self, policy, arm_qadr, grip_qadr, q_closed, sigma: float, rng: np.random.Generator,
                 slip_rng: np.random.Generator | None, horizon: int):
        self.policy, self.arm, self.grip, self.sigma, self.rng = policy, np.asarray(arm_qadr), np.asarray(grip_qadr), float(sigma), rng
        self.q_closed = np.asarray(q_closed, np.float64)[self.grip]  # the finger joints fully closed
        self.slip_rng, self.horizon = slip_rng, int(horizon)
        self.reset()

    def reset(self) -> None:
        self.policy.reset()
        self.clean: list[np.ndarray] = []
        self.t = 0  # steps executed before the current chunk
        self.window: tuple[int, int] | None = None  # the slip's steps [start, end), None: no slip

    def _draw_window(self, env) -> tuple[int, int] | None:
        # the plan's close is the earliest the executed close can come (the oracle's waits only delay it)
        g = np.array([env.g_of_q(q) for q in self.policy.plan])
        closes = np.flatnonzero(g > 0.5)
        n = int(self.slip_rng.integers(SLIP_STEPS[0], SLIP_STEPS[1] + 1))
        last_start = (int(closes[0]) if len(closes) else len(g)) - SLIP_CLEARANCE - n
        if last_start < SLIP_START:
            return None  # the approach is too short for a slip that reopens in time
        start = int(self.slip_rng.integers(SLIP_START, last_start + 1))
        return start, start + n

    def infer(self, obs: dict):
        out = self.policy.infer(obs)
        if self.slip_rng is not None and self.window is None and self.t == 0:
            self.window = self._draw_window(obs["sim"])
        clean = np.asarray(out.actions, np.float64)
        noisy = clean.copy()
        if self.sigma > 0:
            noisy[:, self.arm] += self.rng.normal(0.0, self.sigma, (len(clean), len(self.arm)))
        if self.window is not None:
            steps = self.t + np.arange(len(clean))
            sel = (steps >= self.window[0]) & (steps < self.window[1])
            noisy[np.ix_(sel, self.grip)] = self.q_closed
        self.t += min(len(clean), self.horizon)
        self.clean = list(clean)  # the loop executes this chunk's steps in order, next()'ing these
        return dataclasses.replace(out, actions=noisy)


def make_episode(task: str, seed: int, index: int, cam_trans: float = 0.005, cam_rot_deg: float = 2.0,
                 noise_prob: float = NOISE_PROB, noise_rad: float = NOISE_RAD, slip_prob: float = SLIP_PROB) -> dict:
    """Demonstration `index` of `task` in a dataset seeded `seed` (same dict as `synthetic.make_episode`
    plus "record": the stage detector's result, "noise_rad": the execution noise, 0 if none, and
    "slip": the gripper slip's steps [start, end), None if none)."""
    from cloak_jax.sim import trials
    from cloak_jax.sim.env import SimEnv
    from cloak_jax.sim.policies import Oracle
    from cloak_jax.sim.rollout import OPEN_LOOP_HORIZON, run_episode
    from cloak_jax.sim.tasks import TASKS

    src = robots.load(robots.SOURCE)
    trial = trials.make_trial(task, trials.DATA_SEED_BASE + seed, index)
    rng = np.random.default_rng([seed, TASKS.index(task), index, 7])
    env = SimEnv(src, trial, T_ee_cam=perturbed_camera(src, rng, cam_trans, cam_rot_deg))
    rows = {k: [] for k in ("state", "action", "wrist", "exterior", "ee", "cam")}
    arm = src.arm_qadr
    sigma = noise_rad if rng.random() < noise_prob else 0.0
    # the slip has its own stream: the arm noise (from rng) is the same with or without one
    slip = np.random.default_rng([seed, TASKS.index(task), index, 11])
    policy = _Perturbed(Oracle(src), arm, src.gripper_qadr, src.qpos(src.arm_home(), 1.0), sigma, rng,
                        slip if slip.random() < slip_prob else None, OPEN_LOOP_HORIZON)

    def record(env: SimEnv, executed: np.ndarray) -> None:
        a = policy.clean.pop(0)  # the expert's target for this step (executed: it plus the noise)
        obs = env.observe()
        lo, hi = src.arm_range[:, 0], src.arm_range[:, 1]
        rows["state"].append(np.r_[env.arm, env.g])
        rows["action"].append(np.r_[np.clip(a[arm], lo, hi), env.g_of_q(a)])
        rows["wrist"].append(obs["wrist"])
        rows["exterior"].append(obs["exterior"])
        T_ee = env.T_world_ee()
        rows["ee"].append(tf.T_to_pose6(T_ee))
        rows["cam"].append(tf.T_to_pose6(T_ee @ env.T_ee_cam))

    try:
        rec = run_episode(env, policy, horizon=OPEN_LOOP_HORIZON, on_step=record)
    finally:
        env.close()
    lay = Layout()
    n = len(rows["state"])
    prompt = trial["prompt"]
    columns = {
        lay.state: np.asarray(rows["state"], np.float32), lay.action: np.asarray(rows["action"], np.float32),
        lay.ee_pose: np.asarray(rows["ee"], np.float64), lay.wrist_extrinsics: np.asarray(rows["cam"], np.float64),
        lay.success: np.full(n, rec["success"]), lay.instructions[0]: np.full(n, prompt),
        lay.instructions[1]: np.full(n, prompt.lower()), lay.instructions[2]: np.full(n, ""),
    }
    videos = {lay.wrist: np.stack(rows["wrist"]), lay.exterior[0]: np.stack(rows["exterior"])}
    return {"columns": columns, "videos": videos, "task": prompt, "T_ee_cam": env.T_ee_cam, "success": rec["success"],
            "record": rec, "noise_rad": sigma, "slip": policy.window}


def _one(job) -> dict:
    return make_episode(*job)


def generate(root: Path, n_per_task: int, seed: int = 0, tasks=None, workers: int = 0, progress: bool = True) -> Path:
    """Write n_per_task demonstrations of each task (default all four) to `root`, and norm stats."""
    from cloak_jax.sim.tasks import TASKS, check_task

    tasks = list(TASKS if tasks is None else tasks)
    for t in tasks:
        check_task(t)
    if seed < 0:
        raise ValueError(f"seed must be >= 0 (trial seeds {seed} + DATA_SEED_BASE stay clear of the test set)")
    jobs = [(t, seed, i) for i in range(n_per_task) for t in tasks]  # tasks interleaved (episode_trials inverts it)
    info = {"n_per_task": n_per_task, "seed": seed, "tasks": tasks}
    return write_dataset(root, _one, jobs, "sim", info, workers, progress)


def episode_trials(root: str | Path, episodes) -> list[dict]:
    """The simulator trials that episodes `episodes` of a `generate`d dataset at `root` started from.

    `generate` writes job e as episode e, the jobs interleaving the tasks: task `tasks[e % T]`,
    trial index `e // T`, trial seed `DATA_SEED_BASE + seed`. Each episode's recorded prompt is
    checked against its trial's, so a dataset of another generator version is refused."""
    import json

    from cloak_jax.data.lerobot import read_meta
    from cloak_jax.sim import trials

    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text()).get("sim")
    if info is None:
        raise ValueError(f"{root} is not a make_dataset.py --sim dataset (meta/info.json has no 'sim' entry)")
    tasks, seed = info["tasks"], info["seed"]
    prompts = {int(r["episode_index"]): str(r["tasks"][0]) for r in read_meta(root).episodes}
    out = []
    for e in (int(x) for x in episodes):
        trial = trials.make_trial(tasks[e % len(tasks)], trials.DATA_SEED_BASE + seed, e // len(tasks))
        if prompts.get(e) != trial["prompt"]:
            raise ValueError(f"{root} episode {e}: prompt {prompts.get(e)!r} is not its trial's {trial['prompt']!r} "
                             "(written by another version of the trial generator: regenerate the dataset)")
        out.append(trial)
    return out


__all__ = ["episode_trials", "generate", "make_episode"]
