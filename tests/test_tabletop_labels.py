"""Manipulation affordance / failure-detection labels and pushing-task success, from hand-made physics states
(no skill compile: only the label functions are jitted)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import UP, scene_state as _state  # noqa: I001

from emac_jax.envs.tabletop import domains, layout, scene, skills, tasks

_LYING = layout._Q_LYING




@pytest.fixture(scope="module")
def manip():
    setup = {
        0: ((0.0, -0.15, 0.027), UP),  # red block in the bowl
        1: ((-0.2, 0.05, 0.018), UP),  # blue block on the table
        2: ((-0.2, 0.05, 0.036 + 0.018), UP),  # green cube on the blue block
        3: ((0.1, -0.15, 0.05), UP),  # yellow can standing
        4: ((-0.1, 0.08, 0.016), tuple(_LYING)),  # white can lying
    }
    return _state("manipulation", setup)


def test_affordance_labels(manip):
    model, info, data = manip
    d = skills.make_dictionary(info, "manipulation")
    aff = np.asarray(jax.jit(lambda x: tasks.affordance(x, info, jnp.asarray(d.table)))(data))
    lab = dict(zip(d.texts, aff))
    assert lab["knock the yellow can over"] and not lab["place the yellow can upright"]
    assert lab["place the white can upright"] and not lab["knock the white can over"]
    assert lab["open the drawer"] and not lab["close the drawer"]
    assert lab["pick the red block from the bowl and place it on the table"]
    assert not lab["pick the blue block from the bowl and place it on the table"]
    assert not lab["place the red block into the drawer"]  # the drawer is closed
    assert not lab["place the red block into the bowl"]  # already there
    assert not lab["place the blue block into the bowl"]  # covered by the green cube
    assert not lab["pick the blue block"]  # the green cube is on it
    assert lab["pick the green cube"] and lab["move the green cube near the yellow can"]


def test_failure_detection_labels(manip):
    model, info, data = manip
    d = skills.make_dictionary(info, "manipulation")
    pos0 = np.asarray(data.xpos[info.obj_body])
    cont0 = skills.containment(data, info)
    np.testing.assert_array_equal(np.asarray(cont0)[:, 0], [True, False, False, False, False])
    # After: yellow can knocked over, red block out of the bowl onto the table, drawer opened.
    setup = {
        0: ((0.2, -0.1, 0.02), UP),
        1: ((-0.2, 0.05, 0.018), UP),
        2: ((-0.2, 0.05, 0.036 + 0.018), UP),
        3: ((0.1, -0.15, 0.017), tuple(_LYING)),
        4: ((-0.1, 0.08, 0.016), tuple(_LYING)),
    }
    _, _, after = _state("manipulation", setup, drawer=0.12)
    ok = jax.jit(lambda e: skills.succeeded(jnp.asarray(pos0), cont0, after, info, e))

    def lab(t):
        return bool(ok(jnp.asarray(d.table[d.id(t)])))

    assert lab("knock the yellow can over") and not lab("place the yellow can upright")
    assert lab("pick the red block from the bowl and place it on the table")
    assert not lab("place the red block into the bowl")
    assert lab("open the drawer") and not lab("close the drawer")
    assert not lab("pick the red block")  # not held
    assert not lab("move the red block near the blue block")  # 0.4 m apart
    assert lab("move the white can near the blue block")  # 0.09 m apart, on the table


def test_push_task_success():
    h = 0.02
    left = {0: ((-0.2, 0.0, h), UP), 2: ((-0.15, 0.02, h), UP), 4: ((-0.18, -0.05, 0.016), UP)}
    right = {1: ((0.2, 0.1, 0.016), UP), 3: ((0.15, -0.1, h), UP), 5: ((0.25, 0.0, 0.018), UP),
             6: ((0.1, 0.15, h), UP), 7: ((0.2, -0.15, 0.018), UP)}
    model, info, data = _state("push", {**left, **right})
    d = skills.make_dictionary(info, "push")
    tt = tasks.make_tasks(info, "push", d)
    pos0 = jnp.asarray(data.xpos[info.obj_body])
    cont0 = skills.containment(data, info)
    f = jax.jit(lambda x, p0, row, args: tasks.task_success(x, p0, cont0, info, "push", row, args,
                                                            jnp.asarray(d.table)))
    t3_left = jnp.asarray(tt.rows[tt.texts.index(next(t for t in tt.texts if "are on the left side together" in t))])
    t3_right = jnp.asarray(tt.rows[tt.texts.index(next(t for t in tt.texts if "are on the right side together" in t))])
    np.testing.assert_array_equal(np.asarray(t3_left), [2, 0, 0])
    args = jnp.zeros(4, jnp.int32)
    assert bool(f(data, pos0, t3_left, args))  # left blocks within 0.1 m of their centroid
    assert not bool(f(data, pos0, t3_right, args))  # right ones are spread out
    # A left block crossing to the right breaks task 3.
    moved = {**left, **right, 4: ((0.02, -0.05, 0.016), UP)}
    _, _, data2 = _state("push", moved)
    assert not bool(f(data2, pos0, t3_left, args))
    # Task 1: the block closest to the top-left corner is the red cube (0); its partner is the red bar (1).
    t1 = jnp.asarray(tt.rows[0])
    a = np.asarray(tasks.task_args(data, info, t1))
    assert a[0] == 6 or a[0] == 0
    assert info.spec.objects[a[1]].colour == info.spec.objects[a[0]].colour and a[0] != a[1]
    assert not bool(f(data, pos0, t1, jnp.asarray(a)))
    together = {**left, **right, int(a[1]): ((float(data.xpos[info.obj_body[a[0]], 0]) + 0.05,
                                              float(data.xpos[info.obj_body[a[0]], 1]), 0.02), UP)}
    _, _, data3 = _state("push", together)
    assert bool(f(data3, pos0, t1, jnp.asarray(a)))


def test_push_task_2_sorts_colours_into_corners():
    h = 0.02
    d = skills.make_dictionary(scene.build_scene(domains.scene_spec("push"))[1], "push")

    def at(corners):  # colour c's two blocks (objects 2c, 2c + 1) just inside corner corners[c]
        out = {}
        for c, k in enumerate(corners):
            x, y = skills.CORNER_XY[k]
            out[2 * c] = ((x * 0.9, y * 0.85, h), UP)
            out[2 * c + 1] = ((x * 0.75, y * 0.8, h), UP)
        return out

    def success(setup):
        _, info, data = _state("push", setup)
        tt = tasks.make_tasks(info, "push", d)
        row = jnp.asarray(tt.rows[[i for i, r in enumerate(tt.rows) if r[0] == 1][0]])
        return bool(tasks.task_success(data, jnp.asarray(data.xpos[info.obj_body]), skills.containment(data, info),
                                       info, "push", row, jnp.zeros(4, jnp.int32), jnp.asarray(d.table)))

    assert success(at((0, 1, 2, 3)))  # each colour in its own corner
    assert success(at((3, 2, 1, 0)))  # any one-to-one assignment of colours to corners
    assert not success(at((0, 0, 2, 3)))  # two colours share the top-left corner
    split = at((0, 1, 2, 3))
    split[1] = ((0.2, -0.12, h), UP)  # one red block in the bottom-right quadrant
    assert not success(split)
    far = at((0, 1, 2, 3))
    far[5] = ((-0.05, -0.03, h), UP)  # green's second block in its quadrant but 0.27 m from the corner
    assert not success(far)


def _push_left_side_together():
    """A push scene whose left side's three blocks are already together (task 3 "left" is achieved) and whose
    right side's are spread out; no colour pair touches and no colour sits in a corner (tasks 1 and 2 are open).
    Returns (info, data, dictionary, task table)."""
    h = 0.02
    setup = {0: ((-0.2, 0.0, h), UP), 2: ((-0.15, 0.02, h), UP), 4: ((-0.18, -0.05, 0.016), UP),
             1: ((0.2, 0.1, 0.016), UP), 3: ((0.15, -0.1, h), UP), 5: ((0.25, 0.0, 0.018), UP),
             6: ((0.1, 0.15, h), UP), 7: ((0.2, -0.15, 0.018), UP)}
    _, info, data = _state("push", setup)
    d = skills.make_dictionary(info, "push")
    return info, data, d, tasks.make_tasks(info, "push", d)


def test_push_tasks_are_drawn_equally_often_and_never_already_achieved():
    info, data, d, tt = _push_left_side_together()
    draw = jax.jit(jax.vmap(lambda k: tasks.sample_task(k, data, info, tt, "push", jnp.asarray(d.table))))
    ids = np.asarray(draw(jax.random.split(jax.random.key(0), 3000)))
    left = [i for i, r in enumerate(tt.rows) if tuple(r) == (2, 0, 0)][0]
    assert left not in ids
    share = np.bincount(tt.rows[ids, 0], minlength=3) / len(ids)
    np.testing.assert_allclose(share, 1 / 3, atol=0.04)  # task 1 (4 rows), task 2 (1), task 3 (1 open of 2)


def test_a_task_family_can_be_asked_for_and_falls_back_when_it_has_no_open_row():
    info, data, d, tt = _push_left_side_together()  # task 3 "left" achieved; tasks 1 and 2 open
    draw = jax.jit(jax.vmap(lambda k, f: tasks.sample_task(k, data, info, tt, "push", jnp.asarray(d.table), f)))
    keys = jax.random.split(jax.random.key(1), 600)
    free = np.asarray(jax.jit(jax.vmap(lambda k: tasks.sample_task(k, data, info, tt, "push",
                                                                  jnp.asarray(d.table))))(keys))
    # -1 is "any family": the same draws as without the argument
    np.testing.assert_array_equal(np.asarray(draw(keys, jnp.full(600, -1, jnp.int32))), free)
    for fam in range(3):
        ids = np.asarray(draw(keys, jnp.full(600, fam, jnp.int32)))
        assert (tt.rows[ids, 0] == fam).all(), fam
    # task 3's only open row is "right": asked for task 3, every draw is it; the achieved "left" never comes
    ids = np.asarray(draw(keys, jnp.full(600, 2, jnp.int32)))
    assert {tuple(tt.rows[i]) for i in ids} == {(2, 1, 0)}
    # a family with no row at all (there is no family 5) falls back to all families' rows
    np.testing.assert_array_equal(np.asarray(draw(keys, jnp.full(600, 5, jnp.int32))), free)
