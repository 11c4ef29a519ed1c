"""Embodied question answering on the MJX tabletop domains: questions from the physics state, answers from pixels.

The question families of the paper's Table 2 (TAMP: q1 object-table relation, q2 object-object relation, q3 plan
feasibility, q4 stack structure) and Table 4 (manipulation: affordance, failure detection), their sampling with
candidate answers and labels read from physics, are `agents.vqa_questions` (its names are exported here too).
This module prompts the VLM with them, scores the candidates and measures accuracy. Everything is shape-static and
jittable for one environment (vmap over environments).

Decisions:
* **Closed-set answering**, as VQA accuracy is usually scored: every question carries its candidate answers
  (`candidates int32[C, La]`, `candidate_len int32[C]`, 0 = no candidate) and the index of the correct one;
  `answer` picks the candidate whose `answer <eos>` the VLM gives the highest sequence log-probability. q4's "which
  block" candidates are the blocks on the table (absent ones are no candidates); its count candidates are one..N.
* **Class-balanced sampling** (`balance=True`, the default; see `agents.vqa_questions`): over a dataset each yes/no
  family is answered yes half of the time (chance = 50%). Ask for more questions than needed, and mask by `valid`
  (training and accuracy do).

Prompt and scored sequence in the agents' `TokenSpace` (environment ids pass through):

    prompt    <bos> <task> question <act>
    response  answer <eos>

`vqa_example` gives the training sequence (a `policy.SequenceExample`, right-padded, `response` True on the answer
and its `<eos>`); `vqa_dataset` makes question-answer data for the VLM's alignment (stage B).

    qs = sample_questions(senv, state, key, n=8)          # one environment's state; vmap for a batch
    pred = answer(model, params, space, state.obs.image, qs)   # int32[8]; correct where pred == qs.label
    acc = jax.jit(lambda p, k: vqa_accuracy(model, p, space, senv, k, num_scenes=64, per_scene=8))(params, key)
"""

from __future__ import annotations

import weakref

import jax
import jax.numpy as jnp

from emac_jax.agents.policy import SequenceExample
from emac_jax.agents.tokens import TokenSpace, pack
from emac_jax.agents.vqa_questions import (DOMAIN_FAMILIES, FAMILIES, NO, NUMBERS, TEMPLATES, YES, Questions,
                                           VQABatch, VQASpec, decode_questions, sample_questions, vqa_families,
                                           vqa_spec)
from emac_jax.envs.tabletop import text
from emac_jax.nn.vlm import VLM, vlm_sequence_logprobs

__all__ = ["FAMILIES", "DOMAIN_FAMILIES", "TEMPLATES", "YES", "NO", "NUMBERS", "Questions", "VQABatch", "VQASpec",
           "vqa_spec", "vqa_families", "sample_questions", "vqa_prompt", "vqa_sequence", "vqa_example", "vqa_examples",
           "candidate_scores", "answer", "accuracy_by_family", "batch_accuracy", "vqa_batch", "vqa_accuracy",
           "vqa_dataset", "compile_vqa_dataset", "decode_questions"]


# ---------------------------------------------------------------------------------------- prompt and score
def _check_space(fn, space: TokenSpace):
    if space.env_vocab < len(text.VOCAB):
        raise ValueError(f"{fn}: space.env_vocab={space.env_vocab} < {len(text.VOCAB)} tabletop words; build the "
                         "space as TokenSpace(env_vocab=len(envs.tabletop.text.VOCAB)).")


def vqa_prompt(space: TokenSpace, tokens: jax.Array, length: jax.Array, *, left_pad: bool = True
               ) -> tuple[jax.Array, jax.Array]:
    """The prompt `<bos> <task> question <act>` of one question (tokens int32[Lq], length int32[]), for generation.

    Returns (tokens int32[Lq + 3], attention bool[Lq + 3]), padding first when `left_pad` (else last)."""
    _check_space("vqa_prompt", space)
    if tokens.ndim != 1:
        raise ValueError(f"vqa_prompt: `tokens` has shape {tokens.shape}; expected one question int32[Lq] (vmap "
                         "for batches).")
    p = tokens.shape[0] + 3
    toks, n, _ = pack([(space.ids("<bos>", "<task>"), None), (tokens, length), (space.ids("<act>"), None)], p)
    attn = jnp.arange(p) < n
    if left_pad:
        toks, attn = jnp.roll(toks, p - n), jnp.roll(attn, p - n)
    return toks, attn


def vqa_sequence(space: TokenSpace, q_tokens, q_len, a_tokens, a_len):
    """One question's scored sequence, right-padded `[<bos> <task> q <act> a <eos>]` of T = Lq + La + 4:
    (tokens int32[T], attention bool[T], response bool[T], True on the answer and its `<eos>`)."""
    t = q_tokens.shape[0] + a_tokens.shape[0] + 4
    pieces = [(space.ids("<bos>", "<task>"), None), (q_tokens, q_len), (space.ids("<act>"), None),
              (a_tokens, a_len), (space.ids("<eos>"), None)]
    toks, n, _ = pack(pieces, t)
    pos = jnp.arange(t)
    return toks, pos < n, (pos >= q_len + 3) & (pos < n)


