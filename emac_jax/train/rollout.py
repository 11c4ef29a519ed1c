"""Rollouts of a VLM agent, the scripted expert or random play in vmapped skill environments (any
`envs.protocol.Env`): the data of stages B and C and the evaluation of a policy.

One compiled scan per (env, model, spec, num_envs, num_steps) serves random play, expert play and the VLM policy
(a traced `mode`, a real branch under vmap), recording per step the observation, the agent's history and the
expert's action (its DAgger label), from resets compiled apart (so other starting layouts, `init_env`, reuse the
scan). `collect_captions`, `collect_demos` and `evaluate_policy` are views of it.
"""

from __future__ import annotations

import functools
import inspect

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from emac_jax.agents import policy as pol
from emac_jax.envs.core import Observation
from emac_jax.envs.noise import noisy_image
from emac_jax.nn.vlm import VLM

__all__ = ["MODES", "Trajectory", "rollout", "compile_rollout", "compile_reset", "reset_pool", "Episodes",
           "run_episodes", "compile_episodes", "collect_captions", "collect_demos", "evaluate_policy"]

MODES = {"random": 0, "expert": 1, "policy": 2}


@struct.dataclass
class Trajectory:
    """What `rollout` records, leading axes [B, T] (B environments, T steps).

    Attributes:
      obs: `Observation` before each step. history int32[B, T, H, K], history_len int32[B, T]: the agent's.
      expert_action int32[B, T]; expert_tokens int32[B, T, K]; expert_len int32[B, T]: the expert's label.
      action int32[B, T] the acting policy's id (-1: no command); action_tokens int32[B, T, K] what it said.
      live bool[B, T]: the episode had not ended before this step. won bool[B]: task achieved within T steps.
      steps int32[B]: steps taken until the end (or T).
    """

    obs: Observation
    history: jax.Array
    history_len: jax.Array
    expert_action: jax.Array
    expert_tokens: jax.Array
    expert_len: jax.Array
    action: jax.Array
    action_tokens: jax.Array
    live: jax.Array
    won: jax.Array
    steps: jax.Array

    def flat(self):
        """The per-step fields with [B, T] merged into one axis N = B * T (drops won/steps)."""
        n = self.live.shape[0] * self.live.shape[1]
        f = lambda x: x.reshape((n,) + x.shape[2:])  # noqa: E731
        return jax.tree.map(f, self.replace(won=jnp.zeros(self.live.shape), steps=jnp.zeros(self.live.shape)))



