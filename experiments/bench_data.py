"""Loader throughput: samples/s of `cloak_jax.data.make_loader` (decode + normalize + tokenize + letterbox).

    python experiments/bench_data.py --root data/sim --batch-size 32 --batches 20
    python experiments/bench_data.py            # generates the small synthetic fixture in a temp dir

Prints one line per reader-thread count: samples/s over `--batches` batches after one warm-up
batch (which compiles the letterbox), plus the per-stage costs measured separately: decoding one
sample (two 180 x 320 frames, random access), and letterboxing one batch (two cameras, CPU
device). Runtime: about (warm-up + batches * batch_size / rate) per setting; ~1 min with the
defaults on a 2-core CPU. On a GPU host it runs unchanged (letterbox stays on the CPU device);
compare its samples/s to the train step's samples/s (batch_size * steps/s): the accelerator
never waits while loader samples/s exceeds it.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import cloak_jax  # noqa: E402,F401  (CPU XLA flag before jax)
import numpy as np  # noqa: E402
import tyro  # noqa: E402

from cloak_jax.data import DataConfig, make_loader, open_episodes  # noqa: E402
from cloak_jax.data.pipeline import LetterboxImages  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Args:
    root: str | None = None  # dataset folder; None: generate the synthetic fixture in a temp dir
    batch_size: int = 32  # samples per batch
    batches: int = 20  # timed batches per setting
    read_threads: tuple[int, ...] = (1, 2, 4, 8)  # grain reader threads to compare
    worker_count: int = 0  # grain worker processes


def main(args: Args) -> None:
    root = args.root
    if root is None:
        from cloak_jax.data import synthetic

        root = synthetic.fixture(os.path.join(tempfile.mkdtemp(), "fixture"))
    base = DataConfig(root=str(root), batch_size=args.batch_size, worker_count=args.worker_count)
    eps = open_episodes(base)
    print(f"dataset {root}: {eps.report.summary()}; cpu count {os.cpu_count()}")

    rng = np.random.default_rng(0)
    e_t = [eps.locate("train", int(i)) for i in rng.integers(eps.num_frames("train"), size=64)]
    t0 = time.perf_counter()
    samples = [eps.sample(e, t) for e, t in e_t]
    decode_ms = (time.perf_counter() - t0) / len(e_t) * 1e3
    batch = {k: np.stack([s[k] for s in samples[: args.batch_size]]) for k in ("wrist", "exterior")}
    lb = LetterboxImages(base.image_size)
    lb.map(batch)  # compile
    t0 = time.perf_counter()
    for _ in range(5):
        lb.map(batch)
    lb_ms = (time.perf_counter() - t0) / 5 * 1e3
    print(f"decode (2 frames, random access): {decode_ms:.2f} ms/sample; "
          f"letterbox (2 x {args.batch_size} images): {lb_ms:.1f} ms/batch")

    for n in args.read_threads:
        cfg = dataclasses.replace(base, read_threads=n)
        it = iter(make_loader(cfg, episodes=eps))
        next(it)  # warm-up: compiles, fills the prefetch buffer
        t0 = time.perf_counter()
        for _ in range(args.batches):
            next(it)
        dt = time.perf_counter() - t0
        print(f"read_threads={n:2d} workers={args.worker_count}: {args.batches * args.batch_size / dt:8.1f} samples/s "
              f"({dt / args.batches * 1e3:.0f} ms/batch of {args.batch_size})")


if __name__ == "__main__":
    main(tyro.cli(Args))
