"""Hugging Face parity: tiny random `transformers` models (CPU, float32) saved with `save_pretrained`, loaded with
`emac_jax.hub`, and compared output by output (relative error = max |ours - HF| / max |HF| <= 1e-4); and the other
way, our exports loaded by `transformers`.

These need the `hf` extra (torch, transformers): `pip install -e ".[test,hf]"`. They fail, not skip, without it.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from emac_jax.hub import Tokenizer, load_instructblip, load_llama, load_vlm, save_instructblip, save_llama
from emac_jax.nn import VLM, DecoderConfig, DecoderLM, QFormer, ViT

try:
    import torch
    import transformers
except ImportError as e:  # pragma: no cover - CI installs the extra
    raise ImportError("tests/test_hub_parity.py needs torch and transformers: pip install -e '.[test,hf]'") from e

TOL = 1e-4
MEAN = np.array([0.48145466, 0.4578275, 0.40821073], np.float32)
STD = np.array([0.26862954, 0.26130258, 0.27577711], np.float32)
ERRORS: dict[str, float] = {}


def rel(name, ours, ref):
    ours = np.asarray(ours, np.float32)
    ref = ref.detach().numpy() if isinstance(ref, torch.Tensor) else np.asarray(ref, np.float32)
    assert ours.shape == ref.shape, (name, ours.shape, ref.shape)
    err = float(np.abs(ours - ref).max() / np.abs(ref).max())
    ERRORS[name] = max(err, ERRORS.get(name, 0.0))
    print(f"parity {name}: max relative error {err:.2e}")
    assert err <= TOL, f"{name}: relative error {err:.2e} > {TOL}"
    return err


def randomize(model, seed=0):
    """Weights far from HF's near-zero init, so every term of the forward pass matters."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "norm" in name.lower():
                p.copy_(torch.rand(p.shape, generator=g) + 0.5)
            else:
                p.copy_(torch.randn(p.shape, generator=g) * 0.2)
    return model.eval()


def hidden_of(name):
    return lambda mdl, _: mdl.name == name


# -- Llama -----------------------------------------------------------------------------------------------------------
def _llama(tmp_path_factory, name, **kw):
    cfg = transformers.LlamaConfig(vocab_size=96, hidden_size=32, intermediate_size=56, num_hidden_layers=2,
                                   num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=64,
                                   rms_norm_eps=1e-5, **kw)
    cfg._attn_implementation = "eager"
    model = randomize(transformers.LlamaForCausalLM(cfg))
    path = tmp_path_factory.mktemp(name)
    model.save_pretrained(path, max_shard_size="20KB")  # sharded + index, as real checkpoints are
    return model, path


@pytest.fixture(scope="module")
def llama_gqa(tmp_path_factory):
    return _llama(tmp_path_factory, "llama_gqa", rope_theta=500000.0)  # Llama 3's theta


def test_llama_parity_gqa_logits_and_hidden(llama_gqa):
    hf, path = llama_gqa
    assert (path / "model.safetensors.index.json").is_file()
    cfg, params = load_llama(path)
    assert (cfg.num_heads, cfg.num_kv_heads, cfg.rope_theta, cfg.norm_eps) == (4, 2, 500000.0, 1e-5)
    tokens = np.random.default_rng(0).integers(0, 96, (2, 11))
    with torch.no_grad():
        out = hf(torch.tensor(tokens), output_hidden_states=True)
    (logits, _), state = DecoderLM(cfg).apply({"params": params}, jnp.asarray(tokens),
                                              capture_intermediates=hidden_of("norm"))
    rel("llama logits", logits, out.logits)
    rel("llama final hidden", state["intermediates"]["norm"]["__call__"][0], out.hidden_states[-1])


def test_llama_parity_left_padded_batch(llama_gqa):
    hf, path = llama_gqa
    cfg, params = load_llama(path)
    tokens = np.random.default_rng(1).integers(0, 96, (2, 9))
    mask = np.ones((2, 9), bool)
    mask[0, :3] = False  # left padding, as batched generation uses
    positions = np.maximum(np.cumsum(mask, -1) - 1, 0)
    with torch.no_grad():
        ref = hf(torch.tensor(tokens), attention_mask=torch.tensor(mask.astype(np.int64)),
                 position_ids=torch.tensor(positions)).logits.numpy()
    logits, _ = DecoderLM(cfg).apply({"params": params}, jnp.asarray(tokens), jnp.asarray(mask))
    rel("llama logits, left-padded", np.asarray(logits)[mask], ref[mask])


