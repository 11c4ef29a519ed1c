"""The EMAC+ agent pi_theta: ViT -> Q-Former -> `projection` (Dense, the only trained part) -> frozen DecoderLM.

The projected query outputs are prepended, as `num_queries` visual tokens, to the embeddings of the text
(prompt + response). Since only `projection` trains, the frozen image features (`image_features`) can be computed
once per image and shared by the policy, the reference model and both sides of a DPO pair (see `emac_jax.train.dpo`).

Text layout for scoring: right-padded `[prompt, response, pad...]` with `attention_mask` False on padding and a
`response_mask` True on the response tokens. For generation: left-padded prompts.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from emac_jax import checks
from emac_jax.losses import sequence_logprobs
from emac_jax.nn.config import VLMConfig
from emac_jax.nn.decoder import DecoderLM, KVCache, init_cache
from emac_jax.nn.generate import beam_search, sample
from emac_jax.nn.layers import dtypes
from emac_jax.nn.qformer import QFormer
from emac_jax.nn.vit import ViT

__all__ = ["VLM", "init_vlm", "vlm_sequence_logprobs", "vlm_prefill", "vlm_generate", "vlm_beam_search", "PROJECTION",
           "PARTS", "TRAINABLE_PARTS", "trainable_regex"]

PROJECTION = r"^projection/"  # the regex of the trainable part (emac_jax.optim.trainable_mask)
# the VLM's parts that a stage or the interactive update may train, by name (regexes of `optim.trainable_mask`)
# ("projection+lm": the projection and the LM's transformer layers, not its embeddings or head: a learner at the
# decision, which the paper never trains; experiments/results/rt1_tamp.md, Run 22)
PARTS = {"projection": PROJECTION, "projection+qformer": r"^(projection|qformer)/",
         "vision": r"^(vit|qformer|projection)/", "projection+lm": r"^(projection|lm/layers)/"}
# ... and the names `trainable_regex` resolves ("qformer_top": the projection and the Q-Former's last layer)
TRAINABLE_PARTS = (*PARTS, "qformer_top")


def trainable_regex(part: str, vlm_model=None) -> str:
    """The regex of the VLM's trained parameters for `part`: a key of `PARTS`, "qformer_top" (the projection and
    the Q-Former's last layer: needs `vlm_model`, whose config gives the depth), or a regex itself."""
    if part == "qformer_top":
        if vlm_model is None:
            raise ValueError("trainable 'qformer_top' needs the VLM (its Q-Former's depth).")
        return rf"^(projection|qformer/layer_{vlm_model.config.qformer.depth - 1})/"
    return PARTS.get(part, part)


class VLM(nn.Module):
    config: VLMConfig

    def setup(self):
        cfg = self.config
        self.vit = ViT(cfg.vit)
        self.qformer = QFormer(cfg.qformer)
        # The projection trains: float32 master weights whatever the frozen parts are stored in.
        self.projection = nn.Dense(cfg.lm.dim, dtype=dtypes(cfg.lm)[0], param_dtype=jnp.float32)
        self.lm = DecoderLM(cfg.lm)

    def image_features(self, image):
        """`image: uint8 or float[B, S, S, 3]` -> the Q-Former's output `float[B, Q, qformer.width]` (frozen part)."""
        return self.qformer(self.vit(image))

    def project(self, features):
        """`float[B, Q, qformer.width]` -> visual tokens `float[B, Q, lm.dim]`."""
        return self.projection(features)

    def logits_from_features(self, features, tokens, attention_mask=None, cache: KVCache | None = None):
        """Text logits given image features. Returns `(logits: float32[B, T, V], cache)`.

        `logits[:, t]` predicts `tokens[:, t + 1]`; with a cache, the visual tokens and the text are written to it.
        """
        return self.logits_from_visual(self.project(features), tokens, attention_mask, cache)

    def logits_from_visual(self, visual, tokens, attention_mask=None, cache: KVCache | None = None):
        """`logits_from_features` given the visual tokens `float[B, Q, lm.dim]` themselves (the projection's output,
        or any vectors in the LM's embedding space, e.g. the embeddings of a scene code's tokens)."""
        fn = "VLM"
        b, t = checks.check_rank(fn, "tokens", tokens, 2, "int[B, T]")
        checks.check_integer(fn, "tokens", tokens, "int[B, T]")
        if visual.shape[0] != b:
            raise ValueError(f"{fn}: image batch {visual.shape[0]} != text batch {b} (`tokens`: int[B, T]).")
        if attention_mask is None:
            attention_mask = jnp.ones((b, t), bool)
        checks.check_shape(fn, "attention_mask", attention_mask, (b, t), "bool[B, T]", "the shape of `tokens`")
        q = visual.shape[1]
        text = self.lm.embed(tokens)
        embeds = jnp.concatenate([visual.astype(text.dtype), text], axis=1)
        mask = jnp.concatenate([jnp.ones((b, q), bool), attention_mask.astype(bool)], axis=1)
        logits, cache = self.lm(inputs_embeds=embeds, attention_mask=mask, cache=cache)
        return logits[:, q:], cache

    def decode(self, tokens, cache: KVCache):
        """One incremental step of the LM: `tokens: int[B, 1]` -> `(logits float32[B, 1, V], cache)`."""
        return self.lm(tokens, cache=cache)

    def __call__(self, image, tokens, attention_mask=None):
        """`image: [B, S, S, 3]`, `tokens: int[B, T]` -> text logits `float32[B, T, V]`."""
        logits, _ = self.logits_from_features(self.image_features(image), tokens, attention_mask)
        return logits


