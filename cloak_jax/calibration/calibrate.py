"""Silhouette Calibration (supplement, Alg. 1): per-episode wrist-camera pose `T_ee_cam`.

    T* = argmin_T  1 - IoU(M(T), M_gt)   inside the crop,

M_gt from `pseudo_gt.pseudo_gt_mask`, M(T) our rasterized mask of the source gripper at its open
state (g = 0) seen from candidate pose T, minimised by Nelder–Mead (`cloak_jax.nelder_mead`)
from the dataset's mean pose T^0.

Pose parameterisation (6 numbers, chosen so one simplex scale fits all axes):
  x = (dt_x, dt_y, dt_z in mm, rotation vector in deg), T(x) = [exp(x_rot) R0 | t0 + dt],
i.e. a translation of the camera in the EE frame and a rotation about the camera centre with
axes in the EE frame. The initial simplex steps are 4 mm and 2 deg.

Batch over episodes: `calibrate_episodes` runs one batch-native Nelder–Mead over all episodes in
lock-step; the episode axis is sharded across all local devices with `shard_map`, so the same
call runs on a laptop CPU and on every GPU of a host. Multi-host: call
`jax.distributed.initialize()` first and give each process its own episodes: each process's
call shards them over its own `jax.local_devices()` and returns their results (the solve needs
no communication between episodes).
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec as P
from jaxtyping import Array, Float

from cloak_jax import transforms as tf
from cloak_jax.calibration import pseudo_gt as _pgt
from cloak_jax.calibration.pseudo_gt import Crop
from cloak_jax.nelder_mead import nelder_mead_batch
from cloak_jax.robots import Embodiment

try:  # jax >= 0.7
    from jax import shard_map as _shard_map
except ImportError:  # pragma: no cover
    from jax.experimental.shard_map import shard_map as _shard_map


@dataclasses.dataclass(frozen=True)
class CalibrationOptions:
    crop: Crop | None = None  # region where the gripper always appears; None: DROID default
    tau_open: float = 0.1  # frames with g < tau_open count as open (g = 0 is open)
    # pseudo-GT refinements on top of the paper's median rule (pseudo_gt module doc):
    pgt_otsu: tuple = _pgt.DEFAULT_OTSU  # scores also below their Otsu split, e.g. ("intensity", "std"); () = the paper's rule
    pgt_open_px: int = _pgt.DEFAULT_OPEN_PX  # k x k opening of the mask (0 = off)
    pgt_close_px: int = _pgt.DEFAULT_CLOSE_PX  # k x k closing of the mask (0 = off)
    pgt_border_sides: str = _pgt.DEFAULT_BORDER_SIDES  # keep components touching these crop sides ("tblr"; "" = off)
    # pose-adapted pseudo-GT (pseudo_gt module doc): after the first solve, re-pick each episode's
    # two score quantiles by IoU with our mask at its pose and solve again, this many times
    pgt_adapt_rounds: int = 2  # 0 = the paper's fixed median rule only
    pgt_adapt_bins: int = _pgt.DEFAULT_ADAPT_BINS  # quantile grid 1/bins ... 1
    pgt_adapt_step: float = 0.5  # adapted rounds start near the answer: simplex step x this, restart_max_iter iterations
    pgt_adapt_restarts: int = 2  # restarts after each adapted round's first stage (round 0: `restarts`)
    pgt_soft: float = _pgt.DEFAULT_SOFT  # adapted rounds fit `soft_mask_from_scores` with this quantile half-width (0: the hard mask)
    max_iter: int = 300  # Nelder–Mead iterations (2 loss evaluations each, +6 per shrink)
    step_mm: float = 4.0  # initial simplex step, translation (mm)
    step_deg: float = 2.0  # initial simplex step, rotation (deg)
    xatol: float = 0.05  # stop when the simplex spans <= 0.05 mm / 0.05 deg ...
    fatol: float = 1e-4  # ... and its losses differ by <= 1e-4 (one pixel of IoU at ~1e4 px)
    supersample: int = 2  # render at s x resolution and average-pool: fractional coverage (soft IoU)
    min_open_frames: int = 3  # fewer open frames: flagged, not calibrated
    restarts: int = 2  # re-run Nelder–Mead from its result with a fresh simplex (escapes stalls)
    restart_max_iter: int = 150  # iterations of each restart (its simplex is half the size)
    shrink_capacity: float = 0.125  # at most this share of a batch shrinks per iteration (speed)
    n_starts: int = 1  # initial simplices per episode (the others displaced, see _solve_shard), best kept (x evaluations)
    adaptive: bool = True  # Gao & Han's dimension-adaptive Nelder–Mead coefficients
    seed: int = 0  # for the displaced starts

    def __post_init__(self):  # a list or "intensity,std" (e.g. from the command line): a hashable tuple
        otsu = self.pgt_otsu
        otsu = [s.strip() for s in otsu.split(",") if s.strip()] if isinstance(otsu, str) else otsu
        object.__setattr__(self, "pgt_otsu", tuple(otsu))
        if not (isinstance(self.pgt_adapt_rounds, int) and self.pgt_adapt_rounds >= 0):
            raise ValueError(f"pgt_adapt_rounds must be an int >= 0 (0 = the paper's rule only), got {self.pgt_adapt_rounds!r}")
        if not (isinstance(self.pgt_adapt_restarts, int) and self.pgt_adapt_restarts >= 0):
            raise ValueError(f"pgt_adapt_restarts must be an int >= 0, got {self.pgt_adapt_restarts!r}")
        if not 0.0 < float(self.pgt_adapt_step) <= 1.0:
            raise ValueError(f"pgt_adapt_step must be in (0, 1] (a fraction of step_mm / step_deg), got {self.pgt_adapt_step!r}")
        if not 0.0 <= float(self.pgt_soft) < 0.5:
            raise ValueError(f"pgt_soft must be in [0, 0.5) (a quantile half-width; 0 = hard target), got {self.pgt_soft!r}")
        for name, low in (("max_iter", 1), ("restart_max_iter", 1), ("restarts", 0), ("n_starts", 1),
                          ("supersample", 1), ("min_open_frames", 1)):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= low):
                raise ValueError(f"{name} must be an int >= {low}, got {v!r}")
        for name in ("step_mm", "step_deg"):
            if not float(getattr(self, name)) > 0.0:
                raise ValueError(f"{name} must be > 0 (the initial simplex's size), got {getattr(self, name)!r}")
        if not (float(self.xatol) >= 0.0 and float(self.fatol) >= 0.0):
            raise ValueError(f"xatol and fatol must be >= 0, got {self.xatol!r}, {self.fatol!r}")
        if not 0.0 < float(self.shrink_capacity) <= 1.0:
            raise ValueError(f"shrink_capacity must be in (0, 1] (a share of the batch; 1 = off), got {self.shrink_capacity!r}")
        if not 0.0 < float(self.tau_open) <= 1.0:
            raise ValueError(f"tau_open must be in (0, 1] (frames with gripper g < tau_open are open), got {self.tau_open!r}")
        if not (isinstance(self.pgt_adapt_bins, int) and self.pgt_adapt_bins >= 2):
            raise ValueError(f"pgt_adapt_bins must be an int >= 2 (the quantile grid 1/bins ... 1), got {self.pgt_adapt_bins!r}")

    @classmethod
    def from_assignments(cls, items: Sequence[str]) -> "CalibrationOptions":
        """Options from command-line `NAME=VALUE` strings, VALUE as JSON (e.g. `pgt_soft=0.05`,
        `'pgt_otsu=["intensity","std"]'`); unknown names get the closest field in the error."""
        kw = {}
        for kv in items:
            k, sep, v = kv.partition("=")
            if not sep:
                raise ValueError(f"option {kv!r}: expected NAME=VALUE with a JSON value, e.g. pgt_soft=0.05")
            try:
                kw[k.strip()] = json.loads(v)
            except json.JSONDecodeError as e:
                raise ValueError(f"option {kv!r}: the value is not JSON ({e}); quote strings, e.g. pgt_border_sides='\"b\"'") from None
        return _options(cls(), kw)

    def mask_kwargs(self) -> dict:
        """Keyword arguments of `pseudo_gt.mask_from_scores` (Otsu and mask-level refinements)."""
        return dict(otsu=self.pgt_otsu, open_px=self.pgt_open_px, close_px=self.pgt_close_px,
                    border_sides=self.pgt_border_sides)

    def pseudo_gt_kwargs(self) -> dict:
        """Keyword arguments of `pseudo_gt_mask` for these options (crop excluded; the quantiles
        are the paper's unless an adapted pair is passed, e.g. a result's `pgt_quantiles`)."""
        return dict(tau_open=self.tau_open, **self.mask_kwargs())

    def crop_for(self, height: int, width: int) -> Crop:
        crop = self.crop or Crop.fraction(height, width)
        crop.check(height, width)
        return crop


@dataclasses.dataclass
class CalibrationResult:
    T_ee_cam: np.ndarray  # [4, 4] calibrated pose (the initial pose when not calibrated)
    loss: float  # final 1 - IoU inside the crop
    converged: bool
    n_iter: int
    n_evals: int
    n_open_frames: int
    status: str  # "ok" or the reason the episode was not calibrated
    outlier: bool = False  # set by `flag_outliers`
    pgt_quantiles: tuple = _pgt.PAPER_QUANTILES  # (q_int, q_std) of the target last fitted

    def row(self, episode_index: int | None = None) -> dict:
        """One table row (JSON-ready): pose as xyz + quat_wxyz, loss, iterations, flags."""
        row = {} if episode_index is None else dict(episode_index=int(episode_index))
        row.update(
            T_ee_cam_xyz=[float(v) for v in self.T_ee_cam[:3, 3].round(7)],
            T_ee_cam_quat_wxyz=[float(v) for v in tf.matrix_to_quat_wxyz(self.T_ee_cam[:3, :3]).round(8)],
            loss=float(self.loss), iterations=int(self.n_iter), loss_evals=int(self.n_evals),
            converged=bool(self.converged), n_open_frames=int(self.n_open_frames),
            outlier=bool(self.outlier), status=self.status,
            pgt_quantiles=[round(float(v), 6) for v in self.pgt_quantiles],
        )
        return row


def write_table(path, results: Sequence[CalibrationResult], episode_index: Sequence[int] | None = None):
    """Write the per-episode table as JSON lines (one `CalibrationResult.row` per line); returns
    the path. `episode_index` defaults to 0..E-1. The training data reader reads this file."""
    path = Path(path)
    idx = range(len(results)) if episode_index is None else list(episode_index)
    if len(idx) != len(results):
        raise ValueError(f"episode_index has {len(idx)} entries for {len(results)} results")
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as f:
        for i, r in zip(idx, results):
            f.write(json.dumps(r.row(i)) + "\n")
    return path


# ----------------------------------------------------------------------------- pose parameterisation


def rotvec_to_matrix(w: Float[Array, "*b 3"]) -> Float[Array, "*b 3 3"]:
    """Rodrigues' formula (rad), stable at zero."""
    theta2 = jnp.sum(w * w, axis=-1)[..., None, None]
    theta = jnp.sqrt(jnp.maximum(theta2, 1e-24))
    Kx = jnp.zeros(w.shape[:-1] + (3, 3), w.dtype)
    Kx = Kx.at[..., 0, 1].set(-w[..., 2]).at[..., 0, 2].set(w[..., 1]).at[..., 1, 0].set(w[..., 2])
    Kx = Kx.at[..., 1, 2].set(-w[..., 0]).at[..., 2, 0].set(-w[..., 1]).at[..., 2, 1].set(w[..., 0])
    small = theta2 < 1e-12
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / theta2)
    return jnp.eye(3, dtype=w.dtype) + a * Kx + b * (Kx @ Kx)


