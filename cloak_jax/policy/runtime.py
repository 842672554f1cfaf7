"""The runtime policy: one control step of a trained run on a target embodiment (paper §4: "we
mask the target end-effector the same way, without mask augmentations, and retarget the
proprioceptive state and actions through the two fingertips").

`Policy(run, graphdef, params, norm_stats, target)` is observation in, target actions out; it
reads nothing from disk but the tokenizer, and nothing of the training package. Its factory
`cloak_jax.policy.load(run_dir, target)` (= `Policy.load`, `factory.py`) reads a training run:
its run.json (`cloak_jax.runs.RunSpec`), EMA params if kept, the normalization statistics it
trained with. `policy.infer(obs)` is one control step on the target robot:

  1. state    `retarget.trg2src`: the source qpos whose two tips sit at the target's, warm-started
              from the previous step's (the first step: the target's own arm joints when both
              share the arm and base, else the source's home); the source's gripper g from it
  2. wrist    the TARGET's end-effector mask, rendered from its meshes, its joint state, the
              wrist camera's intrinsics and calibrated `T_ee_cam` straight into the letterboxed
              frame, dilated by the run's `mask_dilate_px`, cut to the image band and patch-voted
              over image pixels: `cloak_jax.wrist.WristFrame.construct`, the construction step
              validation runs (no roll-fill, no augmentation). Variant `nomask` (plain pi0.5)
              masks nothing
  3. model    prompt + the discretized, normalized source state -> tokens; an action chunk
              sampled (Euler steps from noise, prefix KV cache) and unnormalized: source arm
              joint-position targets + gripper g (**0 = open, 1 = closed**)
  4. actions  `retarget.src2trg`: the chunk's source tip poses -> target joint targets, chained
              from the target's current qpos. A chained chunk whose worst step leaves a tip
              further than `max_chunk_tip_err` (default 5 cm) from the chunk's is re-solved
              unchained (every step from the current qpos), and whichever of the two has the
              smaller worst-step residual is returned (`chunk_solve`, `chunk_resolved` say which)

When the target is the source itself (and on its base) steps 1 and 4 are the identity. A target
on another arm needs its mounting (`T_src_trg`, e.g. `retarget.mount_at_home`). The `overlap`
variant deploys like the others, with the deployed robot's own mask only (validation on the source
added the known targets' T(g), a training-time construction).

  obs     "wrist"    uint8 [h, w, 3]    the target's wrist image, any wide size (w >= h)
          "exterior" uint8 [h', w', 3]  one exterior camera
          "qpos"     float [nq_t]       the target's full qpos (fingers included;
                                        `target.qpos(arm_q, g)` builds it from arm joints + g)
          "prompt"   str
  output  `PolicyOutput` (numpy): `actions` [H, nq_t] target qpos targets, `arm` [H, na_t],
          `gripper` [H] the target's g, `source_actions` [H, na_s + 1], `source_state`
          [na_s + 1], `q_src` [nq_s], `wrist` [S, S, 3] uint8 (letterboxed, what the model saw),
          `wrist_mask` [S, S] bool, `patch_mask` [n] bool (True = never attended),
          `state_tip_err` (m) and `chunk_tip_err` [H] (m): how far retargeting left the tips (check
          them before executing: a chunk that jumps far between steps can leave the IK behind),
          `chunk_solve` "identity" (on the source) | "chained" | "unchained", `chunk_resolved`
          whether the chained solve was over `max_chunk_tip_err` and the unchained one was tried

Timing: after each `infer` / `infer_batch`, `policy.last_timing` holds its wall-clock ms per step
(`TIMING_PARTS`: check = validating the observations, trg2src, tokens, mask = render + patch vote
(waited for), model = exterior letterbox + the sampler up to the chunk on the host, src2trg = the
chunk's retargeting with its tip-residual checks and any re-solve, outputs) and their "total"; the
policy server sends them to clients as `policy_timing`.

Jitted pieces: the rasterizer (per image size), letterboxing, the sampler (`jax.jit` over
params, key and observation) and the retargeting solvers; the host code between them only
validates, tokenizes and normalizes. `infer` is one robot per call (no batch axis).

Batched (several environments against one model call, e.g. `cloak_jax.sim.rollout.run_batch`):

    pol.reset_batch(n)                          # n episodes, each with its own warm start and key
    outs = pol.infer_batch([obs_0, ..., obs_k], which=[i_0, ..., i_k])   # -> [PolicyOutput, ...]

`which` names the episode (0 .. n-1) of each observation (default 0 .. k): environments that
have finished are simply left out. One call runs steps 1-4 for all of them at once: one trg2src,
one mask render, one sampler call and one src2trg (plus one unchained re-solve of the batch when
some chunk needs it), each on the same number of rows every call — the observations padded with
copies of the first up to `pad_batch` rows (default: the n of `reset_batch`), padding rows'
results dropped — so each piece compiles once per batch size, not once per number of episodes
still running. Per episode it keeps what `reset` keeps for `infer`: the trg2src warm start and
the sampling key (`fold_in(key(seed), call)`, the episode's own call count), so episode i of a
batch gets the noise, state and actions a fresh `infer` episode with the same seed gets, up to
the float rounding of a batched computation (tests/test_policy.py states the tolerance). All
observations of one call must share one wrist image size and one exterior image size.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Bool, Float, UInt8

from cloak_jax import raster, retarget, robots
from cloak_jax import transforms as tf
from cloak_jax.data import normalization as nrm
from cloak_jax.letterbox import letterbox
from cloak_jax.model.tokenizer import PromptTokenizer, text_tokenizer
from cloak_jax.observation import model_observation
from cloak_jax.robots import Embodiment
from cloak_jax.runs import RunSpec
from cloak_jax.wrist import WristFrame, WristMasks

OBS_KEYS = ("wrist", "exterior", "qpos", "prompt")
MAX_CHUNK_TIP_ERR = 0.05  # m: a chained chunk's worst tip residual above this is re-solved unchained
FIRST_SOLVES = 6  # trg2src calls of an episode's first state (from a cold guess); later states: 1
TIMING_PARTS = ("check", "trg2src", "tokens", "mask", "model", "src2trg", "outputs")  # `Policy.last_timing`


class _Laps:
    """Wall-clock laps (ms) of one control step, one per step name (`Policy.last_timing`)."""

    def __init__(self):
        self.t = time.perf_counter()
        self.ms = {k: 0.0 for k in TIMING_PARTS}

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.ms[name] += 1e3 * (now - self.t)
        self.t = now

    def done(self) -> dict[str, float]:
        return {**self.ms, "total": sum(self.ms.values())}


_fold_in_rows = jax.jit(jax.vmap(jax.random.fold_in))  # row i: fold_in(keys[i], calls[i]), one dispatch


@dataclasses.dataclass(frozen=True)
class PolicyOutput:
    """One control step's result (module docstring for shapes)."""

    actions: np.ndarray  # [H, nq_t] target qpos targets (arm + fingers)
    arm: np.ndarray  # [H, na_t] the target's arm joint targets
    gripper: np.ndarray  # [H] the target's gripper g in [0, 1] (0 = open)
    source_actions: np.ndarray  # [H, na_s + 1] the model's chunk: source arm joints + g (raw units,
    #                               clipped to the source's joint limits and g to [0, 1])
    source_state: np.ndarray  # [na_s + 1] the state the model read: source arm joints + g
    q_src: np.ndarray  # [nq_s] the retargeted source qpos
    wrist: np.ndarray  # [S, S, 3] uint8 letterboxed wrist image
    wrist_mask: np.ndarray  # [S, S] bool rendered target mask (construction step)
    patch_mask: np.ndarray  # [n] bool, True = masked wrist patch
    state_tip_err: float  # m, worst tip of the source state against the target's tips (0 on the source)
    chunk_tip_err: np.ndarray  # [H] m, worst tip of each target action against the chunk's source tips
    chunk_solve: str = "identity"  # how `actions` were solved: "identity" (on the source), "chained", "unchained"
    chunk_resolved: bool = False  # the chained solve exceeded max_chunk_tip_err: the unchained one was tried


