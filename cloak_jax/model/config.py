"""Model configs: frozen dataclasses, a registry of named configs, and the data they consume.

Every `ModelConfig` offers `create(rng)`, `inputs_spec(batch)` and `fake_batch(batch_size)`.
Named configs (`get_config(name)`):

  debug  ~0.2 M params, 224 px images (256 patches); CPU unit tests and the overfit test.
  tiny   ~6 M params; CPU smoke runs.
  sim    ~10 M params (bf16 compute); the closed-loop simulator's Table 1 runs: one variant
         trains in minutes on one H100 and its bf16 weights (~20 MB) come back from that machine.
  small  ~0.27 B params; larger simulation experiments (one H100, batch >= 64).
  pi05   SigLIP So400m/14 + Gemma 2B + Gemma 300M action expert: openpi's pi05_droid shapes
         (3,353,433,872 params; see `cloak_jax.model.openpi_weights`).

Data layout (axis legend: b batch, h/w image rows/cols, p patches = (image_size/14)^2 = 256 at
224 px, l prompt tokens, t action-chunk steps, a action dim):

  Observation.images[cam]       float32 [b, h, w, 3] in [-1, 1]
  Observation.patch_masks[cam]  bool    [b, p]   True = MASKED (never a key). Only cameras in
                                                  `masked_cameras` are read (the wrist); others
                                                  may be given and are ignored (paper §4.2).
  Observation.image_masks[cam]  bool    [b]      True = camera valid (None: all valid).
  Observation.tokens            int32   [b, l]   prompt incl. discretized state (tokenizer.py)
  Observation.token_mask        bool    [b, l]   True = real token, False = padding
  Batch.actions                 float32 [b, t, a]
"""

from __future__ import annotations

import dataclasses
import difflib
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jaxtyping import Array, Bool, Float, Int

if TYPE_CHECKING:
    from cloak_jax.model.vla import Pi05


POSEMBS = ("learn", "sincos2d")  # ViTConfig.posemb


@dataclasses.dataclass(frozen=True)
class ViTConfig:
    """SigLIP-style vision encoder."""

    width: int  # token width
    depth: int  # number of pre-LayerNorm blocks
    mlp_dim: int  # hidden width of each block's MLP
    num_heads: int  # attention heads (head_dim = width / num_heads)
    patch_size: int = 14  # square patches, px
    image_size: int = 224  # square input images, px
    # position embeddings: "learn" (SigLIP's, a parameter; openpi's weights need it) or "sincos2d"
    # (fixed 2D sine-cosine of the patch's row and column, big_vision's posemb_sincos_2d; no parameter)
    posemb: str = "learn"

    def __post_init__(self):
        if self.width % self.num_heads:
            raise ValueError(f"ViT width {self.width} not divisible by heads {self.num_heads}")
        if self.posemb not in POSEMBS:
            raise ValueError(f"ViT posemb must be one of {POSEMBS}, got {self.posemb!r}")
        if self.posemb == "sincos2d" and self.width % 4:
            raise ValueError(f"posemb 'sincos2d' needs a ViT width divisible by 4 (sin/cos of row and column), "
                             f"got {self.width}")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} not a multiple of {self.patch_size}")

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def num_patches(self) -> int:
        return self.grid**2

    @property
    def head_dim(self) -> int:
        return self.width // self.num_heads


