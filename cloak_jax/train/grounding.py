"""Pre-training the policy's ViT *and backbone* on simulator scenes: ground the prompt's words.

Why: pre-training the ViT alone (`cloak_jax.train.vision`) made its tokens carry where the named
object is (`docs/sim_benchmark.md`, attempt 7), but its head was handed a perfect parse of the
prompt; the policy's backbone still had to learn from ~535 demonstrations which of those tokens
"the red marker" means (as bytes), and its arm kept going to distractors. A VLM's pre-training
teaches that link (PaliGemma points at and boxes named things); this is the simulator's stand-in,
with its privileged layout as labels. Per scene (both cameras' first frames + the trial's own
prompt or its lower-case form, as the demonstrations' two instructions, tokenized exactly as the
policy's, without the state):

    the ViT, as `vision.pretrain`:   every object's name-code query attends to its patch, in both
                                     cameras (cross-entropy), and the target's (x, y) is regressed
                                     from the wrist tokens (the ViT must keep locating)
    the backbone, from the prompt:   its outputs at the prompt's tokens, mean-pooled, regress the
                                     target's and the container's table (x, y) and classify the
                                     target's wrist patch (the backbone must read the words, find
                                     that object in its image tokens and carry where it is into the
                                     prompt's tokens, which the action expert reads); and a query
                                     from that pooled output must look at the target's patch among
                                     the backbone's wrist-token outputs (the words and the object's
                                     tokens aligned: an easier signal that starts the reading)

`pretrain_vlm` trains a `Pi05`'s ViT and backbone (the action expert is left untouched and not
saved); `vision.save_vlm` / `vision.load_pretrained` move both into a run (`--init-vision`).
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Bool, Float, Int

from cloak_jax.model.config import Observation
from cloak_jax.model.vla import prefix_masks, token_positions
from cloak_jax.train.vision import LocateHead, attend_ce, locate_loss, near_rate, patch_ce, to_input


class GroundHead(nnx.Module):
    """pooled prompt output [b, w] -> target and container (x, y) [b, 4], target patch logits [b, p] (a
    classifier over patch indices), and a query over the backbone's image-token outputs (`look`)."""

    def __init__(self, width: int, num_patches: int, *, rngs: nnx.Rngs):
        self.width = width
        self.xy = nnx.Sequential(nnx.Linear(width, width, rngs=rngs), nnx.gelu, nnx.Linear(width, 4, rngs=rngs))
        self.patch = nnx.Linear(width, num_patches, rngs=rngs)
        self.query = nnx.Linear(width, width, rngs=rngs)

    def look(self, pooled: Float[Array, "b w"], image_out: Float[Array, "b n w"]) -> Float[Array, "b n"]:
        """Where the prompt's query looks among one camera's image tokens (after the backbone)."""
        return jnp.einsum("bnw,bw->bn", image_out.astype(jnp.float32), self.query(pooled)) / np.sqrt(self.width)


def prefix_outputs(model, obs: Observation) -> tuple[Float[Array, "b c n w"], Float[Array, "b c n w"], Float[Array, "b l w"]]:
    """(the ViT's tokens per camera in `config.cameras` order, the backbone's final outputs at those image
    tokens, and at the prompt's tokens) of one prefix pass, as the policy runs it (masks, RoPE positions)."""
    cfg = model.config
    prefix = model.embed_prefix(obs)
    _, key_readable = prefix_masks(cfg, obs)
    pos0, _ = token_positions(cfg, obs)
    out, _, _ = model.llm(prefix, None, None, pos0, None, key_readable[:, None, :])
    n, c = cfg.vit.num_patches, len(cfg.cameras)
    b = prefix.shape[0]
    return prefix[:, : c * n].reshape(b, c, n, -1), out[:, : c * n].reshape(b, c, n, -1), out[:, c * n:]


def pooled_prompt(out: Float[Array, "b l w"], token_mask: Bool[Array, "b l"]) -> Float[Array, "b w"]:
    """The mean of the backbone's outputs over the prompt's real tokens."""
    m = token_mask.astype(jnp.float32)[..., None]
    return jnp.sum(out.astype(jnp.float32) * m, 1) / jnp.maximum(jnp.sum(m, 1), 1.0)


