"""Step 5 of EMAC+ on its own: the update of pi_theta's projection on one minibatch of preference pairs (DPO or
the token-CE ablation, optionally anchored on demonstrations and bounded by a trust region), and the
demonstration pairs it replays."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from emac_jax import optim
from emac_jax.agents import policy as pol
from emac_jax.batches import concat_padded
from emac_jax.nn.vlm import VLM, trainable_regex
from emac_jax.train.dpo import DPOState, PreferenceBatch, make_ce_step, make_dpo_step
from emac_jax.train.emac_state import Hyper, validate_config

__all__ = ["make_policy_update", "fit_fixed_batch", "demo_pairs", "sequence_pairs", "concat_pairs"]

DPO_METRICS = {"rewards/accuracies": "dpo/accuracies", "rewards/margins": "dpo/margins",
                "rewards/chosen": "dpo/chosen", "rewards/rejected": "dpo/rejected",
                "logps/chosen": "dpo/logps_chosen", "logps/rejected": "dpo/logps_rejected",
                "loss/nll": "policy/nll", "loss/anchor": "policy/anchor_nll"}


def make_policy_update(config, vlm_model: VLM, *, trainable: str | None = None):
    """`(init(params) -> DPOState, update(vstate, batch, valid, hyper) -> (vstate, metrics))`: step 5's update of
    pi_theta's projection on one minibatch, as the EMAC+ step runs it (usable on its own: a fixed batch of pairs).

    `batch = (pairs PreferenceBatch [B], demos PreferenceBatch [N] or None)`, `valid = (bool[B], bool[N] or None)`:
    DPO (`config.loss="dpo"`, with `hyper.nll_weight` x the chosen command's NLL) or token CE on the chosen
    command (`"ce"`, the paper's ablation), plus `hyper.demo_weight` x the demonstrations' NLL; then the trust region
    (`hyper.trust_region`). The optimizer is AdamW over `iterations * epochs * num_batches` updates (linear warm-up
    of `warmup_steps`, linear decay to 0), its rate scaled by `hyper.lr_scale`. `trainable`: the part of the VLM
    that trains (a name of `nn.vlm.TRAINABLE_PARTS` or a regex; None: `config.trainable`, the method's the
    projection; a wider one is a larger learner, or a diagnostic: whether the frozen vision features can express a
    teacher's labels at all)."""
    validate_config(config)
    cfg = config
    trainable = trainable_regex(cfg.trainable if trainable is None else trainable, vlm_model)
    n_updates = cfg.iterations * cfg.epochs * cfg.num_batches
    vlm_tx = optim.adamw(cfg.learning_rate, n_updates, cfg.warmup_steps, weight_decay=cfg.weight_decay)
    dpo_init, dpo_step = make_dpo_step(vlm_model, optimizer=vlm_tx, beta=cfg.beta, loss_type=cfg.dpo_loss_type,
                                       label_smoothing=cfg.label_smoothing, nll_weight=cfg.nll_weight,
                                       average=cfg.average, trainable=trainable)

    ce_step = make_ce_step(vlm_model, optimizer=vlm_tx)

    def bound(vs: DPOState, radius) -> tuple[DPOState, jax.Array]:
        """The trust region: the projection scaled back onto ||theta - theta_ref|| = radius ||theta_ref|| when an
        update took it further (radius 0: unbounded); returns the state and its relative movement."""
        delta = jax.tree.map(jnp.subtract, vs.trainable, vs.ref_trainable)
        move = optax.tree.norm(delta) / jnp.maximum(optax.tree.norm(vs.ref_trainable), 1e-12)
        scale = jnp.where((radius > 0) & (move > radius), radius / jnp.maximum(move, 1e-12), 1.0)
        train = jax.tree.map(lambda t, r, d: jnp.where(scale < 1.0, r + scale * d, t), vs.trainable, vs.ref_trainable,
                             delta)
        return vs.replace(trainable=train), move * scale

    def minibatch_update(vs: DPOState, batch, valid, hp: Hyper):
        (pairs, anchor), (ok, anchor_ok) = batch, valid
        if cfg.loss == "dpo":
            vs, m = dpo_step(vs, pairs, ok, beta=hp.beta, update_scale=hp.lr_scale, nll_weight=hp.nll_weight,
                             anchor=anchor, anchor_valid=anchor_ok, anchor_weight=hp.demo_weight)
        else:
            vs, m = ce_step(vs, pairs, ok, update_scale=hp.lr_scale, anchor=anchor, anchor_valid=anchor_ok,
                            anchor_weight=hp.demo_weight)
        vs, move = bound(vs, hp.trust_region)
        zero = jnp.zeros((), jnp.float32)
        return vs, {"loss": m["loss"], **{kk: m.get(kk, zero) for kk in DPO_METRICS}, "pairs/valid": m["pairs/valid"],
                    "movement": move}

    return dpo_init, minibatch_update


def fit_fixed_batch(update, vstate: DPOState, pairs: PreferenceBatch, hyper: Hyper, key, *, updates: int,
                    batch_size: int, rows=None, anchors=None, anchor_batch: int = 0):
    """`updates` calls of `update` (`make_policy_update`'s) on one fixed batch of preference pairs, as one jitted
    scan: the control of whether an update can install a teacher's labels at all (`experiments/update_control.py`,
    `tests/test_update_fixed_batch.py`). Each call draws `batch_size` pairs with replacement from `rows` (int
    indices into `pairs`; None: all of them) and, with `anchors` = `(PreferenceBatch [N], valid bool[N])` (e.g.
    `demo_pairs` of stage C's demonstrations), `anchor_batch` of those. Returns `(vstate, metrics)`, each metric of
    `update` stacked over the calls ([updates])."""
    n = jax.tree.leaves(pairs)[0].shape[0]
    rows = jnp.arange(n) if rows is None else jnp.asarray(rows, jnp.int32)
    if rows.size == 0:
        raise ValueError("fit_fixed_batch: rows is empty; give at least one pair to train on.")
    if anchors is not None and anchor_batch <= 0:
        raise ValueError(f"fit_fixed_batch: anchors given but anchor_batch={anchor_batch}; set how many each update "
                         "replays (config.demo_batch), or pass anchors=None.")

    @jax.jit
    def run(vs, key):
        def body(vs, k):
            k1, k2 = jax.random.split(k)
            mb = jax.tree.map(lambda x: x[jax.random.choice(k1, rows, (batch_size,))], pairs)
            anchor = anchor_ok = None
            if anchors is not None:
                d = jax.random.randint(k2, (anchor_batch,), 0, anchors[1].shape[0])
                anchor, anchor_ok = jax.tree.map(lambda x: x[d], anchors[0]), anchors[1][d]
            return update(vs, (mb, anchor), (jnp.ones((batch_size,), bool), anchor_ok), hyper)

        return jax.lax.scan(body, vs, jax.random.split(key, updates))

    return run(vstate, key)


def demo_pairs(spec: pol.PolicySpec, demos) -> tuple[PreferenceBatch, jax.Array]:
    """`(PreferenceBatch [N], valid bool[N])` of a flat demonstration `rollout.Trajectory` (`collect_demos(...)`,
    stage C's data): each step's prompt with the expert's command on both sides (an identical pair, which DPO
    masks out of the preference term: only its NLL counts), valid where the step was live."""
    pairs = jax.vmap(lambda o, h, hl, t, n: pol.preference_example(spec, o, h, hl, t, n, t, n))(
        demos.obs, demos.history, demos.history_len, demos.expert_tokens, demos.expert_len)
    return pairs, demos.live.astype(bool)


def sequence_pairs(examples: pol.SequenceExample, valid) -> tuple[PreferenceBatch, jax.Array]:
    """`(PreferenceBatch [N], valid bool[N])` of any batch of `SequenceExample`s (e.g. VQA answers,
    `vqa.vqa_examples`) as identical pairs, to replay beside the demonstrations: only their NLL counts, so the update
    keeps what they teach (the projection is the one path from the vision features into the LM for answers as for
    actions)."""
    t, a, r = examples.tokens, examples.attention, examples.response
    return (PreferenceBatch(image=examples.image, chosen_tokens=t, chosen_attention=a, chosen_response=r,
                            rejected_tokens=t, rejected_attention=a, rejected_response=r),
            jnp.asarray(valid).astype(bool))


def concat_pairs(a: tuple[PreferenceBatch, jax.Array], b: tuple[PreferenceBatch, jax.Array]):
    """Two `(PreferenceBatch, valid)` pools as one ([Na + Nb]), the shorter sequences right-padded (attention and
    response False) to the longer's length; the images must have one size."""
    (pa, va), (pb, vb) = a, b
    if pa.image.shape[1:] != pb.image.shape[1:]:
        raise ValueError(f"concat_pairs: images {pa.image.shape[1:]} and {pb.image.shape[1:]} differ; render both "
                         "pools at one image size.")
    return concat_padded(pa, pb), jnp.concatenate([jnp.asarray(va).astype(bool), jnp.asarray(vb).astype(bool)])