def rollout(env, model: VLM, spec: pol.PolicySpec, params, key, mode, *, num_envs: int, num_steps: int,
            greedy: bool = True, fallback: str = "invalid", init_env=None, init_state=None,
            visual_noise=None, families=None) -> Trajectory:
    """`num_envs` episodes (vmapped resets) of `num_steps` steps (`lax.scan`) under a policy chosen by `mode`.

    Args:
      mode: int32[] (traced, so one compilation serves all): 0 uniform over admissible commands, 1 the expert,
        2 pi_theta (`policy.act` with `params`, `greedy` or sampled).
      params: the VLM's params (used by mode 2; any tree of the right structure otherwise).
      init_env: the environment whose `reset` starts the episodes (default `env`), e.g. the same scene with
        out-of-distribution object counts. It must have `env`'s dynamics (tabletop: `SkillEnv.same_dynamics`);
        the episodes then run in `env`'s compiled rollout, so evaluating on other layouts compiles only a reset.
      init_state: a batch of start `State`s (leading axis num_envs) instead of resets, e.g. every ALFWorld game of
        a set once: `jax.vmap(env.reset_to)(games.scenes)` (the twin's step reads the game from the state).
      families: None, or int32[num_envs]: the task family of each reset (`env.reset(rng, family)`, the tabletop's
        `SkillEnv`; -1: any), in the scenes the same key draws without it, e.g. an evaluation with as many episodes
        of each family. The reset compiles once more; the scan is shared.
      visual_noise: None, or a rate in [0, 1] (float or traced float32[]): pi_theta sees images under the paper's
        noise (`envs.alfworld.noise.noisy_image`: crop, enlarge, random patch, each w.p. the rate); the recorded
        `obs` stay clean. One compiled program serves every rate; None compiles none of it.

    Episodes freeze once done (their later steps are not `live`). Returns a `Trajectory`. Two compiled programs
    (the vmapped reset, then the scan) per (env, model, spec, num_envs, num_steps).
    """
    if init_env is not None and init_env is not env:
        same = getattr(env, "same_dynamics", None)
        if same is None or not same(init_env):
            raise ValueError(f"rollout: init_env {init_env!r} does not have the dynamics of env {env!r} (only the "
                             "layout of the starting scenes may differ); roll out in init_env itself instead.")
    k_reset, k_run = jax.random.split(key)
    if init_state is not None:
        n = int(jax.tree.leaves(init_state.obs)[0].shape[0])
        if n != num_envs:
            raise ValueError(f"rollout: init_state holds {n} environments but num_envs={num_envs}.")
        if families is not None:
            raise ValueError("rollout: families sets the tasks of resets; with init_state nothing is reset.")
        state = init_state
    else:
        start = env if init_env is None else init_env
        if families is not None:
            families = jnp.asarray(families, jnp.int32)
            if families.shape != (num_envs,):
                raise ValueError(f"rollout: families must be int32[num_envs={num_envs}] (got shape {families.shape}).")
            if "family" not in inspect.signature(start.reset).parameters:
                raise ValueError(f"rollout: families needs an environment whose reset takes a family; "
                                 f"{type(start).__name__}.reset does not.")
        state = _reset_batch(start, k_reset, families, num_envs=num_envs)
    rate = None if visual_noise is None else jnp.asarray(visual_noise, jnp.float32)
    if rate is not None and (rate.shape != () or isinstance(visual_noise, (int, float))
                             and not 0.0 <= visual_noise <= 1.0):
        raise ValueError(f"rollout: visual_noise must be a rate in [0, 1] (got {visual_noise!r}).")
    return _rollout_from(env, model, spec, params, state, k_run, mode, rate, num_steps=num_steps, greedy=greedy,
                         fallback=fallback)


def compile_rollout(env, model: VLM, spec: pol.PolicySpec, params, *, num_envs: int, num_steps: int,
                    greedy: bool = True, fallback: str = "invalid", init_env=None) -> None:
    """Compiles `rollout`'s two programs for these arguments without running them; `params` may be abstract
    (`jax.ShapeDtypeStruct`s, e.g. from `jax.eval_shape`). With JAX's persistent compilation cache on, a later
    `rollout` with the same arguments then loads them instead of compiling (what `experiments._ahead` does in a
    background thread)."""
    start = env if init_env is None else init_env
    key = jax.random.key(0)
    state = jax.eval_shape(lambda k: _reset_batch(start, k, num_envs=num_envs), key)
    compile_reset(start, num_envs=num_envs)
    _rollout_from.lower(env, model, spec, params, state, key, jnp.int32(0), None, num_steps=num_steps,
                        greedy=greedy, fallback=fallback).compile()


def compile_reset(env, *, num_envs: int, families: bool = False) -> None:
    """Compiles the vmapped reset `rollout` starts from (e.g. of `init_env`; with `families`, the one that sets each
    episode's task family) without running it (through the persistent compilation cache, a later `rollout` then
    loads it)."""
    fams = jax.ShapeDtypeStruct((num_envs,), jnp.int32) if families else None
    _reset_batch.lower(env, jax.random.key(0), fams, num_envs=num_envs).compile()


@functools.partial(jax.jit, static_argnames=("env", "num_envs"))
def _reset_batch(env, key, families=None, *, num_envs: int):
    keys = jax.random.split(key, num_envs)
    if families is None:
        return jax.vmap(env.reset)(keys)
    return jax.vmap(env.reset)(keys, families)


