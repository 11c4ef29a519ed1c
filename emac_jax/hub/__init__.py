"""Hugging Face checkpoints: safetensors directories <-> emac_jax parameter trees, and tokenizer.json tokenizers.

* `load_llama(dir)` -> `(DecoderConfig, params)` for `DecoderLM` (LlamaForCausalLM: Llama 2/3, Vicuna, TinyLlama;
  grouped-query attention, rope_theta, tied embeddings); `save_llama(dir, config, params)` writes it back.
* `load_instructblip(dir)` -> `(ViTConfig, QFormerConfig, {"vit", "qformer", "projection"})` from InstructBLIP or
  BLIP-2; `load_vlm(dir)` -> `(VLMConfig, params)` when the language model is a Llama (InstructBLIP-Vicuna);
  `save_instructblip(...)` writes them back.
* `save_params(dir, params)` / `load_params(dir, template)`: emac_jax's own trees (e.g. a trained VLM), checked
  leaf by leaf against the tree they fill.
* `Tokenizer.from_pretrained(dir)`: encode / decode / padded batches through the `tokenizers` package.

Reading needs only `safetensors` (numpy API) and `tokenizers`: no torch. Bad input (no config.json, missing
shards, missing tensors, wrong shapes, an unknown architecture) raises `CheckpointError` (a ValueError) naming the
file, key or tensor and what to do.
"""

from emac_jax.hub._io import CheckpointError, SafetensorsDir, write_safetensors_dir
from emac_jax.hub.blip import load_instructblip, load_vlm, save_instructblip
from emac_jax.hub.params import load_params, save_params
from emac_jax.hub.llama import llama_config_from_hf, llama_config_to_hf, load_llama, save_llama
from emac_jax.hub.tokenizer import Tokenizer, load_tokenizer

__all__ = [
    "CheckpointError", "SafetensorsDir", "write_safetensors_dir",
    "load_llama", "save_llama", "llama_config_from_hf", "llama_config_to_hf",
    "load_instructblip", "load_vlm", "save_instructblip",
    "Tokenizer", "load_tokenizer", "save_params", "load_params",
]