def ground_terms(ground: GroundHead, pooled: Float[Array, "b w"], wrist_out: Float[Array, "b n w"], xy4: Float[Array, "b 4"],
                 has_container: Bool[Array, "b"], target_patch: Int[Array, "b"]) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """(MSE of the target's and (where there is one) the container's normalized (x, y), and the
    cross-entropies of the target's wrist patch, classified and looked up among the wrist's image tokens)
    from the pooled prompt."""
    err = (ground.xy(pooled) - xy4) ** 2
    w = jnp.concatenate([jnp.ones_like(err[:, :2]), jnp.broadcast_to(has_container[:, None], err[:, 2:].shape)], 1)
    mse = jnp.sum(err * w) / jnp.maximum(jnp.sum(w), 1.0)
    ce = patch_ce(ground.patch(pooled), target_patch) + patch_ce(ground.look(pooled, wrist_out), target_patch)
    return mse, ce


def scene_observation(cfg, images: dict[str, np.ndarray], tokens: np.ndarray, token_mask: np.ndarray) -> Observation:
    """uint8 first frames per camera + tokenized prompts -> the policy's `Observation` (no patch masked:
    both variants start from the same weights)."""
    b = tokens.shape[0]
    return Observation(images={c: to_input(images[c]) for c in cfg.cameras}, tokens=jnp.asarray(tokens),
                       token_mask=jnp.asarray(token_mask),
                       patch_masks={c: jnp.zeros((b, cfg.vit.num_patches), bool) for c in cfg.masked_cameras})


