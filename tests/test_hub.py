"""emac_jax.hub without torch: export -> load round trips (bitwise), sharding, dtypes, and the errors bad
checkpoints raise (each naming the file, key or tensor)."""

import json

import jax
import ml_dtypes
import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from emac_jax.hub import (
    CheckpointError,
    Tokenizer,
    load_instructblip,
    load_llama,
    load_vlm,
    save_instructblip,
    save_llama,
)
from emac_jax.nn import VLM, DecoderConfig, DecoderLM, get_preset

LM = DecoderConfig(vocab_size=40, dim=16, num_layers=3, num_heads=4, num_kv_heads=2, mlp_dim=24, max_len=32,
                   rope_theta=50000.0, norm_eps=1e-5)
VLM_CFG = get_preset("tiny", lm={"vocab_size": 48})


def random_params(module, *args, seed=0):
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(lambda: module.init(jax.random.key(0), *args))["params"]
    return jax.tree.map(lambda s: rng.normal(0, 0.2, s.shape).astype(np.float32), shapes)


def assert_trees_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape and x.dtype == y.dtype and x.tobytes() == y.tobytes()


@pytest.fixture(scope="module")
def lm_params():
    return random_params(DecoderLM(LM), np.zeros((1, 4), np.int32))


@pytest.fixture(scope="module")
def vlm_params():
    size = VLM_CFG.vit.image_size
    return random_params(VLM(VLM_CFG), np.zeros((1, size, size, 3), np.float32), np.zeros((1, 4), np.int32))


@pytest.fixture()
def llama_dir(tmp_path, lm_params):
    save_llama(tmp_path, LM, lm_params, max_shard_size="4KB")
    return tmp_path


def test_llama_round_trip_sharded_is_bitwise(llama_dir, lm_params):
    index = json.loads((llama_dir / "model.safetensors.index.json").read_text())
    assert len(set(index["weight_map"].values())) > 1
    assert "model.layers.2.self_attn.k_proj.weight" in index["weight_map"]
    cfg, params = load_llama(llama_dir, device_put=False)
    assert cfg == LM
    assert_trees_equal(params, lm_params)


def test_llama3_rope_scaling_round_trips(tmp_path, lm_params):
    cfg = DecoderConfig(**{**LM.__dict__, "rope_scaling": "llama3", "rope_factor": 8.0, "rope_original_max_len": 64})
    save_llama(tmp_path, cfg, lm_params)
    hf = json.loads((tmp_path / "config.json").read_text())
    assert hf["rope_scaling"] == {"rope_type": "llama3", "factor": 8.0, "low_freq_factor": 1.0,
                                  "high_freq_factor": 4.0, "original_max_position_embeddings": 64}
    assert load_llama(tmp_path)[0] == cfg
    # transformers 5's spelling: rope_parameters holds theta and scaling
    del hf["rope_scaling"], hf["rope_theta"]
    hf["rope_parameters"] = {"rope_type": "linear", "factor": 2.0, "rope_theta": 1234.0}
    (tmp_path / "config.json").write_text(json.dumps(hf))
    got = load_llama(tmp_path)[0]
    assert (got.rope_scaling, got.rope_factor, got.rope_theta) == ("linear", 2.0, 1234.0)


def test_llama_bfloat16_and_tied(tmp_path, lm_params):
    tied = DecoderConfig(**{**LM.__dict__, "tie_embeddings": True})
    p = {k: v for k, v in lm_params.items() if k != "lm_head"}
    save_llama(tmp_path, tied, p, dtype="bfloat16")
    tensors = load_file(str(tmp_path / "model.safetensors"))
    assert "lm_head.weight" not in tensors and tensors["model.norm.weight"].dtype == ml_dtypes.bfloat16
    cfg, params = load_llama(tmp_path)
    assert cfg.tie_embeddings and cfg.param_dtype == "bfloat16" and cfg.dtype == "bfloat16"
    expect = jax.tree.map(lambda x: np.asarray(x).astype(ml_dtypes.bfloat16), p)
    assert_trees_equal(jax.tree.map(np.asarray, params), expect)
    cfg32, params32 = load_llama(tmp_path, param_dtype="float32", dtype="float32", remat="full", max_len=16)
    assert (cfg32.param_dtype, cfg32.remat, cfg32.max_len) == ("float32", "full", 16)
    assert params32["norm"]["weight"].dtype == np.float32


