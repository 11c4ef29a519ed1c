"""Embodied VQA (agents.vqa): labels against hand-built physics states, question texts, jit == eager, vmap == loop,
closed-set answering (a hand-set scoring and a brute-force reference), a tiny VLM that learns from the VQA examples,
bad inputs. One small TAMP scene (4 blocks, 32 px) keeps the compiles short."""

import re

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import optax
import pytest
from brax.envs.base import State
from mujoco import mjx

from emac_jax import losses
from emac_jax.agents import vqa
from emac_jax.agents.tokens import TokenSpace
from emac_jax.envs import tabletop
from emac_jax.envs.tabletop import layout, skills, tasks, text
from emac_jax.nn import VLM, get_preset, init_vlm

from _jit import run_jit  # noqa: I001

S = 32
SPACE = TokenSpace(env_vocab=len(text.VOCAB))
UP = (1.0, 0.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def senv():
    return tabletop.make_skill_env("tamp", image_size=S, num_objects=4, min_objects=3, max_objects=4)


@pytest.fixture(scope="module")
def manip():
    return tabletop.make_skill_env("manipulation", image_size=S)


def _put(senv, setup, held=None):
    """An mjx.Data with objects placed by hand: setup maps object index -> ((x, y, z), quat); others stay parked.
    `held`: the object welded to the gripper (placed under the tip)."""
    m, info = senv.env.mj_model, senv.info
    d = mujoco.MjData(m)
    for i, (p, q) in setup.items():
        a = info.obj_qadr[i]
        d.qpos[a : a + 3] = p
        d.qpos[a + 3 : a + 7] = q
    tip = np.array([0.0, -0.1, 0.15])
    d.mocap_pos[info.gripper_mocap] = tip
    if held is not None:
        a = info.obj_qadr[held]
        d.qpos[a : a + 3] = tip - [0.0, 0.0, info.tip_offset[held]]
        d.eq_active[info.obj_eq[held]] = 1
    if len(info.bowl_mocap):
        d.mocap_pos[info.bowl_mocap[0]] = (0.0, -0.15, 0.0)
    mujoco.mj_forward(m, d)
    return mjx.put_data(m, d)


def _tower(senv):
    """red on green on blue at x = -0.2 (left); yellow alone at x = 0.25 (right)."""
    h = senv.info.obj_half[:, 2]
    return _put(senv, {2: ((-0.2, 0.0, h[2]), UP), 1: ((-0.2, 0.0, 2 * h[2] + h[1]), UP),
                       0: ((-0.2, 0.0, 2 * h[2] + 2 * h[1] + h[0]), UP), 3: ((0.25, 0.05, h[3]), UP)})


def _flat(senv):
    """red at x = 0 (centre), green at x = 0.2 (right), yellow in the gripper, blue parked off the table."""
    h = senv.info.obj_half[:, 2]
    return _put(senv, {0: ((0.0, 0.05, h[0]), UP), 1: ((0.2, -0.05, h[1]), UP)}, held=3)


def _symbolic_feasible(senv, plan, on, held, present):
    """Reference for q3: run the plan's preconditions on Python sets (on: set of (top, bottom) pairs)."""
    on, held = set(on), held
    for a_id in plan:
        kind, a, b = (int(x) for x in senv.dictionary.table[a_id])
        clear = lambda k: k in present and k != held and not any(bot == k for _, bot in on)  # noqa: E731
        name = skills.KINDS[kind]
        if name == "pick":
            if held is not None or not clear(a):
                return False
            on = {(t, u) for t, u in on if t != a}
            held = a
        elif name == "place_on":
            if held != a or a == b or not clear(b):
                return False
            on.add((a, b))
            held = None
        elif name == "place_table":
            if held != a:
                return False
            held = None
    return True


def _check_tamp_labels(senv, qs, region, on, top, count, held, present):
    names = [o.colour for o in senv.info.spec.objects]
    idx = {c: i for i, c in enumerate(names)}
    seen = set()
    for r in vqa.decode_questions(qs):
        if not r["valid"]:
            continue
        q, a = r["question"], r["answer"]
        seen.add((r["template"], a if r["family"] in ("q2", "q3") else ""))
        if r["template"] == "q1_region":
            c = re.fullmatch(r"where is the (\w+) block on the table \?", q).group(1)
            assert idx[c] != held and idx[c] in present
            assert r["candidates"][:3] == ["left", "centre", "right"] and a == region[c], r
        elif r["template"] == "q2_on_top":
            x, y = re.fullmatch(r"is the (\w+) block on top of the (\w+) block \?", q).groups()
            assert x != y and r["candidates"][:2] == ["yes", "no"]
            assert a == ("yes" if (idx[x], idx[y]) in on else "no"), r
        elif r["template"] == "q3_plan":
            steps = re.fullmatch(r"can the plan (.*) be executed \?", q).group(1).split(" , ")
            assert 2 <= len(steps) <= 3 and steps[0].startswith("pick the ")
            plan = [senv.dictionary.id(s) for s in steps]
            assert a == ("yes" if _symbolic_feasible(senv, plan, on, held, present) else "no"), r
        elif r["template"] == "q4_top":
            c = re.fullmatch(r"which block is on top of the (\w+) block stack \?", q).group(1)
            assert [x for x in r["candidates"] if x] == [f"{names[i]} block" for i in sorted(present)]
            assert a == f"{top[c]} block", r
        else:
            assert r["template"] == "q4_count"
            c = re.fullmatch(r"how many blocks are in the (\w+) block stack \?", q).group(1)
            assert r["candidates"] == list(vqa.NUMBERS[:4]) and a == vqa.NUMBERS[count[c] - 1], r
    return seen


@pytest.fixture(scope="module")
def sample(senv):
    return jax.jit(lambda d, k: vqa.sample_questions(senv, d, k, 96))


def test_tamp_labels_on_hand_built_scenes(senv, sample):
    qs = sample(_tower(senv), jax.random.key(0))
    assert qs.tokens.shape == (96, vqa.vqa_spec(senv).question_len) and qs.candidates.shape == (96, 4, 2)
    n = np.asarray(qs.length)
    toks = np.asarray(qs.tokens)
    np.testing.assert_array_equal(n, (toks != 0).sum(-1))  # 0-padded after `length`, no zeros inside
    assert (toks < len(text.VOCAB)).all()
    seen = _check_tamp_labels(
        senv, qs, region={"red": "left", "green": "left", "blue": "left", "yellow": "right"},
        on={(0, 1), (1, 2)}, top={"red": "red", "green": "red", "blue": "red", "yellow": "yellow"},
        count={"red": 3, "green": 3, "blue": 3, "yellow": 1}, held=None, present={0, 1, 2, 3})
    # every template is asked, and the yes/no families are answered both ways (class-balanced)
    assert {("q1_region", ""), ("q4_top", ""), ("q4_count", "")} <= seen
    assert {("q2_on_top", "yes"), ("q2_on_top", "no"), ("q3_plan", "yes"), ("q3_plan", "no")} <= seen
    fam = np.asarray(qs.family)
    assert set(fam.tolist()) == {0, 1, 2, 3} and np.asarray(qs.valid).mean() > 0.9

    # Flat scene, yellow held, blue absent: q1 never asks about them; nothing is stacked and every plan needs a free
    # hand first, so q2, q3 and q4 have one possible answer here and the balanced sampler asks none of them.
    qs = sample(_flat(senv), jax.random.key(1))
    _check_tamp_labels(
        senv, qs, region={"red": "centre", "green": "right"}, on=set(),
        top={"red": "red", "green": "green", "yellow": "yellow"}, count={"red": 1, "green": 1, "yellow": 1},
        held=3, present={0, 1, 3})
    valid, fam = np.asarray(qs.valid), np.asarray(qs.family)
    assert valid[fam == 0].all() and not valid[fam != 0].any() and set(fam.tolist()) == {0, 1, 2, 3}


def test_unbalanced_sampling_asks_everything(senv):
    qs = jax.jit(lambda d, k: vqa.sample_questions(senv, d, k, 32, families=("q2", "q4"), balance=False))(
        _flat(senv), jax.random.key(2))
    assert np.asarray(qs.valid).all()
    assert set(np.asarray(qs.family).tolist()) == {1, 3}
    assert (np.asarray(qs.label)[np.asarray(qs.family) == 1] == vqa.NO).all()


def test_jit_matches_eager_and_vmap_matches_loop(senv, sample):
    datas = [_tower(senv), _flat(senv)]
    keys = jax.random.split(jax.random.key(3), 2)
    eager = vqa.sample_questions(senv, datas[0], keys[0], 96)
    jitted = sample(datas[0], keys[0])
    for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(jitted)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    batch = jax.tree.map(lambda *x: jnp.stack(x), *datas)
    vm = jax.jit(jax.vmap(lambda d, k: vqa.sample_questions(senv, d, k, 96)))(batch, keys)
    for i, d in enumerate(datas):
        one = sample(d, keys[i])
        for a, b in zip(jax.tree.leaves(jax.tree.map(lambda x: x[i], vm)), jax.tree.leaves(one)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# ------------------------------------------------------------------------------------------- manipulation
def _manip_scene(manip):
    """The labels test's scene: red block in the bowl, green cube on the blue block, yellow can standing, white
    can lying, drawer closed."""
    return _put(manip, {0: ((0.0, -0.15, 0.027), UP), 1: ((-0.2, 0.05, 0.018), UP),
                        2: ((-0.2, 0.05, 0.036 + 0.018), UP), 3: ((0.1, -0.15, 0.05), UP),
                        4: ((-0.1, 0.08, 0.016), tuple(layout._Q_LYING))})


def test_manipulation_affordance_and_failure_detection(manip):
    data = _manip_scene(manip)
    d = manip.dictionary
    aff = np.asarray(jax.jit(lambda x: tasks.affordance(x, manip.info, manip.table))(data))
    qs = jax.jit(lambda x, k: vqa.sample_questions(manip, x, k, 48))(data, jax.random.key(4))
    rows = vqa.decode_questions(qs)
    assert {r["family"] for r in rows} == {"affordance"}  # no failure question without an executed skill
    answers = set()
    for r in rows:
        if not r["valid"]:
            continue
        skill = re.fullmatch(r"can the policy (.*) here \?", r["question"]).group(1)
        assert r["candidates"] == ["yes", "no"] and r["answer"] == ("yes" if aff[d.id(skill)] else "no"), r
        answers.add(r["answer"])
    assert answers == {"yes", "no"}
    known = {"knock the yellow can over": "yes", "place the yellow can upright": "no", "open the drawer": "yes",
             "close the drawer": "no", "pick the blue block": "no", "pick the green cube": "yes"}
    for skill, want in known.items():
        assert ("yes" if aff[d.id(skill)] else "no") == want

    # Failure detection asks about the executed skill, answered by the step's skill_success.
    fn = jax.jit(lambda s, a, k: vqa.sample_questions(manip, s, k, 8, last_action=a))
    act = d.id("open the drawer")
    for ok in (True, False):
        st = State(pipeline_state=data, obs=jnp.zeros(()), reward=jnp.float32(0), done=jnp.float32(0), metrics={},
                   info={"skill_success": jnp.bool_(ok)})
        rows = vqa.decode_questions(fn(st, jnp.int32(act), jax.random.key(5)))
        fd = [r for r in rows if r["family"] == "failure_detection"]
        assert fd and len(fd) < len(rows)  # both families drawn
        for r in fd:
            assert r["question"] == "was open the drawer executed successfully ?" and r["valid"]
            assert r["answer"] == ("yes" if ok else "no")


# ----------------------------------------------------------------------------------------------- answering
class _BiasVLM:
    """A stand-in VLM whose next-token logits are one fixed vector at every position (hand-set scoring)."""

    def __init__(self, bias):
        self.bias = jnp.asarray(bias, jnp.float32)
        self.config = get_preset("tiny", vit={"image_size": S}, lm={"vocab_size": SPACE.vocab_size})

    def apply(self, variables, *args, method=None, **kw):
        if method is VLM.image_features:
            return jnp.zeros((args[0].shape[0], 1, 1))
        if method is VLM.logits_from_features:
            tokens = args[1]
            return jnp.broadcast_to(self.bias, tokens.shape + self.bias.shape), None
        raise AssertionError(method)


def test_answer_with_hand_set_scoring(senv, sample):
    bias = np.zeros(SPACE.vocab_size, np.float32)
    for w, v in (("no", 4.0), ("centre", 4.0), ("blue", 6.0), ("yellow", 3.0), ("two", 5.0)):
        bias[text.tok(w)] = v
    model = _BiasVLM(bias)
    image = jnp.zeros((S, S, 3), jnp.uint8)
    logp = jax.nn.log_softmax(jnp.asarray(bias))
    for data, top_pick in ((_tower(senv), 2), (_flat(senv), 3)):  # blue favoured, but absent in the flat scene
        qs = sample(data, jax.random.key(6))
        scores = np.asarray(jax.jit(lambda q: vqa.candidate_scores(model, {}, SPACE, image, q))(qs))
        pred = np.asarray(jax.jit(lambda q: vqa.answer(model, {}, SPACE, image, q))(qs))
        cand, clen, tpl = np.asarray(qs.candidates), np.asarray(qs.candidate_len), np.asarray(qs.template)
        assert np.isneginf(scores[clen == 0]).all() and np.isfinite(scores[clen > 0]).all()
        eos = SPACE.id("<eos>")
        i, c = np.nonzero(clen)
        want = [sum(float(logp[t]) for t in cand[a, b, : clen[a, b]]) + float(logp[eos]) for a, b in zip(i, c)]
        np.testing.assert_allclose(scores[i, c], want, rtol=1e-5)
        expect = {0: 1, 1: vqa.NO, 2: vqa.NO, 3: top_pick, 4: 1}  # centre, no, no, blue/yellow, "two"
        np.testing.assert_array_equal(pred, [expect[t] for t in tpl])


def _tiny_vlm(key=0):
    cfg = get_preset("tiny", vit={"image_size": S, "patch_size": 4}, lm={"vocab_size": SPACE.vocab_size})
    return init_vlm(cfg, jax.random.key(key))


def test_answer_matches_brute_force_reference(senv, sample):
    model, params = _tiny_vlm(1)
    qs = jax.tree.map(lambda x: x[:12], sample(_tower(senv), jax.random.key(7)))
    image = jax.random.randint(jax.random.key(8), (S, S, 3), 0, 255).astype(jnp.uint8)
    pred = np.asarray(jax.jit(lambda p, q: vqa.answer(model, p, SPACE, image, q))(params, qs))

    @jax.jit
    def reference(p, q, c):  # one candidate, scored by the full model on its own sequence
        ex = vqa.vqa_example(SPACE, image, q, answer_index=c)
        logits = model.apply({"params": p}, ex.image[None], ex.tokens[None], ex.attention[None])
        return losses.sequence_logprobs(logits, ex.tokens[None], ex.response[None])[0]

    ref = np.zeros(12, int)
    for i in range(12):
        q = jax.tree.map(lambda x: x[i], qs)
        lp = [float(reference(params, q, c)) if int(q.candidate_len[c]) else -np.inf
              for c in range(qs.candidates.shape[1])]
        ref[i] = int(np.argmax(lp))
    np.testing.assert_array_equal(pred, ref)
    assert len(set(ref.tolist())) > 1  # a random VLM does not answer everything the same


def test_vqa_example_layout(senv, sample):
    q = jax.tree.map(lambda x: x[0], sample(_tower(senv), jax.random.key(9)))
    ex = vqa.vqa_example(SPACE, jnp.zeros((S, S, 3), jnp.uint8), q)
    n = int(q.length)
    la = int(q.candidate_len[q.label])
    toks = np.asarray(ex.tokens)
    assert toks.shape == (vqa.vqa_spec(senv).seq_len,)
    assert toks[:2].tolist() == [SPACE.id("<bos>"), SPACE.id("<task>")] and toks[n + 2] == SPACE.id("<act>")
    np.testing.assert_array_equal(toks[2 : n + 2], np.asarray(q.tokens)[:n])
    np.testing.assert_array_equal(toks[n + 3 : n + 3 + la], np.asarray(q.candidates)[q.label, :la])
    assert toks[n + 3 + la] == SPACE.id("<eos>") and not toks[n + 4 + la :].any()
    np.testing.assert_array_equal(np.nonzero(np.asarray(ex.response))[0], np.arange(n + 3, n + 4 + la))
    assert int(np.asarray(ex.attention).sum()) == n + 4 + la
    p, a = vqa.vqa_prompt(SPACE, q.tokens, q.length)
    assert int(np.asarray(p)[-1]) == SPACE.id("<act>") and int(np.asarray(a).sum()) == n + 3


def test_accuracy_by_family_counts():
    q = vqa.Questions(family=jnp.array([0, 0, 1, 1, 1, 3]), template=jnp.zeros(6, jnp.int32),
                      tokens=jnp.zeros((6, 2), jnp.int32), length=jnp.ones(6, jnp.int32),
                      candidates=jnp.zeros((6, 2, 1), jnp.int32), candidate_len=jnp.ones((6, 2), jnp.int32),
                      label=jnp.array([0, 1, 1, 0, 1, 0]), valid=jnp.array([True, True, True, True, False, False]))
    acc = jax.jit(lambda p: vqa.accuracy_by_family(p, q, vqa.DOMAIN_FAMILIES["tamp"]))(jnp.array([0, 0, 1, 1, 1, 0]))
    assert float(acc["q1"]) == 0.5 and float(acc["q2"]) == 0.5  # the invalid q2 (right) does not count
    assert np.isnan(float(acc["q3"])) and np.isnan(float(acc["q4"]))  # no valid question


# --------------------------------------------------------------------------------------------- learning
def test_tiny_vlm_fits_vqa_examples(senv):
    """A tiny VLM trained for 100 steps on `vqa_dataset` examples: held-out q1 accuracy rises from the untrained
    model's to at least the best constant answer's. (Grounding the answer in pixels takes far longer than a test:
    in 800 steps the tiny preset at 32 px stayed at the majority answer even with one block in the scene.)"""
    fams = ("q1",)
    train = vqa.vqa_dataset(senv, jax.random.key(10), 128, 8, families=fams, chunk=128)
    test = vqa.vqa_dataset(senv, jax.random.key(11), 128, 8, families=fams, chunk=128)  # same compiled program
    assert train.image.shape == (128, S, S, 3) and train.questions.tokens.shape[:2] == (128, 8)
    assert np.asarray(train.image).std() > 5 and not np.array_equal(np.asarray(train.image), np.asarray(test.image))
    ex, valid = vqa.vqa_examples(SPACE, train)
    model, params = _tiny_vlm(2)
    tx = optax.adam(3e-3)

    def loss_fn(p, b):
        logits = model.apply({"params": p}, b.image, b.tokens, b.attention)
        return losses.token_cross_entropy(logits, b.tokens, b.response & b.attention, shift=True)

    @run_jit  # 100 steps: XLA's optimisations on
    def step(p, o, k):
        idx = jax.random.choice(k, valid.shape[0], (64,), p=valid / valid.sum())
        loss, g = jax.value_and_grad(loss_fn)(p, jax.tree.map(lambda x: x[idx], ex))
        u, o = tx.update(g, o, p)
        return optax.apply_updates(p, u), o, loss

    acc = jax.jit(lambda p: vqa.batch_accuracy(model, p, SPACE, test, fams)["q1"])
    before = float(acc(params))
    opt = tx.init(params)
    for i in range(100):
        params, opt, _ = step(params, opt, jax.random.key(100 + i))
    after = float(acc(params))
    labels = np.asarray(test.questions.label)[np.asarray(test.questions.valid)]
    prior = np.bincount(labels, minlength=3).max() / len(labels)  # the best constant answer (centre)
    assert after >= prior - 0.02 and after > before + 0.05, (before, after, prior)


# ------------------------------------------------------------------------------------------------ errors
def test_bad_inputs(senv, manip, sample):
    data = _tower(senv)
    with pytest.raises(ValueError, match="positive int"):
        vqa.sample_questions(senv, data, jax.random.key(0), 0)
    with pytest.raises(ValueError, match="asks"):
        vqa.sample_questions(senv, data, jax.random.key(0), 4, families=("affordance",))
    with pytest.raises(ValueError, match="last_action"):
        vqa.sample_questions(manip, _manip_scene(manip), jax.random.key(0), 4,
                             families=("affordance", "failure_detection"))
    with pytest.raises(ValueError, match="domains"):
        vqa.vqa_spec(tabletop.make_skill_env("push", image_size=S))
    qs = sample(data, jax.random.key(0))
    model, params = _tiny_vlm(0)
    with pytest.raises(ValueError, match="ViT takes"):
        vqa.answer(model, params, SPACE, jnp.zeros((16, 16, 3), jnp.uint8), qs)
    with pytest.raises(ValueError, match="one scene"):
        vqa.answer(model, params, SPACE, jnp.zeros((S, S, 3), jnp.uint8), jax.tree.map(lambda x: x[None], qs))
    with pytest.raises(ValueError, match="env_vocab"):
        vqa.answer(model, params, TokenSpace(env_vocab=10), jnp.zeros((S, S, 3), jnp.uint8), qs)
    with pytest.raises(ValueError, match="one question"):
        vqa.vqa_example(SPACE, jnp.zeros((S, S, 3), jnp.uint8), qs)
    with pytest.raises(ValueError, match="num_scenes"):
        vqa.vqa_batch(senv, jax.random.key(0), 0, 4)
