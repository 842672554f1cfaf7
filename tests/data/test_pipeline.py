"""The input pipeline: the batch contract, normalization, tokens, exact resume, seeds, shards."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from cloak_jax.data import (
    BATCH_KEYS,
    from_delta,
    DataConfig,
    ensure_norm_stats,
    load_norm_stats,
    make_loader,
    normalize,
    stats_from_json,
    stats_to_json,
    unnormalize,
    write_norm_stats,
)
from cloak_jax.data.pipeline import delta_action_rows
from cloak_jax.letterbox import letterbox
from cloak_jax.model.tokenizer import ByteTokenizer

from .conftest import decode_frame, state_of, write_tiny

L = 96  # prompt budget of these tests


@pytest.fixture
def config(tmp_path) -> DataConfig:
    root = write_tiny(tmp_path / "ds", lengths=(20, 12, 9, 15, 11, 13), nan_action=(4,))
    cfg = DataConfig(root=str(root), batch_size=4, max_token_len=L, val_fraction=0.2, read_threads=2)
    write_norm_stats(cfg)
    return cfg


def take(it, n):
    return [next(it) for _ in range(n)]


def test_batch_contract(config):
    loader = make_loader(config)
    b = next(iter(loader))
    B = 4
    spec = {"wrist": (np.uint8, (B, 224, 224, 3)), "exterior": (np.uint8, (B, 224, 224, 3)),
            "state": (np.float32, (B, 8)), "actions": (np.float32, (B, 16, 8)), "qpos_src": (np.float32, (B, 8)),
            "T_ee_cam": (np.float32, (B, 4, 4)), "tokens": (np.int32, (B, L)), "token_mask": (np.bool_, (B, L)),
            "episode_index": (np.int32, (B,)), "frame_index": (np.int32, (B,))}
    assert set(b) == set(BATCH_KEYS) == set(spec)
    for k, (dtype, shape) in spec.items():
        assert b[k].dtype == dtype and b[k].shape == shape, k
    assert set(b["episode_index"]) <= set(loader.episodes.episodes("train"))
    for i in range(B):  # each sample agrees with the episode it names
        e, t = int(b["episode_index"][i]), int(b["frame_index"][i])
        raw = loader.episodes.sample(e, t)
        np.testing.assert_array_equal(b["qpos_src"][i], raw["state"])
        np.testing.assert_allclose(b["state"][i], normalize(raw["state"], loader.norm_stats["state"]), atol=1e-6)
        np.testing.assert_allclose(b["actions"][i], normalize(raw["actions"], loader.norm_stats["actions"]), atol=1e-6)
        np.testing.assert_array_equal(b["wrist"][i], np.asarray(letterbox(raw["wrist"], 224, 224)))
        # letterboxed 36 x 64 -> 126 x 224 band, 49 rows of zero padding above and below
        assert (b["wrist"][i, :49] == 0).all() and (b["wrist"][i, 175:] == 0).all()
        assert b["wrist"][i, 49:175].max() > 200  # the image band (MP4 is lossy)


def test_norm_stats_are_train_quantiles(config):
    loader = make_loader(config)
    eps = loader.episodes
    assert eps.report.nonfinite == 1  # episode 4 has a NaN action: skipped, not in the statistics
    rows = np.concatenate([state_of(int(e), eps.episode(int(e))["length"]) for e in eps.episodes("train")])
    s = load_norm_stats(config.root + "/meta/norm_stats.json")["state"]
    np.testing.assert_allclose(s.q01, np.percentile(rows, 1, axis=0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(s.q99, np.percentile(rows, 99, axis=0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(normalize(s.q01, s), -1.0, atol=1e-5)
    np.testing.assert_allclose(normalize(s.q99, s), 1.0, atol=1e-5)
    x = np.random.default_rng(0).normal(size=(5, 8)).astype(np.float32)
    np.testing.assert_allclose(unnormalize(normalize(x, s), s), x, atol=1e-5)
    back = stats_from_json(json.loads(json.dumps(stats_to_json(loader.norm_stats))))  # checkpoint round trip
    for k in ("state", "actions"):
        np.testing.assert_array_equal(back[k].q01, loader.norm_stats[k].q01)
        np.testing.assert_array_equal(back[k].q99, loader.norm_stats[k].q99)
    with pytest.raises(ValueError, match="lacks field 'q99'"):
        stats_from_json({"norm_stats": {"state": {"mean": [0], "std": [1], "q01": [0]}, "actions": {}}})


def test_tokens_hold_prompt_and_discretized_state(config):
    b = next(iter(make_loader(config)))
    tok = ByteTokenizer()
    for i in range(4):
        n = int(b["token_mask"][i].sum())
        assert b["token_mask"][i, :n].all() and not b["token_mask"][i, n:].any()
        assert b["tokens"][i, 0] == tok.bos_id and (b["tokens"][i, n:] == tok.pad_id).all()
        s = b["state"][i].astype(np.float64)  # openpi's bins: 256 over [-1, 1], -1 below -1 (not clipped)
        bins = np.where(s < -1.0, -1, np.clip(np.floor((s + 1.0) / 2.0 * 256), 0, 255)).astype(int)
        e = int(b["episode_index"][i])
        expect = f"Task: task number {e}, State: {' '.join(map(str, bins))};\nAction: "
        assert tok.decode(b["tokens"][i, 1:n]) == expect


def test_state_dropout_drops_the_state_tokens_of_a_share_of_train_samples(config):
    tok = ByteTokenizer()
    cfg = dataclasses.replace(config, state_dropout=0.5)
    it = iter(make_loader(cfg))
    batches = take(it, 30)  # two epochs of the 60 train frames
    state = it.get_state()
    visits = {}  # (episode, frame) -> dropped at each visit
    for b in batches:
        for i in range(len(b["tokens"])):
            n = int(b["token_mask"][i].sum())
            text = tok.decode(b["tokens"][i, 1:n])
            e, t = int(b["episode_index"][i]), int(b["frame_index"][i])
            assert text.startswith(f"Task: task number {e}")  # the prompt always stays
            visits.setdefault((e, t), []).append("State:" not in text)
    dropped = [d for v in visits.values() for d in v]
    assert 0.3 < np.mean(dropped) < 0.7, np.mean(dropped)
    assert any(len(set(v)) == 2 for v in visits.values())  # a fresh draw per visit, not a fixed subset
    again = iter(make_loader(cfg))  # resume: the same draws
    again.set_state(state)
    np.testing.assert_array_equal(next(it)["tokens"], next(again)["tokens"])
    for b in take(iter(make_loader(cfg, "val")), 2):  # validation = deployment: the state is always there
        assert all("State:" in tok.decode(x) for x in b["tokens"])
    with pytest.raises(ValueError, match="state_dropout must lie in"):
        dataclasses.replace(config, state_dropout=1.0)


def test_delta_actions_are_the_chunk_minus_its_state_normalized_by_the_deltas_quantiles(config):
    cfg = dataclasses.replace(config, delta_actions=True)
    assert ensure_norm_stats(cfg) is not None  # its own file, made on first use; the absolute one is kept
    assert load_norm_stats(config.root + "/meta/norm_stats.json")["actions"].q01.tolist() == \
        make_loader(config).norm_stats["actions"].q01.tolist()
    loader = make_loader(cfg)
    eps = loader.episodes
    rows = []  # the deltas by hand: every frame's 16 actions (the last repeated) minus its state's joints
    for e in eps.episodes("train"):
        ep = eps.episode(int(e))
        for t in range(ep["length"]):
            chunk = ep["action"][np.minimum(t + np.arange(16), ep["length"] - 1)].astype(np.float64)
            chunk[:, :7] -= ep["state"][t, :7]
            rows.append(chunk)
    rows = np.concatenate(rows)
    s = loader.norm_stats["actions"]
    np.testing.assert_allclose(s.q01, np.percentile(rows, 1, axis=0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(s.q99, np.percentile(rows, 99, axis=0), rtol=1e-5, atol=1e-6)
    b = next(iter(loader))
    for i in range(len(b["actions"])):  # deployment's inverse recovers the absolute chunk
        raw = eps.sample(int(b["episode_index"][i]), int(b["frame_index"][i]))
        back = from_delta(unnormalize(b["actions"][i], s), b["qpos_src"][i])
        np.testing.assert_allclose(back[:, :7], raw["actions"][:, :7], atol=1e-5)
        np.testing.assert_allclose(back[:, 7], raw["actions"][:, 7], atol=1e-5)  # the gripper stays absolute
    sub = delta_action_rows(eps, "train", max_frames=7)  # a large split: every k-th frame's chunk
    n = eps.num_frames("train")
    assert len(sub) == 16 * len(range(0, n, -(-n // 7)))


def test_resume_gives_the_same_next_batches(config):
    it = iter(make_loader(config))
    take(it, 3)
    state = it.get_state()
    after = take(it, 4)
    it2 = iter(make_loader(config))
    it2.set_state(state)
    again = take(it2, 4)
    for a, b in zip(after, again):
        for k in BATCH_KEYS:
            np.testing.assert_array_equal(a[k], b[k])


def test_seed_fixes_the_order(config):
    order = lambda cfg: np.concatenate([b["episode_index"] * 100 + b["frame_index"]  # noqa: E731
                                        for b in take(iter(make_loader(cfg)), 6)])
    a, b = order(config), order(dataclasses.replace(config, read_threads=1))
    np.testing.assert_array_equal(a, b)  # same seed, same order, whatever the reader threads
    assert not np.array_equal(a, order(dataclasses.replace(config, seed=1)))
    n = make_loader(config).episodes.num_frames("train")
    assert len(set(a[: n - n % 4].tolist())) == min(len(a), n - n % 4)  # an epoch visits frames without repeats


def test_shards_are_disjoint_and_cover(config):
    cfg = dataclasses.replace(config, batch_size=2)
    seen = []
    for k in range(2):
        loader = make_loader(cfg, shuffle=False, num_epochs=1, shard_index=k, shard_count=2)
        assert loader.batch_size == 1
        seen.append({(int(b["episode_index"][0]), int(b["frame_index"][0])) for b in loader})
    n = make_loader(cfg).episodes.num_frames("train")
    assert not seen[0] & seen[1] and len(seen[0] | seen[1]) == n - n % 2


def test_val_loader_one_pass_over_val(config):
    loader = make_loader(config, "val", drop_remainder=False)
    eps = loader.episodes
    got = [(int(e), int(t)) for b in loader for e, t in zip(b["episode_index"], b["frame_index"])]
    want = [(int(e), t) for e in eps.episodes("val") for t in range(eps.episode(int(e))["length"])]
    assert got == want and set(eps.episodes("val")).isdisjoint(eps.episodes("train"))


def test_bad_inputs(config, tmp_path):
    with pytest.raises(ValueError, match="not divisible"):
        make_loader(config, shard_count=3)
    with pytest.raises(ValueError, match="fewer than batch_size"):
        make_loader(dataclasses.replace(config, batch_size=4096))
    with pytest.raises(FileNotFoundError, match="write_norm_stats"):
        make_loader(dataclasses.replace(config, norm_stats=str(tmp_path / "none.json")))
    with pytest.raises(ValueError, match="split must be"):
        make_loader(config, "test")
    with pytest.raises(ValueError, match="DataConfig.batch_size must be >= 1"):
        dataclasses.replace(config, batch_size=0)
    with pytest.raises(FileNotFoundError, match="neither 'byte' nor a file"):
        dataclasses.replace(config, tokenizer="gemma.model")


def test_corrupt_video_fails_loudly_in_the_loader(config):
    from cloak_jax.data import read_meta

    loader = make_loader(config, shuffle=False)
    meta = read_meta(config.root)
    for e in loader.episodes.episodes("train"):
        meta.video_path("observation.images.wrist_left", int(e)).write_bytes(b"garbage")
    with pytest.raises(ValueError, match="cannot be decoded"):
        next(iter(loader))


def test_decoded_frames_match_labels(config):
    b = next(iter(make_loader(config)))
    for i in range(4):  # the letterboxed band still carries the frame's code when undone
        import cv2

        band = cv2.resize(b["wrist"][i, 49:175], (64, 36), interpolation=cv2.INTER_AREA)
        assert decode_frame(band) == (int(b["episode_index"][i]), int(b["frame_index"][i]))


def test_state_is_json_and_refuses_another_loader(config):
    it = iter(make_loader(config))
    next(it)
    state = json.loads(json.dumps(it.get_state()))  # survives a JSON round trip (orbax JsonSave)
    other = iter(make_loader(dataclasses.replace(config, seed=5)))
    with pytest.raises(ValueError, match="does not match"):
        other.set_state(state)
    same = iter(make_loader(config))
    same.set_state(state)
    np.testing.assert_array_equal(next(same)["frame_index"], next(it)["frame_index"])


def test_loader_makes_no_implicit_transfers(config):
    import jax

    it = iter(make_loader(config))
    with jax.transfer_guard("disallow"):  # what a training loop may set around next(batch)
        b = next(it)
    assert b["wrist"].shape == (4, 224, 224, 3)


def test_batch_sheet(config, tmp_path):
    import cv2

    from cloak_jax.figures.data import HEADER_PX, batch_sheet

    b = next(iter(make_loader(config)))
    img = cv2.imread(str(batch_sheet(b, tmp_path / "sheet.png")))
    assert img.shape == (HEADER_PX + 4 * (22 + 224), 2 * 224, 3)  # the column headers, then a row per sample
    top = HEADER_PX + 22
    np.testing.assert_array_equal(img[top:top + 224, :224, ::-1], b["wrist"][0])  # lossless PNG of the model input


def test_training_refuses_a_wrist_video_of_another_size(tiny):
    """The masks' geometry comes from the config's wrist_src_hw: a dataset whose wrist video has
    another size is refused with the setting to change, not trained on misaligned masks."""
    import dataclasses

    from cloak_jax.train import get_config
    from cloak_jax.train.loop import _loader_data

    cfg = dataclasses.replace(get_config("debug_cloak"), dataset_dir=str(tiny), make_fixture=False)
    with pytest.raises(ValueError, match=r"wrist_src_hw = \[\d+, \d+\]"):
        _loader_data(cfg, cfg.model_config())


def test_norm_stats_of_another_split_are_refused_then_recomputed(config, tmp_path):
    """Statistics written for one split are not used for another (the file records its split)."""
    other = dataclasses.replace(config, val_fraction=0.5)
    with pytest.raises(ValueError, match="train split .* but this config's train split"):
        make_loader(other)
    done = ensure_norm_stats(other)
    assert done and "recomputed" in done and ensure_norm_stats(other) is None  # now current
    loader = make_loader(other)
    rows = np.concatenate([state_of(int(e), loader.episodes.episode(int(e))["length"])
                           for e in loader.episodes.episodes("train")])
    np.testing.assert_allclose(loader.norm_stats["state"].q99, np.percentile(rows, 99, axis=0), rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="recompute them"):  # and the first split's loader now refuses
        make_loader(config)
    # a file named explicitly (e.g. openpi's DROID statistics, no split record) is used as given
    explicit = tmp_path / "droid_norm_stats.json"
    explicit.write_text(json.dumps(stats_to_json(loader.norm_stats)))
    assert make_loader(dataclasses.replace(config, norm_stats=str(explicit))).norm_stats["state"].q99.shape == (8,)
    assert ensure_norm_stats(dataclasses.replace(config, norm_stats=str(explicit))) is None
    # a default-path file without a split record (older versions, or copied in) is kept, with a warning
    default = tmp_path / "ds" / "meta" / "norm_stats.json"
    default.write_text(explicit.read_text())
    assert ensure_norm_stats(config) is None and default.read_text() == explicit.read_text()
    with pytest.warns(UserWarning, match="records no train split"):
        make_loader(config)