def pose_from_params(x: Float[Array, "*b 6"], T0: Float[Array, "*b 4 4"]) -> Float[Array, "*b 4 4"]:
    """T(x) = [exp(rot) R0 | t0 + dt]; x = (mm, mm, mm, deg, deg, deg)."""
    R = rotvec_to_matrix(jnp.deg2rad(x[..., 3:])) @ T0[..., :3, :3]
    t = T0[..., :3, 3] + x[..., :3] * 1e-3
    top = jnp.concatenate([R, t[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0, 0, 0, 1], T0.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def pose_errors(T_a: np.ndarray, T_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation distance (m) and geodesic rotation angle (deg) between pose stacks [..., 4, 4]."""
    T_a, T_b = np.asarray(T_a, np.float64), np.asarray(T_b, np.float64)
    dt = np.linalg.norm(T_a[..., :3, 3] - T_b[..., :3, 3], axis=-1)
    R = np.einsum("...ji,...jk->...ik", T_a[..., :3, :3], T_b[..., :3, :3])
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1, 1)
    # arcsin-based form is stable for small angles; use it below 0.5 rad
    skew = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    ang = np.where(cos > 0.9, np.arcsin(np.clip(np.linalg.norm(skew, axis=-1) / 2, 0, 1)), np.arccos(cos))
    return dt, np.rad2deg(ang)


# ----------------------------------------------------------------------------- losses


def iou_in_crop(pred: Float[Array, "*b h w"], gt: Array, crop_mask: Array) -> Float[Array, "*b"]:
    """(soft) IoU of pred with gt inside the crop; either may be bool or fractional in [0, 1]
    (sum of minima over sum of maxima: the plain IoU for bool masks)."""
    p = pred.astype(jnp.float32) * crop_mask
    g = gt.astype(jnp.float32) * crop_mask
    inter = jnp.sum(jnp.minimum(p, g), axis=(-2, -1))
    union = jnp.sum(jnp.maximum(p, g), axis=(-2, -1))
    return jnp.where(union > 0, inter / jnp.maximum(union, 1e-9), 0.0)


def _coverage(renderer, qpos, T, K, height, width, s: int):
    """Mask as fractional coverage: render at s x and average-pool (s = 1: the boolean mask).
    qpos: the joint states or their `GeomPoses` (see `MaskRenderer.render`)."""
    if s == 1:
        return renderer.render(qpos, T, K, height, width).astype(jnp.float32)
    S = jnp.diag(jnp.array([s, s, 1.0], K.dtype))
    # pixel-centre convention: u -> (u + 0.5) s - 0.5
    Ks = S @ K
    Ks = Ks.at[..., 0, 2].add(0.5 * (s - 1)).at[..., 1, 2].add(0.5 * (s - 1))
    hi = renderer.render(qpos, T, Ks, height * s, width * s).astype(jnp.float32)
    return hi.reshape(hi.shape[:-2] + (height, s, width, s)).mean(axis=(-3, -1))


# ----------------------------------------------------------------------------- the batched solve


def _solve_shard(renderer, q_open, T0, K, gt, med, std, *, height, width, opts: CalibrationOptions):
    """Nelder–Mead for a shard of episodes: T0 [E, 4, 4], K [E, 3, 3], gt [E, H, W] (the crop's
    round-0 target), med / std [E, H, W] (its score maps, for the pose-adapted rounds).

    One round: `n_starts` simplices per episode side by side (the first at the round's start,
    start j >= 1 displaced by +-step on every axis, one sign pattern per start drawn once from
    `seed`, the same for every episode and round), each episode's best kept, then `restarts`
    fresh simplices, each half the previous size, around the best point so far. Round 0 fits gt
    from the initial pose; each of the `pgt_adapt_rounds` further rounds re-picks the episode's
    score quantiles against our mask at the current pose (`pseudo_gt.adapt_quantiles`) and
    fits that target from the current pose, with simplices `pgt_adapt_step` times as large, a
    first stage of `restart_max_iter` iterations and `pgt_adapt_restarts` restarts (it starts
    close to the answer). Rounds and restarts are `fori_loop`s: compile time
    does not grow with either. Returns (T [E, 4, 4], loss, converged, iterations, evaluations,
    quantiles [E, 2] of the last round's target).
    """
    E = T0.shape[0]
    S = opts.n_starts
    open_poses = renderer.geom_poses(q_open)  # the gripper's geoms in the camera body: FK once, not per loss

    def posed(m):  # the open gripper, m times
        return jax.tree.map(lambda a: jnp.broadcast_to(a, (m,) + a.shape), open_poses)

    def make_loss(target):
        def loss_at(x, idx=None):  # x [M, 6] for problems idx [M] (None: the first M) -> [M]
            sel = (lambda a: rep(a)[idx]) if idx is not None else (lambda a: rep(a)[: x.shape[0]])  # noqa: E731
            T = pose_from_params(x, sel(T0))
            cov = _coverage(renderer, posed(x.shape[0]), T, sel(K), height, width, opts.supersample)
            return 1.0 - iou_in_crop(cov, sel(target), 1.0)

        def loss(x):  # [S * E, 6] (every start) or [E, 6] (the restarts) -> the same length
            return loss_at(x)
        loss.at = loss_at
        return loss

    step = jnp.array([opts.step_mm] * 3 + [opts.step_deg] * 3, jnp.float32)
    rep = lambda a: jnp.concatenate([a] * S, axis=0) if S > 1 else a  # noqa: E731  start-major copies

    def nm(loss, x0, step, max_iter):
        return nelder_mead_batch(loss, x0, step, max_iter, opts.xatol, opts.fatol, opts.adaptive,
                                 f_at=loss.at, shrink_capacity=opts.shrink_capacity)
    offsets = jnp.zeros((S, 6), jnp.float32)
    if S > 1:
        signs = jax.random.rademacher(jax.random.key(opts.seed), (S - 1, 6), jnp.float32)
        offsets = offsets.at[1:].set(signs * step)
    mask_kw = opts.mask_kwargs()
    adapt = jax.vmap(lambda m, s, r: _pgt.adapt_quantiles(m, s, r, otsu=mask_kw["otsu"], bins=opts.pgt_adapt_bins))
    if opts.pgt_soft:
        target_at = jax.vmap(lambda m, s, qa, qs: _pgt.soft_mask_from_scores(m, s, (qa, qs), opts.pgt_soft, **mask_kw))
    else:
        target_at = jax.vmap(lambda m, s, qa, qs: _pgt.mask_from_scores(m, s, (qa, qs), **mask_kw).astype(jnp.float32))

    def one_round(rnd, st):
        x, _, _, n_iter, n_evals, target, quant = st
        if opts.pgt_adapt_rounds:  # round 0 keeps gt and the paper's quantiles
            def adapted(_):
                ref = renderer.render(posed(E), pose_from_params(x, T0), K, height, width)
                qa, qs = adapt(med, std, ref)
                return target_at(med, std, qa, qs), jnp.stack([qa, qs], axis=-1)
            target, quant = jax.lax.cond(rnd > 0, adapted, lambda _: (target, quant), None)
        loss = make_loss(target)
        first = rnd == 0
        rstep = step * jnp.where(first, 1.0, opts.pgt_adapt_step)
        first_iter = jnp.where(first, opts.max_iter, opts.restart_max_iter)
        n_restarts = opts.restarts if not opts.pgt_adapt_rounds else jnp.where(first, opts.restarts, opts.pgt_adapt_restarts)

        def stage(k, st):  # stage k >= 1 is restart k: one simplex per episode, 0.5^k the size
            x, _, _, n_iter, n_evals = st
            res = nm(loss, x, rstep * 0.5 ** k.astype(jnp.float32),
                     jnp.where(k == 0, first_iter, opts.restart_max_iter))
            return res.x, res.fun, res.converged, n_iter + res.n_iter, n_evals + res.n_evals

        if S == 1:
            # One start: stage 0 is the first solve, so all stages share one Nelder–Mead and the
            # compiled program holds one copy of the loss's renderer per call site, not two.
            st = jax.lax.fori_loop(0, 1 + n_restarts, stage, (x,) + st[1:5])
            return st + (target, quant)
        x0 = (offsets[:, None] * jnp.where(first, 1.0, opts.pgt_adapt_step) + x[None]).reshape(S * E, 6)
        res = nm(loss, x0, rstep, first_iter)
        fun = res.fun.reshape(S, E)
        best = jnp.argmin(fun, axis=0)
        pick = lambda a: a.reshape((S, E) + a.shape[1:])[best, jnp.arange(E)]  # noqa: E731
        st = (pick(res.x), pick(res.fun), pick(res.converged),
              n_iter + res.n_iter.reshape(S, E).sum(0), n_evals + res.n_evals.reshape(S, E).sum(0))
        st = jax.lax.fori_loop(1, 1 + n_restarts, stage, st)  # the restarts (`loss` at E points: the first copy's)
        return st + (target, quant)

    zeros = jnp.zeros(E, jnp.int32)
    init = (jnp.zeros((E, 6), jnp.float32), jnp.ones(E, jnp.float32), jnp.zeros(E, bool), zeros, zeros,
            gt.astype(jnp.float32),
            jnp.broadcast_to(jnp.asarray(_pgt.PAPER_QUANTILES, jnp.float32), (E, 2)))
    x, fun, conv, n_iter, n_evals, _, quant = jax.lax.fori_loop(0, 1 + opts.pgt_adapt_rounds, one_round, init)
    return pose_from_params(x, T0), fun, conv, n_iter, n_evals, quant


@functools.lru_cache(maxsize=32)
def _compiled_solver(renderer, height: int, width: int, opts: CalibrationOptions, devices: tuple):
    """The jitted, episode-sharded solver (cached: one trace per batch shape, not per call)."""
    mesh = Mesh(np.array(devices), ("episodes",))
    solve = functools.partial(_solve_shard, renderer, height=height, width=width, opts=opts)
    return jax.jit(_shard_map(
        solve, mesh=mesh, in_specs=(P(),) + (P("episodes"),) * 5,
        out_specs=(P("episodes"),) * 6, check_vma=False))


def _sharded_solve(renderer, q_open, T0, K, gt, med, std, H, W, opts):
    """Shard the episode axis over all local devices (padding to a multiple of their count)."""
    devices = tuple(jax.local_devices())
    E = len(T0)
    pad = (-E) % len(devices)
    if pad:  # repeat the last episode; its duplicate results are dropped
        T0, K, gt, med, std = (np.concatenate([a, np.repeat(a[-1:], pad, 0)]) for a in (T0, K, gt, med, std))
    # Without adapted rounds the pseudo-GT options do not enter the solve (its target is given):
    # one compiled solver for all of them.
    solver_opts = opts
    if not opts.pgt_adapt_rounds:
        solver_opts = dataclasses.replace(opts, **{f.name: f.default for f in dataclasses.fields(CalibrationOptions)
                                                   if f.name.startswith("pgt_")} | dict(pgt_adapt_rounds=0))
    fn = _compiled_solver(renderer, H, W, solver_opts, devices)
    out = fn(q_open, jnp.asarray(T0, jnp.float32), jnp.asarray(K, jnp.float32), jnp.asarray(gt),
             jnp.asarray(med, jnp.float32), jnp.asarray(std, jnp.float32))
    return [np.asarray(o)[:E] for o in out]


@functools.partial(jax.jit, static_argnames=("crop", "tau_open"))
def _batch_score_maps(frames, grip, valid, crop: Crop, tau_open: float):
    """`pseudo_gt.score_maps` of each episode: med, std [E, ch, cw], open-frame counts [E]."""
    return jax.vmap(lambda f, g, v: _pgt.score_maps(f, g, v, crop, tau_open))(frames, grip, valid)


@functools.partial(jax.jit, static_argnames=("otsu", "open_px", "close_px", "border_sides"))
def _batch_masks(med, std, *, otsu, open_px, close_px, border_sides):
    """`pseudo_gt.mask_from_scores` (the paper's quantiles) of each episode: [E, ch, cw] bool."""
    return jax.vmap(lambda m, s: _pgt.mask_from_scores(m, s, otsu=otsu, open_px=open_px, close_px=close_px,
                                                       border_sides=border_sides))(med, std)


def _options(options: CalibrationOptions | None, kw: dict) -> CalibrationOptions:
    names = {f.name for f in dataclasses.fields(CalibrationOptions)}
    bad = sorted(set(kw) - names)
    if bad:
        import difflib

        hints = [f"{b!r} (did you mean {difflib.get_close_matches(b, names, 1, 0.0)[0]!r}?)" for b in bad]
        raise ValueError(f"unknown calibration option(s) {', '.join(hints)}; options: {sorted(names)}")
    return dataclasses.replace(options or CalibrationOptions(), **kw)


def calibrate_episodes(
    embodiment: Embodiment,
    episodes: Sequence[tuple],
    K,
    T_ee_cam_init,
    options: CalibrationOptions | None = None,
    masks=None,
    **kw,
) -> list[CalibrationResult]:
    """Calibrate many episodes in one batched, device-sharded solve.

    episodes: sequence of (frames [N_i, H, W, 3] uint8, gripper [N_i]) of any lengths N_i.
    K: [3, 3] or one per episode [E, 3, 3]; T_ee_cam_init: [4, 4] or [E, 4, 4].
    masks: optional [E, H, W] bool target masks to fit instead of the pseudo-ground truth (e.g.
      from a segmentation model, or the true masks in a test of the optimiser alone).
    A bad episode (mismatched lengths, too few open frames, an empty pseudo-GT such as all-black
    frames) is flagged in its result's `status` and never stops the batch.
    """
    opts = _options(options, kw)
    E = len(episodes)
    if E == 0:
        return []
    shapes = {np.asarray(f).shape[1:] for f, _ in episodes}
    if len(shapes) != 1:
        raise ValueError(f"all episodes must share one frame size [H, W, 3]; got {sorted(shapes)}")
    (H, W, C), = shapes
    if C != 3:
        raise ValueError(f"frames must be [N, H, W, 3] RGB uint8, got trailing shape {(H, W, C)}")
    crop = opts.crop_for(H, W)

    # Host-side validation per episode, then pad to a common length with a validity mask.
    status = ["ok"] * E
    n_max = max(len(f) for f, _ in episodes)
    frames = np.zeros((E, n_max, H, W, 3), np.uint8)
    grip = np.ones((E, n_max), np.float32)
    valid = np.zeros((E, n_max), bool)
    for i, (f, g) in enumerate(episodes):
        f, g = np.asarray(f), np.asarray(g, np.float32).reshape(-1)
        if len(f) != len(g):
            status[i] = f"frames ({len(f)}) and gripper ({len(g)}) have different lengths"
            continue
        if f.dtype != np.uint8:
            status[i] = f"frames must be uint8, got {f.dtype}"
            continue
        if not np.all(np.isfinite(g)):
            status[i] = "gripper has NaN or inf"
            continue
        frames[i, : len(f)], grip[i, : len(g)], valid[i, : len(f)] = f, g, True

    med, std, n_open = (np.asarray(a) for a in _batch_score_maps(
        jnp.asarray(frames), jnp.asarray(grip), jnp.asarray(valid), crop, opts.tau_open))
    return calibrate_scores(embodiment, med, std, n_open, K, T_ee_cam_init, (H, W), opts, masks=masks, status=status)


def calibrate_scores(
    embodiment: Embodiment,
    med,
    std,
    n_open,
    K,
    T_ee_cam_init,
    image_size: tuple[int, int],
    options: CalibrationOptions | None = None,
    masks=None,
    status: Sequence[str] | None = None,
    **kw,
) -> list[CalibrationResult]:
    """Calibrate from precomputed score maps (`pseudo_gt.score_maps` of each episode, e.g. made in
    a data pipeline): med, std [E, ch, cw] inside the options' crop of an image of `image_size`
    (H, W), n_open [E] open-frame counts; K [3, 3] or [E, 3, 3]; T_ee_cam_init [4, 4] or
    [E, 4, 4]. `calibrate_episodes` is this after computing the maps from frames; `masks` and
    `status` (a per-episode reason not to calibrate, "ok" otherwise) as there."""
    opts = _options(options, kw)
    H, W = image_size
    crop = opts.crop_for(H, W)
    ch, cw = crop.bottom - crop.top, crop.right - crop.left
    med, std, n_open = np.asarray(med, np.float32), np.asarray(std, np.float32), np.asarray(n_open).reshape(-1)
    E = len(n_open)
    if med.shape != (E, ch, cw) or std.shape != (E, ch, cw):
        raise ValueError(f"score maps must be [E, ch, cw] = {(E, ch, cw)} (the crop {crop} of {H} x {W}); "
                         f"got med {med.shape}, std {std.shape}")
    K = np.broadcast_to(np.asarray(K, np.float64), (E, 3, 3)).copy()
    T0 = np.broadcast_to(np.asarray(T_ee_cam_init, np.float64), (E, 4, 4)).copy()
    from cloak_jax.raster import check_intrinsics, check_rigid, mask_renderer

    check_rigid(T0, "T_ee_cam_init")
    for k in K:
        check_intrinsics(k, H, W)
    status = ["ok"] * E if status is None else list(status)
    gt = np.zeros((E, H, W), bool)
    gt[:, crop.top:crop.bottom, crop.left:crop.right] = (
        np.asarray(_batch_masks(jnp.asarray(med), jnp.asarray(std), **opts.mask_kwargs())) & (n_open > 0)[:, None, None])
    if masks is not None:
        masks = np.asarray(masks, bool)
        if masks.shape != (E, H, W):
            raise ValueError(f"masks must be [E, H, W] = {(E, H, W)}, got {masks.shape}")
        gt = masks & np.asarray(crop.as_mask(H, W))
        opts = dataclasses.replace(opts, pgt_adapt_rounds=0)  # a given target has no scores to adapt
    for i in range(E):
        if status[i] != "ok":
            continue
        if n_open[i] < opts.min_open_frames:
            status[i] = f"only {n_open[i]} open frames (g < {opts.tau_open}); need {opts.min_open_frames}"
        elif not gt[i].any():
            status[i] = "empty pseudo-ground-truth mask (uniform frames, e.g. all black)"
    ok = np.array([s == "ok" for s in status])

    results = [CalibrationResult(T0[i], 1.0, False, 0, 0, int(n_open[i]), status[i]) for i in range(E)]
    if not ok.any():
        return results
    idx = np.flatnonzero(ok)
    renderer = mask_renderer(embodiment)
    q_open = jnp.asarray(embodiment.qpos(embodiment.arm_home(), 0.0), jnp.float32)
    # The loss lives inside the crop, so render only the crop: the same pixels (pixel-centre rule)
    # with the principal point moved by the crop's corner.
    K_crop = K[idx].copy()
    K_crop[:, 0, 2] -= crop.left
    K_crop[:, 1, 2] -= crop.top
    gt_crop = gt[idx][:, crop.top:crop.bottom, crop.left:crop.right]
    # Solve a fixed-size batch (bad episodes replaced by copies of a good one, results dropped)
    # so every call with E episodes reuses one compiled solver.
    fill = np.concatenate([np.arange(len(idx)), np.zeros(E - len(idx), int)])
    T_opt, loss, conv, n_iter, n_evals, quant = _sharded_solve(
        renderer, q_open, T0[idx][fill], K_crop[fill], gt_crop[fill], med[idx][fill], std[idx][fill], ch, cw, opts)
    for j, i in enumerate(idx):
        results[i] = CalibrationResult(np.asarray(T_opt[j], np.float64), float(loss[j]), bool(conv[j]),
                                       int(n_iter[j]), int(n_evals[j]), int(n_open[i]), "ok",
                                       pgt_quantiles=tuple(float(v) for v in quant[j]))
    return results


def calibrate_episode(
    embodiment: Embodiment, frames, gripper, K, T_ee_cam_init, **options
) -> CalibrationResult:
    """Calibrate one episode (frames [N, H, W, 3] uint8, gripper [N], 0 = open). See module doc.

    Raises ValueError for inputs that make the episode meaningless (mismatched lengths, no open
    frames, empty pseudo-GT); `calibrate_episodes` flags those instead.
    """
    frames, gripper = np.asarray(frames), np.asarray(gripper)
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be [N, H, W, 3] uint8, got shape {frames.shape}")
    if len(frames) != len(gripper.reshape(-1)):
        raise ValueError(f"frames ({len(frames)}) and gripper ({gripper.size}) must have the same length")
    res = calibrate_episodes(embodiment, [(frames, gripper)], K, T_ee_cam_init, **options)[0]
    if res.status != "ok":
        raise ValueError(f"episode not calibrated: {res.status}")
    return res


def flag_outliers(results: list[CalibrationResult], T_ref, fraction: float = 0.01) -> dict:
    """Flag the calibrated episodes furthest from T_ref (the initial pose: [4, 4], or [E, 4, 4]
    per result) in translation or in geodesic rotation: the furthest `fraction` of the n
    calibrated ones in each, i.e. floor(fraction * n) per measure (none below 1 / fraction
    episodes), at most twice that together; an episode tied with the first one kept is kept.
    Sets each result's `outlier`; returns the counts and the thresholds (flagged: distance
    strictly above; None when nothing can be flagged)."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"outlier fraction must be in [0, 1) (0.01 = the paper's 1 %), got {fraction!r}")
    T_ref = np.asarray(T_ref, np.float64)
    if T_ref.shape not in ((4, 4), (len(results), 4, 4)):
        raise ValueError(f"T_ref must be [4, 4] or one pose per result [{len(results)}, 4, 4], got {T_ref.shape}")
    ok = [i for i, r in enumerate(results) if r.status == "ok"]
    k = int(np.floor(fraction * len(ok) + 1e-9))
    counts = dict(calibrated=len(ok), outliers=0, outliers_translation=0, outliers_rotation=0,
                  translation_threshold_m=None, rotation_threshold_deg=None)
    for r in results:
        r.outlier = False
    if not ok or not k:
        return counts
    T = np.stack([results[i].T_ee_cam for i in ok])
    ref = T_ref[ok] if T_ref.ndim == 3 else np.broadcast_to(T_ref, T.shape)
    flagged = np.zeros(len(ok), bool)
    for name, unit, d in zip(("translation", "rotation"), ("m", "deg"), pose_errors(T, ref)):
        threshold = float(np.sort(d)[-1 - k])  # the (k + 1)-th furthest: kept
        over = d > threshold
        flagged |= over
        counts[f"outliers_{name}"], counts[f"{name}_threshold_{unit}"] = int(over.sum()), threshold
    for i, f in zip(ok, flagged):
        results[i].outlier = bool(f)
    counts["outliers"] = int(flagged.sum())
    return counts
