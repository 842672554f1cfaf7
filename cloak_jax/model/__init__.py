"""pi0.5-style VLA in Flax NNX with Cloak's masked attention (paper §4.2).

Entry points: `get_config(name)` -> `ModelConfig`; `config.create(rng)` -> `Pi05`, whose
`compute_loss(rng, batch)` and `sample_actions(rng, observation)` are the jittable functions.
"""

from cloak_jax.model.attention import MASK_VALUE as MASK_VALUE
from cloak_jax.model.attention import attention as attention
from cloak_jax.model.config import Batch as Batch
from cloak_jax.model.config import GemmaConfig as GemmaConfig
from cloak_jax.model.config import ModelConfig as ModelConfig
from cloak_jax.model.config import Observation as Observation
from cloak_jax.model.config import ViTConfig as ViTConfig
from cloak_jax.model.config import config_names as config_names
from cloak_jax.model.config import get_config as get_config
from cloak_jax.model.config import register as register
from cloak_jax.model.openpi_weights import load_openpi_params as load_openpi_params
from cloak_jax.model.openpi_weights import openpi_param_shapes as openpi_param_shapes
from cloak_jax.model.openpi_weights import restore_openpi_params as restore_openpi_params
from cloak_jax.model.tokenizer import ByteTokenizer as ByteTokenizer
from cloak_jax.model.tokenizer import PromptTokenizer as PromptTokenizer
from cloak_jax.model.tokenizer import SentencePieceTokenizer as SentencePieceTokenizer
from cloak_jax.model.tokenizer import discretize_state as discretize_state
from cloak_jax.model.vla import Pi05 as Pi05
from cloak_jax.model.vla import check_observation as check_observation
from cloak_jax.model.vla import param_counts as param_counts
from cloak_jax.model.vla import prefix_masks as prefix_masks
from cloak_jax.model.vla import token_positions as token_positions