@pytest.mark.parametrize("qkv_bias", ["fused", "split"])
@pytest.mark.parametrize("flavor", ["instructblip", "blip-2"])
def test_instructblip_round_trip_is_bitwise(tmp_path, vlm_params, qkv_bias, flavor):
    params = jax.tree.map(np.copy, vlm_params)
    if qkv_bias == "split":  # the q_bias/v_bias layout holds no key bias
        params["vit"]["blocks"]["attn"]["key"]["bias"][:] = 0
    save_instructblip(tmp_path, VLM_CFG.vit, VLM_CFG.qformer, params, lm=VLM_CFG.lm, flavor=flavor,
                      qkv_bias=qkv_bias, max_shard_size="30KB")
    vit, qformer, parts = load_instructblip(tmp_path, device_put=False)
    assert (vit, qformer) == (VLM_CFG.vit, VLM_CFG.qformer)
    assert_trees_equal(parts, {k: params[k] for k in ("vit", "qformer", "projection")})
    cfg, everything = load_vlm(tmp_path, device_put=False)
    assert cfg == VLM_CFG
    assert_trees_equal(everything, params)


def test_split_qkv_bias_refuses_a_nonzero_key_bias(tmp_path, vlm_params):
    with pytest.raises(CheckpointError, match="key/bias of layer 0 is not zero.*qkv_bias='fused'"):
        save_instructblip(tmp_path, VLM_CFG.vit, VLM_CFG.qformer, vlm_params, qkv_bias="split")


# -- errors ----------------------------------------------------------------------------------------------------------
def test_error_missing_shard_names_it(llama_dir):
    index = json.loads((llama_dir / "model.safetensors.index.json").read_text())
    shard = sorted(set(index["weight_map"].values()))[1]
    (llama_dir / shard).unlink()
    with pytest.raises(CheckpointError, match=rf"{shard} \(holds '.*'.*Download every shard"):
        load_llama(llama_dir)


def test_error_missing_shard_without_index(tmp_path, lm_params):
    save_llama(tmp_path, LM, lm_params, max_shard_size="4KB")
    (tmp_path / "model.safetensors.index.json").unlink()
    second = sorted(tmp_path.glob("model-*.safetensors"))[1]
    second.unlink()
    with pytest.raises(CheckpointError, match=rf"{second.name} are missing"):
        load_llama(tmp_path)


def _rewrite(path, edit):
    tensors = load_file(str(path))
    edit(tensors)
    save_file(tensors, str(path), metadata={"format": "pt"})


def test_error_missing_tensor_names_it(tmp_path, lm_params):
    save_llama(tmp_path, LM, lm_params)
    _rewrite(tmp_path / "model.safetensors", lambda t: t.pop("model.layers.1.mlp.up_proj.weight"))
    with pytest.raises(CheckpointError, match=r"'model\.layers\.1\.mlp\.up_proj\.weight' is missing.*layer 1 of 3"):
        load_llama(tmp_path)


def test_error_mismatched_shape_names_tensor_and_shapes(tmp_path, lm_params):
    save_llama(tmp_path, LM, lm_params)

    def edit(t):
        t["model.layers.0.self_attn.k_proj.weight"] = np.zeros((16, 16), np.float32)  # 4 kv heads, config says 2

    _rewrite(tmp_path / "model.safetensors", edit)
    with pytest.raises(CheckpointError, match=r"'model\.layers\.0\.self_attn\.k_proj\.weight'.*shape \(16, 16\); "
                                              r"config\.json implies \(8, 16\)"):
        load_llama(tmp_path)


def test_error_config_and_weights_disagree_on_depth(tmp_path, lm_params):
    save_llama(tmp_path, LM, lm_params)
    cfg = json.loads((tmp_path / "config.json").read_text())
    (tmp_path / "config.json").write_text(json.dumps({**cfg, "num_hidden_layers": 2}))
    with pytest.raises(CheckpointError, match=r"'model\.layers\.2\.input_layernorm\.weight'.*num_hidden_layers=2"):
        load_llama(tmp_path)


@pytest.mark.parametrize("arch,loader", [(["GPT2LMHeadModel"], load_llama), (["LlamaForCausalLM"], load_instructblip),
                                         (["T5ForConditionalGeneration"], load_vlm)])
