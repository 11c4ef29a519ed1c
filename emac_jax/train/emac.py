"""EMAC+'s Algorithm 1, one trial = one jitted function: `step(state, key) -> (state, metrics)`.

    init, step = make_emac(config, env, vlm=(vlm_model, pi_ref_params), expert=(lm_model, lm_params),
                           world=TextWorld.for_tabletop(env))
    state = init(jax.random.key(0))
    state, metrics = jax.jit(step, donate_argnums=0)(state, key)          # or train.loop.run(step, state, ...)

One call of `step` does the six steps of DESIGN section 1, with no host round trip:
  1. rollout of pi_theta (the VLM, `agents.policy.act`) in the visual world for `horizon` skills over `num_envs`
     vmapped environments (`lax.scan`); visual noise, if any, is applied to what the agent sees;
  2. the parallel text trajectory is the same states' text (the twin keeps one state; text and pixels are two views);
  3. feedback: for each failed episode the expert M_l (`agents.expert.retrospect`) finds the first failing step,
     replans with the environment's feedback in its prompt, executes the replan in the text world and keeps it only
     if it succeeds; verified replans go into memory P (3 per task, FIFO);
  4. aggregation (DAgger): at every live step the expert's action x*_a given the agent's own state and memory
     (`agents.expert.next_action`) and the agent's action x_a form a preference pair (chosen x*_a, rejected x_a)
     that goes into the device-resident buffer D;
  5. `epochs` epochs of minibatches of D: DPO (Eq. 2) on the projection only (`train.dpo`), or token CE on x*_a
     (`loss="ce"`, the paper's ablation); optionally anchored (the NLL of x*_a mixed in, stage C's demonstrations
     replayed in every minibatch) and bounded (a trust region on the projection's distance from pi_ref's):
     `make_policy_update`, usable on its own;
  6. LoRA fine-tune of M_l (Eq. 3, `agents.finetune`) on the verified replans.

Who labels x*_a is `teacher`: "lm" (M_l, the method), "oracle" (the world's privileged scripted expert, a perfect
teacher: the control that separates a learner that cannot learn from a teacher that cannot teach) or "random".
Ablation switches: `loss` in {"dpo", "ce"} (config, static); `expert_finetune` False = the "frozen LLM" row (no
step 6) and `replan` False = "w/o LLM re-planning" (no memory, no step 6) are *values* in the state (set from the
config by `init`, changed by `EmacState.with_switches`), so those rows share one compiled step and vmap together;
the "abla" row (no LM pretraining) is another `lm_params` value (`init(key, lm_params=...)`). DPO's beta, the
learning-rate scales and the `visual_noise` / `text_noise` rates (the robustness figure) are values too
(`EmacState.hyper`, set by `with_hyper`): a sweep over them and the seeds is one vmapped program.

Seeds in parallel: `init` and `step` are pure, so `jax.vmap(init)(keys)` and `jax.vmap(step)(states, keys)` run one
EMAC+ run per seed in one program (see `experiments/`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from emac_jax import optim
from emac_jax.agents import expert as ex
from emac_jax.agents import policy as pol
from emac_jax.agents.finetune import make_finetune_step
from emac_jax.agents.memory import gather
from emac_jax.agents.textworld import TextWorld
from emac_jax.agents.tokens import push_history
from emac_jax.envs import noise as noise_fns
from emac_jax.envs.core import select
from emac_jax.lora import lora_init
from emac_jax.nn.decoder import DecoderLM
from emac_jax.nn.vlm import VLM
from emac_jax.train import buffer as buf
from emac_jax.train.dpo import DPOState, PreferenceBatch

from emac_jax.train.emac_state import (HYPER_KEYS, LOSSES, PAIRS, TEACHERS, EmacState, Hyper, emac_config,
                                       teachers_of, validate_config)
from emac_jax.train.policy_update import DPO_METRICS, demo_pairs, make_policy_update

__all__ = ["EmacState", "Hyper", "HYPER_KEYS", "emac_config", "validate_config", "make_emac", "build_emac",
           "EmacPieces", "RolloutCarry", "demo_pairs", "make_policy_update", "LOSSES", "TEACHERS", "PAIRS"]


class RolloutCarry(NamedTuple):
    """What one environment's rollout carries from skill to skill (add a leading [B] axis for the batch)."""

    state: Any  # the env State
    history: jax.Array  # int32[H, K]: the agent's own past commands (its prompt's)
    history_len: jax.Array  # int32[]
    won: jax.Array  # bool[]: the task was achieved
    expert_history: tuple  # (int32[He, K], int32[]): the executed commands, as the expert reads them


