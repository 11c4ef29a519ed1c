"""Embodied VQA's questions on the MJX tabletop domains: sampled from the physics state, with candidate answers.

The question families of the paper's Table 2 (TAMP) and Table 4 (manipulation), their labels read from physics
(`envs.tabletop.tasks`, and the skill environment's `info["skill_success"]`):

    q1  object-table relation    "where is the red block on the table ?"               left / centre / right
    q2  object-object relation   "is the red block on top of the blue block ?"         yes / no
    q3  plan feasibility         "can the plan pick the red block , place the red block on the blue block be
                                  executed ?"                                          yes / no (tasks.q3_feasible)
    q4  stack structure          "which block is on top of the red block stack ?"      a block name
                                 "how many blocks are in the red block stack ?"        one ... eight
    affordance                   "can the policy open the drawer here ?"               yes / no (tasks.affordance)
    failure_detection            "was open the drawer executed successfully ?"         yes / no (after the skill ran)

Texts are tabletop vocabulary tokens (`envs.tabletop.text`); skills are named by their action-dictionary texts.
Everything is shape-static and jittable for one environment (vmap over environments).

Decisions:
* **Closed-set questions**: every question carries its candidate answers (`candidates int32[C, La]`,
  `candidate_len int32[C]`, 0 = no candidate) and the index of the correct one (`agents.vqa` scores them). q4's
  "which block" candidates are the blocks on the table (absent ones are no candidates); its count candidates are
  one..N.
* **Class-balanced sampling** (`balance=True`, the default), as CLEVR and VQA v2 balance answers so that a prior
  cannot score: for the yes/no families the answer is drawn first (yes or no with equal probability), then the
  arguments among those with that answer; q4 draws blocks of stacks of two or more and single blocks equally often.
  A question is asked (`valid`) only in scenes where both classes occur: a scene without stacks asks no q2 or q4,
  so over a dataset each yes/no family is answered yes half of the time (chance = 50%). q1 is uniform over the
  objects on the table (held objects are not asked about). `balance=False` asks every question the scene allows.
  Ask for more questions than needed, and mask by `valid` (training and accuracy do).
* **Failure detection** asks about the skill that was just executed (`last_action`), on the image after it, with
  the label `state.info["skill_success"]` (an impossible skill that did nothing is a failure).
* q3's plans are drawn from three templates over the objects in the scene: `pick X , place X on Y`,
  `pick X , place X on the table R`, `pick X , place X on Y , pick Z`.

    qs = sample_questions(senv, state, key, n=8)          # one environment's state; vmap for a batch
    decode_questions(qs)                                  # host: their texts, candidates and answers
"""

from __future__ import annotations

import dataclasses
import weakref

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State
from flax import struct

from emac_jax.agents.tokens import pack
from emac_jax.envs.tabletop import physics, skills, tasks, text

__all__ = ["FAMILIES", "DOMAIN_FAMILIES", "TEMPLATES", "YES", "NO", "NUMBERS", "Questions", "VQABatch", "VQASpec",
           "vqa_spec", "vqa_families", "sample_questions", "decode_questions"]

FAMILIES = ("q1", "q2", "q3", "q4", "affordance", "failure_detection")
DOMAIN_FAMILIES = {"tamp": FAMILIES[:4], "manipulation": FAMILIES[4:]}
TEMPLATES = ("q1_region", "q2_on_top", "q3_plan", "q4_top", "q4_count", "affordance", "failure")
_TEMPLATE_FAMILY = (0, 1, 2, 3, 3, 4, 5)
_DOMAIN_TEMPLATES = {"tamp": (0, 1, 2, 3, 4), "manipulation": (5, 6)}
YES, NO = 0, 1  # candidate order of the yes/no families
NUMBERS = ("one", "two", "three", "four", "five", "six", "seven", "eight")
PLAN_LEN = 3  # q3 plans: at most three skills
PLAN_DRAWS = 16  # q3: random plans drawn per question, one kept (balanced by feasibility)
_U_FIXED = 8  # uniforms per question for the argument choices (then the plans', then family and template)

