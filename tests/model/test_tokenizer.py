"""Prompt tokenization: byte backend, state bins (openpi's rule), SentencePiece loading."""

from __future__ import annotations

import numpy as np
import pytest

from cloak_jax.model import ByteTokenizer, PromptTokenizer, SentencePieceTokenizer, discretize_state
from cloak_jax.model.tokenizer import format_prompt


def test_state_bins_follow_openpi_rule():
    s = np.array([-1.0, -0.999, 0.0, 0.5, 0.9999, 1.0, 3.0, -3.0])
    ref = np.digitize(s, bins=np.linspace(-1, 1, 257)[:-1]) - 1  # openpi's expression
    np.testing.assert_array_equal(discretize_state(s), np.clip(ref, 0, 255))
    np.testing.assert_array_equal(discretize_state(s), [0, 0, 128, 192, 255, 255, 255, 0])


def test_prompt_format_and_byte_roundtrip():
    text = format_prompt("pick_up the\ncube ", np.array([-1.0, 0.0]))
    assert text == "Task: pick up the cube, State: 0 128;\nAction: "
    bt = ByteTokenizer()
    assert bt.decode(bt.encode(text)) == text
    tok = PromptTokenizer(bt, 80)
    ids, mask = tok.tokenize("pick_up the\ncube ", np.array([-1.0, 0.0]))
    n = 1 + len(text.encode())
    assert ids.dtype == np.int32 and mask.dtype == np.bool_
    assert ids[0] == bt.bos_id and mask.sum() == n and not mask[n:].any() and (ids[n:] == bt.pad_id).all()
    assert bt.decode(ids) == text
    ids2, masks2 = tok.tokenize_batch(["a", "bb"], [np.zeros(1), np.ones(1)])
    assert ids2.shape == masks2.shape == (2, 80)


def test_sentencepiece_model_file(tmp_path):
    spm = pytest.importorskip("sentencepiece")
    corpus = tmp_path / "corpus.txt"
    corpus.write_text("\n".join(["Task: pick up the red cube, State: 1 2 3;", "Action: open the drawer"] * 50))
    spm.SentencePieceTrainer.train(
        input=str(corpus), model_prefix=str(tmp_path / "sp"), vocab_size=60, model_type="bpe",
        pad_id=0, unk_id=1, bos_id=2, eos_id=3,
    )  # fmt: skip
    sp = SentencePieceTokenizer(tmp_path / "sp.model")
    assert sp.vocab_size == 60 and sp.pad_id == 0 and sp.bos_id == 2
    tok = PromptTokenizer(sp, 64)
    ids, mask = tok.tokenize("pick up the red cube", np.array([0.0]))
    assert ids[0] == 2 and 1 < mask.sum() < 64
    assert list(ids[1 : mask.sum()]) == sp.encode(format_prompt("pick up the red cube", np.array([0.0])))
    assert sp.decode(sp.encode("pick up the red cube")) == "pick up the red cube"