def build_emac(config, env, *, vlm, expert, world, expert_spec=None, demos=None):
    """`(init, step, pieces)`: `make_emac`'s init and step, and the step's parts as pure functions (`EmacPieces`,
    for drivers that run them one by one, e.g. the host-loop baseline of `experiments/benchmarks/emac_step.py`)."""
    validate_config(config)
    cfg = config
    vlm_model, ref_params = vlm
    lm_model, lm_params0 = expert
    espec = expert_spec or ex.ExpertSpec(world.space)
    espec.check(lm_model)
    if vlm_model.config.lm.vocab_size != world.space.vocab_size:
        raise ValueError(f"make_emac: the VLM's LM has vocab_size={vlm_model.config.lm.vocab_size}, the TextWorld's "
                         f"TokenSpace {world.space.vocab_size}: build both models over world.space.")
    spec = pol.PolicySpec.for_env(env, world.space, history_len=cfg.history_len)
    horizon = cfg.horizon or env.horizon
    b, k = cfg.num_envs, spec.action_len
    dpo_init, minibatch_update = make_policy_update(cfg, vlm_model)
    lora_tx = optim.adamw(cfg.lora_lr, cfg.iterations * cfg.lora_steps, cfg.lora_warmup_steps, weight_decay=0.0)
    oracle = env.expert_action
    ft_step = make_finetune_step(lm_model, lora_tx)
    commands_fn = env.command_table
    vocab = world.space.env_vocab
    example = _example_shapes(spec, env)
    teachers = teachers_of(cfg)  # the teachers the step computes (the state's value picks one)

    def check_demos(d):
        pairs, valid = d
        if jax.tree.structure(pairs) != jax.tree.structure(example) or any(
                jnp.shape(x)[1:] != jnp.shape(e) for x, e in zip(jax.tree.leaves(pairs), jax.tree.leaves(example))
        ) or jnp.shape(valid) != jnp.shape(pairs.chosen_tokens)[:1]:
            raise ValueError("make_emac: `demos` do not have this env's pair shapes (image "
                             f"{tuple(example.image.shape)}, tokens {tuple(example.chosen_tokens.shape)}, valid [N]); "
                             "build them with emac.demo_pairs from demonstrations of the same env and PolicySpec.")
        return d

    demos = None if demos is None else check_demos(demos)

    def init(key, lm_params=None, vlm_params=None, demo_data=None) -> EmacState:
        """The start of a run: pi_theta = pi_ref = `vlm_params` (default: the given pi_ref), M_l = `lm_params`
        (default: the given expert's) with fresh LoRA adapters (B = 0: M_l starts exactly as given); the replayed
        demonstrations `demo_data` (default: `make_emac`'s `demos`)."""
        lm_p = lm_params0 if lm_params is None else lm_params
        adapters = lora_init(key, lm_p, rank=cfg.lora_rank, alpha=cfg.lora_alpha, targets=cfg.lora_targets)
        d = demos if demo_data is None else check_demos(demo_data)
        if cfg.demo_batch and d is None:
            raise ValueError(f"make_emac: demo_batch={cfg.demo_batch} replays demonstrations, but none were given; "
                             "pass demos=emac.demo_pairs(spec, stage_c_demos) to make_emac (or demo_data= to init), "
                             "or set demo_batch=0.")
        demo_buf = buf.Buffer.create(example, int(jnp.shape(d[1])[0]) if d is not None else 1)
        if d is not None:
            demo_buf = buf.add(demo_buf, *d)
        return EmacState(vlm=dpo_init(ref_params if vlm_params is None else vlm_params), lm_params=lm_p,
                         adapters=adapters,
                         lora_opt=lora_tx.init(adapters), memory=espec.memory(env.num_tasks),
                         buffer=buf.Buffer.create(example, cfg.buffer_capacity), demos=demo_buf,
                         iteration=jnp.zeros((), jnp.int32),
                         replan=jnp.asarray(cfg.replan, bool), expert_finetune=jnp.asarray(cfg.expert_finetune, bool),
                         hyper=Hyper.from_config(cfg), teacher=jnp.asarray(TEACHERS.index(cfg.teacher), jnp.int32),
                         teachers=teachers)

    # ------------------------------------------------------------------------------ 1, 2, 4: rollout + labels
    def start(state: EmacState, key):
        """The B environments at their start, their task ids and the memory entries of those tasks (fixed for the
        rollout)."""
        s0 = jax.vmap(env.reset)(jax.random.split(key, b))
        tasks = jax.vmap(env.task_id)(s0)
        return s0, tasks, gather(state.memory, tasks)

    def label(name, state: EmacState, s, ct, cl, mem, ehist, k_exp, k_txt):
        """(x_a* id int32[], its tokens int32[K]): the chosen side of the step's pair, by the teacher `name`."""
        if name == "lm":
            text_obs = s.obs.replace(text=noise_fns.replace_tokens(k_txt, s.obs.text, s.obs.text_len,
                                                                   state.hyper.text_noise, vocab))
            a_star, star = ex.next_action(lm_model, state.lm_params, state.adapters, espec, world, text_obs, mem,
                                          k_exp, commands=(ct, cl), temperature=cfg.expert_temperature, history=ehist)
            return a_star.astype(jnp.int32), star.astype(jnp.int32)
        if name == "oracle":
            a_star = oracle(s).astype(jnp.int32)
        else:
            ok = s.obs.admissible & (cl > 0)
            a_star = jax.random.categorical(k_exp, jnp.where(ok, 0.0, -jnp.inf)).astype(jnp.int32)
        star = jnp.where(jnp.arange(k) < cl[a_star], ct[a_star], 0).astype(jnp.int32)
        return a_star, star

    def teacher(state: EmacState, *args):
        """The label of the state's teacher (`EmacState.teacher`, a value: each teacher of `teachers` computed)."""
        out = [label(name, state, *args) for name in teachers]
        if len(out) == 1:
            return out[0]
        which = [state.teacher == TEACHERS.index(name) for name in teachers]
        return tuple(jnp.select(which, [o[i] for o in out], out[0][i]) for i in range(2))

    def one(state: EmacState, carry: RolloutCarry, mem, key):
        """One skill of one environment: the agent acts, the expert labels, the env steps (a live-masked update):
        `(carry, rec)`. The carry's history: the agent's own past actions (its prompt's); expert_history: the
        executed commands (the expert's)."""
        s, hist, hlen, won, ehist = carry
        k_noise, k_act, k_exp, k_txt = jax.random.split(key, 4)
        ct, cl = commands_fn(s)
        hp = state.hyper
        seen = s.obs
        # the rates are values (so they sweep in one program); rate 0 leaves a channel exact
        seen = noise_fns.noisy_observation(k_noise, seen, vocab_size=vocab, crop_rate=hp.visual_noise,
                                           enlarge_rate=hp.visual_noise, patch_rate=hp.visual_noise)
        a, said = pol.act(vlm_model, state.vlm.params, spec, seen, hist, hlen, ct, cl, k_act, greedy=cfg.greedy,
                          temperature=cfg.temperature)
        a_star, star = teacher(state, s, ct, cl, mem, ehist, k_exp, k_txt)
        if cfg.track_ref:  # pi_ref's own greedy action on the same observation and history
            a_ref, _ = pol.act(vlm_model, optim.combine(state.vlm.ref_trainable, state.vlm.frozen), spec, seen, hist,
                               hlen, ct, cl, k_act, greedy=cfg.greedy, temperature=cfg.temperature)
        else:
            a_ref = jnp.int32(-2)  # matches no command: the actions/pi_ref and actions/third metrics are not reported
        live = (s.done == 0) & ~won
        env_a = pol.env_action(a, s.obs.admissible)
        nxt = env.step(s, env_a)
        ok = nxt.info[world.ok_key].astype(bool) & (a >= 0)
        pair = pol.preference_example(spec, seen, hist, hlen, star, pol.tokens_length(star), said,
                                      pol.tokens_length(said))
        new_hist, new_hlen = push_history(hist, hlen, said)
        new_ehist = push_history(*ehist, ct[env_a])  # the expert reads the commands executed (ExpertSpec.history_len)
        keep = lambda n, o: select(live, n, o)  # noqa: E731
        won = won | (live & env.won(nxt).astype(bool))
        rec = dict(pair=pair, live=live, action=env_a, ok=ok,
                   invalid=live & (a < 0), agree=live & (a == a_star), ref_agree=live & (a == a_ref),
                   third=live & (a != a_star) & (a != a_ref), state=keep(nxt, s))
        return RolloutCarry(keep(nxt, s), keep(new_hist, hist), keep(new_hlen, hlen), won, keep(new_ehist, ehist)), rec

    def first_carry(s0):
        ehist = (jnp.zeros((b, espec.history_len, k), jnp.int32), jnp.zeros((b,), jnp.int32))
        return RolloutCarry(s0, jnp.zeros((b, spec.history_len, k), jnp.int32), jnp.zeros((b,), jnp.int32),
                            jnp.zeros((b,), bool), ehist)

    def finish_rollout(s0, rec):
        """rec's leaves [B, T, ...] -> (states [B, T+1, ...], rec without the states)."""
        rec = dict(rec)
        states = jax.tree.map(lambda a, c: jnp.concatenate([a[:, None], c], axis=1), s0, rec.pop("state"))
        return states, rec

    def rollout(state: EmacState, key):
        k_reset, k_run = jax.random.split(key)
        s0, tasks, entries = start(state, k_reset)
        one_b = jax.vmap(one, in_axes=(None, 0, 0, 0))

        def body(carry: RolloutCarry, key):
            return one_b(state, carry, entries, jax.random.split(key, b))

        last, rec = jax.lax.scan(body, first_carry(s0), jax.random.split(k_run, horizon))
        won = last.won
        rec = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), rec)  # [B, T, ...]
        states, rec = finish_rollout(s0, rec)
        return s0, tasks, entries, states, won, rec

    def rollout_metrics(won, rec):
        live = rec["live"]
        n_live = jnp.maximum(jnp.sum(live), 1)
        return {"success": jnp.mean(won.astype(jnp.float32)),
                "steps": jnp.mean(jnp.sum(live, axis=1).astype(jnp.float32)),
                "invalid": jnp.sum(rec["invalid"]) / n_live,
                "expert_agreement": jnp.sum(rec["agree"]) / n_live,
                # where pi_theta's command went: the teacher's, pi_ref's, or a third one (neither)
                "actions/teacher": jnp.sum(rec["agree"]) / n_live,
                **({"actions/pi_ref": jnp.sum(rec["ref_agree"]) / n_live,
                    "actions/third": jnp.sum(rec["third"]) / n_live} if cfg.track_ref else {})}

    # ------------------------------------------------------------------------------ 3: feedback, verified replans
    def trajectory(states, won, rec):
        return ex.Trajectory(states=states, actions=rec["action"], ok=rec["ok"], live=rec["live"], success=won,
                             matched=jnp.ones_like(rec["ok"]))

    def retrospect_one(state: EmacState, traj, entry, key):
        return ex.retrospect(lm_model, state.lm_params, state.adapters, espec, world, env.step, traj, entry, key,
                             commands_fn=commands_fn)

    def remember(state: EmacState, tasks, retro):
        retro = retro.replace(verified=retro.verified & state.replan, failed=retro.failed & state.replan)
        return retro, ex.push_retrospection(state.memory, tasks, retro)

    def feedback(state: EmacState, tasks, entries, states, won, rec, key):
        retro = jax.vmap(retrospect_one, in_axes=(None, 0, 0, 0))(state, trajectory(states, won, rec), entries,
                                                                   jax.random.split(key, b))
        return remember(state, tasks, retro)

    # ------------------------------------------------------------------------------ 5: DPO / CE epochs on D
    def minibatches(buffer, demos, key):
        """One epoch's minibatches of D, `((pairs, demo rows), (valid, demo valid))`, leaves [num_batches, ...]:
        D's without replacement; `demo_batch` demonstration rows per minibatch drawn with replacement (none when
        demo_batch is 0)."""
        pairs, mask = buf.minibatches(buffer, key, batch_size=cfg.batch_size, num_batches=cfg.num_batches)
        if not cfg.demo_batch:
            return (pairs, None), (mask, None)
        idx = jax.random.randint(jax.random.fold_in(key, 1), (cfg.num_batches, cfg.demo_batch), 0,
                                 jnp.maximum(demos.size, 1))
        rows = jax.tree.map(lambda x: x[idx], demos.data)
        return (pairs, rows), (mask, jnp.broadcast_to(demos.size > 0, idx.shape))

    def policy_metrics(ms):
        w = ms["pairs/valid"]
        mean = lambda x: jnp.sum(x * w) / jnp.maximum(jnp.sum(w), 1.0)  # noqa: E731
        # dpo/chosen, dpo/rejected: beta x log(pi_theta / pi_ref) of the expert's and the agent's commands (TRL's
        # rewards/chosen and rewards/rejected); both falling while dpo/margins stays near 0 means the projection
        # lowers the likelihood of every command, the expert's too. policy/movement: the projection's relative
        # distance from pi_ref's after the iteration's last update
        return {"policy/loss": mean(ms["loss"]), **{name: mean(ms[k]) for k, name in DPO_METRICS.items()},
                "policy/movement": ms["movement"].reshape(-1)[-1]}

    def update_policy(vstate: DPOState, buffer, demos, key, hp: Hyper):
        def epoch(vs, k):
            batches, mask = minibatches(buffer, demos, k)
            return jax.lax.scan(lambda v, xs: minibatch_update(v, *xs, hp), vs, (batches, mask))

        vstate, ms = jax.lax.scan(epoch, vstate, jax.random.split(key, cfg.epochs))
        return vstate, policy_metrics(ms)

    # ------------------------------------------------------------------------------ 6: LoRA on verified replans
    def expert_batch(state: EmacState, retro):
        batch = ex.retro_batch(retro)
        return batch.replace(weight=batch.weight * state.expert_finetune.astype(jnp.float32))

    def lora_update(state: EmacState, adapters, opt, batch):
        adapters2, opt2, m = ft_step(adapters, opt, batch, state.lm_params,
                                     update_scale=state.hyper.lora_lr_scale)
        anyv = jnp.sum(batch.weight) > 0
        return select(anyv, adapters2, adapters), select(anyv, opt2, opt), m["lora/loss"]

    def update_expert(state: EmacState, retro):
        batch = expert_batch(state, retro)

        def body(carry, _):
            adapters, opt, loss = lora_update(state, *carry, batch)
            return (adapters, opt), loss

        (adapters, opt), losses = jax.lax.scan(body, (state.adapters, state.lora_opt), None, length=cfg.lora_steps)
        return adapters, opt, losses

    def aggregate(buffer, won, rec):
        pairs = rec["pair"]
        if cfg.pairs == "own_won":  # a won episode's steps: the agent's own command on both sides
            t, a, r = select(won[:, None, None],  # leaves [b, horizon, T]
                             (pairs.rejected_tokens, pairs.rejected_attention, pairs.rejected_response),
                             (pairs.chosen_tokens, pairs.chosen_attention, pairs.chosen_response))
            pairs = pairs.replace(chosen_tokens=t, chosen_attention=a, chosen_response=r)
        pairs = jax.tree.map(lambda x: x.reshape((b * horizon,) + x.shape[2:]), pairs)
        keep = rec["live"] & (~won[:, None] if cfg.pairs == "failed" else True)
        return buf.add(buffer, pairs, keep.reshape(-1))

    def finish(state: EmacState, metrics, retro, memory, adapters, lora_opt, last_lora_loss, buffer, vstate, pm):
        metrics = dict(metrics)
        metrics["replans/failed"] = jnp.sum(retro.failed).astype(jnp.float32)
        metrics["replans/verified"] = jnp.sum(retro.verified).astype(jnp.float32)
        metrics["expert/plan_nll"] = last_lora_loss
        metrics.update(pm)
        metrics["buffer/size"] = buffer.size.astype(jnp.float32)
        new = state.replace(vlm=vstate, adapters=adapters, lora_opt=lora_opt, memory=memory, buffer=buffer,
                            iteration=state.iteration + 1)
        return new, metrics

    def step(state: EmacState, key) -> tuple[EmacState, dict]:
        k_roll, k_fb, k_pol = jax.random.split(key, 3)
        s0, tasks, entries, states, won, rec = rollout(state, k_roll)
        metrics = rollout_metrics(won, rec)
        retro, memory = feedback(state, tasks, entries, states, won, rec, k_fb)
        adapters, lora_opt, losses = update_expert(state, retro)
        buffer = aggregate(state.buffer, won, rec)
        vstate, pm = update_policy(state.vlm, buffer, state.demos, k_pol, state.hyper)
        return finish(state, metrics, retro, memory, adapters, lora_opt, losses[-1], buffer, vstate, pm)

    pieces = EmacPieces(start=start, one=one, first_carry=first_carry, finish_rollout=finish_rollout,
                     rollout_metrics=rollout_metrics, trajectory=trajectory, retrospect_one=retrospect_one,
                     remember=remember, expert_batch=expert_batch, lora_update=lora_update, aggregate=aggregate,
                     minibatches=minibatches, minibatch_update=minibatch_update, policy_metrics=policy_metrics,
                     finish=finish, num_envs=b, horizon=horizon, epochs=cfg.epochs, num_batches=cfg.num_batches,
                     lora_steps=cfg.lora_steps)
    return init, step, pieces