def _agent(model: VLM, spec: pol.PolicySpec, params, mode, noise_rate, *, greedy: bool, fallback: str):
    """The acting policy of one environment chosen by the traced `mode` (0 random, 1 expert, 2 pi_theta):
    `agent(state, hist, hlen, key, tokens, lens, a_exp) -> (command id, the tokens it said)`."""

    def agent(s, hist, hlen, key, tokens, lens, a_exp):
        k_pol, k_rand = jax.random.split(key)

        def random_(_):
            ok = s.obs.admissible & (lens > 0)
            a = jax.random.categorical(k_rand, jnp.where(ok, 0.0, -jnp.inf)).astype(jnp.int32)
            return a, tokens[a]

        def expert_(_):
            return a_exp, tokens[a_exp]

        def policy_(_):
            seen = s.obs
            if noise_rate is not None:  # a stream of its own: the policy's and the random agent's keys unchanged
                seen = seen.replace(image=noisy_image(jax.random.fold_in(key, 7), seen.image, noise_rate))
            return pol.act(model, params, spec, seen, hist, hlen, tokens, lens, k_pol, greedy=greedy,
                           fallback=fallback)

        return jax.lax.switch(jnp.clip(mode, 0, 2), [random_, expert_, policy_], None)

    return agent


def _act_step(env, agent, s, hist, hlen, key):
    """One environment's step under `agent` (`_agent`): `(next state, new history, new history_len, (command
    tokens, their lengths, the expert's id, the agent's id, the tokens it said))`, what both programs play."""
    tokens, lens = env.command_table(s)
    a_exp = env.expert_action(s)
    a, said = agent(s, hist, hlen, key, tokens, lens, a_exp)
    nxt = env.step(s, pol.env_action(a, s.obs.admissible))
    new_hist, new_hlen = pol.push_history(hist, hlen, said)
    return nxt, new_hist, new_hlen, (tokens, lens, a_exp, a, said)


@functools.partial(jax.jit, static_argnames=("env", "model", "spec", "num_steps", "greedy", "fallback"))
def _rollout_from(env, model: VLM, spec: pol.PolicySpec, params, state, k_run, mode, noise_rate, *,
                  num_steps: int, greedy: bool, fallback: str) -> Trajectory:
    num_envs = jax.tree.leaves(state)[0].shape[0]
    h, k = spec.history_len, spec.action_len
    agent = _agent(model, spec, params, mode, noise_rate, greedy=greedy, fallback=fallback)

    def one_step(s, hist, hlen, won, nsteps, key):
        live = s.done == 0
        nxt, new_hist, new_hlen, (tokens, lens, a_exp, a, said) = _act_step(env, agent, s, hist, hlen, key)
        keep = lambda n, o: jnp.where(live, n, o)  # noqa: E731
        out = dict(obs=s.obs, history=hist, history_len=hlen, expert_action=a_exp, expert_tokens=tokens[a_exp],
                   expert_len=lens[a_exp], action=a, action_tokens=said, live=live)
        s = jax.tree.map(keep, nxt, s)
        won = won | (live & env.won(nxt))
        return s, keep(new_hist, hist), keep(new_hlen, hlen), won, nsteps + live, out

    def body(carry, key):
        s, hist, hlen, won, nsteps = carry
        s, hist, hlen, won, nsteps, out = jax.vmap(one_step)(s, hist, hlen, won, nsteps,
                                                             jax.random.split(key, num_envs))
        return (s, hist, hlen, won, nsteps), out

    init = (state, jnp.zeros((num_envs, h, k), jnp.int32), jnp.zeros((num_envs,), jnp.int32),
            jnp.zeros((num_envs,), bool), jnp.zeros((num_envs,), jnp.int32))
    (_, _, _, won, nsteps), out = jax.lax.scan(body, init, jax.random.split(k_run, num_steps))
    out = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), out)
    return Trajectory(**out, won=won, steps=nsteps)


def reset_pool(env, keys, families=None, *, num_envs: int):
    """The start states of several batches of episodes, one after the other (leading axis len(keys) * num_envs):
    batch r is `rollout`'s resets under `keys[r]` (the key `rollout` is given; with `families[r]`,
    int32[num_envs], its task families). `run_episodes` plays them; every agent given the same pool meets the same
    scenes and tasks, the scenes `rollout` would reset to with these keys."""
    if families is not None and len(families) != len(keys):
        raise ValueError(f"reset_pool: {len(keys)} keys but {len(families)} rows of families (one per key).")
    batches = [_reset_batch(env, jax.random.split(k)[0], None if families is None else jnp.asarray(f, jnp.int32),
                            num_envs=num_envs) for k, f in zip(keys, families or [None] * len(keys))]
    return jax.tree.map(lambda *x: jnp.concatenate(x), *batches)


