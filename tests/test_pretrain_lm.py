"""Stage A: the causal-LM step (token CE on plan tokens), checkpoints, resume, the build-once cache, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emac_jax.agents.corpus import Corpus
from emac_jax.agents.tokens import TokenSpace
from emac_jax.train import pretrain_lm as pl
from emac_jax.train.checkpoint import CheckpointMismatchError

SPACE = TokenSpace(env_vocab=20, max_steps=4)


def _corpus(n=24, t=16, seed=0):
    """Copy rows: <bos> x1..x5 <plan> x5..x1 <eos>, loss on the reversed half."""
    rng = np.random.default_rng(seed)
    toks = np.zeros((n, t), np.int32)
    lm = np.zeros((n, t), bool)
    for i in range(n):
        x = rng.integers(1, SPACE.env_vocab, 5)
        row = [SPACE.id("<bos>"), *x, SPACE.id("<plan>"), *x[::-1], SPACE.id("<eos>")]
        toks[i, : len(row)] = row
        lm[i, 7: len(row)] = True
    return Corpus(tokens=toks, attention=toks != 0, loss_mask=lm, kind=np.zeros(n, np.int32))


def _config(**kw):
    lm = kw.pop("lm", pl.expert_lm_config(SPACE, "tiny", max_len=32))
    return pl.PretrainConfig(lm=lm, **{"steps": 40, "batch_size": 8, "learning_rate": 3e-3, "warmup_steps": 4,
                                       "checkpoint_every": 20, **kw})


def test_step_matches_eager_loss_and_donation():
    cfg = _config()
    model = pl.DecoderLM(cfg.lm)
    tx = pl.make_optimizer(cfg)
    state = pl._init_state(model, cfg, tx, 16)
    batch = _corpus().batch(np.arange(8))
    step = pl.make_lm_step(model, tx)
    s_plain, m_plain = jax.jit(step)(state, batch)
    # the eager loss (forward pass + masked CE on the plan tokens) is the step's reported loss
    from emac_jax.losses import token_cross_entropy
    logits, _ = model.apply({"params": state.params}, batch.tokens, batch.attention)
    eager = float(token_cross_entropy(logits, batch.tokens, batch.plan_mask & batch.attention, shift=True))
    np.testing.assert_allclose(float(m_plain["lm/loss"]), eager, rtol=1e-5)
    assert abs(eager - np.log(SPACE.vocab_size)) < 1.0  # about uniform at init
    copy = jax.tree.map(jnp.array, state)
    s_don, m_don = jax.jit(step, donate_argnums=0)(copy, batch)  # donation changes nothing in the values
    assert int(s_don.step) == 1 and float(m_don["lm/loss"]) == float(m_plain["lm/loss"])
    for a, b in zip(jax.tree.leaves(s_plain.params), jax.tree.leaves(s_don.params)):
        np.testing.assert_array_equal(a, b)


def test_pretrain_trains_resumes_and_caches(tmp_path, monkeypatch):
    corpus, cfg = _corpus(), _config()
    params = pl.pretrain_lm(cfg, corpus, workdir=tmp_path / "a", progress=False)
    model = pl.DecoderLM(cfg.lm)
    b = corpus.batch(np.arange(24))
    logits, _ = model.apply({"params": params}, b.tokens, b.attention)
    from emac_jax.losses import token_cross_entropy
    loss = float(token_cross_entropy(logits, b.tokens, b.plan_mask, shift=True))
    assert loss < 0.7 * np.log(SPACE.vocab_size), loss  # learned something of the copy task
    # the second call with the same config loads: no step function is built or run
    monkeypatch.setattr(pl, "lm_step", lambda *a, **k: pytest.fail("retrained a cached stage"))
    again = pl.pretrain_lm(cfg, corpus, workdir=tmp_path / "a", progress=False)
    for x, y in zip(jax.tree.leaves(params), jax.tree.leaves(again)):
        np.testing.assert_array_equal(x, y)
    monkeypatch.undo()
    # an interrupted run (checkpoint at 20 of 40) resumes to the same parameters as the uninterrupted one
    short = pl.pretrain_lm(_config(steps=40, checkpoint_every=20), corpus, workdir=tmp_path / "b", progress=False)
    del short
    run = pl.run_dir(cfg, corpus, tmp_path / "b")
    import shutil
    shutil.rmtree(run / "checkpoints" / "40")
    resumed = pl.pretrain_lm(cfg, corpus, workdir=tmp_path / "b", progress=False)
    for x, y in zip(jax.tree.leaves(params), jax.tree.leaves(resumed)):
        np.testing.assert_allclose(x, y, atol=1e-6)


def test_a_continued_stage_starts_from_the_given_weights_and_is_cached_by_them(tmp_path):
    corpus, cfg = _corpus(), _config(steps=8, checkpoint_every=8)
    base = pl.pretrain_lm(cfg, corpus, workdir=tmp_path, progress=False)
    model = pl.DecoderLM(cfg.lm)
    b = corpus.batch(np.arange(24))
    from emac_jax.losses import token_cross_entropy

    def loss(p):
        logits, _ = model.apply({"params": p}, b.tokens, b.attention)
        return float(token_cross_entropy(logits, b.tokens, b.plan_mask, shift=True))

    # continued from `base` (a fresh optimizer) the loss starts where base left it and goes on down; from the seed's
    # initialisation the same 8 steps end higher
    cont_cfg = _config(steps=8, checkpoint_every=8, learning_rate=1e-3)
    cont = pl.pretrain_lm(cont_cfg, corpus, workdir=tmp_path, progress=False, init_params=base)
    fresh = pl.pretrain_lm(cont_cfg, corpus, workdir=tmp_path, progress=False)
    assert loss(cont) < loss(base) < loss(fresh)
    # its own cache entry, keyed by the starting weights: other weights are another run
    assert pl.run_dir(cont_cfg, corpus, tmp_path, base) != pl.run_dir(cont_cfg, corpus, tmp_path)
    other = jax.tree.map(lambda x: x * 0.5, base)
    assert pl.run_dir(cont_cfg, corpus, tmp_path, other) != pl.run_dir(cont_cfg, corpus, tmp_path, base)
    again = pl.pretrain_lm(cont_cfg, corpus, workdir=tmp_path, progress=False, init_params=base)
    for x, y in zip(jax.tree.leaves(cont), jax.tree.leaves(again)):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError, match="init_params is not a parameter tree of config.lm's DecoderLM"):
        pl.pretrain_lm(cont_cfg, corpus, workdir=tmp_path, progress=False, init_params={"w": jnp.zeros(3)})


def test_bad_input_and_mismatched_checkpoint(tmp_path):
    corpus, cfg = _corpus(), _config(steps=4, checkpoint_every=4)
    with pytest.raises(ValueError, match="max_len"):
        pl.pretrain_lm(_config(lm=pl.expert_lm_config(SPACE, "tiny", max_len=8)), corpus, workdir=tmp_path)
    toks = np.array(corpus.tokens)
    toks[0, 0] = SPACE.vocab_size + 5  # an unknown token
    bad = corpus.replace(tokens=toks)
    with pytest.raises(ValueError, match="outside the LM's vocab_size"):
        pl.pretrain_lm(cfg, bad, workdir=tmp_path)
    pl.pretrain_lm(cfg, corpus, workdir=tmp_path / "x", progress=False)
    # another model's checkpoint in this config's directory: a clear error, not silent garbage
    other = _config(steps=4, checkpoint_every=4, lm=pl.expert_lm_config(SPACE, "tiny", max_len=32, dim=16))
    import shutil
    shutil.copytree(pl.run_dir(cfg, corpus, tmp_path / "x"), pl.run_dir(other, corpus, tmp_path / "x"))
    with pytest.raises(CheckpointMismatchError, match="another config"):
        pl.pretrain_lm(other, corpus, workdir=tmp_path / "x", progress=False)
    with pytest.raises(ValueError, match="unknown size"):
        pl.expert_lm_config(SPACE, "huge")


def test_length_bucketing_covers_rows_cuts_padding_and_keeps_the_loss(tmp_path):
    # rows of varied length: the copy task with 2 to 6 symbols, in a corpus 32 columns wide
    rng = np.random.default_rng(1)
    n, t = 40, 32
    toks, lm = np.zeros((n, t), np.int32), np.zeros((n, t), bool)
    for i in range(n):
        x = rng.integers(1, SPACE.env_vocab, rng.integers(2, 7))
        row = [SPACE.id("<bos>"), *x, SPACE.id("<plan>"), *x[::-1], SPACE.id("<eos>")]
        toks[i, : len(row)] = row
        lm[i, len(x) + 2: len(row)] = True
    corpus = Corpus(tokens=toks, attention=toks != 0, loss_mask=lm, kind=np.zeros(n, np.int32))
    lengths = corpus.attention.sum(1)
    batches = pl.bucketed_batches(lengths, 8, 4, (0, 0))
    assert len(batches) == n // 8
    ids = np.concatenate([b for b, _ in batches])
    assert len(np.unique(ids)) == len(ids) == n  # an epoch: every row once (40 = 5 x 8)
    for b, width in batches:
        assert width % 4 == 0 and lengths[b].max() <= width < lengths[b].max() + 4
    assert sum(w for _, w in batches) < len(batches) * 16  # most batches cut well below the longest row (16)
    assert [list(b) for b, _ in batches] == [list(b) for b, _ in pl.bucketed_batches(lengths, 8, 4, (0, 0))]
    assert [list(b) for b, _ in batches] != [list(b) for b, _ in pl.bucketed_batches(lengths, 8, 4, (0, 1))]
    # a bucket wider than the corpus: widths stop at max_width (rows here are at most 15 tokens)
    assert {w for _, w in pl.bucketed_batches(lengths, 8, 32, (0, 0), max_width=16)} == {16}
    # cutting a batch to its width leaves the step's loss as it was at full width
    cfg = _config(steps=4, checkpoint_every=4, length_bucket=4)
    model = pl.DecoderLM(cfg.lm)
    tx = pl.make_optimizer(cfg)
    state = pl._init_state(model, cfg, tx, t)
    step = jax.jit(pl.make_lm_step(model, tx))
    b, width = batches[0]
    full = corpus.batch(b)
    cut = jax.tree.map(lambda x: x[:, :width] if x.ndim == 2 else x, full)
    np.testing.assert_allclose(float(step(state, cut)[1]["lm/loss"]), float(step(state, full)[1]["lm/loss"]),
                               rtol=1e-5)
    # and it trains: the bucketed run learns the copy task as the plain one does
    params = pl.pretrain_lm(_config(steps=60, length_bucket=4), corpus, workdir=tmp_path, progress=False)
    logits, _ = model.apply({"params": params}, full.tokens, full.attention)
    from emac_jax.losses import token_cross_entropy
    loss = float(token_cross_entropy(logits, full.tokens, full.plan_mask, shift=True))
    assert loss < 0.7 * np.log(SPACE.vocab_size), loss
    with pytest.raises(ValueError, match="length_bucket"):
        _config(length_bucket=-1)