@dataclasses.dataclass(frozen=True)
class EmacPieces:
    """The EMAC+ step's parts as pure functions (`build_emac`; a host-driven loop jits them one by one)."""

    start: Any
    one: Any
    first_carry: Any
    finish_rollout: Any
    rollout_metrics: Any
    trajectory: Any
    retrospect_one: Any
    remember: Any
    expert_batch: Any
    lora_update: Any
    aggregate: Any
    minibatches: Any
    minibatch_update: Any
    policy_metrics: Any
    finish: Any
    num_envs: int
    horizon: int
    epochs: int
    num_batches: int
    lora_steps: int


def make_emac(config, env, *, vlm: tuple[VLM, Any], expert: tuple[DecoderLM, Any], world: TextWorld,
              expert_spec: ex.ExpertSpec | None = None, demos: tuple[PreferenceBatch, jax.Array] | None = None):
    """`(init(key) -> EmacState, step(state, key) -> (state, metrics))` for `env` (a tabletop `SkillEnv` or the
    ALFWorld twin `AlfworldEnv`).

    Args:
      config: `emac_config()` (validated here, before anything compiles).
      vlm: (the `VLM` module, pi_ref's full params: stage C's result; its LM is frozen).
      expert: (the `DecoderLM` of M_l, its pretrained params: stage A's result, or random ones for "abla").
      world: the domain's `TextWorld` (its TokenSpace must be the VLM's and the expert's).
      expert_spec: M_l's prompt shapes (default `ExpertSpec(world.space)`).
      demos: `demo_pairs(spec, stage_c_demos)`, the demonstrations replayed beside D when `config.demo_batch` > 0.
    """
    init, step, _ = build_emac(config, env, vlm=vlm, expert=expert, world=world, expert_spec=expert_spec, demos=demos)
    return init, step


def _example_shapes(spec: pol.PolicySpec, env) -> PreferenceBatch:
    """One preference pair of zeros (the buffer's item template)."""
    obs = jax.eval_shape(env.reset, jax.random.key(0)).obs
    t = spec.seq_len
    z = lambda shape, dt: jnp.zeros(shape, dt)  # noqa: E731
    return PreferenceBatch(image=z(obs.image.shape, obs.image.dtype), chosen_tokens=z((t,), jnp.int32),
                           chosen_attention=z((t,), bool), chosen_response=z((t,), bool),
                           rejected_tokens=z((t,), jnp.int32), rejected_attention=z((t,), bool),
                           rejected_response=z((t,), bool))