def vqa_example(space: TokenSpace, image: jax.Array, questions: Questions, *, answer_index=None) -> SequenceExample:
    """One training sequence: `<bos> <task> question <act>` + the correct answer (or candidate `answer_index`)
    + `<eos>`, the response mask on the answer and its `<eos>`.

    Args: image uint8[S, S, 3]; questions: one question (no leading axis, e.g. `tree.map(lambda x: x[i], qs)`).
    Returns: a `SequenceExample` of T = Lq + La + 4.
    """
    _check_space("vqa_example", space)
    if questions.tokens.ndim != 1:
        raise ValueError(f"vqa_example: `questions.tokens` has shape {questions.tokens.shape}; expected one "
                         "question int32[Lq] (vmap over questions, or use vqa_examples for a VQABatch).")
    k = questions.label if answer_index is None else jnp.asarray(answer_index, jnp.int32)
    toks, attn, resp = vqa_sequence(space, questions.tokens, questions.length, questions.candidates[k],
                                 questions.candidate_len[k])
    return SequenceExample(image=image, tokens=toks, attention=attn, response=resp)


def vqa_examples(space: TokenSpace, batch: VQABatch) -> tuple[SequenceExample, jax.Array]:
    """All questions of a `VQABatch` as training sequences: (`SequenceExample[B * n]` with each scene's image
    repeated, valid bool[B * n])."""
    q = batch.questions
    if q.tokens.ndim != 3:
        raise ValueError(f"vqa_examples: questions of shape {q.tokens.shape}; expected a VQABatch's [B, n, Lq].")
    b, n = q.tokens.shape[:2]
    flat = jax.tree.map(lambda x: x.reshape((b * n,) + x.shape[2:]), q)
    image = jnp.repeat(batch.image, n, axis=0)
    ex = jax.vmap(lambda i, qq: vqa_example(space, i, qq))(image, flat)
    return ex, flat.valid


def candidate_scores(model: VLM, params, space: TokenSpace, image: jax.Array, questions: Questions, *,
                     average: bool = False) -> jax.Array:
    """float32[n, C]: log pi(candidate + <eos> | image, prompt) of every candidate of every question of one scene
    (summed over tokens, or length-averaged), -inf where `candidate_len == 0`. The image features are computed
    once and shared by the n x C scored sequences."""
    fn = "candidate_scores"
    _check_space(fn, space)
    size = model.config.vit.image_size
    if image.shape != (size, size, 3):
        raise ValueError(f"{fn}: `image` has shape {image.shape}; the VLM's ViT takes [{size}, {size}, 3] (one "
                         "scene; vmap for batches; set the env's image_size to the preset's vit.image_size).")
    if questions.tokens.ndim != 2 or questions.candidates.ndim != 3:
        raise ValueError(f"{fn}: questions of shapes {questions.tokens.shape} / {questions.candidates.shape}; "
                         "expected one scene's int32[n, Lq] / int32[n, C, La] (vmap over scenes).")
    if model.config.lm.vocab_size < space.vocab_size:
        raise ValueError(f"{fn}: the VLM's lm.vocab_size={model.config.lm.vocab_size} < space.vocab_size="
                         f"{space.vocab_size}; set the preset's lm vocab_size to the TokenSpace's.")
    n, c, _ = questions.candidates.shape
    seq = jax.vmap(jax.vmap(lambda qt, ql, ct, cl: vqa_sequence(space, qt, ql, ct, cl), (None, None, 0, 0)))
    toks, attn, resp = seq(questions.tokens, questions.length, questions.candidates, questions.candidate_len)
    toks, attn, resp = (x.reshape((n * c,) + x.shape[2:]) for x in (toks, attn, resp))
    feats = model.apply({"params": params}, image[None], method=VLM.image_features)
    feats = jnp.broadcast_to(feats, (n * c,) + feats.shape[1:])
    lp = vlm_sequence_logprobs(model, params, None, toks, attn, resp, average=average, features=feats)
    return jnp.where(questions.candidate_len > 0, lp.reshape(n, c), -jnp.inf)


def answer(model: VLM, params, space: TokenSpace, image: jax.Array, questions: Questions, *,
           average: bool = False) -> jax.Array:
    """int32[n]: the VLM's closed-set answers to one scene's questions: the candidate with the highest sequence
    log-prob (`candidate_scores`). image uint8[S, S, 3]; vmap over scenes."""
    return jnp.argmax(candidate_scores(model, params, space, image, questions, average=average), -1).astype(jnp.int32)


# --------------------------------------------------------------------------------------------- evaluation
def accuracy_by_family(pred: jax.Array, questions: Questions, families) -> dict[str, jax.Array]:
    """{family: float32[] accuracy over its valid questions} (NaN for a family with none), any leading axes."""
    correct = (pred == questions.label) & questions.valid
    out = {}
    for f in families:
        m = questions.valid & (questions.family == FAMILIES.index(f))
        cnt = jnp.sum(m)
        out[f] = jnp.where(cnt > 0, jnp.sum(correct & m) / jnp.maximum(cnt, 1), jnp.nan).astype(jnp.float32)
    return out


