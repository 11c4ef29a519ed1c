"""The scene code between the LM and the vision side (TAMP): what the LM reads, and what the vision learns to write.

With `config.stage_a.scene_prefix`, stage A's agent rows put the scene code (`envs.tabletop.text.scene_code`, two
tokens per block: its colour and what it rests on) where the VLM has its visual tokens. Three stages build on it:

    lm, m = code_vqa_tuning(config, envs, models, lm, corpus, workdir)   # stage A: VQA from fresh scenes' codes
    vlm, m = scene_alignment(config, envs, models, vlm, workdir)         # stage B: visual tokens -> code embeddings
    acc = code_vqa_accuracy(models.lm, lm, senv, space, row_len, key, scenes=256)  # the LM's answers from the code

`code_vqa_tuning` (`stage_a.code_vqa_steps` > 0) trains the LM on embodied-VQA answers about new scenes in every step
(`agents.vqa_questions`, read from the true code; no fixed set of states to memorise), with stage A's own rows
replayed beside them so that it keeps planning. Its input embeddings stay frozen: the vision side's alignment
(`scene_alignment`) targets them, so a VLM aligned before the tuning still writes what the tuned LM reads. Why: the
LM given the true code answered q1-q4 at only 87 / 87 / 86 / 76% after stage A's 12,288 states
(`experiments/results/pretrain.md`), a ceiling on what any vision side can reach through it.
"""

from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import optax

from emac_jax import optim
from emac_jax.agents import vqa
from emac_jax.agents.corpus import prefixed_row
from emac_jax.agents.vqa_questions import sample_questions
from emac_jax.experiments.validate import check_scene_code
from emac_jax.losses import sequence_logprobs, token_cross_entropy
from emac_jax.train import stages
from emac_jax.train.checkpoint import config_to_dict

__all__ = ["scene_prefix", "fresh_scenes", "scene_alignment", "code_vqa_rows", "code_vqa_accuracy",
           "code_vqa_steps", "code_vqa_tuning", "LM_BODY"]

# the LM's parameters that the code-VQA tuning trains: all but the input embeddings (the alignment's targets)
LM_BODY = ("^layers", "^norm", "^lm_head")


def scene_prefix(config) -> bool:
    """`config.stage_a.scene_prefix` (default False): stage A's agent rows (and its `vqa_rows` questions) read the
    scene code (`envs.tabletop.text.scene_code`) where the VLM has its visual tokens, so the frozen LM inside the VLM
    acts from the scene (without it, from the task alone); stage B's `align_steps` then teach each visual token its
    code token's embedding (`scene_alignment`)."""
    return bool(config.stage_a.get("scene_prefix", False))


def _after_random_skills(senv, key, max_steps: int):
    """A reset scene after 0 to `max_steps` (uniform) random admissible skills."""
    k_keep, k_reset, *ks = jax.random.split(key, 2 + max_steps)
    state = senv.reset(k_reset)
    keep = jax.random.randint(k_keep, (), 0, max_steps + 1)
    for i, k in enumerate(ks):
        a = jax.random.categorical(k, jnp.where(state.obs.admissible, 0.0, -jnp.inf)).astype(jnp.int32)
        nxt = senv.step(state, a)
        state = jax.tree.map(lambda x, y: jnp.where(i < keep, x, y), nxt, state)  # noqa: B023
    return state


def fresh_scenes(envs, num_scenes: int, max_steps: int = 2):
    """`draw(key) -> (image uint8[S, ...], code int32[S, 2 N], valid bool[S])`: `num_scenes` new in-distribution
    scenes, each after 0 to `max_steps` (uniform) random admissible skills (so that held and moved blocks occur), with
    their scene codes (jittable)."""
    from emac_jax.envs.tabletop import text

    senv = envs.train

    def one(key):
        state = _after_random_skills(senv, key, max_steps)
        return state.obs.image, text.scene_code(state.pipeline_state, senv.info), jnp.bool_(True)

    return lambda key: jax.vmap(one)(jax.random.split(key, num_scenes))