@dataclasses.dataclass(frozen=True)
class GemmaConfig:
    """One Gemma-style expert (weight set) of the backbone."""

    width: int  # residual width
    depth: int  # decoder layers
    mlp_dim: int  # GeGLU hidden width
    num_heads: int  # query heads
    num_kv_heads: int  # key/value heads (1 = multi-query attention)
    head_dim: int  # per-head width

    def __post_init__(self):
        if self.num_heads % self.num_kv_heads:
            raise ValueError("num_heads must be a multiple of num_kv_heads")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """A pi0.5-style VLA with Cloak's masked attention."""

    name: str  # registry name
    vit: ViTConfig  # vision encoder
    llm: GemmaConfig  # expert 0: the VLM backbone (prefix: images + prompt)
    expert: GemmaConfig  # expert 1: the action expert (suffix: action tokens)
    vocab_size: int  # embedding rows (tokenizer ids must be < vocab_size)
    max_token_len: int  # prompt token budget (openpi: 200 for pi05)
    action_dim: int  # action width (openpi pads to 32)
    action_horizon: int  # H, actions per chunk
    state_dim: int = 8  # proprio width; used only by fake_batch (state is tokenized on host)
    cameras: tuple[str, ...] = ("exterior", "wrist")  # image slots, in prefix order
    masked_cameras: tuple[str, ...] = ("wrist",)  # cameras whose patch masks are applied
    mask_patches: bool = True  # False: ignore patch masks entirely (plain pi0.5 attention)
    num_sample_steps: int = 10  # Euler steps of the flow-matching sampler
    compute_dtype: str = "float32"  # activations/matmuls; params stay float32
    remat: bool = False  # rematerialize each scanned layer (ViT and backbone) in backward
    rope_max_wavelength: float = 10_000.0  # RoPE base

    def __post_init__(self):
        if self.llm.depth != self.expert.depth:
            raise ValueError("both experts share every layer's attention: depths must match")
        for f in ("num_heads", "num_kv_heads", "head_dim"):
            if getattr(self.llm, f) != getattr(self.expert, f):
                raise ValueError(f"experts share attention: {f} must match")
        unknown = set(self.masked_cameras) - set(self.cameras)
        if unknown:
            raise ValueError(f"masked_cameras {sorted(unknown)} not in cameras {self.cameras}")
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"compute_dtype must be float32 or bfloat16, got {self.compute_dtype}")

    @property
    def dtype(self):
        return jnp.dtype(self.compute_dtype)

    @property
    def prefix_len(self) -> int:
        return len(self.cameras) * self.vit.num_patches + self.max_token_len

    def create(self, rng: jax.Array) -> Pi05:
        """Build the model with parameters drawn from `rng` (float32).

        Initialization runs as one jitted function (one compile instead of one per init op).
        Its draws use the "rbg" PRNG seeded from `rng`: XLA compiles ~40 threefry draws ~5x
        slower than rbg ones on CPU (20 s vs 4 s measured for the debug config).
        """
        from flax import nnx

        from cloak_jax.model.vla import Pi05

        def init(rng):
            key = jax.random.key(jax.random.bits(rng, (), jnp.uint32), impl="rbg")
            return nnx.split(Pi05(self, rngs=nnx.Rngs(params=key)))

        graphdef, _ = jax.eval_shape(init, rng)
        state = jax.jit(lambda r: init(r)[1])(rng)
        return nnx.merge(graphdef, state)

    def inputs_spec(self, batch: int) -> Batch:
        """ShapeDtypeStructs of a training batch (observation + actions)."""
        s = jax.ShapeDtypeStruct
        n, px = self.vit.num_patches, self.vit.image_size
        obs = Observation(
            images={c: s((batch, px, px, 3), jnp.float32) for c in self.cameras},
            patch_masks={c: s((batch, n), jnp.bool_) for c in self.cameras},
            image_masks={c: s((batch,), jnp.bool_) for c in self.cameras},
            tokens=s((batch, self.max_token_len), jnp.int32),
            token_mask=s((batch, self.max_token_len), jnp.bool_),
        )
        return Batch(observation=obs, actions=s((batch, self.action_horizon, self.action_dim), jnp.float32))

    def fake_batch(self, batch_size: int = 2, seed: int = 0, mask_prob: float = 0.3) -> Batch:
        """A deterministic random batch matching `inputs_spec`, prompt tokenized on host.

        Wrist patch masks ~ Bernoulli(mask_prob) per patch; the exterior mask is all False.
        Pixels ~ U[-1, 1]; actions ~ N(0, 0.5^2); state ~ U[-1, 1].
        """
        from cloak_jax.model.tokenizer import ByteTokenizer, PromptTokenizer

        rs = np.random.default_rng(seed)
        n, px = self.vit.num_patches, self.vit.image_size
        images = {c: rs.uniform(-1, 1, (batch_size, px, px, 3)).astype(np.float32) for c in self.cameras}
        patch_masks = {
            c: (rs.uniform(size=(batch_size, n)) < mask_prob)
            if c in self.masked_cameras
            else np.zeros((batch_size, n), bool)
            for c in self.cameras
        }
        tok = PromptTokenizer(ByteTokenizer(), self.max_token_len, on_overflow="truncate")
        prompts = ["pick up the cube", "open the drawer", "stack the blocks", "wipe the table"]
        toks, masks = zip(
            *(tok.tokenize(prompts[i % len(prompts)], rs.uniform(-1, 1, self.state_dim)) for i in range(batch_size))
        )
        obs = Observation(
            images={c: jnp.asarray(v) for c, v in images.items()},
            patch_masks={c: jnp.asarray(v) for c, v in patch_masks.items()},
            image_masks={c: jnp.ones((batch_size,), jnp.bool_) for c in self.cameras},
            tokens=jnp.asarray(np.stack(toks)),
            token_mask=jnp.asarray(np.stack(masks)),
        )
        actions = 0.5 * rs.standard_normal((batch_size, self.action_horizon, self.action_dim))
        return Batch(observation=obs, actions=jnp.asarray(actions, jnp.float32))

    def replace(self, **kw) -> ModelConfig:
        return dataclasses.replace(self, **kw)


