"""The host-driven EMAC+ iteration: the baseline that `emac_step.py` measures the fused step against.

It runs the very functions the fused step is made of (`train.emac.build_emac`'s pieces), each jitted on its own,
one environment and one call at a time.
"""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp

from emac_jax.agents import expert as ex
from emac_jax.agents.textworld import TextWorld
from emac_jax.nn.decoder import DecoderLM
from emac_jax.nn.vlm import VLM
from emac_jax.train.dpo import PreferenceBatch
from emac_jax.train.emac import EmacState, build_emac

__all__ = ["HOST_LOOP_PARTS", "make_emac_host_loop"]


# The host loop's calls by the part of the iteration they belong to (the keys of `host_step(..., timings=d)`).
HOST_LOOP_PARTS = {
    "rollout": ("start", "first_carry", "one", "finish_rollout", "rollout_metrics", "trajectory"),
    "retrospection": ("retrospect_one", "remember", "expert_batch"),
    "lora": ("lora_update",),
    "dpo": ("aggregate", "minibatches", "minibatch_update", "policy_metrics"),
    "finish": ("finish",),
}


def make_emac_host_loop(config, env, *, vlm: tuple[VLM, Any], expert: tuple[DecoderLM, Any], world: TextWorld,
                        expert_spec: ex.ExpertSpec | None = None,
                        demos: tuple[PreferenceBatch, jax.Array] | None = None):
    """The same iteration as `make_emac`'s step, driven from the host: `(init, host_step)`.

    `host_step(state, key) -> (state, metrics)` runs the very functions the fused step is made of, each jitted on
    its own, the way agent loops that talk to their environments one at a time run (EMMA's public code drives its
    environments from an HTTP server): every environment's every skill is one call (act, label, step), every
    episode's retrospection is one call, every minibatch and every LoRA step is one call, and the results travel
    through the host between calls. It uses the same random keys as the fused step, so both give the same run (up
    to floating-point reassociation between batched and per-environment kernels). It exists as the baseline of
    `emac_step.py` beside it; train with `make_emac`.

    `host_step(state, key, timings=d)` also adds every call's wall seconds (waiting for its result) to the dict `d`
    under its part of the iteration, `HOST_LOOP_PARTS`' keys (rollout, retrospection, lora, dpo, finish): where the
    host loop's time goes. Waiting on each call loses a little overlap, so time the whole loop without it.
    """
    init, _, p = build_emac(config, env, vlm=vlm, expert=expert, world=world, expert_spec=expert_spec, demos=demos)
    b, horizon = p.num_envs, p.horizon
    jitted = {name: jax.jit(getattr(p, name)) for names in HOST_LOOP_PARTS.values() for name in names}
    part_of = {name: part for part, names in HOST_LOOP_PARTS.items() for name in names}

    def timed(name, timings):
        def call(*args):
            t = time.perf_counter()
            out = jax.block_until_ready(jitted[name](*args))
            timings[part_of[name]] = timings.get(part_of[name], 0.0) + time.perf_counter() - t
            return out
        return call

    row = lambda tree, i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
    stack = lambda trees: jax.tree.map(lambda *xs: jnp.stack(xs), *trees)  # noqa: E731

    def host_step(state: EmacState, key, timings: dict | None = None):
        j = jitted if timings is None else {name: timed(name, timings) for name in jitted}
        k_roll, k_fb, k_pol = jax.random.split(key, 3)
        k_reset, k_run = jax.random.split(k_roll)
        s0, tasks, entries = j["start"](state, k_reset)
        carry0 = j["first_carry"](s0)
        carries = [row(carry0, i) for i in range(b)]
        mems = [row(entries, i) for i in range(b)]
        recs = [[] for _ in range(b)]
        for kt in jax.random.split(k_run, horizon):
            keys = jax.random.split(kt, b)
            for i in range(b):
                carries[i], rec = j["one"](state, carries[i], mems[i], keys[i])
                recs[i].append(rec)
        rec = stack([stack(r) for r in recs])  # [B, T, ...]
        won = jnp.stack([c.won for c in carries])
        states, rec = j["finish_rollout"](s0, rec)
        metrics = j["rollout_metrics"](won, rec)
        traj = j["trajectory"](states, won, rec)
        keys = jax.random.split(k_fb, b)
        retro = stack([j["retrospect_one"](state, row(traj, i), mems[i], keys[i]) for i in range(b)])
        retro, memory = j["remember"](state, tasks, retro)
        batch = j["expert_batch"](state, retro)
        adapters, lora_opt = state.adapters, state.lora_opt
        for _ in range(p.lora_steps):
            adapters, lora_opt, lora_loss = j["lora_update"](state, adapters, lora_opt, batch)
        buffer = j["aggregate"](state.buffer, won, rec)
        vstate, ms = state.vlm, []
        for ke in jax.random.split(k_pol, p.epochs):
            batches, mask = j["minibatches"](buffer, state.demos, ke)
            for n in range(p.num_batches):
                vstate, m = j["minibatch_update"](vstate, row(batches, n), row(mask, n), state.hyper)
                ms.append(m)
        pm = j["policy_metrics"](stack(ms))
        return j["finish"](state, metrics, retro, memory, adapters, lora_opt, lora_loss, buffer, vstate, pm)

    return init, host_step