_W = {  # constant question pieces
    "q1": ("where is the", "on the table ?"),
    "q2": ("is the", "on top of the", "?"),
    "q3": ("can the plan", ",", "be executed ?"),
    "q4_top": ("which block is on top of the", "stack ?"),
    "q4_count": ("how many blocks are in the", "stack ?"),
    "affordance": ("can the policy", "here ?"),
    "failure": ("was", "executed successfully ?"),
}


@struct.dataclass
class Questions:
    """`n` questions about one scene (leading axes added under vmap: `[B, n, ...]`).

    Attributes:
      family: int32[n] index into `FAMILIES`. template: int32[n] index into `TEMPLATES`.
      tokens: int32[n, Lq] question tokens (tabletop vocabulary, 0-padded); length: int32[n].
      candidates: int32[n, C, La] candidate answers, 0-padded; candidate_len: int32[n, C] (0: not a candidate).
      label: int32[n] index of the correct candidate.
      valid: bool[n] the question could be formed in this scene (e.g. q2 needs two objects on the table).
    """

    family: jax.Array
    template: jax.Array
    tokens: jax.Array
    length: jax.Array
    candidates: jax.Array
    candidate_len: jax.Array
    label: jax.Array
    valid: jax.Array


@struct.dataclass
class VQABatch:
    """Question-answer data: image uint8[B, S, S, 3] (the scene the questions ask about) and `Questions[B, n]`."""

    image: jax.Array
    questions: Questions


@dataclasses.dataclass(frozen=True)
class VQASpec:
    """Static shapes of a skill environment's questions (hashable).

    Attributes: domain; question_len Lq; num_candidates C; answer_len La; num_actions A; num_objects N.
    """

    domain: str
    question_len: int
    num_candidates: int
    answer_len: int
    num_actions: int
    num_objects: int

    @property
    def seq_len(self) -> int:
        """T of `vqa_example`: `<bos> <task>` + Lq + `<act>` + La + `<eos>`."""
        return self.question_len + self.answer_len + 4


@dataclasses.dataclass(frozen=True)
class _Tables:
    spec: VQASpec
    names: np.ndarray  # int32[N, 2] colour, kind
    cmd: np.ndarray  # int32[A, Kc] dictionary texts
    cmd_len: np.ndarray  # int32[A]
    lut: np.ndarray  # int32[len(KINDS), N, max(N, 4)] dictionary id of (kind, a, b), -1 if none
    pieces: dict


def _enc(s: str) -> np.ndarray:
    return text.encode(s)


_TABLES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # senv -> its _Tables (dropped with the env)