def scene_alignment(config, envs, models, params, workdir):
    """Stage B's scene-code alignment (`stage_b.align_steps` > 0 with `scene_prefix`): the vision side learns to
    write each visual token as the frozen LM's embedding of its scene-code token (`stages.align_loss`), on
    `stage_b.align_batch` scenes per step (`fresh_scenes`, each after 0 to `stage_b.align_skills` random skills): new
    ones in every step, or (`stage_b.align_pool` = N > 0) drawn from a pool of N made once (a skill's physics in every
    step costs more than the step), with `stage_b.align_fresh` new reset scenes beside them in every step (cheap: no
    skill; a pool alone is fit and read worse on new scenes, results/pretrain.md); `params` unchanged when off."""
    b = config.stage_b
    n = int(b.get("align_steps", 0))
    if not n:
        return params, {}
    check_scene_code(config)  # (the code that stage A's rows read: stage_a.scene_prefix)
    from emac_jax.envs.tabletop import text

    q, width = models.vlm_config.qformer.num_queries, text.scene_code_len(envs.train.info)
    if q != width:
        raise ValueError(f"scene alignment: the VLM has {q} visual tokens (qformer.num_queries) but the scene code "
                         f"is {width} tokens wide (2 per object, env.num_objects={envs.train.info.num_objects}); "
                         "they must match.")
    batch, pool = int(b.get("align_batch", b.batch_size)), int(b.get("align_pool", 0))
    skills, n_fresh = int(b.get("align_skills", 2)), int(b.get("align_fresh", 0))
    if pool:  # a fixed pool of scenes, drawn in chunks of at most 1,024 (one compile), sampled by every step
        size = min(1024, pool)
        fn = jax.jit(fresh_scenes(envs, size, skills))
        chunks = [fn(jax.random.fold_in(jax.random.key(config.seed + 23), i)) for i in range(-(-pool // size))]
        data = jax.tree.map(lambda *x: jnp.concatenate(x)[:pool], *chunks)

        def draw_fn(d, key):
            idx = jax.random.randint(key, (batch,), 0, pool)
            return jax.tree.map(lambda x: x[idx], d)

        if n_fresh:  # new reset scenes beside the pool's
            pooled, extra = draw_fn, fresh_scenes(envs, n_fresh, 0)

            def draw_fn(d, key):
                k_idx, k_new = jax.random.split(key)
                return jax.tree.map(lambda x, y: jnp.concatenate([x, y]), pooled(d, k_idx), extra(k_new))
    else:
        data, fresh = None, fresh_scenes(envs, batch, skills)
        draw_fn = lambda _, key: fresh(key)  # noqa: E731
    tx = optim.adamw(b.learning_rate, n, max(1, n // 10), weight_decay=0.0, clip_norm=1.0)
    init_fn, step_fn = stages.make_align_step(models.vlm, tx, draw_fn)
    cfg = stages.stage_b_config(steps=n, batch_size=batch,
                                learning_rate=b.learning_rate, warmup_steps=max(1, n // 10), seed=config.seed,
                                ckpt_every=max(100, n // 10), log_every=max(10, n // 100))
    parts = {"model": config_to_dict(models.vlm_config), "env": config_to_dict(envs.train.fingerprint()),
             "params": stages.params_fingerprint(params), "pool": pool, "skills": skills,
             **({"fresh": n_fresh} if pool and n_fresh else {})}
    out, metrics, _, _ = stages.run_stage("stage_b_align", cfg, parts, init_fn, step_fn, params, data,
                                          pathlib.Path(workdir) / "stages", True)
    return out, metrics


# ------------------------------------------------------------------------------------------ the LM's VQA
def code_vqa_rows(senv, space, row_len: int, key, num_scenes: int, per_scene: int = 4, max_steps: int = 2):
    """Embodied-VQA rows about `num_scenes` new scenes of `senv` (each after 0 to `max_steps` random skills), in stage
    A's format: the scene code, then `<bos> <task> question <act> answer <eos>`, the answer and its `<eos>` scored.
    Returns `(tokens int32[R, row_len], attention bool[R, row_len], loss_mask bool[R, row_len])`, R = num_scenes x
    per_scene, the mask False on questions the scene cannot pose (jittable; `senv` may be built with render=False)."""
    from emac_jax.envs.tabletop import text

    def one(k):
        k_scene, k_q = jax.random.split(k)
        state = _after_random_skills(senv, k_scene, max_steps)
        code = text.scene_code(state.pipeline_state, senv.info)
        qs = sample_questions(senv, state, k_q, per_scene, families=vqa.DOMAIN_FAMILIES["tamp"])

        def row(q):  # as stage A's `vqa_rows` (agents.corpus): the VLM's sequence after the code
            ex_ = vqa.vqa_example(space, state.obs.image, q)
            return prefixed_row(code, ex_.tokens, ex_.attention, ex_.response, row_len)

        t, a, m = jax.vmap(row)(qs)
        return t, a, m & qs.valid[:, None]

    t, a, m = jax.vmap(one)(jax.random.split(key, num_scenes))
    return tuple(x.reshape((-1, row_len)) for x in (t, a, m))


def code_vqa_accuracy(lm, params, senv, space, row_len: int, key, *, scenes: int = 256, per_scene: int = 4,
                      chunk: int = 32) -> dict[str, float]:
    """The LM's closed-set answers (the candidate of the highest sequence log-prob, as `agents.vqa` scores the VLM)
    to q1-q4 about `scenes` new reset scenes of `senv`, read from their true scene code: {family: accuracy in %}.
    What the LM inside the VLM answers when its vision writes the code exactly (host loop over chunks of scenes)."""
    from emac_jax.envs.tabletop import text

    fams = vqa.DOMAIN_FAMILIES["tamp"]

    @jax.jit
    def part(p, k):
        def one(kk):
            k_reset, k_q = jax.random.split(kk)
            s = senv.reset(k_reset)
            return text.scene_code(s.pipeline_state, senv.info), sample_questions(senv, s, k_q, per_scene,
                                                                                  families=fams)

        code, qs = jax.vmap(one)(jax.random.split(k, chunk))

        def seq(c, qt, ql, ct, cl):
            return prefixed_row(c, *vqa.vqa_sequence(space, qt, ql, ct, cl), row_len)

        f = jax.vmap(jax.vmap(jax.vmap(seq, (None, None, None, 0, 0)), (None, 0, 0, 0, 0)))
        t, a, r = (x.reshape(-1, row_len) for x in f(code, qs.tokens, qs.length, qs.candidates, qs.candidate_len))
        logits, _ = lm.apply({"params": p}, t, a)
        lp = sequence_logprobs(logits, t, r & a).reshape(qs.candidate_len.shape)
        return jnp.argmax(jnp.where(qs.candidate_len > 0, lp, -jnp.inf), -1), qs

    parts = [part(params, jax.random.fold_in(key, i)) for i in range(-(-scenes // chunk))]
    pred, qs = jax.tree.map(lambda *x: jnp.concatenate(x), *parts)
    acc = vqa.accuracy_by_family(pred, qs, fams)
    return {f: round(100.0 * float(v), 1) for f, v in acc.items()}


def code_vqa_steps(config) -> int:
    """`config.stage_a.code_vqa_steps` (default 0: off): steps of `code_vqa_tuning` after stage A."""
    return int(config.stage_a.get("code_vqa_steps", 0))


def code_vqa_tuning(config, envs, models, lm_params, corpus, workdir):
    """Stage A's second part (`stage_a.code_vqa_steps` > 0 with `scene_prefix`): the LM trained on
    `stage_a.code_vqa_scenes` new scenes per step (each after 0 to `code_vqa_skills` random skills), 4 questions
    each answered from the true code (`code_vqa_rows`), beside `code_vqa_replay` rows of stage A's `corpus` (its
    plans, replans and agent rows; drawn uniformly), token CE on both; the input embeddings frozen (module
    docstring); AdamW at `code_vqa_lr`, a tenth of the steps warm-up, then linear decay. Returns `(params,
    metrics)`: the last logged step's, with the LM's answers from the code on held-out scenes before and after
    (`code_vqa_accuracy`, 256 scenes)."""
    a = config.stage_a
    n = code_vqa_steps(config)
    if not n:
        return lm_params, {}
    check_scene_code(config)
    from emac_jax.experiments.pipeline import make_env

    senv = make_env(config, tuple(config.env.id_objects), render=False)  # the rows need no camera
    space, width = envs.world.space, int(np.asarray(corpus.tokens).shape[1])
    scenes, replay = int(a.get("code_vqa_scenes", 64)), int(a.get("code_vqa_replay", 64))
    skills, lr = int(a.get("code_vqa_skills", 2)), float(a.get("code_vqa_lr", 3e-4))
    data = tuple(jnp.asarray(getattr(corpus, k)) for k in ("tokens", "attention", "loss_mask"))
    lm = models.lm

    def step_fn(state, frozen, d, key):
        k_new, k_old = jax.random.split(jax.random.fold_in(key, state.step))
        t, at, m = code_vqa_rows(senv, space, width, k_new, scenes, 4, skills)
        idx = jax.random.randint(k_old, (replay,), 0, d[0].shape[0])
        rt, ra, rm = (x[idx] for x in d)

        def loss_fn(train):
            params = optim.combine(train, frozen)
            logits, _ = lm.apply({"params": params}, jnp.concatenate([t, rt]), jnp.concatenate([at, ra]))
            ce = lambda lg, tk, mk: token_cross_entropy(lg, tk, mk, shift=True)  # noqa: E731
            vqa_ce, replay_ce = ce(logits[:len(t)], t, m), ce(logits[len(t):], rt, rm)
            return (vqa_ce + replay_ce) / 2, (vqa_ce, replay_ce)

        (loss, (vqa_ce, replay_ce)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.trainable)
        metrics = {"loss": loss, "vqa_loss": vqa_ce, "replay_loss": replay_ce, "grad_norm": optax.tree.norm(grads)}
        return stages.apply_updates(tx, state, grads), metrics

    tx = optim.adamw(lr, n, max(1, n // 10), weight_decay=0.0, clip_norm=1.0)
    cfg = stages.stage_b_config(steps=n, batch_size=scenes * 4 + replay, learning_rate=lr,
                                warmup_steps=max(1, n // 10), seed=config.seed, trainable="|".join(LM_BODY),
                                ckpt_every=max(100, n // 10), log_every=max(10, n // 100))
    parts = {"model": config_to_dict(lm.config), "env": config_to_dict(senv.fingerprint()), "skills": skills,
             "params": stages.params_fingerprint(lm_params), "corpus": stages.params_fingerprint(data)}
    held = jax.random.key(config.seed + 29)  # scenes of other keys than the steps'
    root = pathlib.Path(workdir) / "stages"
    # the scores before and after, kept beside the stage's checkpoints: a resumed call scores neither again
    kept = stages.stage_dir("stage_a_code_vqa", cfg, parts, root) / "code_vqa_scores.json"
    scores = json.loads(kept.read_text()) if kept.is_file() else {}
    if "before" not in scores:
        scores["before"] = code_vqa_accuracy(lm, lm_params, senv, space, width, held)
        kept.parent.mkdir(parents=True, exist_ok=True)
        kept.write_text(json.dumps(scores))
    out, metrics, _, _ = stages.run_stage("stage_a_code_vqa", cfg, parts, stages.init_state(tx), step_fn, lm_params,
                                          data, root, True)
    if "after" not in scores:
        scores["after"] = code_vqa_accuracy(lm, out, senv, space, width, held)
        kept.write_text(json.dumps(scores))
    return out, {**metrics, **{f"code_{f} before": v for f, v in scores["before"].items()},
                 **{f"code_{f}": v for f, v in scores["after"].items()}}