@struct.dataclass
class Episodes:
    """What `run_episodes` returns: won bool[N], steps int32[N] (steps taken until the end), and the frames of the
    first R episodes: image uint8[R, T, S, S, 3] (before each step, then the end's; what `Trajectory.obs.image`
    holds up to the step after the last live one) and live bool[R, T]."""

    won: jax.Array
    steps: jax.Array
    image: jax.Array
    live: jax.Array


def run_episodes(env, model: VLM, spec: pol.PolicySpec, params, init_state, key, mode, *, slots: int,
                 num_steps: int, greedy: bool = True, fallback: str = "invalid", record: int = 0) -> Episodes:
    """Plays every start state of `init_state` (leading axis N) to its end on `slots` vmapped environments, each
    slot taking the next waiting episode as soon as its own ends (a work queue inside one `lax.while_loop`): the
    outcomes `rollout` records (an `Episodes`), without its per-step records but the frames of the first `record`
    episodes.

    `rollout` steps every environment of a batch until the batch's longest episode ends (`num_steps` when any
    fails); here the slots run the episodes' own lengths: on the CPU default's TAMP scenes 208 environment steps
    of 288 out of distribution (48 episodes of pi_ref), 87 of 144 in distribution (24).
    With a greedy policy or the expert (`mode` 1 or 2) each episode's outcome is what `rollout` gives from the same
    start state; the per-step keys of sampling or random play differ. `env` as in `rollout`; N >= 1.
    """
    n = int(jax.tree.leaves(init_state)[0].shape[0])
    if not isinstance(record, int) or not 0 <= record <= n:
        raise ValueError(f"run_episodes: record must be an int in [0, N={n}] (got {record!r}).")
    if not isinstance(slots, int) or slots < 1:
        raise ValueError(f"run_episodes: slots must be an int >= 1 (got {slots!r}).")
    if not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"run_episodes: num_steps must be an int >= 1 (got {num_steps!r}).")
    return _episodes_from(env, model, spec, params, init_state, key, jnp.asarray(mode, jnp.int32),
                          slots=min(slots, n), num_steps=num_steps, greedy=greedy, fallback=fallback, record=record)


def compile_episodes(env, model: VLM, spec: pol.PolicySpec, params, *, episodes: int, slots: int, num_steps: int,
                     greedy: bool = True, fallback: str = "invalid", record: int = 0) -> None:
    """Compiles `run_episodes`' program for a pool of `episodes` start states of `env` without running it (`params`
    may be abstract), for the compile-ahead worker (`experiments.ahead`)."""
    one = jax.eval_shape(lambda k: _reset_batch(env, k, num_envs=1), jax.random.key(0))
    pool = jax.tree.map(lambda x: jax.ShapeDtypeStruct((episodes,) + x.shape[1:], x.dtype), one)
    _episodes_from.lower(env, model, spec, params, pool, jax.random.key(0), jnp.int32(2),
                         slots=min(slots, episodes), num_steps=num_steps, greedy=greedy, fallback=fallback,
                         record=record).compile()


@functools.partial(jax.jit, static_argnames=("env", "model", "spec", "slots", "num_steps", "greedy", "fallback",
                                             "record"))