def _tables(senv) -> _Tables:
    """The question tables of `senv`, built once per env."""
    cached = _TABLES.get(senv)
    if cached is not None:
        return cached
    domain = senv.domain
    if domain not in DOMAIN_FAMILIES:
        raise ValueError(f"embodied VQA is defined for the domains {sorted(DOMAIN_FAMILIES)} (Tables 2 and 4), not "
                         f"{domain!r}; make the skill env with make_skill_env('tamp') or ('manipulation').")
    info = senv.info
    n = info.num_objects
    names = np.array([[text.tok(o.colour), text.tok(o.kind)] for o in info.spec.objects], np.int32)
    rows = [_enc(t) for t in senv.dictionary.texts]
    kc = max(len(r) for r in rows)
    cmd = np.stack([np.pad(r, (0, kc - len(r))) for r in rows]).astype(np.int32)
    cmd_len = np.array([len(r) for r in rows], np.int32)
    lut = -np.ones((len(skills.KINDS), n, max(n, 4)), np.int32)
    for idx, (k, a, b) in enumerate(senv.dictionary.table):
        lut[k, a, b] = idx
    pieces = {k: tuple(_enc(s) for s in v) for k, v in _W.items()}
    width = lambda key: sum(len(p) for p in pieces[key])  # noqa: E731
    if domain == "tamp":
        kinds = senv.dictionary.table[:, 0]
        pick = cmd_len[kinds == skills.K["pick"]].max()
        place = cmd_len[(kinds == skills.K["place_on"]) | (kinds == skills.K["place_table"])].max()
        q_len = max(width("q1") + 2, width("q2") + 4, width("q4_top") + 2, width("q4_count") + 2,
                    width("q3") + len(pieces["q3"][1]) + 2 * int(pick) + int(place))
        c, la = max(3, n), 2
    else:
        q_len = max(width("affordance"), width("failure")) + int(cmd_len.max())
        c, la = 2, 1
    spec = VQASpec(domain=domain, question_len=int(q_len), num_candidates=int(c), answer_len=la,
                   num_actions=senv.num_actions, num_objects=n)
    tables = _Tables(spec=spec, names=names, cmd=cmd, cmd_len=cmd_len, lut=lut, pieces=pieces)
    _TABLES[senv] = tables
    return tables


def vqa_spec(senv) -> VQASpec:
    """The static shapes of `senv`'s questions (a tabletop `SkillEnv` of domain `tamp` or `manipulation`)."""
    return _tables(senv).spec


def vqa_families(senv, families=None) -> tuple[str, ...]:
    """The families `senv`'s questions are drawn from: `families` (names, checked against the domain's
    `DOMAIN_FAMILIES`), or all of the domain's when None. Raises a ValueError on a name the domain does not ask."""
    domain = _tables(senv).spec.domain
    allowed = DOMAIN_FAMILIES[domain]
    if families is None:
        return allowed
    families = tuple(families)
    bad = [f for f in families if f not in allowed]
    if bad or not families:
        raise ValueError(f"families={families!r}: the {domain!r} domain asks {allowed}; pick a non-empty subset.")
    return families


# ------------------------------------------------------------------------------------------------ sampling
def _answers(tab: _Tables, words) -> tuple[np.ndarray, np.ndarray]:
    """Candidate table int32[C, La] and lengths int32[C] of one-token answers (rest: no candidate)."""
    s = tab.spec
    cand = np.zeros((s.num_candidates, s.answer_len), np.int32)
    lens = np.zeros((s.num_candidates,), np.int32)
    for i, w in enumerate(words):
        cand[i, 0], lens[i] = text.tok(w), 1
    return cand, lens


def _pick(u, mask):
    """int32[]: a uniform draw among the True entries of `mask` (bool[M]) from `u` ~ U[0, 1) (0 when none)."""
    cnt = jnp.sum(mask)
    j = jnp.minimum(jnp.floor(u * cnt), jnp.maximum(cnt - 1, 0))
    return jnp.argmax(jnp.cumsum(mask) > j).astype(jnp.int32)


def _choose(u, valid, label, balance: bool):
    """A uniformly drawn index among `valid` (bool[M]) from `u` float32[2] ~ U[0, 1): (int32[], ok bool[]). With
    `balance`, the class of the bool `label` is drawn first (each with probability 1/2) and the index within it;
    `ok` (the question is asked) then needs both classes among the valid members, so that a dataset's answers are
    balanced (scenes where only one answer is possible ask nothing of this kind). Without `balance`, `ok` is
    `any(valid)`."""
    pool, ok = valid, jnp.any(valid)
    if balance:
        pool = valid & (label == (u[0] < 0.5))
        ok = jnp.any(valid & label) & jnp.any(valid & ~label)
    return _pick(u[1], pool), ok


def _scene(senv, data):
    info = senv.info
    pres = physics.present(data, info)
    held = physics.held_object(data, info)
    top, count = tasks.q4_stack(data, info)
    return dict(pres=pres, held=held, table_obj=pres & (jnp.arange(info.num_objects) != held),
                region=tasks.q1_region(data, info), on=tasks.q2_on_top(data, info), top=top, count=count)