def test_error_unknown_architecture(tmp_path, lm_params, arch, loader):
    save_llama(tmp_path, LM, lm_params)
    cfg = json.loads((tmp_path / "config.json").read_text())
    (tmp_path / "config.json").write_text(json.dumps({**cfg, "architectures": arch, "model_type": "x"}))
    with pytest.raises(CheckpointError, match=rf"architectures=\['{arch[0]}'\].*not supported.*supported: "):
        loader(tmp_path)


@pytest.mark.parametrize("key,value,match", [
    ("rope_scaling", {"rope_type": "yarn", "factor": 8.0}, "rope_scaling type 'yarn' is not supported"),
    ("rope_scaling", {"rope_type": "llama3", "factor": 8.0}, "type 'llama3' has no 'low_freq_factor'"),
    ("hidden_act", "gelu", "hidden_act='gelu'"),
    ("attention_bias", True, "attention_bias=true"),
    ("hidden_size", None, "has no 'hidden_size'"),
])
def test_error_unsupported_config_keys(tmp_path, lm_params, key, value, match):
    save_llama(tmp_path, LM, lm_params)
    cfg = json.loads((tmp_path / "config.json").read_text())
    (tmp_path / "config.json").write_text(json.dumps({**cfg, key: value}))
    with pytest.raises(CheckpointError, match=match):
        load_llama(tmp_path)


def test_error_no_config_no_weights_no_directory(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_llama(tmp_path / "nope")
    with pytest.raises(CheckpointError, match="has no config.json"):
        load_llama(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"architectures": ["LlamaForCausalLM"]}))
    (tmp_path / "pytorch_model.bin").write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"no \*\.safetensors.*pytorch_model\.bin.*safe_serialization=True"):
        load_llama(tmp_path)


def test_error_unexpected_tensors_unless_not_strict(tmp_path, lm_params):
    save_llama(tmp_path, LM, lm_params)
    _rewrite(tmp_path / "model.safetensors", lambda t: t.update({"model.extra.weight": np.zeros(3, np.float32)}))
    with pytest.raises(CheckpointError, match=r"1 tensor\(s\) match no parameter, e\.g\. \['model\.extra\.weight'\]"):
        load_llama(tmp_path)
    load_llama(tmp_path, strict=False)


def test_error_export_of_a_wrong_tree(tmp_path, lm_params):
    with pytest.raises(CheckpointError, match=r"no 'lm_head'"):
        save_llama(tmp_path, LM, {k: v for k, v in lm_params.items() if k != "lm_head"})
    wider = DecoderConfig(**{**LM.__dict__, "dim": 32})
    with pytest.raises(CheckpointError, match=r"'embed_tokens/embedding' has shape \(40, 16\); the config implies "
                                              r"\(40, 32\)"):
        save_llama(tmp_path, wider, lm_params)


# -- tokenizer -------------------------------------------------------------------------------------------------------
def _word_tokenizer():
    from tokenizers import Tokenizer as RawTokenizer
    from tokenizers import decoders, models, pre_tokenizers, processors

    vocab = {w: i for i, w in enumerate(["<pad>", "<s>", "</s>", "<unk>", "go", "to", "the", "fridge", "1", "take"])}
    raw = RawTokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    raw.add_special_tokens(["<pad>", "<s>", "</s>", "<unk>"])
    raw.pre_tokenizer = pre_tokenizers.Whitespace()
    raw.decoder = decoders.WordPiece()  # joins words with spaces
    raw.post_processor = processors.TemplateProcessing(single="<s> $A </s>", special_tokens=[("<s>", 1), ("</s>", 2)])
    return Tokenizer(raw, bos_token="<s>", eos_token="</s>", pad_token="<pad>", unk_token="<unk>")