def vqa_batch(senv, key: jax.Array, num_scenes: int, per_scene: int, *, families=None, balance: bool = True
              ) -> VQABatch:
    """Fresh scenes (vmapped `senv.reset`) and `per_scene` questions about each (jittable).

    Manipulation with failure detection executes one skill per scene first (`senv.step`): with probability 1/2 the
    episode's task skill (afforded), else a uniform dictionary entry (often not afforded: it fails or does
    nothing), so successes and failures both occur; the image and all questions are of the scene after it.
    """
    for name, v in (("num_scenes", num_scenes), ("per_scene", per_scene)):
        if not isinstance(v, int) or v < 1:
            raise ValueError(f"vqa_batch: {name}={v!r} must be a positive int.")
    fams = vqa_families(senv, families)
    failure = "failure_detection" in fams
    rows = jnp.asarray(senv.tasks.rows)

    def one(k):
        k_reset, k_act, k_pick, k_q = jax.random.split(k, 4)
        state = senv.reset(k_reset)
        action = None
        if failure:
            rand = jax.random.randint(k_pick, (), 0, senv.num_actions)
            action = jnp.where(jax.random.bernoulli(k_act), rows[state.info["task"], 1], rand).astype(jnp.int32)
            state = senv.step(state, action)
        q = sample_questions(senv, state, k_q, per_scene, families=fams, last_action=action, balance=balance)
        return state.obs.image, q

    image, q = jax.vmap(one)(jax.random.split(key, num_scenes))
    return VQABatch(image=image, questions=q)


def batch_accuracy(model: VLM, params, space: TokenSpace, batch: VQABatch, families, *, average: bool = False
                   ) -> dict[str, jax.Array]:
    """Per-family accuracy of the VLM's closed-set answers on a `VQABatch` (jittable)."""
    pred = jax.vmap(lambda i, q: answer(model, params, space, i, q, average=average))(batch.image, batch.questions)
    return accuracy_by_family(pred, batch.questions, families)


def vqa_accuracy(model: VLM, params, space: TokenSpace, senv, key: jax.Array, *, num_scenes: int, per_scene: int,
                 families=None, balance: bool = True) -> dict[str, jax.Array]:
    """Embodied-VQA accuracy per family over `num_scenes` fresh scenes: {"q1", "q2", "q3", "q4"} for TAMP,
    {"affordance", "failure_detection"} for manipulation (float32[] each; jittable with the sizes static)."""
    fams = vqa_families(senv, families)
    batch = vqa_batch(senv, key, num_scenes, per_scene, families=fams, balance=balance)
    return batch_accuracy(model, params, space, batch, fams)


def vqa_dataset(senv, key: jax.Array, num_scenes: int, per_scene: int, *, families=None, balance: bool = True,
                chunk: int = 256) -> VQABatch:
    """Question-answer data for the VLM's alignment: `num_scenes` fresh scenes x `per_scene` questions, made by a
    jitted `vqa_batch` over chunks of at most `chunk` scenes (one compile; the last chunk is cut)."""
    if not isinstance(num_scenes, int) or num_scenes < 1:
        raise ValueError(f"vqa_dataset: num_scenes={num_scenes!r} must be a positive int.")
    size = min(chunk, num_scenes)
    sampler = _sampler(senv, size, per_scene, vqa_families(senv, families), balance)
    parts = [sampler(jax.random.fold_in(key, i)) for i in range(-(-num_scenes // size))]
    return jax.tree.map(lambda *x: jnp.concatenate(x)[:num_scenes], *parts)


_BATCH_FNS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # senv -> {signature: jitted vqa_batch}


def _sampler(senv, size: int, per_scene: int, fams, balance: bool):
    """The jitted `vqa_batch` of `size` scenes that `vqa_dataset` calls per chunk (one per env and signature, kept
    while the env lives: the program reaches the env through a weak reference, so the cache does not hold it)."""
    fns = _BATCH_FNS.setdefault(senv, {})
    sig = (size, per_scene, fams, balance)
    if sig not in fns:
        env = weakref.ref(senv)
        fns[sig] = jax.jit(lambda k: vqa_batch(env(), k, size, per_scene, families=fams, balance=balance))
    return fns[sig]


def compile_vqa_dataset(senv, num_scenes: int, per_scene: int, *, families=None, balance: bool = True,
                        chunk: int = 256) -> None:
    """Compiles the program `vqa_dataset(senv, key, num_scenes, per_scene, ...)` runs, without running it (with
    JAX's persistent compilation cache on, a later `vqa_dataset` call then loads it instead of compiling)."""
    size = min(chunk, num_scenes)
    _sampler(senv, size, per_scene, vqa_families(senv, families), balance).lower(jax.random.key(0)).compile()