def _tamp_templates(senv, tab: _Tables, data, sc, u, balance, fams):
    """{template id: (tokens int32[Lq], len, label, valid, cand int32[C, La], cand_len int32[C])} for the TAMP
    templates of the families `fams` (q1, q2, q3, q4_top, q4_count), from the uniforms `u`."""
    s, info = tab.spec, senv.info
    n, lq = s.num_objects, s.question_len
    names = jnp.asarray(tab.names)
    P = tab.pieces
    obj = sc["table_obj"]
    yn, yn_len = (jnp.asarray(x) for x in _answers(tab, ("yes", "no")))
    out = {}
    if "q1" in fams:  # where is the X on the table ?
        a, a_ok = _choose(u[0:2], obj, jnp.zeros(n, bool), False)
        tok, ln, _ = pack([(P["q1"][0], None), (names[a], None), (P["q1"][1], None)], lq)
        cand, clen = _answers(tab, ("left", "centre", "right"))
        out[0] = (tok, ln, sc["region"][a], a_ok, jnp.asarray(cand), jnp.asarray(clen))
    if "q2" in fams:  # is the X on top of the Y ?
        pair_ok = (obj[:, None] & obj[None, :] & ~jnp.eye(n, dtype=bool)).reshape(-1)
        ij, ij_ok = _choose(u[2:4], pair_ok, sc["on"].reshape(-1), balance)
        i, j = ij // n, ij % n
        tok, ln, _ = pack([(P["q2"][0], None), (names[i], None), (P["q2"][1], None), (names[j], None),
                           (P["q2"][2], None)], lq)
        out[1] = (tok, ln, jnp.where(sc["on"][i, j], YES, NO), ij_ok, yn, yn_len)
    if "q3" in fams:  # can the plan <p0> , <p1> [, <p2>] be executed ?
        draws = u[_U_FIXED : _U_FIXED + 5 * PLAN_DRAWS].reshape(PLAN_DRAWS, 5)
        plans, plan_ok = jax.vmap(lambda v: _draw_plan(tab, sc, v))(draws)
        feasible = jax.vmap(lambda p: tasks.q3_feasible(data, info, senv.table, p))(plans)
        m, m_ok = _choose(u[4:6], plan_ok, feasible, balance)
        plan = plans[m]
        cmd, cmd_len = jnp.asarray(tab.cmd), jnp.asarray(tab.cmd_len)
        live2 = (plan[2] >= 0).astype(jnp.int32)
        last = jnp.maximum(plan[2], 0)
        tok, ln, _ = pack([(P["q3"][0], None), (cmd[plan[0]], cmd_len[plan[0]]), (P["q3"][1], None),
                           (cmd[plan[1]], cmd_len[plan[1]]), (P["q3"][1], live2), (cmd[last], cmd_len[last] * live2),
                           (P["q3"][2], None)], lq)
        out[2] = (tok, ln, jnp.where(feasible[m], YES, NO), m_ok, yn, yn_len)
    if "q4" in fams:  # which block is on top of the X stack ? / how many blocks are in the X stack ?
        b, b_ok = _choose(u[6:8], obj, sc["count"] >= 2, balance)
        tok, ln, _ = pack([(P["q4_top"][0], None), (names[b], None), (P["q4_top"][1], None)], lq)
        cand = jnp.zeros((s.num_candidates, s.answer_len), jnp.int32).at[:n].set(names)
        clen = jnp.zeros(s.num_candidates, jnp.int32).at[:n].set(jnp.where(sc["pres"], 2, 0))
        out[3] = (tok, ln, sc["top"][b], b_ok, cand, clen)
        tok, ln, _ = pack([(P["q4_count"][0], None), (names[b], None), (P["q4_count"][1], None)], lq)
        cand, clen = _answers(tab, NUMBERS[:n])
        out[4] = (tok, ln, jnp.clip(sc["count"][b] - 1, 0, n - 1), b_ok, jnp.asarray(cand), jnp.asarray(clen))
    return out