def test_llama_parity_tied_embeddings(tmp_path_factory):
    hf, path = _llama(tmp_path_factory, "llama_tied", tie_word_embeddings=True)
    cfg, params = load_llama(path)
    assert cfg.tie_embeddings and "lm_head" not in params
    tokens = np.random.default_rng(2).integers(0, 96, (1, 7))
    with torch.no_grad():
        ref = hf(torch.tensor(tokens)).logits
    rel("llama logits, tied embeddings", DecoderLM(cfg).apply({"params": params}, jnp.asarray(tokens))[0], ref)


def random_params(module, *args, seed=0):
    """Random float32 params of `module` (numpy; shapes from `jax.eval_shape`, so nothing compiles)."""
    import jax

    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(lambda: module.init(jax.random.key(0), *args))["params"]
    return jax.tree_util.tree_map_with_path(
        lambda path, s: (rng.uniform(0.5, 1.5, s.shape) if "norm" in jax.tree_util.keystr(path)
                         else rng.normal(0, 0.2, s.shape)).astype(np.float32), shapes)


def test_llama_parity_llama3_rope_scaling(tmp_path_factory):
    """Llama 3.1+'s 'llama3' RoPE; a short original context so that all three frequency bands occur."""
    scaling = {"rope_type": "llama3", "factor": 8.0, "low_freq_factor": 1.0, "high_freq_factor": 4.0,
               "original_max_position_embeddings": 16}
    hf, path = _llama(tmp_path_factory, "llama31", rope_scaling=scaling, rope_theta=10000.0)
    cfg, params = load_llama(path)
    assert (cfg.rope_scaling, cfg.rope_factor, cfg.rope_original_max_len) == ("llama3", 8.0, 16)
    tokens = np.random.default_rng(4).integers(0, 96, (1, 40))
    with torch.no_grad():
        ref = hf(torch.tensor(tokens)).logits
    rel("llama logits, llama3 rope scaling", DecoderLM(cfg).apply({"params": params}, jnp.asarray(tokens))[0], ref)


@pytest.mark.parametrize("rope", [{}, {"rope_scaling": "llama3", "rope_factor": 4.0, "rope_original_max_len": 8}])
def test_llama_export_parity_transformers_reads_ours(tmp_path, rope):
    cfg = DecoderConfig(vocab_size=80, dim=32, num_layers=2, num_heads=4, num_kv_heads=1, mlp_dim=48, max_len=32,
                        rope_theta=20000.0, norm_eps=1e-5, **rope)
    model = DecoderLM(cfg)
    tokens = np.random.default_rng(3).integers(0, 80, (2, 24))
    params = random_params(model, jnp.asarray(tokens))
    save_llama(tmp_path, cfg, params, max_shard_size="16KB")
    hf = transformers.LlamaForCausalLM.from_pretrained(tmp_path, attn_implementation="eager").eval()
    with torch.no_grad():
        ref = hf(torch.tensor(tokens)).logits
    rel("exported llama logits (transformers)", model.apply({"params": params}, jnp.asarray(tokens))[0], ref)


# -- InstructBLIP / BLIP-2 -------------------------------------------------------------------------------------------
def _pixels(images):
    return torch.tensor(((images - MEAN) / STD).transpose(0, 3, 1, 2))


@pytest.fixture(scope="module")
def instructblip(tmp_path_factory):
    vision = transformers.InstructBlipVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                                                   num_attention_heads=2, image_size=16, patch_size=8)
    qformer = transformers.InstructBlipQFormerConfig(hidden_size=24, intermediate_size=40, num_hidden_layers=3,
                                                     num_attention_heads=2, encoder_hidden_size=32, vocab_size=50,
                                                     max_position_embeddings=16)
    text = transformers.LlamaConfig(vocab_size=64, hidden_size=16, intermediate_size=32, num_hidden_layers=2,
                                    num_attention_heads=2, num_key_value_heads=1, max_position_embeddings=64)
    cfg = transformers.InstructBlipConfig(vision_config=vision.to_dict(), qformer_config=qformer.to_dict(),
                                          text_config=text.to_dict(), num_query_tokens=4, image_token_index=63)
    cfg._attn_implementation = "eager"
    model = randomize(transformers.InstructBlipForConditionalGeneration(cfg))
    path = tmp_path_factory.mktemp("instructblip")
    model.save_pretrained(path)
    images = np.random.default_rng(0).uniform(0, 1, (2, 16, 16, 3)).astype(np.float32)
    return model, path, images