@functools.partial(jax.jit, static_argnums=(1,))
def _letterbox(image: UInt8[Array, "h w 3"], size: int) -> UInt8[Array, "size size 3"]:
    return letterbox(image, size, size)


@functools.partial(jax.jit, static_argnums=(1,))
def _letterbox_batch(images: UInt8[Array, "b h w 3"], size: int) -> UInt8[Array, "b size size 3"]:
    return jax.vmap(lambda im: letterbox(im, size, size))(images)


@functools.partial(jax.jit, static_argnums=0)
def _construct(frame: WristFrame, m: Bool[Array, "b S S"]) -> tuple[Bool[Array, "b S S"], Bool[Array, "b n"]]:
    """The construction step of the frame (band cut + patch vote), one compile per frame and batch size."""
    return frame.construct(m)


def _as_embodiment(e: Embodiment | str) -> Embodiment:
    return robots.load(e) if isinstance(e, str) else e


def _image(obs: dict, key: str) -> np.ndarray:
    x = obs[key]
    a = np.asarray(x)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"obs[{key!r}] is {a.dtype}{list(a.shape)}; expected one uint8 RGB image [h, w, 3] "
                         "(no batch axis: one robot per observation)")
    return a


@dataclasses.dataclass
class _Episode:
    """What one episode carries from call to call: the sampling key, the trg2src warm start and the call count."""

    rng: jax.Array  # key(seed); call c samples with fold_in(rng, c)
    q_src_prev: np.ndarray | None = None  # [nq_s] the last call's source qpos (None: `_first_guess`)
    calls: int = 0


