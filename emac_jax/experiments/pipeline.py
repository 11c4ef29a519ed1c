"""The pipeline every experiment builds before EMAC+: scenes, models and stages A-C, each built once and cached.

    envs = make_envs(config)                                   # in-distribution and out-of-distribution SkillEnvs
    models = build_models(config, envs)
    lm_params, vlm_lm, _ = build_lms(config, envs, models, workdir)  # stage A: the expert's prior, the VLM's LM
    pi_ref, _ = build_vision(config, envs, models, vlm_lm, workdir)  # stages B (+ VQA) and C (cached)

Stage A is one LM for the expert and the VLM unless `config.stage_a.expert_rows="plan"` (`build_lms`). The tabletop
experiments use `make_envs`; the ALFWorld experiment builds its own `Envs` over the twin and shares the rest.
`Models.ahead` holds the programs compiling in the background for these models (`harness.compile_ahead`); the
stages wait for theirs before their first call.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import pathlib
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from emac_jax import optim
from emac_jax.agents import expert as ex
from emac_jax.agents import policy as pol
from emac_jax.agents import vqa
from emac_jax.agents.corpus import VLM_KINDS, Corpus, skill_corpus
from emac_jax.agents.textworld import TextWorld
from emac_jax.envs.tabletop import make_skill_env
from emac_jax.experiments import base_models
from emac_jax.experiments.scene_code import (code_vqa_steps, code_vqa_tuning, fresh_scenes,  # noqa: F401
                                             scene_alignment, scene_prefix)
from emac_jax.experiments.validate import check_scene_code
from emac_jax.experiments.ahead import CompileAhead
from emac_jax.nn import DecoderLM, get_preset, init_vlm
from emac_jax.nn.config import VLMConfig
from emac_jax.nn.vlm import VLM
from emac_jax.train import rollout as ro
from emac_jax.train import stages
from emac_jax.train.checkpoint import cache_key, config_to_dict
from emac_jax.train.emac import demo_pairs
from emac_jax.train.policy_update import concat_pairs, sequence_pairs
from emac_jax.train.pretrain_lm import PretrainConfig, expert_lm_config, pretrain_lm

log = logging.getLogger("emac_jax.experiments")


# task families (tasks.make_tasks), as columns
FAMILY_NAMES = {"tamp": ("p1", "p2"), "push": ("task1", "task2", "task3"), "manipulation": ("skill",)}


def vqa_families(config) -> tuple[str, ...]:
    """The embodied-VQA question families of the config's domain (`vqa.DOMAIN_FAMILIES`); () for pushing, which the
    paper evaluates on task success only (Table 3): no VQA stage, no questions in the evaluation."""
    return vqa.DOMAIN_FAMILIES.get(domain_of(config), ())


def domain_of(config) -> str:
    """The tabletop domain of an experiment config (`config.env.domain`, default "tamp")."""
    return config.env.get("domain", "tamp")


@dataclasses.dataclass
class Envs:
    train: Any  # SkillEnv, in-distribution scenes (EMAC+ trains here)
    ood: Any  # SkillEnv, out-of-distribution scenes (evaluation only), or None (config.env.ood_objects None)
    world: TextWorld
    spec: pol.PolicySpec
    espec: ex.ExpertSpec


@dataclasses.dataclass
class Models:
    vlm: VLM
    vlm_config: VLMConfig
    lm: DecoderLM
    # the programs compiling in the background for these models (harness.compile_ahead); none by default
    ahead: CompileAhead = dataclasses.field(default_factory=lambda: CompileAhead(enabled=False))


def make_env(config, objects, render: bool = True):
    """The tabletop `SkillEnv` of `config.env` with `objects = (min, max)` objects per scene."""
    e = config.env
    return make_skill_env(
        domain_of(config), num_objects=e.num_objects, min_objects=objects[0], max_objects=objects[1],
        stack_prob=e.stack_prob, image_size=e.image_size, max_skill_steps=e.max_skill_steps, render=render,
        skill=dict(settle=e.settle))


def make_envs(config) -> Envs:
    ood_objects = config.env.get("ood_objects")
    train = make_env(config, tuple(config.env.id_objects))
    ood = make_env(config, tuple(ood_objects)) if ood_objects else None
    world = TextWorld.for_tabletop(train)
    spec = pol.PolicySpec.for_env(train, world.space, history_len=config.emac.history_len)
    return Envs(train=train, ood=ood, world=world, spec=spec, espec=expert_spec(config, world.space))


def expert_kwargs(config) -> dict:
    """`config.expert` as `ExpertSpec` keyword arguments (absent: {}, the defaults); an unknown key raises a
    ValueError naming it and the known fields."""
    kw = dict(config.get("expert", None) or {})
    known = [f.name for f in dataclasses.fields(ex.ExpertSpec) if f.name != "space"]
    bad = sorted(set(kw) - set(known))
    if bad:
        raise ValueError(f"config.expert has unknown key(s) {bad}: ExpertSpec's fields are {known}.")
    return kw


def expert_spec(config, space) -> ex.ExpertSpec:
    """The expert's `ExpertSpec` over `space` from `config.expert` (`expert_kwargs`)."""
    return ex.ExpertSpec(space, **expert_kwargs(config))


