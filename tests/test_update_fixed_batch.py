"""The shipped interactive update (`rt1_tamp.BOUNDED` through `train.policy_update.make_policy_update`) on a fixed
batch with oracle labels, at tiny scale: experiments/update_control.py's control in seconds."""

import importlib.util
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emac_jax.agents import policy as pol
from emac_jax.experiments.configs.rt1_tamp import BOUNDED
from emac_jax.testing import tiny_emac
from emac_jax.train.emac_state import Hyper, emac_config
from emac_jax.train.policy_update import fit_fixed_batch, make_policy_update

STATES = 64  # scenes per set (clone, train, held out)
CLONE_STEPS, UPDATES, BATCH = 25, 150, 8
# 2 x BOUNDED's 1e-4: at 1e-4 the tiny models reach 76.6% on the training states in 150 updates (100% in 300,
# ~60 s); 2e-4 is the smallest rate tried that passes in 100 (on 5 of 8 keys of the minibatch draws: 84-100%); in
# 150 it reaches 100% on all 8
LEARNING_RATE = 2 * BOUNDED["learning_rate"]


def _update_control():
    """experiments/update_control.py as a module (its `agreement`: the experiment's measures)."""
    path = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "update_control.py"
    spec = importlib.util.spec_from_file_location("update_control", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_oracle_labels_install_the_chosen_actions_and_keep_what_pi_ref_had_right():
    """With the oracle's commands as chosen and pi_ref's greedy ones as rejected on a fixed batch, BOUNDED's loss
    (DPO + the chosen command's NLL at weight 1, no trust region, the projection and the LM's layers trainable; lr
    2e-4, `LEARNING_RATE`) raises the greedy agreement with the oracle on the training states well above its start,
    and on held-out states (other scene keys) keeps what pi_ref already had right. Demonstration and VQA replay are
    left out (they need stage C's data). The states are 2-block scenes at reset (an episode's second step would
    compile the physics step, ~20 s more); pi_ref is the tiny random VLM cloned briefly (25 token-CE steps at lr 1e-3
    on the oracle's commands of a third set of scenes): it says "pick the red block" everywhere, right where the task
    wants red. Pairs where pi_ref was right are identical (only their NLL counts), as in the method.

    Measured (this shared 2-core CPU, 150 updates of 8 pairs, `policy_update.fit_fixed_batch`): train agreement
    59.4% -> 100%; held out 67.2% -> 100%, kept right 100% (the same on each of 8 keys of the minibatch draws);
    about 35 s. The assertions fail without the update (pi_ref's 59.4%) and with the labels shuffled (train 54.7%
    and 84.4% on two keys: even random labels can lift it from pi_ref's, hence the 90% bar, not the rise alone).
    """
    t0 = time.perf_counter()
    uc = _update_control()
    config, env, kw = tiny_emac("tiny")
    model, params = kw["vlm"]
    spec = pol.PolicySpec.for_env(env, kw["world"].space, history_len=config.history_len)
    ct, cl = env.command_table()
    scenes = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), 3 * STATES))
    oracle = np.asarray(jax.jit(jax.vmap(env.expert_action))(scenes))
    obs = scenes.obs
    hist = jnp.zeros((spec.history_len, spec.action_len), jnp.int32)  # the first step: no past actions
    hlen = jnp.int32(0)
    part = lambda i: jax.tree.map(lambda x: x[i * STATES:(i + 1) * STATES], obs)  # noqa: E731

    @jax.jit
    def greedy(params, obs):
        return jax.vmap(lambda o: pol.act(model, params, spec, o, hist, hlen, ct, cl, jax.random.key(0)))(obs)

    def pairs(obs, chosen, rejected, rejected_len):
        return jax.vmap(lambda o, c, n, r, rn: pol.preference_example(spec, o, hist, hlen, c, n, r, rn))(
            obs, ct[chosen], cl[chosen], rejected, rejected_len)

    def train(params, batch, cfg, key):
        init, update = make_policy_update(cfg, model)
        vs, _ = fit_fixed_batch(update, init(params), batch, Hyper.from_config(cfg), key, updates=cfg.epochs,
                                batch_size=cfg.batch_size)
        return vs.params

    # pi_ref: the random VLM cloned briefly on the first set's oracle commands (token CE, identical pairs)
    clone = pairs(part(0), oracle[:STATES], ct[oracle[:STATES]], cl[oracle[:STATES]])
    ce = emac_config(loss="ce", learning_rate=1e-3, iterations=1, epochs=CLONE_STEPS, num_batches=1,
                     batch_size=BATCH, warmup_steps=0, trainable=BOUNDED["trainable"])
    # (its minibatch draws from key 2: 4 of the keys 1-6 give this pi_ref, 59.4% right on the training states; key 1
    # gives one right on 1.6%, key 5 on 34.4%)
    pi_ref = train(params, clone, ce, jax.random.key(2))
    train_obs, held_obs = part(1), part(2)
    train_star, held_star = oracle[STATES:2 * STATES], oracle[2 * STATES:]
    old_train, said = greedy(pi_ref, train_obs)
    old_held = np.asarray(greedy(pi_ref, held_obs)[0])
    # the fixed batch: chosen = the oracle's command, rejected = pi_ref's greedy one
    batch = pairs(train_obs, train_star, said, jax.vmap(pol.tokens_length)(said))
    dpo = emac_config(loss="dpo", learning_rate=LEARNING_RATE, nll_weight=BOUNDED["nll_weight"],
                      trust_region=BOUNDED["trust_region"], trainable=BOUNDED["trainable"], demo_batch=0,
                      iterations=1, epochs=UPDATES, num_batches=1, batch_size=BATCH, warmup_steps=UPDATES // 10)
    theta = train(pi_ref, batch, dpo, jax.random.key(3))
    new = np.concatenate([np.asarray(greedy(theta, o)[0]) for o in (train_obs, held_obs)])
    old = np.concatenate([np.asarray(old_train), old_held])
    star = np.concatenate([train_star, held_star])
    is_train = np.arange(2 * STATES) < STATES
    start = uc.agreement(old, old, star, is_train, ~is_train, np.ones(2 * STATES, bool), env.dictionary.table)
    end = uc.agreement(new, old, star, is_train, ~is_train, np.ones(2 * STATES, bool), env.dictionary.table)
    figures = {k: (round(start[k], 1), round(end[k], 1)) for k in ("train/oracle", "held/oracle", "held/kept right")}
    figures["seconds"] = round(time.perf_counter() - t0, 1)
    print(figures)
    # pi_ref is partly right (so that "kept right" means something), and the update installs the oracle's commands
    assert 20 <= start["train/oracle"] <= 80 and 20 <= start["held/oracle"] <= 80, figures
    assert end["train/oracle"] >= 90 and end["train/oracle"] >= start["train/oracle"] + 30, figures
    # ... without losing, on held-out states, what pi_ref had right
    assert end["held/oracle"] >= start["held/oracle"] - 5 and end["held/kept right"] >= 90, figures


def test_fit_fixed_batch_names_a_bad_input():
    """`fit_fixed_batch` refuses an empty set of rows and anchors without a count, naming the fix."""
    pairs = {"x": jnp.arange(4.0)}
    update = lambda vs, batch, valid, hp: (vs + batch[0]["x"].sum(), {"loss": vs})  # noqa: E731
    vs, m = fit_fixed_batch(update, jnp.float32(0), pairs, None, jax.random.key(0), updates=3, batch_size=2)
    assert m["loss"].shape == (3,) and float(vs) > 0
    with pytest.raises(ValueError, match="rows is empty"):
        fit_fixed_batch(update, jnp.float32(0), pairs, None, jax.random.key(0), updates=3, batch_size=2, rows=[])
    with pytest.raises(ValueError, match="anchor_batch=0"):
        fit_fixed_batch(update, jnp.float32(0), pairs, None, jax.random.key(0), updates=3, batch_size=2,
                        anchors=(pairs, jnp.ones(4, bool)))