def _hf_vision_qformer(model, images, qformer_module=None):
    with torch.no_grad():
        emb = model.vision_model(pixel_values=_pixels(images)).last_hidden_state
        queries = model.query_tokens.expand(images.shape[0], -1, -1)
        q = model.qformer(input_ids=None, query_embeds=queries, encoder_hidden_states=emb,
                          encoder_attention_mask=torch.ones(emb.shape[:2], dtype=torch.long),
                          output_hidden_states=True) if qformer_module is None else qformer_module(emb, queries)
        return emb, q, model.language_projection(q.last_hidden_state)


def test_instructblip_parity_vision_qformer_projection(instructblip):
    hf, path, images = instructblip
    vit_cfg, qf_cfg, params = load_instructblip(path)
    assert (vit_cfg.width, vit_cfg.depth, qf_cfg.width, qf_cfg.depth, qf_cfg.num_queries) == (32, 2, 24, 3, 4)
    emb, q, proj = _hf_vision_qformer(hf, images)
    rel("instructblip vit last_hidden_state", ViT(vit_cfg).apply({"params": params["vit"]}, jnp.asarray(images)), emb)
    out, state = QFormer(qf_cfg).apply({"params": params["qformer"]}, jnp.asarray(emb.numpy()),
                                       capture_intermediates=lambda mdl, _: (mdl.name or "").startswith("layer_"))
    for i in range(qf_cfg.depth):  # hidden_states[0] is the embedding LayerNorm's output
        rel("instructblip qformer hidden (per layer)", state["intermediates"][f"layer_{i}"]["__call__"][0],
            q.hidden_states[i + 1])
    rel("instructblip qformer output", out, q.last_hidden_state)
    p = params["projection"]
    rel("instructblip language_projection", np.asarray(out) @ np.asarray(p["kernel"]) + np.asarray(p["bias"]), proj)


def test_instructblip_parity_whole_vlm_logits(instructblip):
    """InstructBLIP's own forward (image placeholders, an empty instruction) vs `VLM` (visual tokens first)."""
    hf, path, images = instructblip
    cfg, params = load_vlm(path)
    tokens = np.random.default_rng(1).integers(0, 63, (2, 6))
    ids = np.concatenate([np.full((2, cfg.qformer.num_queries), 63), tokens], 1)
    with torch.no_grad():
        ref = hf(pixel_values=_pixels(images), input_ids=torch.tensor(ids),
                 qformer_input_ids=torch.zeros((2, 0), dtype=torch.long)).logits[:, cfg.qformer.num_queries:]
    rel("instructblip-llama VLM logits", VLM(cfg).apply({"params": params}, jnp.asarray(images), jnp.asarray(tokens)),
        ref)


def test_instructblip_export_parity_transformers_reads_ours(instructblip, tmp_path):
    """load_vlm -> save_instructblip -> transformers' from_pretrained reproduces the original model's outputs."""
    original, path, images = instructblip
    cfg, params = load_vlm(path)
    save_instructblip(tmp_path, cfg.vit, cfg.qformer, params, lm=cfg.lm, image_token_index=63)
    hf = transformers.InstructBlipForConditionalGeneration.from_pretrained(tmp_path, attn_implementation="eager").eval()
    emb, q, proj = _hf_vision_qformer(hf, images)
    emb0, q0, proj0 = _hf_vision_qformer(original, images)
    rel("exported instructblip vit (transformers)", emb.numpy(), emb0)
    rel("exported instructblip language_projection (transformers)", proj.numpy(), proj0)
    tokens = np.random.default_rng(3).integers(0, 63, (2, 5))
    ids = torch.tensor(np.concatenate([np.full((2, cfg.qformer.num_queries), 63), tokens], 1))
    with torch.no_grad():
        kw = dict(pixel_values=_pixels(images), input_ids=ids, qformer_input_ids=torch.zeros((2, 0), dtype=torch.long))
        rel("exported VLM logits (transformers)", hf(**kw).logits.numpy(), original(**kw).logits)