def pretrain_vlm(model_config, images: dict[str, np.ndarray], prompts: list[str], labels: dict[str, dict],
                 held_images: dict[str, np.ndarray], held_prompts: list[str], held_labels: dict[str, dict], *,
                 steps: int, batch_size: int = 64, learning_rate: float = 1e-3, tokenizer: str = "byte",
                 seed: int = 0, evals: int = 5, progress: bool = True) -> tuple[nnx.Module, list[dict]]:
    """Train a fresh `Pi05`'s ViT and backbone on rendered first frames (module docstring's objective).

    images: {camera: uint8 [n, 224, 224, 3]} for every camera of the config; prompts: the trials' own;
    labels: {camera: `cloak_jax.sim.labels.scene_labels(..., camera, ...)`} for "wrist" and "exterior";
    held_*: unseen scenes, scored `evals` times. AdamW with cosine decay, explicit seed (init and batch
    order). Returns (model, history); history's "held_out_rmse_m" is the backbone's target (x, y) from
    the prompt alone, "held_out_hit_rate" its classified wrist patch (or a neighbour), "look_hit_rate"
    the patch its prompt query looks at among the backbone's wrist tokens, "vit_hit_rate" the ViT
    head's (a perfect parse of the prompt, as `vision.pretrain`'s)."""
    import optax
    from tqdm import tqdm

    from cloak_jax.model.tokenizer import PromptTokenizer, text_tokenizer

    cams = tuple(model_config.cameras)
    if set(cams) != {"wrist", "exterior"} or set(labels) != {"wrist", "exterior"}:
        raise ValueError(f"pretrain_vlm needs the cameras 'wrist' and 'exterior' (model {cams}, labels {sorted(labels)})")
    n = len(prompts)
    if steps < 1 or batch_size < 1 or n < 1 or any(len(images[c]) != n for c in cams):
        raise ValueError(f"pretrain_vlm: steps {steps}, batch_size {batch_size}, {n} prompts, images "
                         f"{ {c: len(images[c]) for c in cams} }: need >= 1 each and one image per prompt per camera")
    tok = PromptTokenizer(text_tokenizer(tokenizer), model_config.max_token_len, on_overflow="error")
    toks, tmask = tok.tokenize_batch(prompts)
    ltoks, ltmask = tok.tokenize_batch([p.lower() for p in prompts])  # the demonstrations' second instruction
    htoks, htmask = tok.tokenize_batch(held_prompts)
    model = model_config.create(jax.random.key(seed))
    rngs = nnx.Rngs(seed + 1)
    wl, el = labels["wrist"], labels["exterior"]
    locate = LocateHead(model_config.llm.width, wl["code"].shape[1], rngs=rngs)
    ground = GroundHead(model_config.llm.width, model_config.vit.num_patches, rngs=rngs)
    xy_all = np.concatenate([wl["xy"], wl["container_xy"]], 1)
    has = wl["has_container"].astype(bool)
    cont = wl["container_xy"][has] if has.any() else np.zeros((1, 2), np.float32)  # normalized over real ones
    mu = np.concatenate([wl["xy"].mean(0), cont.mean(0)])
    sd = np.concatenate([wl["xy"].std(0), cont.std(0)]) + 1e-6
    trainable = nnx.List([model, locate, ground])
    # the action expert and the action / time projections are not part of a VLM: left as initialized
    expert = ("layers1", "final_norm1_kernel", "final_norm1_bias", "action_in_proj", "action_out_proj",
              "time_mlp_in", "time_mlp_out")
    wrt = nnx.All(nnx.Param, nnx.Not(nnx.Any(*(nnx.PathContains(k) for k in expert))))
    opt = nnx.Optimizer(trainable, optax.adamw(optax.cosine_decay_schedule(learning_rate, steps)), wrt=wrt)
    wi, ei = cams.index("wrist"), cams.index("exterior")

    @nnx.jit
    def step(b, opt, obs, xy4, has_c, code, ocode, wpatch, epatch):
        def loss_fn(b):
            img, img_out, out = prefix_outputs(b[0], obs)
            vit = (locate_loss(b[1], img[:, wi], code, xy4[:, :2], ocode, wpatch)
                   + attend_ce(b[1], img[:, ei], ocode, epatch))
            mse, ce = ground_terms(b[2], pooled_prompt(out, obs.token_mask), img_out[:, wi], xy4, has_c, wpatch[:, 0])
            return vit + mse + ce
        loss, g = nnx.value_and_grad(loss_fn, argnums=nnx.DiffState(0, wrt))(b)
        opt.update(b, g)
        return loss

    @nnx.jit
    def predict(b, obs, code):
        img, img_out, out = prefix_outputs(b[0], obs)
        pooled = pooled_prompt(out, obs.token_mask)
        return (b[2].xy(pooled)[:, :2], jnp.argmax(b[2].patch(pooled), -1),
                jnp.argmax(b[1].logits(img[:, wi].astype(jnp.float32), code), -1),
                jnp.argmax(b[2].look(pooled, img_out[:, wi]), -1))

    def score():
        outs = [predict(trainable, scene_observation(model_config, {c: held_images[c][i:i + 64] for c in cams},
                                                     htoks[i:i + 64], htmask[i:i + 64]),
                        jnp.asarray(held_labels["wrist"]["code"][i:i + 64])) for i in range(0, len(held_prompts), 64)]
        xy = np.concatenate([np.asarray(o[0]) for o in outs]) * sd[:2] + mu[:2]
        hl = held_labels["wrist"]
        rmse = float(np.sqrt(np.mean(np.sum((xy - hl["xy"]) ** 2, -1))))
        hit = near_rate(np.concatenate([np.asarray(o[1]) for o in outs]), hl["object_patch"][:, 0], model_config.vit.grid)
        vit_hit = near_rate(np.concatenate([np.asarray(o[2]) for o in outs]), hl["object_patch"][:, 0], model_config.vit.grid)
        look_hit = near_rate(np.concatenate([np.asarray(o[3]) for o in outs]), hl["object_patch"][:, 0], model_config.vit.grid)
        return rmse, hit, vit_hit, look_hit

    rs = np.random.default_rng(seed)
    xy_n = (xy_all - mu) / sd
    hist: list[dict] = []
    for s in tqdm(range(1, steps + 1), desc="pretrain vision + backbone", disable=not progress):
        i = np.sort(rs.integers(0, n, batch_size))
        low = rs.random(batch_size) < 0.5  # as the policy's samples: either instruction
        t_i, tm_i = np.where(low[:, None], ltoks[i], toks[i]), np.where(low[:, None], ltmask[i], tmask[i])
        obs = scene_observation(model_config, {c: images[c][i] for c in cams}, t_i, tm_i)
        loss = step(trainable, opt, obs, jnp.asarray(xy_n[i], jnp.float32),
                    jnp.asarray(wl["has_container"][i]), jnp.asarray(wl["code"][i]), jnp.asarray(wl["object_codes"][i]),
                    jnp.asarray(wl["object_patch"][i]), jnp.asarray(el["object_patch"][i]))
        if s % max(steps // max(evals, 1), 1) == 0 or s == steps:
            rmse, hit, vit_hit, look_hit = score()
            hist.append({"step": s, "loss": float(loss), "held_out_rmse_m": rmse, "held_out_hit_rate": hit,
                         "look_hit_rate": look_hit, "vit_hit_rate": vit_hit})
            if progress:
                tqdm.write(json.dumps(hist[-1]))
            else:  # a call cut short keeps these in its log
                print(json.dumps(hist[-1]), flush=True)
    return model, hist


__all__ = ["GroundHead", "ground_terms", "pooled_prompt", "prefix_outputs", "pretrain_vlm", "scene_observation"]
