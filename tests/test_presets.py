"""Size presets: the paper preset builds abstractly, parameter counts and FLOPs match closed forms."""

import dataclasses

import jax
import jax.numpy as jnp
import pytest

from emac_jax.nn import DecoderLM, get_preset, lm_flops_per_token, param_counts
from emac_jax.nn.presets import _abstract_params


def test_paper_preset_builds_with_eval_shape_and_has_7b_lm():
    cfg = get_preset("paper")
    params = _abstract_params(cfg)  # jax.eval_shape: nothing is allocated
    assert all(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree.leaves(params))
    counts = param_counts(cfg)
    d, v, f, n = 4096, 32000, 11008, 32
    llama7b = 2 * v * d + n * (4 * d * d + 3 * d * f + 2 * d) + d
    assert counts["lm"] == llama7b == 6_738_415_616
    assert counts["projection"] == 768 * 4096 + 4096
    assert 300e6 < counts["vit"] < 310e6  # ViT-L/14
    assert cfg.qformer.num_queries == 32 and cfg.vit.num_patches == 256
    assert params["lm"]["layers"]["self_attn"]["q_proj"]["kernel"].shape == (32, 4096, 4096)


def test_overrides_and_errors():
    cfg = get_preset("tiny", lm={"vocab_size": 300}, vit={"width": 48, "num_heads": 4})
    assert cfg.lm.vocab_size == 300 and cfg.qformer.encoder_width == 48
    with pytest.raises(ValueError, match="unknown preset 'huge'; valid: tiny, small, paper"):
        get_preset("huge")
    with pytest.raises(ValueError, match="lm has no field\\(s\\) \\['vocab'\\]"):
        get_preset("tiny", lm={"vocab": 3})
    with pytest.raises(ValueError, match="not a multiple of patch_size"):
        get_preset("tiny", vit={"patch_size": 5})


def test_lm_flops_formula_matches_compiled_cost_analysis():
    # One layer: XLA's cost analysis counts a while loop's body once, whatever the trip count (the scan over layers).
    cfg = dataclasses.replace(get_preset("small").lm, num_layers=1)
    model = DecoderLM(cfg)
    t = 128
    tokens = jnp.zeros((1, t), jnp.int32)
    params = jax.eval_shape(lambda: model.init(jax.random.key(0), tokens))["params"]
    compiled = jax.jit(lambda p, x: model.apply({"params": p}, x)[0]).lower(params, tokens).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    xla = float(cost["flops"])
    formula = t * lm_flops_per_token(cfg, context=t)
    assert 0.9 * formula < xla < 1.25 * formula, (xla, formula)
