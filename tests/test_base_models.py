"""The base models (`experiments.base_models`): written with a card, loaded with every file's hash and the config's
fingerprint checked, a damaged or mismatched file refused with an error naming it; the pretraining command's
checks."""

import os
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest

from emac_jax.experiments import base_models, pipeline
from emac_jax.experiments.configs import rt1_planning, rt1_tamp
from emac_jax.hub import CheckpointError
from emac_jax.nn import init_vlm


@pytest.fixture(scope="module")
def tiny():
    """A CPU-sized TAMP config (tiny vision at 32 px, base "scratch"), its scenes and models, random weights."""
    c = rt1_tamp.get_config("cpu")
    c.base, c.model.vision, c.model.lm, c.env.image_size = "scratch", "tiny", "expert", 32
    envs = pipeline.make_envs(c)
    models = pipeline.build_models(c, envs)
    expert = models.lm.init(jax.random.key(1), np.ones((1, 8), np.int32))["params"]
    vlm = init_vlm(models.vlm_config, jax.random.key(2))[1]
    return c, envs, models, expert, vlm


@pytest.fixture()
def written(tiny, tmp_path):
    c, envs, models, expert, vlm = tiny
    card = base_models.write_base(tmp_path / "tamp", c, envs, models, expert, vlm, card={"world": "tamp"})
    return tmp_path, card


def test_written_base_models_load_back_as_their_bf16_rounding(tiny, written):
    c, envs, models, expert, vlm = tiny
    root, card = written
    assert set(card["files"]) == {"expert/config.json", "expert/model.safetensors", "vlm/config.json",
                                  "vlm/model.safetensors"}
    assert card["arch"] == {"model.vision": "tiny", "model.lm": "expert", "env.image_size": 32}
    assert card["bytes"] == sum((root / "tamp" / f).stat().st_size for f in card["files"])
    e, v, got = base_models.load_shipped(c, envs, models, root=root)
    assert got["files"] == card["files"]
    for want, have in ((expert, e), (vlm, v)):
        want = base_models.bf16_round(want)
        assert jax.tree.structure(want) == jax.tree.structure(have)
        for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(have)):
            assert a.shape == b.shape and b.dtype == np.float32
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # bfloat16 on disk: the files hold half the float32 bytes (plus their headers)
    n = base_models.count_params(expert) + base_models.count_params(vlm)
    assert 2 * n < card["bytes"] < 2.2 * n + 20_000


def test_stage_a_reads_its_lm_from_a_written_base(tiny, written, tmp_path):
    """`stage_a.init_from`: stage A's LM is the base's expert (bf16 on disk), the VLM's too; no corpus is built."""
    c, envs, models, expert, _ = tiny
    root, _ = written
    c = c.copy_and_resolve_references()
    c.stage_a.init_from = str(root)
    e, vlm_lm, m = pipeline.build_lms(c, envs, models, tmp_path / "run")
    assert vlm_lm is e and m["stage_a_from"] == str(root)
    for a, b in zip(jax.tree.leaves(base_models.bf16_round(expert)), jax.tree.leaves(e)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not (tmp_path / "run").exists()  # (nothing trained, nothing cached)
    c.stage_a.vlm_steps = 5
    with pytest.raises(ValueError, match=r"stage_a.init_from=.* needs stage_a.vlm_steps=0"):
        pipeline.build_lms(c, envs, models, tmp_path / "run")


def test_a_damaged_file_is_refused_naming_it(tiny, written):
    c, envs, models, *_ = tiny
    root, _ = written
    path = root / "tamp" / "vlm" / "model.safetensors"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"vlm/model\.safetensors has sha256 .* damaged or was replaced"):
        base_models.load_shipped(c, envs, models, root=root)


def test_a_missing_file_is_refused_naming_it(tiny, written):
    c, envs, models, *_ = tiny
    root, _ = written
    (root / "tamp" / "expert" / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match=r"expert/model\.safetensors is missing .*--config\.base=scratch"):
        base_models.load_shipped(c, envs, models, root=root)


def test_another_config_is_refused_naming_each_key_and_both_values(tiny, written):
    c, envs, models, *_ = tiny
    root, _ = written
    other = c.copy_and_resolve_references()
    other.env.stack_prob = 0.9
    with pytest.raises(CheckpointError, match=r"env\.stack_prob: 0\.9 here, 0\.4 shipped"):
        base_models.verify("tamp", other, envs, models, root=root)


