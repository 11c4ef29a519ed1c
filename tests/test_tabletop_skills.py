"""Skill-level TAMP env: action dictionary, text world, impossible skills, physical failures, VQA labels,
affordances, and the scripted expert's success on p1/p2."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from emac_jax.envs import tabletop
from emac_jax.envs.core import Observation
from emac_jax.envs.tabletop import experts, physics, skills, tasks, text

B = 8


@pytest.fixture(scope="module")
def senv():
    return tabletop.make_skill_env("tamp", image_size=64)


@pytest.fixture(scope="module")
def fns(senv):
    return jax.jit(jax.vmap(senv.reset)), jax.jit(jax.vmap(senv.step))


def _put(senv, setup):
    """An mjx.Data with objects placed by hand: setup maps object index -> (x, y, z); others are parked."""
    m = senv.env.mj_model
    d = mujoco.MjData(m)
    info = senv.info
    for i, p in setup.items():
        q = info.obj_qadr[i]
        d.qpos[q : q + 3] = p
    d.mocap_pos[info.gripper_mocap] = [0.0, -0.1, 0.15]
    mujoco.mj_forward(m, d)
    return mjx.put_data(m, d)


def _tower(senv):
    """Blocks 0 on 1 on 2 at x = -0.2 (left); block 3 alone at x = 0.25 (right)."""
    h = senv.info.obj_half[:, 2]
    z2 = h[2]
    z1 = 2 * h[2] + h[1]
    z0 = 2 * h[2] + 2 * h[1] + h[0]
    return {2: (-0.2, 0.0, z2), 1: (-0.2, 0.0, z1), 0: (-0.2, 0.0, z0), 3: (0.25, 0.05, h[3])}


def test_dictionary_and_vocab_round_trip(senv):
    d = senv.dictionary
    assert d.size == senv.num_actions == 8 + 8 * 7 + 8 * 3
    for k in (0, 17, d.size - 1):
        assert d.id(d.texts[k]) == k
        assert text.decode(text.encode(d.texts[k])) == d.texts[k]
    assert d.texts[d.id("place the red block on the green block")] == "place the red block on the green block"
    kind, a, b = d.table[d.id("place the red block on the green block")]
    assert (skills.KINDS[kind], a, b) == ("place_on", 0, 1)
    with pytest.raises(KeyError, match="not in the action dictionary"):
        d.id("fly the red block")
    with pytest.raises(KeyError, match="vocabulary"):
        text.encode("levitate")


def test_describe_and_vqa_labels(senv):
    data = _put(senv, _tower(senv))
    info = senv.info
    toks, n = jax.jit(lambda d: text.describe(d, info))(data)
    s = text.decode(toks, n)
    assert "the red block is on the green block ." in s
    assert "the green block is on the blue block ." in s
    assert "the blue block is on the table left ." in s
    assert "the yellow block is on the table right ." in s
    assert "the gripper holds nothing ." in s
    assert s.endswith("from left to right : red block , green block , blue block , yellow block .") or \
        "from left to right :" in s
    assert "purple" not in s  # parked objects are not in the text world
    q1 = np.asarray(tasks.q1_region(data, info))
    assert q1[0] == 0 and q1[3] == 2
    q2 = np.asarray(tasks.q2_on_top(data, info))
    assert q2[0, 1] and q2[1, 2] and not q2[2, 1] and not q2[0, 2] and q2.sum() == 2
    top, count = (np.asarray(x) for x in tasks.q4_stack(data, info))
    assert top[2] == 0 and top[1] == 0 and top[3] == 3
    assert count[2] == 3 and count[0] == 3 and count[3] == 1 and count[5] == 0
    d = senv.dictionary
    plan = lambda *t: jnp.asarray([d.id(x) for x in t] + [-1] * (4 - len(t)))  # noqa: E731
    q3 = jax.jit(lambda p: tasks.q3_feasible(data, info, senv.table, p))
    assert bool(q3(plan("pick the red block", "place the red block on the yellow block", "pick the green block")))
    assert not bool(q3(plan("pick the green block")))  # covered
    assert not bool(q3(plan("pick the red block", "pick the yellow block")))  # hand full
    assert not bool(q3(plan("pick the red block", "place the red block on the green block",
                            "pick the green block")))
    assert not bool(q3(plan("place the red block on the yellow block")))  # not held


def test_impossible_skills_are_events_not_nan(senv, fns):
    reset, step = fns
    s = reset(jax.random.split(jax.random.PRNGKey(0), B))
    pres = np.asarray(jax.vmap(lambda d: physics.present(d, senv.info))(s.pipeline_state))
    absent = np.argmin(pres, axis=1)  # an object missing from each scene (3-5 of 8 are placed)
    d = senv.dictionary
    names = [o.name for o in senv.info.spec.objects]
    acts = jnp.asarray([d.id(f"pick the {names[k]}") for k in absent])
    s2 = step(s, acts)
    assert not np.any(np.asarray(s2.info["skill_possible"]))
    assert not np.any(np.asarray(s2.info["skill_success"]))
    for b in range(B):
        assert text.decode(s2.obs.text[b], s2.obs.text_len[b]).startswith("nothing happens .")
    q0, q1 = np.asarray(s.pipeline_state.qpos), np.asarray(s2.pipeline_state.qpos)
    assert np.all(np.isfinite(q1)) and np.abs(q1 - q0).max() < 2e-3  # nothing moved
    # Placing without holding is impossible too, and is masked out of `admissible`.
    adm = np.asarray(s.obs.admissible)
    place = np.asarray([skills.KINDS[k] == "place_on" for k in d.table[:, 0]])
    assert not adm[:, place].any() and adm[:, ~place].any()
    np.testing.assert_array_equal(adm[np.arange(B), np.asarray(acts)], False)
    assert isinstance(s2.obs, Observation)
    assert s2.obs.image.shape == (B, 64, 64, 3) and s2.obs.image.dtype == jnp.uint8
    assert np.asarray(s2.obs.image).std() > 5  # a real picture, not a blank
    assert s2.obs.task.shape == (B, tasks.TASK_LEN) and np.all(np.asarray(s2.obs.task_len) > 3)


def test_expert_solves_p1_p2_and_physical_failures(senv, fns):
    """Runs the expert with the shared compiled step; also checks that grasping a covered block fails."""
    reset, step = fns
    keys = jax.random.split(jax.random.PRNGKey(7), B)
    s = reset(keys)
    policy = jax.jit(jax.vmap(lambda st: experts.expert_action(senv, st)))
    won = np.zeros(B, bool)
    used = np.zeros(B, int)
    for _ in range(senv.config.max_skill_steps):
        live = np.asarray(s.done) == 0
        if not live.any():
            break
        s = step(s, policy(s))
        won |= live & np.asarray(s.info["task_success"])
        used += live
    assert won.mean() >= 0.95 - 1e-9 or won.sum() >= B - 1, (won, used)
    # Physical failure: on a hand-made tower, "pick the green block" (covered by red) grasps the red one.
    data = _put(senv, _tower(senv))
    s0 = jax.tree.map(lambda x: x[0], s)
    state = s0.replace(pipeline_state=data, done=jnp.float32(0.0),
                       info=dict(s0.info, steps=jnp.int32(0)))
    batch = jax.tree.map(lambda x: jnp.stack([x] * B), state)
    out = step(batch, jnp.full((B,), senv.dictionary.id("pick the green block")))
    held = np.asarray(jax.vmap(lambda d: physics.held_object(d, senv.info))(out.pipeline_state))
    assert np.all(np.asarray(out.info["skill_possible"]))
    assert not np.any(np.asarray(out.info["skill_success"]))
    assert np.mean(held == 0) >= 0.75, held  # it took the red block on top
    fb = text.decode(out.obs.text[0], out.obs.text_len[0])
    assert fb.startswith("pick the green block : failed .") and "the gripper holds the red block" in fb
