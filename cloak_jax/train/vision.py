"""Pre-training the policy's vision encoder on simulator scenes: find the object a prompt names.

Why: trained from scratch through the policy's chunk loss, the ViT never learns to find the named
object in a new scene, and even a direct regression of its position does not until ~5,000
scenes (`docs/sim_benchmark.md`, "Attempt 6"). Rendered first frames come with their layout, so
every object's patch is known (`cloak_jax.sim.labels`): dense, privileged supervision that the
localization probe showed to transfer from far fewer scenes. The objective, per scene:

    for each object o:  a query from o's name code attends over the ViT's tokens,
                        cross-entropy against the patch o's centre projects to     (attend)
    for the prompt's:   (x, y) regressed from its attention-pooled token            (locate, MSE)

`LocateHead` holds the query and the regression head; `locate_loss` is the objective (pure);
`pretrain` trains the policy's own ViT (`ViT(model_config.vit, backbone width)`, as `Pi05.img`)
and `save_vit` / `load_vit` move its weights into a `Pi05` (`TrainConfig.init_vision`, i.e.
`experiments/train.py --init-vision FILE`). The paper starts from a pre-trained VLM instead, which
an offline project cannot download; this is the simulator's stand-in, and it is documented as one.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Float, Int

VISION_FORMAT = 1  # save_vit's file layout (the ViT)
VLM_FORMAT = 2  # save_vlm's (the ViT and the backbone)


class LocateHead(nnx.Module):
    """tokens [b, p, w] + name code [b, c] -> attention logits [b, (m,) p] and (x, y) [b, 2]."""

    def __init__(self, width: int, code_dim: int, *, rngs: nnx.Rngs):
        self.width = width
        self.query = nnx.Linear(code_dim, width, rngs=rngs)
        self.value = nnx.Linear(code_dim, width, rngs=rngs)
        self.out = nnx.Sequential(nnx.Linear(2 * width, width, rngs=rngs), nnx.gelu, nnx.Linear(width, 2, rngs=rngs))

    def logits(self, tok: Float[Array, "b p w"], code: Float[Array, "b *m c"]) -> Float[Array, "b *m p"]:
        """Where each name code's query looks."""
        return jnp.einsum("bpw,b...w->b...p", tok.astype(jnp.float32), self.query(code)) / np.sqrt(self.width)

    def __call__(self, tok: Float[Array, "b p w"], code: Float[Array, "b c"]) -> Float[Array, "b 2"]:
        att = jax.nn.softmax(self.logits(tok, code), -1)
        pooled = jnp.einsum("bp,bpw->bw", att, tok.astype(jnp.float32))
        return self.out(jnp.concatenate([pooled, self.value(code)], -1))


def attend_ce(head: LocateHead, tok: Float[Array, "b p w"], object_codes: Float[Array, "b m c"],
              object_patch: Int[Array, "b m"]) -> Float[Array, ""]:
    """The mean cross-entropy of every present object's attention against its patch (-1: absent)."""
    return patch_ce(head.logits(tok, object_codes), object_patch)


def patch_ce(logits: Float[Array, "*b p"], patch: Int[Array, "*b"]) -> Float[Array, ""]:
    """Mean cross-entropy of patch logits against each row's patch, over the rows where it is known (>= 0)."""
    lp = jax.nn.log_softmax(logits, -1)
    ok = patch >= 0
    ce = -jnp.take_along_axis(lp, jnp.maximum(patch, 0)[..., None], -1)[..., 0]
    return jnp.sum(jnp.where(ok, ce, 0.0)) / jnp.maximum(jnp.sum(ok), 1)


def locate_loss(head: LocateHead, tok: Float[Array, "b p w"], code: Float[Array, "b c"], y: Float[Array, "b 2"],
                object_codes: Float[Array, "b m c"], object_patch: Int[Array, "b m"],
                attend_weight: float = 1.0) -> Float[Array, ""]:
    """MSE of the prompt's (x, y) (normalized) + attend_weight x `attend_ce`."""
    loss = jnp.mean((head(tok, code) - y) ** 2)
    if attend_weight:
        loss = loss + attend_weight * attend_ce(head, tok, object_codes, object_patch)
    return loss