def test_blip2_parity_vision_qformer(tmp_path):
    vision = transformers.Blip2VisionConfig(hidden_size=32, intermediate_size=48, num_hidden_layers=2,
                                            num_attention_heads=4, image_size=16, patch_size=4)
    qformer = transformers.Blip2QFormerConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                                              num_attention_heads=4, encoder_hidden_size=32,
                                              cross_attention_frequency=1)
    text = transformers.OPTConfig(vocab_size=50, hidden_size=16, num_hidden_layers=1, ffn_dim=32,
                                  num_attention_heads=2, word_embed_proj_dim=16, max_position_embeddings=32)
    cfg = transformers.Blip2Config(vision_config=vision.to_dict(), qformer_config=qformer.to_dict(),
                                   text_config=text.to_dict(), num_query_tokens=3)
    cfg._attn_implementation = "eager"
    hf = randomize(transformers.Blip2ForConditionalGeneration(cfg))
    hf.save_pretrained(tmp_path)
    vit_cfg, qf_cfg, params = load_instructblip(tmp_path)
    assert qf_cfg.cross_attention_freq == 1
    images = np.random.default_rng(4).uniform(0, 1, (2, 16, 16, 3)).astype(np.float32)

    def qformer(emb, queries):
        return hf.qformer(query_embeds=queries, encoder_hidden_states=emb, output_hidden_states=True)

    emb, q, proj = _hf_vision_qformer(hf, images, qformer)
    rel("blip-2 vit last_hidden_state", ViT(vit_cfg).apply({"params": params["vit"]}, jnp.asarray(images)), emb)
    out = QFormer(qf_cfg).apply({"params": params["qformer"]}, jnp.asarray(emb.numpy()))
    rel("blip-2 qformer output", out, q.last_hidden_state)
    p = params["projection"]
    rel("blip-2 language_projection", np.asarray(out) @ np.asarray(p["kernel"]) + np.asarray(p["bias"]), proj)


# -- tokenizer -------------------------------------------------------------------------------------------------------
def test_tokenizer_parity_with_transformers_fast_tokenizer(tmp_path):
    from tokenizers import Tokenizer as RawTokenizer
    from tokenizers import decoders, models, pre_tokenizers, processors, trainers

    raw = RawTokenizer(models.BPE(unk_token="<unk>"))
    raw.pre_tokenizer = pre_tokenizers.Metaspace()
    raw.decoder = decoders.Metaspace()
    corpus = ["go to the countertop 1", "take the apple from the fridge", "put the mug in the microwave",
              "open the drawer 2 and look", "pick up the red block and place it on the blue block"] * 4
    raw.train_from_iterator(corpus, trainers.BpeTrainer(vocab_size=120, special_tokens=["<unk>", "<s>", "</s>"]))
    raw.post_processor = processors.TemplateProcessing(single="<s> $A", special_tokens=[("<s>", 1)])
    fast = transformers.PreTrainedTokenizerFast(tokenizer_object=raw, bos_token="<s>", eos_token="</s>",
                                                unk_token="<unk>", pad_token="</s>")
    fast.save_pretrained(tmp_path)
    hf = transformers.AutoTokenizer.from_pretrained(tmp_path)
    ours = Tokenizer.from_pretrained(tmp_path)
    assert (ours.bos_id, ours.eos_id, ours.pad_id) == (hf.bos_token_id, hf.eos_token_id, hf.pad_token_id)
    texts = ["go to the fridge 1", "put the apple on the countertop", "pick up the blue mug"]
    for text in texts:
        ids = ours.encode(text)
        assert ids == hf(text)["input_ids"] and ids[0] == ours.bos_id
        assert ours.encode(text, add_special_tokens=False) == hf(text, add_special_tokens=False)["input_ids"]
        assert ours.decode(ids) == hf.decode(ids, skip_special_tokens=True)
    tokens, mask = ours.encode_batch(texts, padding_side="left")
    ref = hf(texts, padding=True, padding_side="left")
    np.testing.assert_array_equal(tokens, np.asarray(ref["input_ids"]))
    np.testing.assert_array_equal(mask, np.asarray(ref["attention_mask"], bool))