def _episodes_from(env, model: VLM, spec: pol.PolicySpec, params, pool, key, mode, *, slots: int, num_steps: int,
                   greedy: bool, fallback: str, record: int) -> Episodes:
    n = jax.tree.leaves(pool)[0].shape[0]
    h, k = spec.history_len, spec.action_len
    agent = _agent(model, spec, params, mode, None, greedy=greedy, fallback=fallback)

    def one_step(s, hist, hlen, key):
        nxt, new_hist, new_hlen, _ = _act_step(env, agent, s, hist, hlen, key)
        return nxt, new_hist, new_hlen, env.won(nxt), nxt.done > 0

    def body(c):
        s, hist, hlen, ep, won, steps, taken, out_won, out_steps, t, frames, live = c
        active = ep >= 0
        rec = jnp.where(active & (ep < record), ep, record)  # the recorded episodes' rows (record: dropped)
        frames = frames.at[rec, steps].set(s.obs.image, mode="drop")
        live = live.at[rec, steps].set(True, mode="drop")
        s, hist, hlen, won_now, ended = jax.vmap(one_step)(s, hist, hlen,
                                                           jax.random.split(jax.random.fold_in(key, t), slots))
        won, steps = won | won_now, steps + 1
        # an episode also ends at num_steps (the rollout's horizon), whatever the environment's own limit
        fin = active & (ended | (steps >= num_steps))
        at = jnp.where(fin, ep, n)  # n: out of range, dropped
        out_won = out_won.at[at].set(won, mode="drop")
        out_steps = out_steps.at[at].set(steps, mode="drop")
        frames = frames.at[jnp.where(fin, rec, record), steps].set(s.obs.image, mode="drop")  # the end's frame
        nxt_ep = taken + jnp.cumsum(fin) - 1  # the finished slots take the next waiting episodes, in slot order
        fresh = fin & (nxt_ep < n)
        start = jax.tree.map(lambda x: x[jnp.clip(nxt_ep, 0, n - 1)], pool)
        s = jax.tree.map(lambda a, b: jnp.where(fresh.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), start, s)
        zero = lambda x: jnp.where(fin.reshape((-1,) + (1,) * (x.ndim - 1)), jnp.zeros_like(x), x)  # noqa: E731
        ep = jnp.where(fin, jnp.where(fresh, nxt_ep, -1), ep)
        return (s, zero(hist), zero(hlen), ep, zero(won), zero(steps), taken + fin.sum(), out_won, out_steps, t + 1,
                frames, live)

    first = jnp.arange(slots)
    init = (jax.tree.map(lambda x: x[first], pool), jnp.zeros((slots, h, k), jnp.int32),
            jnp.zeros((slots,), jnp.int32), first.astype(jnp.int32), jnp.zeros((slots,), bool),
            jnp.zeros((slots,), jnp.int32), jnp.int32(slots), jnp.zeros((n,), bool), jnp.zeros((n,), jnp.int32),
            jnp.int32(0), jnp.zeros((record, num_steps) + pool.obs.image.shape[1:], pool.obs.image.dtype),
            jnp.zeros((record, num_steps), bool))
    out = jax.lax.while_loop(lambda c: jnp.any(c[3] >= 0), body, init)
    return Episodes(won=out[7], steps=out[8], image=out[10], live=out[11])


def collect_captions(env, model, spec, params, key, *, num_envs: int, num_steps: int):
    """Stage B's data: (image uint8[N, S, S, 3], text int32[N, L], text_len int32[N]) of resets and random
    admissible steps, N = num_envs * num_steps (frozen episodes' repeated frames included)."""
    traj = rollout(env, model, spec, params, key, jnp.int32(MODES["random"]), num_envs=num_envs,
                   num_steps=num_steps, greedy=True, fallback="invalid").flat()
    return traj.obs.image, traj.obs.text, traj.obs.text_len


def collect_demos(env, model, spec, params, key, *, num_envs: int, num_steps: int, mode: str = "expert"):
    """Stage C's data: a flat `Trajectory` (N = num_envs * num_steps; `live` marks real steps) whose
    `expert_tokens` label each step. `mode="expert"`: the expert acts (behaviour cloning); `"policy"`: pi_theta
    acts and the expert labels (DAgger)."""
    return rollout(env, model, spec, params, key, jnp.int32(MODES[mode]), num_envs=num_envs,
                   num_steps=num_steps, greedy=True, fallback="invalid").flat()


def evaluate_policy(env, model, spec, params, key, *, num_envs: int, num_steps: int, greedy: bool = True,
                    fallback: str = "invalid") -> dict[str, float]:
    """pi_theta's success in `env`: `success` (fraction of episodes won within `num_steps`), `invalid` (fraction
    of live steps whose text was no command), `expert_agreement` (fraction of live steps where it chose the
    expert's id), `steps` (mean steps used)."""
    t = rollout(env, model, spec, params, key, jnp.int32(MODES["policy"]), num_envs=num_envs, num_steps=num_steps,
                greedy=greedy, fallback=fallback)
    live = np.asarray(t.live)
    n = max(live.sum(), 1)
    return {"success": float(np.mean(np.asarray(t.won))),
            "invalid": float((live & (np.asarray(t.action) < 0)).sum() / n),
            "expert_agreement": float((live & (np.asarray(t.action) == np.asarray(t.expert_action))).sum() / n),
            "steps": float(np.mean(np.asarray(t.steps)))}


# ------------------------------------------------------------------------------------------------ configs