def _draw_plan(tab: _Tables, sc, u):
    """One random q3 plan int32[PLAN_LEN] (-1 padded) over the objects in the scene, from `u` float32[5] ~ U[0, 1),
    and whether it is well formed."""
    n = tab.spec.num_objects
    lut = jnp.asarray(tab.lut)
    pres = sc["pres"]
    t = jnp.minimum(jnp.floor(u[0] * 3), 2).astype(jnp.int32)
    x = _pick(u[1], pres)
    y = _pick(u[2], pres & (jnp.arange(n) != x))
    z = _pick(u[3], pres)
    r = jnp.minimum(jnp.floor(u[4] * 3), 2).astype(jnp.int32)
    K = skills.K
    second = jnp.where(t == 1, lut[K["place_table"], x, r], lut[K["place_on"], x, y])
    third = jnp.where(t == 2, lut[K["pick"], z, 0], -1)
    plan = jnp.stack([lut[K["pick"], x, 0], second, third]).astype(jnp.int32)
    ok = pres[x] & ((t == 1) | (pres[y] & (x != y))) & ((t != 2) | pres[z]) & jnp.all(plan[:2] >= 0)
    return plan, ok


def _manip_scene(senv, data):
    table = senv.table
    pres = physics.present(data, senv.info)
    K = skills.K
    drawer_only = (table[:, 0] == K["open"]) | (table[:, 0] == K["close"])
    two = table[:, 0] == K["move_near"]
    args_ok = drawer_only | (pres[table[:, 1]] & jnp.where(two, pres[table[:, 2]], True))
    return dict(args_ok=args_ok, aff=tasks.affordance(data, senv.info, table))


def _manip_templates(tab: _Tables, sc, state_info, last_action, u, balance, fams):
    """{template id: (tokens int32[Lq], len, label, valid, cand, cand_len)} for affordance / failure detection."""
    lq = tab.spec.question_len
    P = tab.pieces
    cmd, cmd_len = jnp.asarray(tab.cmd), jnp.asarray(tab.cmd_len)
    yn, yn_len = (jnp.asarray(x) for x in _answers(tab, ("yes", "no")))
    out = {}
    if "affordance" in fams:  # can the policy <skill> here ?
        aff = sc["aff"]
        k, k_ok = _choose(u[0:2], sc["args_ok"], aff, balance)
        tok, ln, _ = pack([(P["affordance"][0], None), (cmd[k], cmd_len[k]), (P["affordance"][1], None)], lq)
        out[5] = (tok, ln, jnp.where(aff[k], YES, NO), k_ok, yn, yn_len)
    if "failure_detection" in fams:  # was <skill> executed successfully ?
        a = jnp.clip(jnp.asarray(last_action, jnp.int32), 0, tab.spec.num_actions - 1)
        ok = jnp.asarray(state_info["skill_success"], bool)
        tok, ln, _ = pack([(P["failure"][0], None), (cmd[a], cmd_len[a]), (P["failure"][1], None)], lq)
        out[6] = (tok, ln, jnp.where(ok, YES, NO), jnp.asarray(last_action) >= 0, yn, yn_len)
    return out


