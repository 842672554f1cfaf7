"""Bad inputs raise clear errors (checked at trace time, so also under jit)."""

from __future__ import annotations

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cloak_jax.model import ByteTokenizer, PromptTokenizer


def _obs(debug, **kw):
    obs = debug.cfg.fake_batch(2).observation
    return dataclasses.replace(obs, **kw)


def test_image_of_wrong_size(debug):
    obs = debug.cfg.fake_batch(2).observation
    bad = _obs(debug, images={**obs.images, "wrist": jnp.zeros((2, 180, 320, 3))})
    with pytest.raises(ValueError, match=r"image 'wrist' has shape \(2, 180, 320, 3\), expected \(2, 224, 224, 3\)"):
        debug.sample(debug.state, jax.random.key(0), bad)


def test_uint8_image_is_rejected(debug):
    obs = debug.cfg.fake_batch(2).observation
    bad = _obs(debug, images={**obs.images, "exterior": jnp.zeros((2, 224, 224, 3), jnp.uint8)})
    with pytest.raises(ValueError, match="expected float in"):
        debug.sample(debug.state, jax.random.key(0), bad)


def test_patch_mask_of_wrong_length(debug):
    obs = debug.cfg.fake_batch(2).observation
    bad = _obs(debug, patch_masks={**obs.patch_masks, "wrist": jnp.zeros((2, 196), bool)})
    with pytest.raises(ValueError, match=r"patch mask 'wrist' has shape \(2, 196\), expected \(2, 256\)"):
        debug.sample(debug.state, jax.random.key(0), bad)


def test_missing_camera(debug):
    obs = debug.cfg.fake_batch(2).observation
    with pytest.raises(ValueError, match=r"lacks camera\(s\) \['wrist'\]"):
        debug.sample(debug.state, jax.random.key(0), _obs(debug, images={"exterior": obs.images["exterior"]}))
    with pytest.raises(ValueError, match="patch_masks lacks camera 'wrist'"):
        debug.sample(debug.state, jax.random.key(0), _obs(debug, patch_masks={"exterior": obs.patch_masks["exterior"]}))
    with pytest.raises(ValueError, match="unknown camera"):
        debug.sample(debug.state, jax.random.key(0), _obs(debug, images={**obs.images, "left_wrist": obs.images["wrist"]}))


def test_prompt_longer_than_budget_truncates_with_warning_or_errors(debug):
    L = debug.cfg.max_token_len
    tok = PromptTokenizer(ByteTokenizer(), L)
    long = "pick up the " + "very " * 40 + "red cube"
    with pytest.warns(UserWarning, match=f"over the budget of {L}; truncating"):
        ids, mask = tok.tokenize(long, np.zeros(8))
    assert ids.shape == mask.shape == (L,) and mask.all()
    with pytest.raises(ValueError, match="over the budget"):
        PromptTokenizer(ByteTokenizer(), L, on_overflow="error").tokenize(long)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, m = tok.tokenize("pick", np.zeros(2))  # fits: no warning
    assert 0 < m.sum() < L
    # A token array over the budget handed straight to the model is an error, not a silent crop.
    obs = debug.cfg.fake_batch(2).observation
    too_long = _obs(debug, tokens=jnp.zeros((2, L + 1), jnp.int32), token_mask=jnp.ones((2, L + 1), bool))
    with pytest.raises(ValueError, match=f"over the budget max_token_len={L}"):
        debug.sample(debug.state, jax.random.key(0), too_long)
    assert obs.tokens.shape == (2, L)


def test_wrong_action_shape(debug):
    b = debug.cfg.fake_batch(2)
    with pytest.raises(ValueError, match="actions"):
        debug.loss(debug.state, jax.random.key(0), dataclasses.replace(b, actions=b.actions[:, :2]))