def check_state_tokens(spec: RunSpec, state_tokens: bool) -> None:
    """Prompts without the state only for a run that trained on some (state_dropout > 0)."""
    if not state_tokens and not spec.state_dropout > 0:
        raise ValueError(f"state_tokens=False, but this run trained with state_dropout = {spec.state_dropout}: it "
                         f"never saw a prompt without its state. Deploy it with its state (state_tokens=True, "
                         f"no --no-state), or train with --state-dropout p > 0")


class Policy:
    """A trained run deployed on `target` (module docstring). Build it with `Policy.load`."""

    def __init__(self, config: RunSpec, graphdef, params, norm_stats: nrm.NormStats, target: Embodiment | str, *,
                 T_ee_cam: Float[Array, "4 4"] | None = None, K: Float[Array, "3 3"] | None = None,
                 T_src_trg: Float[Array, "4 4"] | None = None, num_steps: int | None = None, seed: int = 0,
                 tokenizer: str | None = None, retarget_options: dict[str, Any] | None = None,
                 max_chunk_tip_err: float = MAX_CHUNK_TIP_ERR, pad_batch: int | None = None,
                 state_tokens: bool = True):
        """config: the run's `RunSpec` (`cloak_jax.runs.read_run`) or its TrainConfig (any object with
        the RunSpec's fields); (graphdef, params): its model; norm_stats: the statistics it
        trained with. target: the robot it runs on (name or Embodiment). T_ee_cam: the target's
        calibrated wrist-camera pose in its flange frame (None: the description's nominal pose).
        K: the wrist camera's intrinsics at the images' size (None: the description's, rescaled).
        T_src_trg: the target's base in the source's base frame (None: the same base;
        `retarget.mount_at_home` for another arm). num_steps: Euler steps (None: the model's).
        tokenizer: override the run's tokenizer path (e.g. moved files). retarget_options: keyword
        options of `retarget.src2trg` / `trg2src` (grip, wrist, fingers; chain for src2trg; device,
        e.g. "cpu": retargeting and the tip residuals on the host while the model runs on a GPU;
        src2trg_iters: LM iterations per chunk step, default `retarget.SRC2TRG.n_iters` (60). An
        unchained solve starts the late steps farther away: 240 iterations unchained were more
        accurate than 60 chained on held-out expert chunks, docs/benchmarks.md "Policy server").
        max_chunk_tip_err: m; a chained chunk whose worst step's tip residual exceeds it is re-solved
        unchained and the better of the two returned (module docstring; inf: never).
        pad_batch: `infer_batch` runs its pieces on at least this many rows (None: the n of
        `reset_batch`), so batches of up to that many environments compile once.
        state_tokens: False sends the model prompts without the state (as the share `state_dropout`
        of its training samples were); only for a run trained with state_dropout > 0. The state is
        still read for retargeting."""
        config = RunSpec.of(config)
        self.config = config
        self.model_config = config.model_config()
        self.source = robots.load(config.source_embodiment)
        self.target = _as_embodiment(target)
        self.variant = config.variant
        self.size, self.patch = self.model_config.vit.image_size, self.model_config.vit.patch_size
        for k in ("state", "actions"):
            if k not in norm_stats:
                raise ValueError(f"norm_stats lacks {k!r}: pass the run's {{'state': Stats, 'actions': Stats}}")
        self.stats = norm_stats
        self.n_state = len(np.asarray(norm_stats["state"].q01))
        na_s = len(self.source.arm_joints)
        for k in ("state", "actions"):
            d = len(np.asarray(norm_stats[k].q01))
            if d != na_s + 1:
                raise ValueError(f"norm stats of {k!r} have {d} dims; source {self.source.name!r} needs {na_s} arm "
                                 f"joints + the gripper g = {na_s + 1}: use the statistics the run trained with")
        spec = tokenizer or config.tokenizer
        if spec != "byte" and not Path(spec).is_file():
            raise FileNotFoundError(f"the run's tokenizer {spec} is not a file here (relative paths are read from "
                                    f"the working directory); pass tokenizer='<path of that tokenizer.model>'")
        self.tokenizer = PromptTokenizer(text_tokenizer(spec), self.model_config.max_token_len, on_overflow="truncate")
        self.T_ee_cam = np.asarray(self.target.wrist_camera.T_ee_cam if T_ee_cam is None else T_ee_cam, np.float32)
        tf.check_rigid(self.T_ee_cam, "T_ee_cam")
        self.K = None if K is None else np.asarray(K, np.float64)
        self.T_src_trg = None if T_src_trg is None else np.asarray(T_src_trg, np.float64)
        self.same = self.target.name == self.source.name and T_src_trg is None
        if T_src_trg is None and tuple(self.target.arm_joints) != tuple(self.source.arm_joints):
            raise ValueError(f"target {self.target.name!r} is another arm than the source's "
                             f"({self.source.name!r}): give its base pose in the source's base frame, e.g. "
                             f"T_src_trg=cloak_jax.retarget.mount_at_home(source, target)")
        self.options = dict(retarget_options or {})
        unknown = set(self.options) - {"grip", "wrist", "fingers", "chain", "device", "src2trg_iters"}
        if unknown:
            raise ValueError(f"retarget_options {sorted(unknown)} unknown; use grip, wrist, fingers, chain, device, "
                             "src2trg_iters")
        iters = self.options.pop("src2trg_iters", None)
        if iters is not None and (isinstance(iters, bool) or not isinstance(iters, (int, np.integer)) or iters < 1):
            raise ValueError(f"retarget_options src2trg_iters must be an int >= 1 (LM iterations per chunk step), "
                             f"got {iters!r}")
        self.src2trg_weights = retarget.SRC2TRG if iters is None else dataclasses.replace(retarget.SRC2TRG,
                                                                                            n_iters=int(iters))
        retarget.check_options(**{k: v for k, v in self.options.items() if k not in ("chain", "device")})
        self.options["device"] = retarget.resolve_device(self.options.get("device"))
        self.max_chunk_tip_err = float(max_chunk_tip_err)
        if not self.max_chunk_tip_err > 0:
            raise ValueError(f"max_chunk_tip_err must be > 0 m (inf: never re-solve), got {max_chunk_tip_err}")
        if pad_batch is not None and int(pad_batch) < 1:
            raise ValueError(f"pad_batch must be >= 1 rows (None: the n of reset_batch), got {pad_batch}")
        self.pad_batch = None if pad_batch is None else int(pad_batch)
        check_state_tokens(config, state_tokens)
        self.state_tokens = bool(state_tokens)
        self._sides = (retarget.side(self.source), retarget.side(self.target))  # two tips each, or a clear error
        self.renderer = None if self.variant == "nomask" else raster.mask_renderer(self.target)
        self.params = params
        steps = int(self.model_config.num_sample_steps if num_steps is None else num_steps)
        if steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {steps}")
        self.num_steps = steps
        self._sample = jax.jit(lambda p, rng, obs: nnx.merge(graphdef, p).sample_actions(rng, obs, steps))
        H, A = self.model_config.action_horizon, self.model_config.action_dim

        def sample_keys(p, keys, obs):
            # row i's noise is what `sample_actions(keys[i], one observation)` draws itself: normal [1, H, A]
            noise = jax.vmap(lambda k: jax.random.normal(k, (1, H, A))[0])(keys)
            return nnx.merge(graphdef, p).sample_actions(None, obs, steps, noise=noise)

        self._sample_batch = jax.jit(sample_keys)
        # g of qpos rows [b, nq] of the source (0) or the target (1): one vmapped call, eager (its
        # few primitives compile once per shape for every Policy; a jit here would per instance)
        self._g_rows = lambda i, q: jax.vmap(functools.partial(retarget.g_of_q, self._sides[i]))(q)
        self.seed = int(seed)
        self._frames: dict[tuple[int, int], WristFrame] = {}
        self._episodes: list[_Episode] | None = None  # reset_batch's
        self.last_timing: dict[str, float] = {}  # ms per step of the last infer / infer_batch (module docstring)
        self.reset()

    @classmethod
    def load(cls, run_dir: str | Path, target: Embodiment | str, *, step: int | None = None, ema: bool = True,
             **kwargs) -> "Policy":
        """The run in `run_dir` (a `--checkpoint-dir` of experiments/train.py) on `target`, from its
        latest checkpoint (or `step`), EMA params if the run kept them; kwargs: `Policy(...)`.
        The factory `cloak_jax.policy.load` (this is it)."""
        from cloak_jax.policy.factory import load

        return load(run_dir, target, step=step, ema=ema, **kwargs)

    def _episode_start(self, q_src: Float[Array, " nq_s"] | None, seed: int | None) -> _Episode:
        prev = None if q_src is None else self.source.check_qpos(q_src).astype(np.float64)
        return _Episode(jax.random.key(self.seed if seed is None else int(seed)), prev)

    def reset(self, q_src: Float[Array, " nq_s"] | None = None, seed: int | None = None) -> None:
        """Start an episode of `infer`: forget the warm start (or set it: the source qpos to start
        trg2src from) and restart the sampling key (`seed`, default the constructor's)."""
        self._episode = self._episode_start(q_src, seed)

    @property
    def episode(self) -> _Episode:
        """The state `infer` carries from call to call (sampling key, call count, warm start), as an
        opaque handle: a server with several clients keeps one per client and puts it back before
        that client's next call (`policy.episode = handle`), so each gets the outputs it would get alone."""
        return self._episode

    @episode.setter
    def episode(self, handle: _Episode) -> None:
        if not isinstance(handle, _Episode):
            raise TypeError(f"Policy.episode takes a handle read from Policy.episode, got {type(handle).__name__}")
        self._episode = handle

    def reset_batch(self, n: int, seeds: list[int] | None = None) -> None:
        """Start n episodes of `infer_batch` (module docstring), each as `reset(seed=seeds[i])` starts
        one (seeds: default the constructor's seed for every episode, so episode i samples the noise
        a single `infer` episode would)."""
        n = int(n)
        if n < 1:
            raise ValueError(f"reset_batch needs n >= 1 episodes, got {n}")
        seeds = [None] * n if seeds is None else list(seeds)
        if len(seeds) != n:
            raise ValueError(f"reset_batch: {len(seeds)} seeds for {n} episodes; give one per episode or None")
        self._episodes = [self._episode_start(None, s) for s in seeds]

    # ------------------------------------------------------------------ the steps (batched over rows b)

    def source_qpos(self, q_trg: Float[Array, " nq_t"]) -> np.ndarray:
        """Step 1: the source qpos [nq_s] for target qpos q_trg (trg2src, warm-started)."""
        return self._source_qpos(np.asarray(q_trg)[None], [self._episode.q_src_prev])[0]

    def _source_qpos(self, q_trg: np.ndarray, prevs: list[np.ndarray | None]) -> np.ndarray:
        """[b, nq_s] of q_trg [b, nq_t], each row warm-started from its episode's last source qpos."""
        if self.same:
            return np.asarray(q_trg, np.float64)
        fresh = np.array([p is None for p in prevs])
        prev = np.stack([self._first_guess(q) if p is None else p for p, q in zip(prevs, q_trg)])
        kw = {k: v for k, v in self.options.items() if k != "chain"}
        q = np.asarray(retarget.trg2src(self.target, self.source, q_trg, prev, T_src_trg=self.T_src_trg, **kw),
                       np.float64)
        # An episode's first solve starts from a guess ~5 cm off at the tips, which one call's LM
        # iterations close only in part (UMI at home: 4.15 mm left after 1 call, 2.1 after 6); the
        # later ones start from the last solution. So a fresh row gets FIRST_SOLVES warm calls (same
        # shapes: no new compile); rows already running keep their single call.
        for _ in range(FIRST_SOLVES - 1 if fresh.any() else 0):
            again = np.asarray(retarget.trg2src(self.target, self.source, q_trg, q, T_src_trg=self.T_src_trg, **kw),
                               np.float64)
            q = np.where(fresh[:, None], again, q)
        return q

    def _first_guess(self, q_trg) -> np.ndarray:
        s, t = self.source, self.target
        if self.T_src_trg is None and tuple(s.arm_joints) == tuple(t.arm_joints):
            arm = np.asarray(q_trg)[np.asarray(t.arm_qadr)]
        else:
            arm = s.arm_home()
        return np.asarray(s.qpos(arm, 0.0), np.float64)

    def wrist_masks(self, wrist: UInt8[Array, "h w 3"], q_trg: Float[Array, " nq_t"]) -> WristMasks:
        """Step 2: the letterboxed wrist image and the target's construction mask ([1, ...] each)."""
        image = _letterbox(jnp.asarray(wrist), self.size)[None]
        return self._wrist_masks(image, wrist.shape[:2], np.asarray(q_trg)[None])

    def _wrist_masks(self, image: UInt8[Array, "b S S 3"], hw: tuple[int, int], q_trg: np.ndarray) -> WristMasks:
        """Step 2 of b letterboxed wrist images of h x w cameras at target qpos q_trg [b, nq_t]."""
        frame = self.frame(*hw)
        b = image.shape[0]
        if self.renderer is None:
            none = jnp.zeros((b, self.size, self.size), bool)
            return WristMasks(image, none, *_construct(frame, none))
        T = np.broadcast_to(self.T_ee_cam, (b, 4, 4))
        m = frame.render(self.renderer, jnp.asarray(q_trg, jnp.float32), T, self.config.mask_dilate_px)
        m, pm = _construct(frame, m)
        return WristMasks(image, m, m, pm)

    def frame(self, h: int, w: int) -> WristFrame:
        """The target wrist camera's frame for h x w images (built once per size; wide images only)."""
        if (h, w) not in self._frames:
            self._frames[(h, w)] = WristFrame.of_camera(self.target, (h, w), self.size, self.patch, K=self.K)
        return self._frames[(h, w)]

    def _state(self, q_src: np.ndarray) -> np.ndarray:
        return self._states(np.asarray(q_src)[None])[0]

    def _states(self, q_src: np.ndarray) -> list[np.ndarray]:
        """The model's state (source arm joints + g, float32 [na_s + 1]) of each source qpos row [b, nq_s]."""
        g = np.asarray(self._g_rows(0, jnp.asarray(q_src, jnp.float32)), np.float64)
        arm = np.asarray(q_src)[:, np.asarray(self.source.arm_qadr)]
        return list(np.concatenate([arm, g[:, None]], axis=1).astype(np.float32))

    def _check_obs(self, obs: dict) -> tuple[np.ndarray, np.ndarray, str, np.ndarray]:
        """(wrist, exterior, prompt, q_trg [nq_t]) of one observation, or a ValueError naming the problem."""
        missing = [k for k in OBS_KEYS if k not in obs]
        if missing:
            raise ValueError(f"obs lacks {missing}; a deployment observation has {OBS_KEYS} (cloak_jax.policy)")
        wrist, exterior = _image(obs, "wrist"), _image(obs, "exterior")
        prompt = obs["prompt"]
        if not isinstance(prompt, str) or not prompt.strip():
            raise ValueError(f"obs['prompt'] must be a non-empty string, got {prompt!r}")
        q_trg = self.target.check_qpos(np.asarray(obs["qpos"], np.float64))
        if q_trg.shape != (self.target.nq,):
            raise ValueError(f"obs['qpos'] is {q_trg.shape}; expected the target's full qpos [{self.target.nq}] "
                             f"(no batch axis; {self.target.name}.qpos(arm_q, g) builds it)")
        return wrist, exterior, prompt, q_trg

    def _tokens(self, prompts: list[str], states: list[np.ndarray]) -> tuple[jax.Array, jax.Array]:
        """Prompt + normalized state tokens [b, l] and their mask [b, l]."""
        toks, masks = zip(*(self.tokenizer.tokenize(p, nrm.normalize(s, self.stats["state"]) if self.state_tokens
                                                    else None) for p, s in zip(prompts, states)))
        return jnp.asarray(np.stack(toks)), jnp.asarray(np.stack(masks))

    def _source_chunk(self, chunk: np.ndarray, states: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(source actions [b, H, na_s + 1] in raw units, clipped; their full source qpos [b, H, nq_s])
        of the model's normalized chunk [b, H, >= na_s + 1] (a delta_actions run's: relative to the
        raw source states [b][na_s + 1])."""
        a_src = nrm.unnormalize(chunk[..., : self.n_state], self.stats["actions"])
        if self.config.delta_actions:
            a_src = nrm.from_delta(a_src, np.stack(states))
        na = len(self.source.arm_joints)
        a_src[..., na] = np.clip(a_src[..., na], 0.0, 1.0)
        lo, hi = self.source.arm_range[:, 0], self.source.arm_range[:, 1]
        a_src[..., :na] = np.clip(a_src[..., :na], lo, hi)  # a sampled chunk may leave the joint limits
        return a_src, np.asarray(self.source.qpos(a_src[..., :na], a_src[..., na]), np.float64)

    def _state_err(self, q_src: np.ndarray, q_trg: np.ndarray) -> np.ndarray:
        """[b] m: the worst tip of each source state against the target's tips (0 on the source)."""
        if self.same:
            return np.zeros(len(q_src))
        r_s = retarget.tip_residuals(self.source, q_src, self.target, q_trg, T_a_b=self.T_src_trg)
        return np.max(np.asarray(r_s.pos), axis=-1)

    def _target_g(self, q_chunk: np.ndarray) -> np.ndarray:
        """[b, H] the target's g of its qpos chunk [b, H, nq_t]."""
        flat = jnp.asarray(q_chunk.reshape(-1, self.target.nq), jnp.float32)
        return np.asarray(self._g_rows(1, flat)).reshape(q_chunk.shape[:-1])

    def _outputs(self, wm: WristMasks, states: list[np.ndarray], q_src: np.ndarray, a_src: np.ndarray,
                 q_src_chunk: np.ndarray, q_trg: np.ndarray, rows: int, laps: _Laps) -> list[PolicyOutput]:
        """Steps 4 and the outputs of the first `rows` rows of a batch (wm, q_src, a_src, ... [b, ...])."""
        state_err = self._state_err(q_src, q_trg)  # retargeting's best effort, reported
        q_chunk, chunk_err, solve, resolved = self._target_chunks(q_src_chunk, q_trg)
        laps.lap("src2trg")
        g_t = self._target_g(q_chunk)
        wrist, mask, patch = (np.asarray(x) for x in (wm.wrist, wm.mask, wm.patch_mask))
        arm = np.asarray(self.target.arm_qadr)
        return [PolicyOutput(actions=q_chunk[i], arm=q_chunk[i][:, arm], gripper=g_t[i], source_actions=a_src[i],
                             source_state=states[i], q_src=q_src[i], wrist=wrist[i], wrist_mask=mask[i],
                             patch_mask=patch[i], state_tip_err=float(state_err[i]), chunk_tip_err=chunk_err[i],
                             chunk_solve=solve[i], chunk_resolved=resolved[i]) for i in range(rows)]

    def infer(self, obs: dict) -> PolicyOutput:
        """One control step on the target (module docstring): observation -> target action chunk."""
        laps = _Laps()
        wrist, exterior, prompt, q_trg = self._check_obs(obs)
        ep = self._episode
        laps.lap("check")
        q_src = self.source_qpos(q_trg)
        state = self._state(q_src)
        laps.lap("trg2src")
        tokens, token_mask = self._tokens([prompt], [state])
        laps.lap("tokens")
        wm = jax.block_until_ready(self.wrist_masks(wrist, q_trg))
        laps.lap("mask")
        ext = _letterbox(jnp.asarray(exterior), self.size)[None]
        observation = model_observation(self.model_config, {"exterior": ext, "tokens": tokens,
                                                            "token_mask": token_mask}, wm)
        rng = jax.random.fold_in(ep.rng, ep.calls)
        chunk = np.asarray(self._sample(self.params, rng, observation))
        laps.lap("model")
        a_src, q_src_chunk = self._source_chunk(chunk, [state])
        out = self._outputs(wm, [state], q_src[None], a_src, q_src_chunk, q_trg[None], 1, laps)[0]
        ep.q_src_prev, ep.calls = q_src, ep.calls + 1
        laps.lap("outputs")
        self.last_timing = laps.done()
        return out

    def infer_batch(self, obs: list[dict], which: list[int] | None = None) -> list[PolicyOutput]:
        """One control step of several episodes in one model call (module docstring): observation k
        belongs to episode which[k] of `reset_batch` (default k); returns their outputs in order."""
        eps = self._episodes
        if eps is None:
            raise RuntimeError("infer_batch before reset_batch: call policy.reset_batch(n) to start n episodes")
        which = list(range(len(obs))) if which is None else [int(i) for i in which]
        if len(which) != len(obs):
            raise ValueError(f"infer_batch: {len(obs)} observations but {len(which)} episode indices")
        if len(set(which)) != len(which) or any(not 0 <= i < len(eps) for i in which):
            raise ValueError(f"infer_batch: episode indices {which} must be distinct, in 0 .. {len(eps) - 1} "
                             f"(reset_batch({len(eps)}))")
        if not obs:
            return []
        laps = _Laps()
        checked = [self._check_obs(o) for o in obs]
        for k, name in ((0, "wrist"), (1, "exterior")):
            sizes = sorted({c[k].shape for c in checked})
            if len(sizes) > 1:
                raise ValueError(f"infer_batch: {name} images of several sizes {sizes} in one call; batch "
                                 f"observations of one camera size together")
        n = len(obs)
        rows = list(range(n)) + [0] * (max(self.pad_batch or len(eps), n) - n)  # padding: copies of row 0
        wrists, exteriors, prompts, q_trg = zip(*(checked[r] for r in rows))
        q_trg = np.stack(q_trg)
        laps.lap("check")
        q_src = self._source_qpos(q_trg, [eps[which[r]].q_src_prev for r in rows])
        states = self._states(q_src)
        laps.lap("trg2src")
        tokens, token_mask = self._tokens(list(prompts), states)
        laps.lap("tokens")
        image = _letterbox_batch(jnp.asarray(np.stack(wrists)), self.size)
        wm = jax.block_until_ready(self._wrist_masks(image, wrists[0].shape[:2], q_trg))
        laps.lap("mask")
        ext = _letterbox_batch(jnp.asarray(np.stack(exteriors)), self.size)
        observation = model_observation(self.model_config, {"exterior": ext, "tokens": tokens,
                                                            "token_mask": token_mask}, wm)
        keys = _fold_in_rows(jnp.stack([eps[which[r]].rng for r in rows]),
                             jnp.asarray([eps[which[r]].calls for r in rows], jnp.uint32))
        chunk = np.asarray(self._sample_batch(self.params, keys, observation))
        laps.lap("model")
        a_src, q_src_chunk = self._source_chunk(chunk, states)
        outs = self._outputs(wm, states, q_src, a_src, q_src_chunk, q_trg, n, laps)
        for k, i in enumerate(which):
            eps[i].q_src_prev, eps[i].calls = q_src[k], eps[i].calls + 1
        laps.lap("outputs")
        self.last_timing = laps.done()
        return outs

    def target_chunk(self, q_src_chunk: Float[Array, "H nq_s"], q_trg: Float[Array, " nq_t"]
                     ) -> tuple[np.ndarray, np.ndarray, str, bool]:
        """Step 4: (target qpos chunk [H, nq_t], worst tip residual per step [H] m, how it was solved,
        whether the unchained re-solve was tried) of a source qpos chunk from the target's qpos.

        src2trg chained (unless retarget_options chain=False); a chained chunk whose worst step is
        over `max_chunk_tip_err` (a chunk that jumps can leave the chained IK behind, in a pose it
        does not come back from) is re-solved with every step from q_trg, and the solve with the
        smaller worst-step residual is returned. On the source itself: the chunk, residuals 0."""
        q, err, solve, resolved = self._target_chunks(np.asarray(q_src_chunk)[None], np.asarray(q_trg)[None])
        return q[0], err[0], solve[0], resolved[0]

    def _target_chunks(self, q_src_chunk: np.ndarray, q_trg: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, list[str], list[bool]]:
        """`target_chunk` of b chunks [b, H, nq_s] from q_trg [b, nq_t]; one unchained re-solve of
        all b rows when any row needs it (one compile per batch size), used where it is better."""
        q_src_chunk = np.asarray(q_src_chunk, np.float64)
        b, H = q_src_chunk.shape[:2]
        if self.same:
            return q_src_chunk, np.zeros((b, H)), ["identity"] * b, [False] * b
        chain = bool(self.options.get("chain", True))
        q, err = self._src2trg(q_src_chunk, q_trg, chain)
        worst = err.max(axis=-1)
        solve, resolved = ["chained" if chain else "unchained"] * b, [False] * b
        over = np.flatnonzero(worst > self.max_chunk_tip_err) if chain else []
        if len(over):
            q_u, err_u = self._src2trg(q_src_chunk, q_trg, False)
            for i in over:
                resolved[i] = True
                if np.max(err_u[i]) < worst[i]:
                    q[i], err[i], solve[i] = q_u[i], err_u[i], "unchained"
        return q, err, solve, resolved

    def _src2trg(self, q_src_chunk: np.ndarray, q_trg: np.ndarray, chain: bool) -> tuple[np.ndarray, np.ndarray]:
        """src2trg of b chunks [b, H, nq_s] from q_trg [b, nq_t] and each step's worst tip residual [b, H] (m)."""
        opts = {**self.options, "chain": chain}
        q = np.array(retarget.src2trg(self.source, self.target, q_src_chunk, np.asarray(q_trg),
                                      weights=self.src2trg_weights, T_src_trg=self.T_src_trg, **opts), np.float64)
        r = retarget.tip_residuals(self.source, q_src_chunk, self.target, q, T_a_b=self.T_src_trg,
                                   device=self.options["device"])
        return q, np.asarray(np.max(r.pos, axis=-1), np.float64)


__all__ = ["OBS_KEYS", "Policy", "PolicyOutput", "TIMING_PARTS"]
