"""Scripted experts for the six task types, as jittable policies over (Scene, GameState).

- `privileged_policy(scene, gs, layout) -> action`: knows where every object is (reads the state). Reactive:
  pick a goal object (open its receptacle if needed, take it), heat/cool/clean it at the right appliance if the
  goal asks, then go to a goal receptacle (open it) and put it down; for two-object goals twice; for
  look-in-light goals, take the object to the lamp and use the lamp.
- `searching_policy(carry, scene, gs, layout) -> (carry, action)`: partially observable. It only knows the
  contents of receptacles it has looked into (`carry.seen`), visits unseen receptacles in a prior order (by
  `search_prior`), opening closed ones, then acts as the privileged expert on what it has seen.

Both only ever choose admissible commands (or `look` when nothing applies), so their trajectories are valid
text-world episodes for the LM corpus. `expert_walkthrough` plays one game on the host and returns the command
strings (for conformance runs against the real engine).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from .commands import Layout, admissible_commands, admissible_mask
from .engine import goal_objects
from .env import jit_reset_to, jit_step
from .scene import OBJ_STATIC, STATE_COLS, Scene

__all__ = ["privileged_policy", "searching_policy", "SearchCarry", "init_search", "expert_walkthrough",
           "rollout"]

_S = {k: i for i, k in enumerate(OBJ_STATIC)}
_P = {k: i for i, k in enumerate(STATE_COLS)}


def _first(mask):
    """(index of the first True, any True)."""
    return jnp.argmax(mask), jnp.any(mask)


def _plan(scene: Scene, gs, layout: Layout, known_in):
    """The next command given which (object, receptacle) memberships are known (bool[O, R])."""
    R = scene.recep_valid.shape[0]
    adm = admissible_mask(scene, gs, layout)
    here = scene.recep_valid & (scene.recep_loc == gs.loc)
    visible = ~scene.recep_openable | gs.opened
    holding = gs.held >= 0
    h = jnp.maximum(gs.held, 0)
    need = scene.goal_props
    good = goal_objects(scene, gs)
    count = jnp.sum(gs.in_recep & good[:, None], axis=0)
    # target receptacle: the goal receptacle holding most good objects (ties: first)
    score = jnp.where(scene.recep_goal, count, -1)
    r_t = jnp.argmax(score)

    def go_use(r, verb_ok, verb_id):
        """At r: the verb (if admissible there), else open r; elsewhere: go to r."""
        at = here[r]
        open_id = layout.id("open") + r
        return jnp.where(at, jnp.where(verb_ok, verb_id, jnp.where(adm[open_id], open_id, layout.id("look"))),
                         layout.id("goto") + r)

    # -- holding something
    need_heat = need[1] & ~gs.props[h, _P["ishot"]]
    need_cool = need[2] & ~gs.props[h, _P["iscool"]]
    need_clean = need[0] & ~gs.props[h, _P["isclean"]]
    app_mask = jnp.where(need_heat, scene.recep_microwave, jnp.where(need_cool, scene.recep_fridge,
                                                                     scene.recep_sink))
    app, _ = _first(app_mask & scene.recep_valid)
    app_kind = jnp.where(need_heat, layout.id("heat"), jnp.where(need_cool, layout.id("cool"), layout.id("clean")))
    app_id = app_kind + app
    treat = go_use(app, adm[app_id], app_id)
    put_id = layout.id("put") + r_t
    place = go_use(r_t, adm[put_id], put_id)
    held_good_type = scene.obj_goal[h]
    place_or_treat = jnp.where(need_heat | need_cool | need_clean, treat, place)
    # light goal: bring the object to a lamp and switch it on
    lamp_in = known_in & scene.obj_lamp[:, None]
    lamp_o, _ = _first(jnp.any(lamp_in, axis=1))
    lamp_r, lamp_known = _first(lamp_in[lamp_o])
    use_id = layout.id("use") + lamp_o
    light = jnp.where(lamp_known, go_use(lamp_r, adm[use_id], use_id), layout.id("look"))
    with_obj = jnp.where(scene.goal_light, light, place_or_treat)
    # holding the wrong thing: put it down where it can go, here if possible
    drop_here, drop_ok = _first(here & visible & scene.can_put[h])
    drop = jnp.where(drop_ok, layout.id("put") + drop_here, layout.id("look"))
    act_holding = jnp.where(held_good_type, with_obj, drop)

    # -- empty-handed: fetch a goal object not already done
    done_here = gs.in_recep[:, r_t] & good & ~scene.goal_light
    cand_in = known_in & (scene.obj_goal & ~done_here & scene.obj_static[:, _S["pickupable"]])[:, None]
    cand_in_here = cand_in & here[None, :]
    # prefer a candidate at the current location
    any_here = jnp.any(cand_in_here)
    flat = jnp.where(any_here, cand_in_here, cand_in).reshape(-1)
    k, found = _first(flat)
    o, r = k // R, k % R
    take_id = layout.take_id(o, scene.recep_rank[r])
    fetch = jnp.where(found, go_use(r, adm[take_id], take_id), layout.id("look"))
    act = jnp.where(holding, act_holding, fetch)
    act = jnp.where(gs.won, layout.id("look"), act)
    return act.astype(jnp.int32), found | holding


def privileged_policy(scene: Scene, gs, layout: Layout):
    """int32[] next command id of the privileged expert (knows every object's receptacle)."""
    act, _ = _plan(scene, gs, layout, gs.in_recep)
    return act


@struct.dataclass
class SearchCarry:
    """Memory of the searching expert: seen bool[R], receptacles whose contents it has seen."""

    seen: jax.Array


def init_search(scene: Scene) -> SearchCarry:
    return SearchCarry(seen=jnp.zeros_like(scene.recep_valid))


def search_prior(scene: Scene):
    """float32[R] search priority (higher first): open surfaces (one step to see) before closed receptacles (two
    steps), fridges and microwaves first among those (food hides there), goal receptacles last (the object is
    rarely already where it must go); ties by index."""
    R = scene.recep_valid.shape[0]
    cheap = ~scene.recep_openable * 1.0 + (scene.recep_fridge | scene.recep_microwave) * 0.5
    return (cheap - scene.recep_goal * 0.25 - jnp.arange(R) * 1e-3).astype(jnp.float32)


def searching_policy(carry: SearchCarry, scene: Scene, gs, layout: Layout):
    """(new carry, int32[] command id) of the partially observable expert."""
    here = scene.recep_valid & (scene.recep_loc == gs.loc)
    visible = ~scene.recep_openable | gs.opened
    seen = carry.seen | (here & visible)
    known = gs.in_recep & seen[None, :]
    act, have_plan = _plan(scene, gs, layout, known)
    # the lamp or the object still unknown: search the next unseen receptacle
    lamp_known = jnp.any(known & scene.obj_lamp[:, None])
    stuck = ~have_plan | (scene.goal_light & (gs.held >= 0) & ~lamp_known)
    unseen = scene.recep_valid & ~seen
    prio = jnp.where(unseen, search_prior(scene), -jnp.inf)
    nxt = jnp.argmax(prio)
    adm = admissible_mask(scene, gs, layout)
    open_id = layout.id("open") + nxt
    search = jnp.where(here[nxt], jnp.where(adm[open_id], open_id, layout.id("look")), layout.id("goto") + nxt)
    search = jnp.where(jnp.any(unseen), search, layout.id("look"))
    act = jnp.where(stuck & ~gs.won, search, act)
    return SearchCarry(seen=seen), act.astype(jnp.int32)


def rollout(env, scene: Scene, n_steps: int, *, searching: bool = False):
    """Plays the expert for n_steps from the start of `scene` with lax.scan (jittable, vmappable).

    Returns (final State, actions int32[n_steps], won-after-step bool[n_steps], admissible bool[n_steps]) where
    the last says whether each command was admissible (commands after winning are `noop`s, counted admissible).
    """
    layout = env.layout
    state = env.reset_to(scene)

    def body(c, _):
        state, carry = c
        gs = state.pipeline_state.game
        if searching:
            carry, a = searching_policy(carry, scene, gs, layout)
        else:
            a = privileged_policy(scene, gs, layout)
        a = jnp.where(gs.won, layout.id("noop"), a)
        state = env.step(state, a)
        return (state, carry), (a, state.pipeline_state.game.won, state.info["valid"] | gs.won)

    (state, _), (acts, won, valid) = jax.lax.scan(body, (state, init_search(scene)), None, length=n_steps)
    return state, acts, won, valid


@functools.partial(jax.jit, static_argnums=(0, 2, 3))
def _rollout_jit(env, scene, n_steps: int, searching: bool):
    return rollout(env, scene, n_steps, searching=searching)


def expert_walkthrough(env, games, i: int, *, max_steps: int = 50, searching: bool = False) -> list[str]:
    """Command strings of the expert on game i, until won or max_steps (host loop over the jitted policy)."""
    scene = env.scene(i)
    _, acts, won, _ = _rollout_jit(env, scene, max_steps, searching)
    state = jit_reset_to(env, scene)
    out = []
    for a, w in zip(np.asarray(acts), np.asarray(won)):
        gs = state.pipeline_state.game
        adm = admissible_commands(games.infos[i], env.layout, state.obs.admissible, int(gs.loc), int(gs.held))
        inv = {v: k for k, v in adm.items()}
        out.append(inv.get(int(a), "look"))
        state = jit_step(env, state, jnp.int32(a))
        if w:
            break
    return out