def sample_questions(senv, state, key: jax.Array, n: int, *, families=None, last_action=None,
                     balance: bool = True) -> Questions:
    """`n` questions about one scene, with candidate answers and labels from its physics state (jittable).

    Args:
      senv: a tabletop `SkillEnv` of domain `tamp` (q1-q4) or `manipulation` (affordance, failure_detection).
      state: the skill env's `State` (or its `mjx.Data` when no failure-detection question is asked).
      key: PRNG key. n: questions (static).
      families: names of `DOMAIN_FAMILIES[domain]` to draw from, uniformly (default: all of the domain's; for
        manipulation without `last_action`, affordance only).
      last_action: int32[] the dictionary id of the skill that produced `state` (failure detection asks whether it
        succeeded, from `state.info["skill_success"]`).
      balance: class-balanced sampling (see the module docstring).

    Returns:
      `Questions` with leading axis n.
    """
    tab = _tables(senv)
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"sample_questions: n={n!r} must be a positive int (questions per scene).")
    if families is None and tab.spec.domain == "manipulation" and last_action is None:
        families = ("affordance",)
    fams = vqa_families(senv, families)
    need_failure = "failure_detection" in fams
    is_state = isinstance(state, State)
    if need_failure and (last_action is None or not is_state):
        raise ValueError("sample_questions: failure_detection asks about the skill just executed: pass the skill "
                         "env's State after `step` and `last_action=` the dictionary id it executed (or leave "
                         "failure_detection out of `families`).")
    data = state.pipeline_state if is_state else state
    domain = tab.spec.domain
    tpls = tuple(t for t in _DOMAIN_TEMPLATES[domain] if FAMILIES[_TEMPLATE_FAMILY[t]] in fams)
    if domain == "tamp":
        scene = _scene(senv, data)
    else:
        scene = _manip_scene(senv, data) if "affordance" in fams else {}

    def one(u):
        if domain == "tamp":
            outs = _tamp_templates(senv, tab, data, scene, u, balance, fams)
        else:
            outs = _manip_templates(tab, scene, state.info if is_state else {}, last_action, u, balance, fams)
        outs = [outs[t] for t in tpls]
        fam = jnp.asarray([FAMILIES.index(f) for f in fams])[_pick(u[-1], jnp.ones(len(fams), bool))]
        # the family's template (q4: "which block" or "how many", equally often)
        fam_of = jnp.asarray([_TEMPLATE_FAMILY[t] for t in tpls])
        first = jnp.argmax(fam_of == fam)
        pick = jnp.where(jnp.sum(fam_of == fam) > 1, first + (u[-2] < 0.5).astype(jnp.int32), first)
        tok, ln, lab, ok, cand, clen = (jnp.stack([o[f] for o in outs])[pick] for f in range(6))
        return Questions(family=fam.astype(jnp.int32), template=jnp.asarray(tpls, jnp.int32)[pick],
                         tokens=tok.astype(jnp.int32), length=ln.astype(jnp.int32), candidates=cand.astype(jnp.int32),
                         candidate_len=clen.astype(jnp.int32), label=lab.astype(jnp.int32), valid=ok.astype(bool))

    # One uniform draw per question feeds every choice (one PRNG call: cheaper to compile than many).
    width = _U_FIXED + 2 + (5 * PLAN_DRAWS if domain == "tamp" else 0)
    return jax.vmap(one)(jax.random.uniform(key, (n, width)))


def decode_questions(questions: Questions) -> list[dict]:
    """Host-side text of one scene's questions `[n]`: dicts with family, question, candidates, answer, valid."""
    q = jax.tree.map(np.asarray, questions)
    if q.tokens.ndim != 2:
        raise ValueError(f"decode_questions: questions of shape {q.tokens.shape}; expected one scene's [n, Lq].")
    out = []
    for i in range(q.tokens.shape[0]):
        cands = [text.decode(q.candidates[i, c], q.candidate_len[i, c]) if q.candidate_len[i, c] else None
                 for c in range(q.candidates.shape[1])]
        out.append(dict(family=FAMILIES[q.family[i]], template=TEMPLATES[q.template[i]],
                        question=text.decode(q.tokens[i], q.length[i]), candidates=cands,
                        answer=cands[q.label[i]], label=int(q.label[i]), valid=bool(q.valid[i])))
    return out