def build_models(config, envs: Envs) -> Models:
    lm_cfg = expert_lm_config(envs.world.space, config.model.lm)
    base = get_preset(config.model.vision, vit={"image_size": config.env.image_size})
    vlm_cfg = dataclasses.replace(base, lm=lm_cfg)
    return Models(vlm=VLM(vlm_cfg), vlm_config=vlm_cfg, lm=DecoderLM(lm_cfg))


def compilation_cache() -> None:
    """JAX's persistent compilation cache (`$EMAC_JAX_CACHE`, default ~/.cache/emac_jax/xla): a second run, a
    `--resume` or another experiment over the same scenes reuses the compiled programs instead of compiling again."""
    import os

    path = os.environ.get("EMAC_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "emac_jax", "xla"))
    if path and path != "0":
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


PRECISION_ENV = "JAX_DEFAULT_MATMUL_PRECISION"


def matmul_precision() -> str:
    """The experiments' matmul precision: full float32 ("highest") on a GPU or TPU unless
    `$JAX_DEFAULT_MATMUL_PRECISION` names another (JAX's own variable; e.g. "default" for the accelerator's faster
    TF32/bf16 passes); JAX's default on the CPU, whose float32 matmuls are full precision anyway. Returns the
    precision in force.

    At the GPU's default precision a one-iteration EMAC+ update of the projection differed between two drivers of the
    same computation by more than the update itself (H200: 2.51e-2 against at most 1.94e-2; identical under
    "highest", `experiments/results/emac_step.md`): the learning signal was rounding."""
    chosen = os.environ.get(PRECISION_ENV, "")
    if chosen:  # JAX read it at import
        return chosen
    if jax.default_backend() == "cpu":
        return "default"
    jax.config.update("jax_default_matmul_precision", "highest")
    return "highest"


def jax_setup() -> str:
    """What every experiment and script turns on before it builds anything: the persistent compilation cache
    (`compilation_cache`) and the experiments' matmul precision (`matmul_precision`, whose value it returns)."""
    compilation_cache()
    return matmul_precision()


def agent_rows_spec(config, envs: Envs):
    """The VLM agent's `PolicySpec` when stage A's corpus holds agent rows (`config.stage_a.agent_rows`, default
    True: the frozen LM inside the VLM then knows the agent's prompt, `<act>` -> a command, before stage C), else
    None. Without them the LM has only seen the expert's plan format and answers `<act>` with no command."""
    return envs.spec if config.stage_a.get("agent_rows", True) else None


EXPERT_ROWS = ("all", "plan")


def expert_rows(config) -> str:
    """`config.stage_a.expert_rows` (default "all"): "all", the expert is stage A's LM, the one inside the VLM;
    "plan", the expert is a second stage-A LM trained on the corpus's plan rows only (no agent rows), the VLM keeping
    the LM trained on every row (two LMs, as the paper's expert and VLM are two models)."""
    rows = config.stage_a.get("expert_rows", "all")
    if rows not in EXPERT_ROWS:
        raise ValueError(f"config.stage_a.expert_rows={rows!r}; valid: {', '.join(map(repr, EXPERT_ROWS))}.")
    return rows


def build_lms(config, envs: Envs, models: Models, workdir, **kw) -> tuple[Any, Any, dict]:
    """Stage A's LMs: `(expert params, params of the LM inside the VLM, metrics)`, one LM for both unless
    `config.stage_a.expert_rows == "plan"` (`expert_rows`); `kw` as `build_stage_a`'s (a domain's corpus).
    `config.base="shipped"`: the world's shipped expert (`base_models.load_shipped`, checked against its card) in
    place of stage A (no LM for the VLM: its shipped pi_ref holds one, `build_vision`)."""
    if base_models.base_of(config) == "shipped":
        expert, card = base_models.load_shipped(config, envs, models, parts=("expert",))
        return expert, None, {"base": "shipped", "base_commit": card.get("commit")}
    src = config.stage_a.get("init_from", "")
    if src:  # stage A's LM from a base-model folder (its card checked): stages B and C train over it
        if vlm_lm_steps(config) or expert_rows(config) != "all":
            raise ValueError(f"config.stage_a.init_from={src!r} reads one LM (the expert's, also the VLM's): it needs "
                             "stage_a.vlm_steps=0 and stage_a.expert_rows='all'.")
        expert, card = base_models.load_shipped(config, envs, models, root=pathlib.Path(src), parts=("expert",))
        expert, m = _code_vqa(config, envs, models, expert, workdir, kw)
        return expert, expert, {"stage_a_from": str(src), "stage_a_commit": card.get("commit"),
                                "corpus_rows": card.get("data", {}).get("stage_a_corpus_rows"), **m}
    lm, metrics = build_stage_a(config, envs, models, workdir, **kw)
    lm, m = _code_vqa(config, envs, models, lm, workdir, kw)
    metrics = {**metrics, **m}
    vlm_lm = lm
    vlm_steps = vlm_lm_steps(config)
    if vlm_steps:
        vlm_lm, m = build_stage_a(config, envs, models, workdir, steps=vlm_steps, **kw)
        metrics = {**metrics, "vlm_lm_steps": vlm_steps, "vlm_lm_stage_a_s": m["stage_a_s"]}
    if expert_rows(config) == "all":
        return lm, vlm_lm, metrics
    expert, m = build_stage_a(config, envs, models, workdir, rows="plan", **kw)
    return expert, vlm_lm, {**metrics, "expert_corpus_rows": m["corpus_rows"], "expert_stage_a_s": m["stage_a_s"]}


def _code_vqa(config, envs: Envs, models: Models, lm, workdir, kw) -> tuple[Any, dict]:
    """Stage A's LM after `scene_code.code_vqa_tuning` (when `stage_a.code_vqa_steps` > 0; the VLM's LM too)."""
    if not code_vqa_steps(config):
        return lm, {}
    if vlm_lm_steps(config) or expert_rows(config) != "all":
        raise ValueError("config.stage_a.code_vqa_steps tunes the one LM of the expert and the VLM: it needs "
                         "stage_a.vlm_steps=0 and stage_a.expert_rows='all'.")
    corpus = stage_a_corpus(config, envs, workdir, **{k: v for k, v in kw.items() if k in ("corpus_fn", "data_key")})
    lm, m = code_vqa_tuning(config, envs, models, lm, corpus, workdir)
    return lm, {f"stage_a_{k}": v for k, v in m.items()}


def vlm_lm_steps(config) -> int:
    """`config.stage_a.vlm_steps` (default 0): 0, the VLM's frozen LM is stage A's LM; N > 0, a second LM trained N
    steps on the same corpus (every row; the warm-up cut to a tenth of N at most). A frozen LM trained long on a
    large corpus leaves the vision side's prefix less to move: over the gpu preset's 8,000-step LM the VQA probe's
    q2 stayed at chance after 6,000 steps, over the CPU default's 200-step LM it reached 75.6% (results/pretrain.md)."""
    return int(config.stage_a.get("vlm_steps", 0))  # (an int >= 0: validate.check_experiment)


def stage_a_corpus(config, envs: Envs, workdir, *, corpus_fn=None, data_key=None) -> Corpus:
    """Stage A's corpus (`build_stage_a`'s arguments), built once per config under `workdir/stages` and read back
    after (one corpus for every LM trained on it: the expert's, the VLM's, the code-VQA tuning's replay)."""
    a = config.stage_a
    agent = agent_rows_spec(config, envs)
    # the corpus does not depend on which of its rows the expert trains on (expert_rows) nor on the VLM's LM
    # (vlm_steps): one corpus for every LM
    a_key = {k: v for k, v in config_to_dict(a).items() if k not in ("expert_rows", "vlm_steps", "init_from")
             and not k.startswith("code_vqa")}
    key = cache_key({"env": config_to_dict(config.env), "stage_a": a_key, "seed": config.seed,
                     "espec": config_to_dict(envs.espec.prompt_shapes()),
                     **({} if agent is None else {"agent": config_to_dict(agent)}),
                     **({} if data_key is None else {"data": data_key})})
    path = pathlib.Path(workdir) / "stages" / f"corpus-{key}.npz"
    if path.exists():  # the corpus is a function of the config: built once
        corpus = Corpus.load(path)
    else:
        log.info("stage A: the scripted expert's corpus, %d episodes x %d skills (compiling its rollout first)",
                 a.num_envs, a.num_steps)
        if corpus_fn is None:
            text_only = make_env(config, tuple(config.env.id_objects), render=False)  # the corpus needs no camera
            corpus_fn = lambda k: skill_corpus(text_only, envs.world, envs.espec, k, num_envs=a.num_envs,  # noqa
                                               num_steps=a.num_steps, epsilon=a.epsilon, agent_spec=agent,
                                               scene_prefix=scene_prefix(config),
                                               vqa_rows=int(a.get("vqa_rows", 0)))
        corpus = corpus_fn(jax.random.key(config.seed + 11))
        path.parent.mkdir(parents=True, exist_ok=True)
        corpus.save(path)
    return corpus


def build_stage_a(config, envs: Envs, models: Models, workdir, *, corpus_fn=None, data_key=None,
                  rows: str = "all", steps: int | None = None) -> tuple[Any, dict]:
    """The expert's prior: a corpus of the domain's scripted expert (with random detours), then causal-LM training.

    corpus_fn(key) -> Corpus builds another domain's corpus (default: the tabletop `skill_corpus` of config.env);
    data_key: what else the corpus depends on (e.g. the game files), for its cache key. rows: "all" the corpus's
    rows, "plan" all but its rows in the VLM's formats (`Corpus.kind` in `VLM_KINDS`; the same cached corpus).
    steps: train this many steps instead of `config.stage_a.steps` (the warm-up cut to a tenth of them at most)."""
    if rows not in EXPERT_ROWS:
        raise ValueError(f"build_stage_a: rows={rows!r}; valid: {', '.join(map(repr, EXPERT_ROWS))}.")
    a = config.stage_a
    t0 = time.perf_counter()
    corpus = stage_a_corpus(config, envs, workdir, corpus_fn=corpus_fn, data_key=data_key)
    if rows == "plan":
        corpus = corpus.select(~np.isin(np.asarray(corpus.kind), VLM_KINDS))
    n = a.steps if steps is None else steps
    warmup = a.warmup_steps if steps is None else min(a.warmup_steps, max(1, steps // 10))
    pcfg = PretrainConfig(lm=models.lm.config, steps=n, batch_size=a.batch_size,
                          learning_rate=a.learning_rate, warmup_steps=warmup, seed=config.seed,
                          length_bucket=a.get("length_bucket", 0))
    desc = "stage A (expert LM, plan rows)" if rows == "plan" else \
        "stage A (LM)" if steps is None else "stage A (the VLM's LM)"
    params = pretrain_lm(pcfg, corpus, workdir=pathlib.Path(workdir) / "stages", desc=desc)
    return params, {"corpus_rows": len(corpus), "stage_a_s": round(time.perf_counter() - t0, 1)}


def fresh_vqa(envs: Envs, answers: int, per_scene: int):
    """`(draw(key) -> (SequenceExample [S * per_scene], valid), ["fresh", S, per_scene])`: VQA answers on S =
    `answers // per_scene` (at least 1) new in-distribution scenes per call (jittable; the list names it in a
    stage's cache key)."""
    scenes = max(1, answers // per_scene)
    space, senv = envs.world.space, envs.train
    return (lambda key: vqa.vqa_examples(space, vqa.vqa_batch(senv, key, scenes, per_scene)),
            ["fresh", scenes, per_scene])


def vqa_tuning(config, envs: Envs, models: Models, params, workdir):
    """Embodied-VQA question-answer pairs (labels from physics) through the frozen LM, vision side trainable (none
    for a domain without questions: `params` unchanged).

    `stage_b.vqa_fresh` (the default): every step draws `vqa_batch_size // vqa_per_scene` new scenes and their questions
    inside the jitted step, so there is no fixed pool to memorise (the evaluation's scenes come from other keys:
    held out). Else the steps sample a fixed pool of `vqa_scenes` scenes (on the gpu preset's 512 scenes the VQA loss
    fell to 0.17 while held-out answers stayed at chance; `experiments/results/vqa.md`)."""
    b = config.stage_b
    if not vqa_families(config) or not b.vqa_steps:
        return params, {}
    fresh = bool(b.get("vqa_fresh", False))
    space, senv = envs.world.space, envs.train
    if fresh:
        draw, pool = fresh_vqa(envs, b.get("vqa_batch_size", b.batch_size), b.vqa_per_scene)
        scenes, data = pool[1], None
        example_fn = lambda _, key: draw(key)  # noqa: E731
    else:
        models.ahead.wait(vqa_job("id", b.vqa_scenes, b.vqa_per_scene))
        data = vqa.vqa_examples(space, vqa.vqa_dataset(senv, jax.random.key(config.seed + 21), b.vqa_scenes,
                                                       b.vqa_per_scene))
        n = data[0].tokens.shape[0]

        def example_fn(d, key):
            ex_, ok = d
            w = ok.astype(jnp.float32)
            idx = jax.random.choice(key, n, (b.batch_size,), p=w / jnp.maximum(w.sum(), 1.0))
            return jax.tree.map(lambda x: x[idx], ex_), ok[idx]

        pool = [b.vqa_scenes, b.vqa_per_scene]
    tx = optim.adamw(b.learning_rate, b.vqa_steps, b.vqa_steps // 10, weight_decay=0.0, clip_norm=1.0)
    init_fn, step_fn = stages.make_step(models.vlm, tx, example_fn)
    cfg = stages.stage_b_config(steps=b.vqa_steps, batch_size=scenes * b.vqa_per_scene if fresh else b.batch_size,
                                learning_rate=b.learning_rate, warmup_steps=b.vqa_steps // 10, seed=config.seed,
                                ckpt_every=max(100, b.vqa_steps // 10), log_every=max(10, b.vqa_steps // 100))
    parts = {"model": config_to_dict(models.vlm_config), "vqa": pool, "params": stages.params_fingerprint(params)}
    if fresh:  # the scenes come from the env inside the step: its fingerprint is part of the stage's identity
        parts["env"] = config_to_dict(senv.fingerprint())
    out, metrics, loaded, _ = stages.run_stage("stage_b_vqa", cfg, parts, init_fn, step_fn, params, data,
                                               pathlib.Path(workdir) / "stages", True)
    return out, metrics


def build_vision(config, envs: Envs, models: Models, lm_params, workdir, *,
                 after_b: Callable[[Any], None] | None = None) -> tuple[Any, dict]:
    """Stage B (captions, then VQA pairs) and stage C (behaviour cloning): pi_ref, with the stage-A LM inside.
    `config.stage_b.init_from` (a folder of `hub.save_params`, e.g. `experiments/vqa_probe.py --save`, or a base's
    `vlm/`): the whole VLM, its LM included, read from there (checked leaf by leaf against this config's VLM) in place
    of stage B's captions and VQA; its scene-code alignment (`stage_b.align_steps`) still runs over it.
    `config.base="shipped"`: the world's shipped pi_ref (`base_models.load_shipped`) in place of stages B and C.
    `after_b(params)`: called with the VLM between stages B and C (e.g. to score what stage C keeps of its VQA)."""
    if base_models.base_of(config) == "shipped":
        vlm, card = base_models.load_shipped(config, envs, models, parts=("vlm",))
        vqa_ = {k: v for k, v in card.get("metrics", {}).get("vlm", {}).items() if k.split("/")[-1] in vqa.FAMILIES}
        return vlm, {"base": "shipped", **{f"shipped {k}": v for k, v in vqa_.items()}}
    _, params = init_vlm(models.vlm_config, jax.random.key(config.seed + 3))
    params = stages.with_lm_params(params, lm_params)
    b, c = config.stage_b, config.stage_c
    root = pathlib.Path(workdir) / "stages"
    loaded = bool(b.get("init_from", ""))
    if loaded:  # a trained VLM (vision side, projection and its LM) in place of stage B's captions and VQA
        from emac_jax.hub import load_params

        params, sb_metrics = load_params(b.init_from, params), {}
        if code_vqa_steps(config):  # the LM stage A tuned, in place of the one the folder holds
            params = stages.with_lm_params(params, lm_params)
    else:
        models.ahead.wait(rollout_job(b.num_envs, b.num_steps))
        sb = stages.build_stage_b(envs.train, models.vlm, params, envs.spec,
                                  stages.stage_b_config(steps=b.steps, batch_size=b.batch_size, num_envs=b.num_envs,
                                                        num_steps=b.num_steps, learning_rate=b.learning_rate,
                                                        warmup_steps=b.steps // 10, seed=config.seed), root)
        params, sb_metrics = sb.params, sb.metrics
    params, align_metrics = scene_alignment(config, envs, models, params, workdir)
    params, vqa_metrics = (params, {}) if loaded else vqa_tuning(config, envs, models, params, workdir)
    sb_metrics = {**sb_metrics, **{f"align_{k}": v for k, v in align_metrics.items()}}
    if after_b is not None:
        after_b(params)
    models.ahead.wait(rollout_job(c.num_envs, c.num_steps))
    extra, extra_id = None, None
    if c.get("vqa_replay", 0) and vqa_families(config):  # VQA answers on fresh scenes beside the demonstrations
        extra, (_, scenes, per_scene) = fresh_vqa(envs, c.vqa_replay, b.vqa_per_scene)
        extra_id = ["vqa fresh", scenes, per_scene]
    anchor, anchor_id = None, None
    if c.get("align_weight", 0.0):  # the scene-code alignment beside the cloning (else cloning undoes it)
        check_scene_code(config)
        draw, w = fresh_scenes(envs, c.align_batch, c.align_skills), float(c.align_weight)
        anchor = lambda p, key: w * stages.align_loss(models.vlm, p, *draw(key))[0]  # noqa: E731
        anchor_id = ["align fresh", w, c.align_batch, c.align_skills]
    sc = stages.build_stage_c(envs.train, models.vlm, params, envs.spec,
                              stages.stage_c_config(steps=c.steps, batch_size=c.batch_size, num_envs=c.num_envs,
                                                    num_steps=c.num_steps, learning_rate=c.learning_rate,
                                                    trainable=c.trainable, warmup_steps=c.steps // 10,
                                                    seed=config.seed), root, extra=extra, extra_id=extra_id,
                              anchor=anchor, anchor_id=anchor_id)
    metrics = {"caption_loss": sb_metrics.get("caption_loss"), "vqa_loss": vqa_metrics.get("loss"),
               **{k: sb_metrics[k] for k in ("align_loss", "align_accuracy") if k in sb_metrics},
               "demo_logprob_start": sc.metrics.get("demo_logprob_start"),
               "demo_logprob": sc.metrics.get("demo_logprob")}
    return sc.params, metrics


def stage_c_demos(config, envs: Envs, models: Models, params):
    """The demonstrations stage C cloned pi_ref from (the privileged expert acting, `ro.collect_demos` with
    stage C's key and sizes; `params` only fill the policy's unused branch), as EMAC+'s replayed identical pairs
    (`train.emac.demo_pairs`)."""
    c = config.stage_c
    traj = ro.collect_demos(envs.train, models.vlm, envs.spec, params, jax.random.key(config.seed),
                            num_envs=c.num_envs, num_steps=c.num_steps)
    return demo_pairs(envs.spec, traj)


# the fold of the run's seed whose key draws EMAC+'s replayed VQA scenes (other keys than the evaluation's)
VQA_REPLAY_KEY = 0x51A


def replay_pool(config, envs: Envs, models: Models, params, demos=None):
    """What EMAC+ replays beside D, `emac.demo_batch` rows per minibatch (`train.emac`'s `demo_data`): stage C's
    demonstrations (`demos`, else collected: `stage_c_demos`), and `emac.vqa_replay` VQA answers on new
    in-distribution scenes beside them (identical pairs, `policy_update.sequence_pairs`; none where the world has no
    questions), so that the update of the projection keeps pi_ref's answers as stage C's `vqa_replay` keeps stage
    B's."""
    if demos is None:
        demos = stage_c_demos(config, envs, models, params)
    n = config.emac.get("vqa_replay", 0)
    if not n or not vqa_families(config):
        return demos
    draw, _ = fresh_vqa(envs, n, config.stage_b.vqa_per_scene)
    examples, valid = jax.jit(draw)(jax.random.fold_in(jax.random.key(config.seed), VQA_REPLAY_KEY))
    return concat_pairs(demos, sequence_pairs(examples, valid))


def rollout_job(num_envs: int, num_steps: int) -> str:
    """The name of the compile-ahead job of a rollout of this size."""
    return f"rollout {num_envs}x{num_steps}"


def vqa_job(split: str, scenes: int, per_scene: int) -> str:
    """The name of the compile-ahead job of a VQA data set of this size."""
    return f"vqa {split} {min(256, scenes)}x{per_scene}"