def test_tokenizer_save_load_encode_decode_and_padded_batches(tmp_path):
    _word_tokenizer().save(tmp_path)
    tok = Tokenizer.from_pretrained(tmp_path)
    assert (tok.bos_id, tok.eos_id, tok.pad_id, tok.vocab_size) == (1, 2, 0, 10)
    assert tok.encode("go to the fridge") == [1, 4, 5, 6, 7, 2]
    assert tok.encode("go to the fridge", add_special_tokens=False) == [4, 5, 6, 7]
    assert tok.encode("go home") == [1, 4, 3, 2]
    assert tok.decode([1, 4, 5, 6, 7, 2]) == "go to the fridge"
    tokens, mask = tok.encode_batch(["take 1", "go to the fridge"], padding_side="left")
    np.testing.assert_array_equal(tokens, [[0, 0, 1, 9, 8, 2], [1, 4, 5, 6, 7, 2]])
    np.testing.assert_array_equal(mask, tokens != 0)
    assert tokens.dtype == np.int32 and mask.dtype == bool
    right, rmask = tok.encode_batch(["take 1", "go to the fridge"], max_len=5)
    np.testing.assert_array_equal(right, [[1, 9, 8, 2, 0], [1, 4, 5, 6, 7]])
    assert tok.decode_batch(right, rmask.sum(-1)) == ["take 1", "go to the fridge"]


def test_tokenizer_errors(tmp_path):
    (tmp_path / "tokenizer.model").write_bytes(b"")
    with pytest.raises(CheckpointError, match="no tokenizer.json.*sentencepiece tokenizer.model"):
        Tokenizer.from_pretrained(tmp_path)
    (tmp_path / "tokenizer.json").write_text("{}")
    with pytest.raises(CheckpointError, match="not a tokenizers JSON file"):
        Tokenizer.from_pretrained(tmp_path)


# ------------------------------------------------------------------------------------ our own trees: save/load_params
def test_save_params_round_trip_and_the_errors_of_a_bad_file(tmp_path):
    from emac_jax.hub import load_params, save_params

    tree = {"a": {"kernel": np.arange(6, dtype=np.float32).reshape(2, 3)},
            "b": np.ones(4, ml_dtypes.bfloat16)}
    d = save_params(tmp_path / "ok", tree, {"note": "test"})
    assert json.loads((d / "config.json").read_text()) == {"note": "test"}
    back = load_params(d, tree)
    np.testing.assert_array_equal(back["a"]["kernel"], tree["a"]["kernel"])
    assert back["b"].dtype == ml_dtypes.bfloat16  # cast back to the template's dtype
    # a template of another shape, a tensor the template lacks, one it has no place for, a NaN: each named
    with pytest.raises(CheckpointError, match=r"tensor 'a/kernel' .* has shape \(2, 3\); .* implies \(3, 2\)"):
        load_params(d, {**tree, "a": {"kernel": np.zeros((3, 2), np.float32)}})
    with pytest.raises(CheckpointError, match=r"tensor 'c' is missing from the checkpoint"):
        load_params(d, {**tree, "c": np.zeros(1, np.float32)})
    with pytest.raises(CheckpointError, match=r"holds 1 tensor\(s\) the parameter tree has no place for, e.g. 'b'"):
        load_params(d, {"a": tree["a"]})
    bad = {"a": {"kernel": np.array([[0, np.nan, 1], [np.inf, 2, 3]], np.float32)}, "b": tree["b"]}
    with pytest.raises(CheckpointError, match=r"tensor 'a/kernel' .* holds 2 non-finite value\(s\)"):
        load_params(save_params(tmp_path / "nan", bad), tree)


def test_llama_with_a_nan_or_values_its_dtype_cannot_hold_is_refused_naming_the_parameter(tmp_path, lm_params):
    bad = jax.tree.map(np.array, lm_params)
    bad["layers"]["mlp"]["down_proj"]["kernel"][1, 0, 0] = np.nan
    save_llama(tmp_path / "nan", LM, bad)
    with pytest.raises(CheckpointError, match=r"parameter 'layers/mlp/down_proj/kernel' holds NaN or inf"):
        load_llama(tmp_path / "nan", device_put=False)
    big = jax.tree.map(np.array, lm_params)
    big["norm"]["weight"][0] = 1e6  # finite in float32, beyond float16's 65,504
    save_llama(tmp_path / "big", LM, big)
    with pytest.raises(CheckpointError, match=r"parameter 'norm/weight' overflows float16 .* 1e\+06"):
        load_llama(tmp_path / "big", param_dtype="float16", device_put=False)
    assert load_llama(tmp_path / "big", device_put=False)[1]["norm"]["weight"][0] == 1e6  # float32 holds it