def test_an_unreadable_card_and_a_missing_world_are_named(tiny, written):
    c, envs, models, *_ = tiny
    root, _ = written
    (root / "tamp" / "card.json").write_text("{ not json")
    with pytest.raises(CheckpointError, match=r"tamp/card\.json is not a readable model card"):
        base_models.read_card("tamp", root)
    with pytest.raises(CheckpointError, match=r"holds no shipped base models .*--config\.base=scratch"):
        base_models.verify("push", c, envs, models, root=root)


def test_the_default_base_follows_the_card(tiny, written, monkeypatch):
    root, card = written
    arch = rt1_tamp.preset_arch("cpu")
    monkeypatch.setattr(base_models, "ROOT", root / "none")  # no card: stages A-C from nothing, the preset's models
    c = rt1_tamp.get_config("cpu")
    assert c.base == "scratch" and (c.model.vision, c.model.lm, c.env.image_size) == tuple(arch.values())
    monkeypatch.setattr(base_models, "ROOT", root)  # a card: shipped, at the card's architecture
    c = rt1_tamp.get_config("cpu")
    assert c.base == "shipped" and (c.model.vision, c.env.image_size) == ("tiny", 32)
    assert rt1_tamp.get_config("paper").base == "scratch"  # the paper's models are never the shipped ones


def test_bad_base_values_are_named():
    c = rt1_tamp.get_config("cpu")
    c.base = "pretrained"
    with pytest.raises(ValueError, match=r"config\.base='pretrained'; valid: 'shipped', 'scratch'"):
        base_models.base_of(c)
    from emac_jax.experiments.harness import check_config

    p = rt1_planning.get_config("cpu")
    if base_models.read_card("push") is None:
        p.base = "shipped"
        with pytest.raises(ValueError, match=r"ships no base models of push .*--config\.base=scratch"):
            check_config(p)