@struct.dataclass
class Observation:
    """Model inputs; see the module docstring for the axis legend."""

    images: dict[str, Float[Array, "b h w 3"]]
    patch_masks: dict[str, Bool[Array, "b p"]]
    tokens: Int[Array, "b l"]
    token_mask: Bool[Array, "b l"]
    image_masks: dict[str, Bool[Array, " b"]] | None = None


@struct.dataclass
class Batch:
    observation: Observation
    actions: Float[Array, "b t a"]


# ----------------------------------------------------------------------------- registry

_CONFIGS: dict[str, ModelConfig] = {}


def register(config: ModelConfig) -> ModelConfig:
    """Add a named config; a second config of the same name is an error."""
    if config.name in _CONFIGS:
        raise ValueError(f"config {config.name!r} is already registered")
    _CONFIGS[config.name] = config
    return config


def get_config(name: str) -> ModelConfig:
    """Look a config up by name; on a typo the error names the closest config."""
    try:
        return _CONFIGS[name]
    except KeyError:
        close = difflib.get_close_matches(name, list(_CONFIGS), n=1, cutoff=0.0)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"unknown model config {name!r}.{hint} Known: {sorted(_CONFIGS)}") from None


def config_names() -> list[str]:
    return sorted(_CONFIGS)


register(
    ModelConfig(
        name="debug",
        vit=ViTConfig(width=32, depth=2, mlp_dim=64, num_heads=2),
        llm=GemmaConfig(width=64, depth=2, mlp_dim=128, num_heads=2, num_kv_heads=1, head_dim=16),
        expert=GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=16),
        vocab_size=320,
        max_token_len=96,
        action_dim=8,
        action_horizon=4,
    )
)
register(
    ModelConfig(
        name="tiny",
        vit=ViTConfig(width=128, depth=4, mlp_dim=512, num_heads=4),
        llm=GemmaConfig(width=256, depth=4, mlp_dim=1024, num_heads=4, num_kv_heads=1, head_dim=64),
        expert=GemmaConfig(width=128, depth=4, mlp_dim=512, num_heads=4, num_kv_heads=1, head_dim=64),
        vocab_size=512,
        max_token_len=96,
        action_dim=8,
        action_horizon=10,
    )
)
register(
    ModelConfig(
        name="sim",
        # A ViT-Ti-like 6-layer encoder and 6-layer backbone / expert: the simulator's two
        # 224 px cameras cost 512 of its ~640 tokens, so the width goes to the image encoder.
        vit=ViTConfig(width=192, depth=6, mlp_dim=768, num_heads=3),
        llm=GemmaConfig(width=256, depth=6, mlp_dim=1024, num_heads=4, num_kv_heads=1, head_dim=64),
        expert=GemmaConfig(width=128, depth=6, mlp_dim=512, num_heads=4, num_kv_heads=1, head_dim=64),
        vocab_size=512,  # byte tokenizer (259 ids) + room
        max_token_len=128,
        action_dim=8,
        action_horizon=16,
        compute_dtype="bfloat16",
    )
)
register(
    ModelConfig(
        name="small",
        # ViT-S/14 encoder, a 12-layer 1024-wide backbone and a 512-wide action expert.
        vit=ViTConfig(width=384, depth=12, mlp_dim=1536, num_heads=6),
        llm=GemmaConfig(width=1024, depth=12, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=128),
        expert=GemmaConfig(width=512, depth=12, mlp_dim=2048, num_heads=8, num_kv_heads=1, head_dim=128),
        vocab_size=512,  # byte tokenizer (259 ids) + room
        max_token_len=96,
        action_dim=8,
        action_horizon=16,
        compute_dtype="bfloat16",
        # Without remat, scan saves every layer's fp32 attention logits/probs: XLA's CPU memory
        # analysis of fwd+bwd at batch 64 gives 127 GiB of temporaries; with remat 10.7 GiB
        # (batch 128: 21.3 GiB).
        remat=True,
    )
)
register(
    ModelConfig(
        name="pi05",
        # Shapes of openpi's pi05_droid (reference/openpi_pi05.md): So400m/14, gemma_2b, gemma_300m.
        vit=ViTConfig(width=1152, depth=27, mlp_dim=4304, num_heads=16),
        llm=GemmaConfig(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256),
        expert=GemmaConfig(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256),
        vocab_size=257_152,
        max_token_len=200,
        action_dim=32,
        action_horizon=15,
        state_dim=8,
        compute_dtype="bfloat16",
        remat=True,
    )
)
