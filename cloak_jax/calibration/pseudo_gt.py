"""Pseudo-ground-truth gripper mask from an episode's own wrist frames (supplement, Alg. 1).

DROID's wrist view has two properties the mask exploits: the gripper occupies roughly the same
image region in every episode, and its pixels are dark with low temporal variance compared with
the moving scene. Over the episode's gripper-open frames (g < tau_open; **g = 0 is open**),
inside a crop where the gripper always appears, we compute per pixel the temporal median of the
grayscale intensity and its temporal standard deviation, keep the pixels below the (spatial)
median of each score — M_int (dark) and M_std (rigid) — and intersect them:
M_gt = M_int ∩ M_std. A dark background is dark but not rigid; a solid table that never moves
in the view is rigid but (in general) not dark; only the gripper is both.

That is the paper's rule and always the core of the mask. On top of it, optional refinements
(each a keyword of `pseudo_gt_mask` and a field of `CalibrationOptions`; the defaults below are
what the calibration uses unless told otherwise):

* ``otsu`` (default ``()`` = off, the paper's exact rule): a pixel must also lie below the Otsu
  split of each named score's histogram over the crop (``("intensity", "std")`` for both). The
  spatial median is a fixed 50 % quantile, so when the gripper covers a third of the crop the
  intensity median falls inside the background and background pixels just below it (shadows,
  dark objects) pass; Otsu's two-class split falls between the dark gripper and the
  background. Below the median AND below Otsu: the result is a subset of the paper's mask.
  Measured on the 50 synthetic benchmark episodes (experiments/calibrate.py --synthetic 50,
  2026-12-14): it lifts the pseudo-GT's IoU with the true mask inside the crop from median
  0.874 / min 0.599 to 0.927 / 0.772 and the worst calibrated mask IoU from 0.661 to 0.835,
  but not the median calibrated IoU (0.964 -> 0.965), and the p95 rotation error grew from
  2.83 to 3.22 deg (goal <= 3); so it is not the default.
* ``open_px`` / ``close_px`` (default 0 / 0 = off): binary opening (removes specks and strands
  thinner than ``k`` pixels) then closing (fills gaps thinner than ``k``) with a ``k x k`` square.
  Pixels beyond the crop count as foreground for the erosions, so a gripper part that enters
  through the crop's edge is not eaten from that edge. Off by default: on the benchmark
  episodes a 3 x 3 opening removes specks (pseudo-GT IoU 0.874 -> 0.891) but also thin gripper
  edges, 5 x 5 costs more than it gains, and neither moved the pose a random-search proxy picks.
* ``border_sides`` (default ``""`` = off): keep only the 8-connected components that touch the
  named sides of the crop (letters of ``"tblr"``: top, bottom, left, right). The gripper enters
  the wrist view through the image border; a blob inside the crop is a dark static object.
  Off by default: on the benchmark episodes the false positives are mostly attached to the
  fingers (they pass the filter), and after an opening cuts thin gripper parts it drops them.

**Pose-adapted quantiles** (`adapt_quantiles`; used by the calibration's rounds after the first,
``CalibrationOptions.pgt_adapt_rounds``): the paper's rule is the point (0.5, 0.5) of a family
of masks "below the q_int quantile of the intensity and below the q_std quantile of the std".
The median is right only when the gripper's share of the crop and of the dark pixels happens to
suit it; on the 50 synthetic benchmark episodes the best pair per episode (chosen against the
true mask) ranges over q_int 0.20–0.60 and q_std 0.25–0.90 and lifts the pseudo-GT's IoU with
the true mask in the crop from 0.870 to 0.963 (medians). The truth is unknown, but after a first
solve our own mask at the estimated pose is a close stand-in: `adapt_quantiles` picks the pair
whose mask best matches it (IoU), and the calibration fits that target again. Two numbers per
episode are all the estimate chooses, so the target cannot copy the estimate's pose error; the
pixels are still decided by the episode's scores. After the default two adapted rounds the
targets reach pseudo-GT IoU 0.967 (median; min 0.866, vs 0.874 / 0.599 for the median rule)
and the calibrated median pose error drops from 1.74 mm / 0.67 deg to 1.44 mm / 0.38 deg
(measured 2026-12-14, docs/benchmarks.md).

**Fractional target** (`soft_mask_from_scores`; the calibration's adapted rounds fit it,
``CalibrationOptions.pgt_soft``, default 0.15; 0 = the hard mask): each score's step at its
quantile q becomes a linear ramp from the (q - w) to the (q + w) spatial quantile, the two ramps
multiplied, and the solver's soft IoU (sum of minima over sum of maxima) is taken against that.
Pixels far inside both thresholds count fully, pixels near a threshold — silhouette pixels,
whose median and std blend gripper and background, and borderline shading — count in part, so
one borderline pixel no longer flips the target. This is an empirical choice, measured on the
two sets of 50 synthetic benchmark episodes (2026-12-16, docs/benchmarks.md; w chosen on the
first set, checked on the second): w = 0.15 lifts the median mask IoU from 0.9700 / 0.9694
(hard target) to 0.9738 / 0.9718 and the median pose error from 1.45 / 1.62 mm to 1.30 /
1.51 mm (w = 0.05 / 0.10 / 0.20: 0.9711 / 0.9734 / 0.9734 on the first set). The ramp's value
is not the pixel's coverage: in a toy scene whose background scores are spread uniformly just
above the gripper's, it under-counts outline pixels and the loss's minimum moves off the true
pose by ~0.5 mm (checked 2026-12-16), so on data unlike the benchmark compare `pgt_soft=0`.

All of it is pure and fixed-shape (histograms with a fixed bin count, morphology as
`reduce_window`, components as a flood fill by dilation constrained to the mask in a
`while_loop`), so it jits and vmaps over episodes.

Shapes: ``N`` frames (padded; `valid` marks real ones), ``H x W`` image. Fixed shapes throughout
so a batch of episodes of different lengths vmaps without Python loops.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, UInt8

# ITU-R BT.601 luma, as cv2.cvtColor(RGB2GRAY).
_LUMA = jnp.array([0.299, 0.587, 0.114], dtype=jnp.float32)

SCORES = ("intensity", "std")
SIDES = "tblr"
# Defaults of the refinements (also `CalibrationOptions`' defaults).
DEFAULT_OTSU: tuple[str, ...] = ()  # the paper's exact rule; ("intensity", "std") opts in
DEFAULT_OPEN_PX = 0
DEFAULT_CLOSE_PX = 0
DEFAULT_BORDER_SIDES = ""
PAPER_QUANTILES = (0.5, 0.5)  # (q_int, q_std): below the spatial median of both scores
DEFAULT_ADAPT_BINS = 128  # quantile grid of `adapt_quantiles`: 1/128 ... 1
DEFAULT_SOFT = 0.15  # quantile half-width of the fractional target's ramps (`soft_mask_from_scores`)


@dataclasses.dataclass(frozen=True)
class Crop:
    """Image region (pixel rows [top, bottom), columns [left, right)) where the gripper lives."""

    top: int
    bottom: int
    left: int
    right: int

    def check(self, height: int, width: int) -> None:
        if not (0 <= self.top < self.bottom <= height and 0 <= self.left < self.right <= width):
            raise ValueError(
                f"crop {self} lies outside the {height} x {width} image (need 0 <= top < bottom <= "
                f"{height} and 0 <= left < right <= {width})"
            )

    def as_mask(self, height: int, width: int) -> Bool[Array, "h w"]:
        r = jnp.arange(height)[:, None]
        c = jnp.arange(width)[None, :]
        return (r >= self.top) & (r < self.bottom) & (c >= self.left) & (c < self.right)

    @staticmethod
    def fraction(height: int, width: int, top=0.6, left=0.25, bottom=1.0, right=1.0) -> "Crop":
        """A crop given as image fractions; the default, rows 60-100 % x columns 25-100 %, is the
        DROID wrist view's lower part where the gripper always appears (calibration's default)."""
        return Crop(int(round(top * height)), int(round(bottom * height)), int(round(left * width)),
                    int(round(right * width)))


def _masked_median(x: Float[Array, "n p"], keep: Bool[Array, " n"]) -> Float[Array, " p"]:
    """Median over the kept rows of x (lower median for even counts), fixed shape."""
    big = jnp.finfo(x.dtype).max
    xs = jnp.sort(jnp.where(keep[:, None], x, big), axis=0)
    k = jnp.maximum(jnp.sum(keep) - 1, 0) // 2
    return jnp.take(xs, k, axis=0)


# ----------------------------------------------------------------------------- refinements


def otsu_threshold(x: Float[Array, " p"], bins: int = 256) -> Float[Array, ""]:
    """Otsu's split of the values x: the threshold t maximising the between-class variance of
    {x < t} and {x >= t}, searched over `bins` equal steps of [min x, max x] (fixed shape).
    Constant x gives t = min x, so `x < t` is empty."""
    x = x.reshape(-1).astype(jnp.float32)
    lo, hi = jnp.min(x), jnp.max(x)
    span = jnp.maximum(hi - lo, 1e-12)
    idx = jnp.clip(jnp.floor((x - lo) / span * bins).astype(jnp.int32), 0, bins - 1)
    hist = jnp.zeros(bins, jnp.float32).at[idx].add(1.0)
    centres = lo + span * (jnp.arange(bins, dtype=jnp.float32) + 0.5) / bins
    w0 = jnp.cumsum(hist)[:-1]  # pixels in bins < k, for the split before bin k = 1..bins-1
    s0 = jnp.cumsum(hist * centres)[:-1]
    n, total = jnp.sum(hist), jnp.sum(hist * centres)
    w1 = n - w0
    between = w0 * w1 * (s0 / jnp.maximum(w0, 1e-12) - (total - s0) / jnp.maximum(w1, 1e-12)) ** 2
    # every split inside an empty stretch of the histogram is the same partition: take the
    # middle of the (first) run of maximal splits, not its dark end
    best = between >= jnp.max(between)
    first = jnp.argmax(best)
    breaks = (jnp.arange(bins - 1) >= first) & ~best  # the run of maximal splits ends before this
    last = jnp.where(jnp.any(breaks), jnp.argmax(breaks) - 1, bins - 2)
    t = lo + span * ((first + last) / 2 + 1) / bins
    return jnp.where(hi > lo, t, lo)


def dilate(m: Bool[Array, "h w"], k: int) -> Bool[Array, "h w"]:
    """Binary dilation by a k x k square (k odd); outside the image counts as background."""
    return jax.lax.reduce_window(m, False, jax.lax.bitwise_or, (k, k), (1, 1), "SAME")


def erode(m: Bool[Array, "h w"], k: int) -> Bool[Array, "h w"]:
    """Binary erosion by a k x k square (k odd); outside the image counts as foreground."""
    return jax.lax.reduce_window(m, True, jax.lax.bitwise_and, (k, k), (1, 1), "SAME")


def opening(m: Bool[Array, "h w"], k: int) -> Bool[Array, "h w"]:
    """Erode then dilate (k x k square): drops parts thinner than k px; k <= 1 is the identity."""
    return m if k <= 1 else dilate(erode(m, k), k)


def closing(m: Bool[Array, "h w"], k: int) -> Bool[Array, "h w"]:
    """Dilate then erode (k x k square): fills gaps thinner than k px; k <= 1 is the identity."""
    return m if k <= 1 else erode(dilate(m, k), k)


def components_touching(m: Bool[Array, "h w"], sides: str) -> Bool[Array, "h w"]:
    """The 8-connected components of m that touch the named image sides (letters of "tblr").

    A flood fill from the mask's pixels on those sides, by 3 x 3 dilation constrained to the
    mask, until nothing changes (a `while_loop`: at most one iteration per pixel of the longest
    path inside a component)."""
    bad = set(sides) - set(SIDES)
    if bad:
        raise ValueError(f"border sides must be letters of {SIDES!r} (top, bottom, left, right), got {sides!r}")
    if not sides:
        return m
    h, w = m.shape
    r, c = jnp.arange(h)[:, None], jnp.arange(w)[None, :]
    edge = jnp.zeros((h, w), bool)
    for s, e in dict(t=r == 0, b=r == h - 1, l=c == 0, r=c == w - 1).items():
        if s in sides:
            edge = edge | e
    seed = m & edge

    def body(state):
        _, cur = state
        return cur, dilate(cur, 3) & m

    def changed(state):
        prev, cur = state
        return jnp.any(prev != cur)

    return jax.lax.while_loop(changed, body, (jnp.zeros_like(seed), seed))[1]


def refine_mask(
    m: Bool[Array, "h w"], open_px: int = DEFAULT_OPEN_PX, close_px: int = DEFAULT_CLOSE_PX,
    border_sides: str = DEFAULT_BORDER_SIDES,
) -> Bool[Array, "h w"]:
    """The mask-level refinements, in order: opening, closing, border components (module doc)."""
    for name, k in (("open_px", open_px), ("close_px", close_px)):
        if k < 0 or (k > 1 and k % 2 == 0):
            raise ValueError(f"{name} must be 0, 1 (off) or an odd size >= 3, got {k}")
    return components_touching(closing(opening(m, open_px), close_px), border_sides)


# ----------------------------------------------------------------------------- the mask


def score_maps(
    frames: UInt8[Array, "n h w 3"],
    gripper: Float[Array, " n"],
    valid: Bool[Array, " n"],
    crop: Crop,
    tau_open: float = 0.1,
) -> tuple[Float[Array, "ch cw"], Float[Array, "ch cw"], Array]:
    """The two per-pixel scores inside the crop over the open frames (g < tau_open, valid):
    (temporal median of the grayscale intensity [ch, cw], its temporal std [ch, cw], number of
    open frames). Pure, fixed shape; with no open frame both maps are 0 and the count is 0."""
    n = frames.shape[0]
    use = valid & (gripper < tau_open)
    gray = jnp.einsum("nhwc,c->nhw", frames[:, crop.top:crop.bottom, crop.left:crop.right].astype(jnp.float32), _LUMA)
    ch, cw = gray.shape[1:]
    g = gray.reshape(n, -1)  # n p
    cnt = jnp.sum(use)
    med = jnp.where(cnt > 0, _masked_median(g, use), 0.0)
    wts = use.astype(jnp.float32)[:, None]
    mean = jnp.sum(g * wts, axis=0) / jnp.maximum(cnt, 1)
    std = jnp.sqrt(jnp.sum(((g - mean) ** 2) * wts, axis=0) / jnp.maximum(cnt, 1))
    return med.reshape(ch, cw), std.reshape(ch, cw), cnt


def _otsu_names(otsu) -> tuple[str, ...]:
    otsu = tuple(s.strip() for s in otsu.split(",") if s.strip()) if isinstance(otsu, str) else tuple(otsu)
    bad = set(otsu) - set(SCORES)
    if bad:
        raise ValueError(f"otsu must name scores among {SCORES}, got {otsu}")
    return otsu


def _otsu_ok(med, std, otsu: tuple[str, ...]) -> Bool[Array, "ch cw"]:
    ok = jnp.ones(med.shape, bool)
    if "intensity" in otsu:
        ok = ok & (med < otsu_threshold(med))
    if "std" in otsu:
        ok = ok & (std < otsu_threshold(std))
    return ok


def check_quantiles(quantiles) -> None:
    """Raise unless `quantiles` is a pair in (0, 1] (concrete values only)."""
    try:
        q = [float(v) for v in quantiles]
    except (TypeError, jax.errors.ConcretizationTypeError):
        return  # traced (inside the solver): its values come from `adapt_quantiles`
    if len(q) != 2 or not all(0.0 < v <= 1.0 for v in q):
        raise ValueError(f"quantiles must be (q_intensity, q_std), each in (0, 1]; got {quantiles!r} "
                         "((0.5, 0.5) is the paper's median rule)")


def mask_from_scores(
    med: Float[Array, "ch cw"],
    std: Float[Array, "ch cw"],
    quantiles=PAPER_QUANTILES,
    *,
    otsu: tuple[str, ...] = DEFAULT_OTSU,
    open_px: int = DEFAULT_OPEN_PX,
    close_px: int = DEFAULT_CLOSE_PX,
    border_sides: str = DEFAULT_BORDER_SIDES,
) -> Bool[Array, "ch cw"]:
    """The crop's mask from its score maps: below the `quantiles` = (q_int, q_std) spatial
    quantiles of both scores ((0.5, 0.5): the paper's median rule), below the Otsu split of the
    scores named in `otsu`, then the mask-level refinements. Pure; quantiles may be traced."""
    check_quantiles(quantiles)
    otsu = _otsu_names(otsu)
    q_int, q_std = quantiles
    m = (med < jnp.quantile(med, q_int)) & (std < jnp.quantile(std, q_std)) & _otsu_ok(med, std, otsu)
    return refine_mask(m, open_px, close_px, border_sides)


def soft_mask_from_scores(
    med: Float[Array, "ch cw"],
    std: Float[Array, "ch cw"],
    quantiles=PAPER_QUANTILES,
    width: float = DEFAULT_SOFT,
    *,
    otsu: tuple[str, ...] = DEFAULT_OTSU,
    open_px: int = DEFAULT_OPEN_PX,
    close_px: int = DEFAULT_CLOSE_PX,
    border_sides: str = DEFAULT_BORDER_SIDES,
) -> Float[Array, "ch cw"]:
    """The fractional version of `mask_from_scores` (module doc, "Fractional target"): per score
    a ramp from 1 at its (q - width) spatial quantile to 0 at its (q + width) quantile, the two
    ramps multiplied, 0 where a score named in `otsu` fails its Otsu split. A pixel well below
    both thresholds is 1, one well above either is 0, a silhouette pixel (its median and std
    blend gripper and background) lands in between. With mask-level refinements on, the hard
    mask they produce decides the support: its pixels are 1 and the ramp survives only within
    1 px of it (so removed specks stay removed and closed gaps stay filled). width -> 0 gives the
    hard mask (up to pixels exactly at a threshold). Pure; quantiles may be traced."""
    check_quantiles(quantiles)
    otsu = _otsu_names(otsu)

    def ramp(x, q):
        lo, hi = jnp.quantile(x, jnp.clip(jnp.stack([q - width, q + width]), 0.0, 1.0))
        return jnp.clip((hi - x) / jnp.maximum(hi - lo, 1e-6), 0.0, 1.0)

    q_int, q_std = quantiles
    soft = ramp(med, q_int) * ramp(std, q_std) * _otsu_ok(med, std, otsu)
    if open_px > 1 or close_px > 1 or border_sides:
        hard = mask_from_scores(med, std, quantiles, otsu=otsu, open_px=open_px, close_px=close_px,
                                border_sides=border_sides)
        soft = jnp.maximum(hard.astype(soft.dtype), soft * dilate(hard, 3))
    return soft


def adapt_quantiles(
    med: Float[Array, "ch cw"],
    std: Float[Array, "ch cw"],
    ref: Bool[Array, "ch cw"],
    *,
    otsu: tuple[str, ...] = DEFAULT_OTSU,
    bins: int = DEFAULT_ADAPT_BINS,
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """The quantile pair (q_int, q_std), each on the grid 1/bins, 2/bins, ..., 1, whose score mask
    (`mask_from_scores` before the mask-level refinements) has the highest IoU with `ref`.

    `ref` is the model's mask at the current pose estimate (the pose-adapted pseudo-GT, module
    doc). Every pair of the grid is scored at once: each pixel falls in the cell (a, b) of the
    first grid levels its scores pass, so a pair's mask is a 2-D prefix of the cells and its
    intersection and size are 2-D cumulative sums of two (bins + 1)^2 histograms.
    O(pixels + bins^2); pure, vmaps over episodes. Ties go to the smallest quantiles."""
    otsu = _otsu_names(otsu)
    levels = jnp.arange(1, bins + 1, dtype=jnp.float32) / bins
    m, s = med.reshape(-1), std.reshape(-1)
    # passes level k of a score iff score < threshold_k iff k >= (number of thresholds <= score)
    ia = jnp.searchsorted(jnp.quantile(m, levels), m, side="right")
    ib = jnp.searchsorted(jnp.quantile(s, levels), s, side="right")
    ia = jnp.where(_otsu_ok(med, std, otsu).reshape(-1), ia, bins)  # fails Otsu: in no mask
    r = ref.reshape(-1).astype(jnp.float32)
    cells = jnp.zeros((2, bins + 1, bins + 1), jnp.float32).at[:, ia, ib].add(jnp.stack([r, jnp.ones_like(r)]))
    inter, size = jnp.cumsum(jnp.cumsum(cells, axis=1), axis=2)[:, :bins, :bins]
    iou = inter / jnp.maximum(size + jnp.sum(r) - inter, 1.0)
    k = jnp.argmax(iou.reshape(-1))
    return levels[k // bins], levels[k % bins]


def pseudo_gt_mask(
    frames: UInt8[Array, "n h w 3"],
    gripper: Float[Array, " n"],
    valid: Bool[Array, " n"],
    crop: Crop,
    tau_open: float = 0.1,
    *,
    quantiles=PAPER_QUANTILES,
    otsu: tuple[str, ...] = DEFAULT_OTSU,
    open_px: int = DEFAULT_OPEN_PX,
    close_px: int = DEFAULT_CLOSE_PX,
    border_sides: str = DEFAULT_BORDER_SIDES,
) -> tuple[Bool[Array, "h w"], Array]:
    """(M_gt [H, W] bool, number of open frames used). Pure; jit/vmap over episodes.

    The paper's rule (below the spatial median of both scores; `quantiles` = (q_int, q_std)
    other than (0.5, 0.5) moves the two thresholds, e.g. to the pair `adapt_quantiles` chose),
    then the refinements of the module doc: `otsu` (scores that must also lie below their Otsu
    split; () = the paper's exact rule), `open_px`, `close_px` and `border_sides` (0, 0, "" =
    off), all computed in the crop. M_gt is False outside the crop. With no usable open frame
    the mask is all False and the count is 0 (the caller flags the episode).
    """
    h, w = frames.shape[1:3]
    med, std, cnt = score_maps(frames, gripper, valid, crop, tau_open)
    inside = mask_from_scores(med, std, quantiles, otsu=otsu, open_px=open_px, close_px=close_px,
                              border_sides=border_sides) & (cnt > 0)
    full = jnp.zeros((h, w), bool).at[crop.top:crop.bottom, crop.left:crop.right].set(inside)
    return full, cnt