def test_pretrain_refuses_a_world_it_cannot_build():
    r = subprocess.run([sys.executable, "-m", "emac_jax.experiments.pretrain", "--config.world=alfworld"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode != 0
    assert "config.world='alfworld'; valid: tamp, push, manipulation" in r.stderr
    assert "Traceback" not in r.stderr


def test_the_card_counts_a_stage_read_from_another_base_as_that_bases_data(tiny, tmp_path):
    """`pretrain.lineage`, the card's `data` and `steps`: a stage read from another base (`stage_a.init_from`, and
    `stage_b.init_from` a base's `vlm/`) counts that base's card's rows and steps, not this config's; the scene-code
    alignment that ran over it counts this config's; a folder with no card gives None (unknown)."""
    from emac_jax.experiments import pretrain

    c, envs, models, expert, vlm = tiny
    src = {"world": "tamp", "data": {"stage_a_corpus_rows": 99, "stage_b_caption_rows": 640,
                                     "stage_b_vqa_answers": 7680, "stage_b_align_scenes": 1},
           "steps": {"stage_a": 5, "stage_b_captions": 10, "stage_b_vqa": 30, "stage_b_align": 1}}
    base_models.write_base(tmp_path / "tamp", c, envs, models, expert, vlm, card=src)
    cfg = c.copy_and_resolve_references()
    cfg.stage_b.align_steps, cfg.stage_b.align_batch = 7, 3
    own = pretrain.lineage(cfg, "tamp", {"corpus_rows": 12})
    assert own["data"]["stage_b_caption_rows"] == cfg.stage_b.steps * cfg.stage_b.batch_size != 640
    assert own["data"]["stage_a_corpus_rows"] == 12 and own["steps"]["stage_b_captions"] == cfg.stage_b.steps
    cfg.stage_a.init_from, cfg.stage_b.init_from = str(tmp_path), str(tmp_path / "tamp" / "vlm")
    read = pretrain.lineage(cfg, "tamp", {})
    assert read["data"]["stage_b_caption_rows"] == 640 and read["data"]["stage_b_vqa_answers"] == 7680
    assert read["steps"]["stage_b_captions"] == 10 and read["steps"]["stage_b_vqa"] == 30
    assert read["data"]["stage_b_align_scenes"] == 21 and read["steps"]["stage_b_align"] == 7
    assert read["data"]["stage_a_corpus_rows"] == 99 and read["steps"]["stage_a"] == 5
    cfg.stage_b.init_from = str(tmp_path / "probe")  # a folder of hub.save_params, no base card beside it
    assert pretrain.lineage(cfg, "tamp", {})["data"]["stage_b_caption_rows"] is None


def test_the_code_vqa_tuning_scores_once_and_a_resumed_call_reads_the_scores(tiny, tmp_path, monkeypatch):
    """`scene_code.code_vqa_tuning` scores the LM before and after its steps once, kept beside the stage's
    checkpoints: a later call (a resumed pretraining) reads both back instead of scoring again (the stage and the
    scorer are fakes here: what is checked is what a call scores and returns)."""
    from emac_jax.experiments import scene_code
    from emac_jax.train import stages

    c, envs, models, expert, _ = tiny
    cfg = c.copy_and_resolve_references()
    cfg.stage_a.scene_prefix, cfg.stage_a.code_vqa_steps = True, 3
    scored = []

    def score(lm, params, *a, **k):
        scored.append(params["marker"])
        return {"q1": 10.0 * (len(scored))}

    monkeypatch.setattr(scene_code, "code_vqa_accuracy", score)
    monkeypatch.setattr(stages, "run_stage", lambda name, cfg_, parts, *a: ({**a[2], "marker": "after"}, {}, False,
                                                                             stages.stage_dir(name, cfg_, parts, a[4])))
    corpus = type("C", (), {k: np.zeros((4, 8), np.int32) for k in ("tokens", "attention", "loss_mask")})()
    params = {"marker": "before", "w": np.zeros(2, np.float32)}
    for call in range(2):
        out, m = scene_code.code_vqa_tuning(cfg, envs, models, params, corpus, tmp_path)
        assert out["marker"] == "after" and m == {"code_q1 before": 10.0, "code_q1": 20.0}, (call, m)
    assert scored == ["before", "after"]  # the second call scored nothing
    assert len(list((tmp_path / "stages").glob("stage_a_code_vqa-*/code_vqa_scores.json"))) == 1


def test_the_pretrained_folder_is_the_environments_and_the_suite_reads_none(written):
    """`$EMAC_JAX_PRETRAINED` names where base models are read from (here the suite's empty folder, so its tiny
    configs train from nothing); a process given another folder reads that one's card."""
    root, card = written
    assert base_models.ROOT == pathlib.Path(os.environ["EMAC_JAX_PRETRAINED"]) != base_models.PACKAGE_ROOT
    assert base_models.read_card("tamp") is None and rt1_tamp.get_config("cpu").base == "scratch"
    code = ("from emac_jax.experiments import base_models as b; c = b.read_card('tamp'); "
            "print(b.ROOT, c is not None and c['files'] == {files!r})").format(files=card["files"])
    out = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, EMAC_JAX_PRETRAINED=str(root)),
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == [str(root), "True"], out.stdout


def test_the_shipped_tamp_base_models_match_their_card_and_load_at_the_cpu_default(monkeypatch):
    """The files in `emac_jax/pretrained/tamp/`: every sha256 as its card says, within the issue's 25 MB, scored (the
    card's metrics present), and the CPU default (which takes them by default) loads them: its fingerprint matches and
    every tensor has the shape the running models expect."""
    root = base_models.PACKAGE_ROOT
    card = base_models.read_card("tamp", root)
    assert card is not None, f"no shipped base models in {root / 'tamp'}"
    assert set(card["files"]) == {"expert/config.json", "expert/model.safetensors", "vlm/config.json",
                                  "vlm/model.safetensors"}
    assert card["bytes"] == sum((root / "tamp" / f).stat().st_size for f in card["files"]) <= 25e6
    assert card["dtype"] == "bfloat16" and card["commit"] and card["command"].startswith(
        "python -m emac_jax.experiments.pretrain")
    for who, keys in (("expert", ("id/p1", "id/p2", "ood/p1", "ood/p2")),
                      ("vlm", ("id/p1", "id/q1", "id/q2", "id/q3", "id/q4", "ood/q1", "ood/q4"))):
        assert all(0 <= card["metrics"][who][k] <= 100 for k in keys), card["metrics"][who]
    monkeypatch.setattr(base_models, "ROOT", root)
    c = rt1_tamp.get_config("cpu")
    assert c.base == "shipped"
    assert {k: c[k.split(".")[0]][k.split(".")[1]] for k in base_models.ARCH_KEYS} == card["arch"]
    envs = pipeline.make_envs(c)
    models = pipeline.build_models(c, envs)
    expert, vlm, got = base_models.load_shipped(c, envs, models)  # (hashes and fingerprint checked)
    assert got["files"] == card["files"]
    for part, params in (("expert", expert), ("vlm", vlm)):
        want = base_models.template(models, part)
        assert jax.tree.structure(want) == jax.tree.structure(params)
        for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(params)):
            assert a.shape == b.shape and b.dtype == np.float32 and np.isfinite(b).all()
        assert base_models.count_params(params) == card["params"][part]
        # stored in bfloat16: rounding to it changes nothing
        for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(base_models.bf16_round(params))):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