def near_rate(got: np.ndarray, patch: np.ndarray, grid: int = 16) -> float:
    """Share of the scenes with a patch (>= 0) whose chosen patch is it or one of its 8 neighbours."""
    ok = patch >= 0
    near = (np.abs(got // grid - patch // grid) <= 1) & (np.abs(got % grid - patch % grid) <= 1)
    return float(np.mean(near[ok])) if ok.any() else float("nan")


def to_input(images: np.ndarray) -> Float[Array, "b h w 3"]:
    """uint8 [b, 224, 224, 3] -> the ViT's input range [-1, 1]."""
    return jnp.asarray(images, jnp.float32) / 127.5 - 1.0


def pretrain(model_config, images: np.ndarray, labels: dict, held_images: np.ndarray, held_labels: dict, *,
             steps: int, batch_size: int = 64, learning_rate: float = 1e-3, attend_weight: float = 1.0,
             seed: int = 0, evals: int = 5, progress: bool = True, vit: nnx.Module | None = None,
             freeze_vit: bool = False) -> tuple[nnx.Module, LocateHead, list[dict]]:
    """Train `Pi05.img`'s ViT (model_config's, same dtype) + a `LocateHead` on rendered first frames.

    images [n, 224, 224, 3] uint8 with `cloak_jax.sim.labels.scene_labels` labels; held_*: unseen
    scenes, scored `evals` times (held-out RMSE of the prompt's object's (x, y) in metres, and the
    share of scenes whose target query attends to the target's patch or a neighbour). AdamW with
    cosine decay; explicit seed (init and batch order). Returns (vit, head, history).

    vit: start from this ViT (e.g. a trained policy's `Pi05.img`) instead of a fresh one;
    freeze_vit: train the head alone on its tokens, computed once (a probe of what the ViT encodes)."""
    import optax
    from tqdm import tqdm

    from cloak_jax.model.vit import ViT

    if steps < 1 or batch_size < 1 or len(images) < 1:
        raise ValueError(f"pretrain: steps {steps}, batch_size {batch_size}, {len(images)} scenes: all must be >= 1")
    rngs = nnx.Rngs(seed)
    if vit is None:
        vit = ViT(model_config.vit, model_config.llm.width, dtype=model_config.dtype, remat=False, rngs=rngs)
    head = LocateHead(model_config.llm.width, labels["code"].shape[1], rngs=rngs)
    mu, sd = labels["xy"].mean(0), labels["xy"].std(0) + 1e-6
    if freeze_vit:  # the inputs become the ViT's tokens, once; only the head trains
        encode = nnx.jit(lambda v, x: v(to_input(x), None).astype(jnp.float16))
        images, held_images = ([np.concatenate([np.asarray(encode(vit, jnp.asarray(im[i:i + 32])))
                                                for i in range(0, len(im), 32)]) for im in (images, held_images)])
    trainable = nnx.List([head] if freeze_vit else [vit, head])
    opt = nnx.Optimizer(trainable, optax.adamw(optax.cosine_decay_schedule(learning_rate, steps)), wrt=nnx.Param)

    def tokens(b, x):
        return x.astype(jnp.float32) if freeze_vit else b[0](to_input(x), None)

    @nnx.jit
    def step(b, opt, x, code, y, ocode, opatch):
        def loss_fn(b):
            return locate_loss(b[-1], tokens(b, x), code, y, ocode, opatch, attend_weight)
        loss, g = nnx.value_and_grad(loss_fn)(b)
        opt.update(b, g)
        return loss

    @nnx.jit
    def predict(b, x, code):
        tok = tokens(b, x)
        return b[-1](tok, code), jnp.argmax(b[-1].logits(tok, code), -1)

    def score(imgs, lab):
        outs = [predict(trainable, jnp.asarray(imgs[i:i + 64]), jnp.asarray(lab["code"][i:i + 64]))
                for i in range(0, len(imgs), 64)]
        xy = np.concatenate([np.asarray(o[0]) for o in outs]) * sd + mu
        look = np.concatenate([np.asarray(o[1]) for o in outs])
        return (float(np.sqrt(np.mean(np.sum((xy - lab["xy"]) ** 2, -1)))),
                near_rate(look, lab["object_patch"][:, 0], model_config.vit.grid))

    rs = np.random.default_rng(seed)
    hist: list[dict] = []
    for s in tqdm(range(1, steps + 1), desc="pretrain vision", disable=not progress):
        i = rs.integers(0, len(images), batch_size)
        loss = step(trainable, opt, jnp.asarray(images[i]), jnp.asarray(labels["code"][i]), jnp.asarray((labels["xy"][i] - mu) / sd),
                    jnp.asarray(labels["object_codes"][i]), jnp.asarray(labels["object_patch"][i]))
        if s % max(steps // max(evals, 1), 1) == 0 or s == steps:
            rmse, hit = score(held_images, held_labels)
            hist.append({"step": s, "loss": float(loss), "held_out_rmse_m": rmse, "held_out_hit_rate": hit})
            if progress:
                tqdm.write(json.dumps(hist[-1]))
            else:  # a call cut short keeps these in its log
                print(json.dumps(hist[-1]), flush=True)
    return vit, head, hist


def _flat(module: nnx.Module) -> dict[str, nnx.Variable]:
    return {"/".join(map(str, k)): v for k, v in nnx.to_flat_state(nnx.state(module, nnx.Param))}


def backbone_params(llm: nnx.Module) -> dict[str, nnx.Variable]:
    """A `Gemma`'s backbone (expert 0) params by path: the token embedding, `layers0`, `final_norm`;
    not the action expert's (`layers1`, `final_norm1_*`)."""
    return {k: v for k, v in _flat(llm).items() if not k.startswith(("layers1", "final_norm1"))}


def _write(path: str | Path, meta: dict, flat: dict[str, np.ndarray]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part.npz")
    np.savez(tmp, __meta__=json.dumps(meta), **flat)
    tmp.replace(path)
    return path


def save_vit(vit: nnx.Module, path: str | Path, meta: dict) -> Path:
    """The ViT's params as one .npz (keys: param paths) + `meta` (model, ViT config, results) as JSON inside."""
    return _write(path, {"format": VISION_FORMAT, **meta}, {k: np.asarray(v.get_value()) for k, v in _flat(vit).items()})


def save_vlm(model: nnx.Module, path: str | Path, meta: dict) -> Path:
    """A `Pi05`'s ViT and backbone (`backbone_params`) as one .npz (keys "img/<path>", "llm/<path>") +
    `meta`; `load_pretrained` (i.e. `--init-vision`) puts both into a run's model."""
    flat = {f"img/{k}": np.asarray(v.get_value()) for k, v in _flat(model.img).items()}
    flat |= {f"llm/{k}": np.asarray(v.get_value()) for k, v in backbone_params(model.llm).items()}
    return _write(path, {"format": VLM_FORMAT, **meta}, flat)


def read_pretrained(path: str | Path) -> tuple[dict, dict[str, np.ndarray]]:
    """(meta, {key: array}) of a `save_vit` or `save_vlm` file."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: no pre-trained vision weights there (experiments/pretrain_vision.py --out "
                                f"writes them)")
    with np.load(path) as z:
        meta = json.loads(str(z["__meta__"]))
        params = {k: z[k] for k in z.files if k != "__meta__"}
    if meta.get("format") not in (VISION_FORMAT, VLM_FORMAT):
        raise ValueError(f"{path}: vision weights of format {meta.get('format')}, this code reads {VISION_FORMAT} "
                         f"(ViT) and {VLM_FORMAT} (ViT + backbone): re-run experiments/pretrain_vision.py")
    return meta, params


def _check(ours: dict[str, nnx.Variable], saved: dict[str, np.ndarray], path, meta: dict, what: str) -> None:
    """Raise unless `saved` has exactly `ours`' keys with their shapes (so nothing is written on a mismatch)."""
    missing, extra = sorted(set(ours) - set(saved)), sorted(set(saved) - set(ours))
    bad = [(k, saved[k].shape, ours[k].get_value().shape) for k in sorted(set(ours) & set(saved))
           if tuple(saved[k].shape) != tuple(ours[k].get_value().shape)]
    if missing or extra or bad:
        raise ValueError(f"{path} does not fit this model's {what} (pre-trained for model {meta.get('model')!r}): "
                         f"missing {missing[:4]}, unexpected {extra[:4]}, other shapes {bad[:3]}; pre-train "
                         f"with the run's --model")


def _set(ours: dict[str, nnx.Variable], saved: dict[str, np.ndarray]) -> None:
    for k, v in ours.items():
        v.set_value(jnp.asarray(saved[k], v.get_value().dtype))


def _part(saved: dict[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
    return {k[len(prefix):]: v for k, v in saved.items() if k.startswith(prefix)}


def load_vit(vit: nnx.Module, path: str | Path) -> dict:
    """Put a `save_vit` file's params (or a `save_vlm` file's ViT) into `vit` (a `Pi05.img` of the same ViT
    config); returns its meta. Every param must be there with its shape: a file of another model is
    refused, naming the mismatch."""
    meta, saved = read_pretrained(path)
    ours, theirs = _flat(vit), saved if meta["format"] == VISION_FORMAT else _part(saved, "img/")
    _check(ours, theirs, path, meta, "ViT")
    _set(ours, theirs)
    return meta


def load_pretrained(model: nnx.Module, path: str | Path) -> dict:
    """Put a pre-trained file into a `Pi05`: the ViT (both formats) and, from a `save_vlm` file, the
    backbone too (the action expert keeps its init). Returns the file's meta, with "loaded": the parts."""
    meta, saved = read_pretrained(path)
    vlm = meta["format"] == VLM_FORMAT
    parts = [(_flat(model.img), _part(saved, "img/") if vlm else saved, "ViT")]
    if vlm:
        parts.append((backbone_params(model.llm), _part(saved, "llm/"), "backbone"))
    for ours, theirs, what in parts:  # all checked before anything is written
        _check(ours, theirs, path, meta, what)
    for ours, theirs, _ in parts:
        _set(ours, theirs)
    return {**meta, "loaded": ["ViT", "backbone"] if vlm else ["ViT"]}


__all__ = ["LocateHead", "VISION_FORMAT", "VLM_FORMAT", "attend_ce", "backbone_params", "load_pretrained", "load_vit",
           "locate_loss", "near_rate", "patch_ce", "pretrain", "read_pretrained", "save_vit", "save_vlm", "to_input"]