def vlm_sequence_logprobs(model: VLM, params, image, tokens, attention_mask, response_mask, *, average=False,
                          features=None):
    """log pi(response | image, prompt) as float32[B]; pass precomputed `features` to skip the ViT/Q-Former."""
    variables = {"params": params}
    if features is None:
        features = model.apply(variables, image, method=VLM.image_features)
    logits, _ = model.apply(variables, features, tokens, attention_mask, method=VLM.logits_from_features)
    return sequence_logprobs(logits, tokens, response_mask.astype(bool) & attention_mask.astype(bool),
                             average=average)


def vlm_prefill(model: VLM, params, image, tokens, attention_mask=None, *, cache_len: int):
    """Visual tokens + left-padded prompt into a fresh cache. Returns `(first_logits [B, V], cache, decode_fn)`."""
    variables = {"params": params}
    b, t = checks.check_rank("vlm_prefill", "tokens", tokens, 2, "int[B, T]")
    q = model.config.qformer.num_queries
    cache = init_cache(model.config.lm, b, q + cache_len)
    features = model.apply(variables, image, method=VLM.image_features)
    logits, cache = model.apply(variables, features, tokens, attention_mask, cache=cache,
                                method=VLM.logits_from_features)

    def decode_fn(tok, cache):
        logits, cache = model.apply(variables, tok[:, None], cache, method=VLM.decode)
        return logits[:, -1], cache

    return logits[:, -1], cache, decode_fn


def vlm_generate(model: VLM, params, image, tokens, attention_mask=None, *, max_new_tokens: int, **kwargs):
    """Action text from the VLM by greedy/temperature decoding. Returns `(int32[B, N], lengths int32[B])`."""
    first, cache, decode_fn = vlm_prefill(model, params, image, tokens, attention_mask,
                                          cache_len=tokens.shape[1] + max_new_tokens)
    return sample(first, cache, decode_fn, max_new_tokens=max_new_tokens, **kwargs)


def vlm_beam_search(model: VLM, params, image, tokens, attention_mask=None, *, beam_size: int = 5,
                    max_new_tokens: int, **kwargs):
    """Action text by beam search (the paper decodes with beam 5). Returns `(int32[B, K, N], float32[B, K])`."""
    first, cache, decode_fn = vlm_prefill(model, params, image, tokens, attention_mask,
                                          cache_len=tokens.shape[1] + max_new_tokens)
    return beam_search(first, cache, decode_fn, beam_size=beam_size, max_new_tokens=max_new_tokens, **kwargs)


def init_vlm(config: VLMConfig, key: jax.Array, *, batch: int = 1, text_len: int = 8):
    """`(model, params)` for a config (float32 params unless `param_dtype` says otherwise)."""
    model = VLM(config)
    size = config.vit.image_size
    image = jnp.zeros((batch, size, size, 3), jnp.float32)
    tokens = jnp.zeros((batch, text_len), jnp.int32)
    return model, jax.jit(model.init)(key, image, tokens)["params"]
