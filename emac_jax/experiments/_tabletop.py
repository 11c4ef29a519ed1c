"""The pipeline the tabletop experiments share: scenes, models, stages A-C (cached), EMAC+ rows, evaluation.

    envs = make_envs(config)                                   # in-distribution and out-of-distribution SkillEnvs
    models = build_models(config, envs.world)
    lm_params, vlm_lm, _ = build_lms(config, envs, models, workdir)  # stage A: the expert's prior, the VLM's LM
    pi_ref = build_vision(config, envs, models, vlm_lm, workdir)   # stages B (+ VQA) and C (cached)
    states, history = run_rows(config, envs, models, lm_params, pi_ref, workdir)   # rows x seeds, one program

Stage A is one LM for the expert and the VLM unless `config.stage_a.expert_rows="plan"` (`build_lms`). Every stage
is built once and cached by its config.

Rows (the paper's Table 2): `emac` (EMAC+), `abla` (M_l without stage A: a randomly initialised LM, LoRA still
on), `frozen_llm` (M_l never fine-tuned: no step 6). They and the seeds are one vmapped EMAC+ program.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from emac_jax import optim
from emac_jax.agents import expert as ex
from emac_jax.agents import policy as pol
from emac_jax.agents import vqa
from emac_jax.agents.corpus import AGENT_KIND, Corpus, skill_corpus
from emac_jax.agents.textworld import TextWorld
from emac_jax.envs.tabletop import make_skill_env
from emac_jax.experiments._ahead import CompileAhead
from emac_jax.experiments.configs import DPO_OPTIONS, UPDATE_OPTIONS
from emac_jax.nn import DecoderLM, get_preset, init_vlm
from emac_jax.nn.config import VLMConfig
from emac_jax.nn.vlm import VLM
from emac_jax.train import stages
from emac_jax.train.checkpoint import cache_key, config_to_dict
from emac_jax.train.emac import demo_pairs, emac_config, make_emac, validate_config
from emac_jax.train.loop import read_metrics, run
from emac_jax.train.pretrain_lm import PretrainConfig, expert_lm_config, pretrain_lm

ROWS = {
    "emac": dict(pretrained=True, replan=True, expert_finetune=True),
    "abla": dict(pretrained=False, replan=True, expert_finetune=True),
    "frozen_llm": dict(pretrained=True, replan=True, expert_finetune=False),
    # EMAC+ with token cross-entropy instead of DPO (the paper's "w/ CE loss"); the loss is static, so these rows
    # are a second compiled program (run_rows groups the rows by loss)
    "ce": dict(pretrained=True, replan=True, expert_finetune=True, loss="ce"),
}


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


def _env(config, objects, render: bool = True):
    e = config.env
    return make_skill_env(
        domain_of(config), num_objects=e.num_objects, min_objects=objects[0], max_objects=objects[1],
        stack_prob=e.stack_prob, image_size=e.image_size, max_skill_steps=e.max_skill_steps, render=render,
        skill=dict(travel=e.travel, descend=e.descend, grip=e.grip, lift=e.lift, settle=e.settle))


def make_envs(config) -> Envs:
    ood_objects = config.env.get("ood_objects")
    train = _env(config, tuple(config.env.id_objects))
    ood = _env(config, tuple(ood_objects)) if ood_objects else None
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


def check_config(config, check=None) -> None:
    """Raises a ValueError naming the bad key for `config` (and every config in `check`, e.g. a sweep's groups).
    Cheap: builds nothing. The command line calls it before `--overwrite` deletes anything."""
    if config.seeds < 1:
        raise ValueError(f"config.seeds={config.seeds} must be >= 1.")
    for c in (config,) if check is None else tuple(check):
        validate_config(emac_cfg(c))
        expert_kwargs(c)
        expert_rows(c)


def check_domain(name: str, config, domain: str) -> None:
    """A tabletop experiment run with another domain's config: a ValueError naming the experiment to use."""
    if domain_of(config) != domain:
        words = {"tamp": "TAMP", "push": "pushing", "manipulation": "manipulation"}
        runs = {"tamp": "rt1_tamp", "push": "rt1_planning", "manipulation": "rt1_manipulation"}
        hint = " or ".join(f"{runs[d]} for {words[d]}" for d in runs if d != domain)
        raise ValueError(f"{name}: config.env.domain={domain_of(config)!r}; this experiment is the {words[domain]} "
                         f"domain's (use {hint}).")


def start_run(name: str, config, workdir, resume: bool, *, check=None) -> dict:
    """Validates `config` (and every config in `check`, e.g. a sweep's groups: all before anything compiles), turns
    on the compilation cache and writes `workdir/config.json` (refusing `--resume` into a run made with another
    config). Returns the config as a dict."""
    import json

    check_config(config, check)
    compilation_cache()
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    saved = workdir / "config.json"
    cfg_dict = config_to_dict(config)
    if saved.exists() and resume and json.loads(saved.read_text()) != json.loads(json.dumps(cfg_dict)):
        raise ValueError(f"{workdir} was run with another config ({saved}); drop --resume or pick a new --workdir.")
    saved.write_text(json.dumps(cfg_dict, indent=1) + "\n")
    print(f"{name}: preset {config.preset}, devices {jax.devices()}, run directory {workdir}", flush=True)
    return cfg_dict


def build_pipeline(config, workdir):
    """Scenes, models, stage A (the expert's prior) and stages B, C (pi_ref), each built once and cached:
    `(envs, models, lm_params, pi_ref)`."""
    envs = make_envs(config)
    models = build_models(config, envs)
    compile_ahead(config, envs, models)
    lm_params, vlm_lm, a_metrics = build_lms(config, envs, models, workdir)
    print(f"stage A done: {a_metrics}", flush=True)
    pi_ref, v_metrics = build_vision(config, envs, models, vlm_lm, workdir)
    print(f"stages B, C done: {v_metrics}", flush=True)
    return envs, models, lm_params, pi_ref


def write_outputs(workdir, text: str, data: dict, history, labels, *, title: str, gifs: dict) -> None:
    """What every tabletop experiment writes and prints at the end: `table.md` / `table.json`, `curves.png` (the
    EMAC+ training curves of every row x seed), one GIF per `gifs` entry (`{name: (frames, live)}`: an evaluation
    episode, cut after its last live step), then the table on the terminal."""
    from emac_jax.experiments import report

    workdir = pathlib.Path(workdir)
    report.write_table(workdir / "table", text, data)
    report.plot_curves(workdir / "curves.png", history, labels,
                       ["success", "expert_agreement", "dpo/accuracies", "replans/verified"], title=title)
    for name, (imgs, live) in gifs.items():
        report.write_gif(workdir / f"{name}.gif", imgs[: min(int(live.sum()) + 1, imgs.shape[0])])
    print("\n" + text, flush=True)
    written = ["table.md", "table.json", "curves.png"] + [f"{n}.gif" for n in gifs]
    print(f"\nwrote {workdir}/" + ", ".join(written), flush=True)


def outcomes_by_row(results: dict, columns) -> dict:
    """`{row: [{column: 0/1 per episode} per seed]}` of `results_by_row`'s result (`evaluate`'s `<column>/won`
    lists), for `report.difference_rows`."""
    return {row: [{c: r[f"{c}/won"] for c in columns if f"{c}/won" in r} for r in runs]
            for row, runs in results.items()}


def results_by_row(labels, evals, row_names: dict) -> dict:
    """`{table label: [one evaluation per seed]}` of `evaluate`'s list (the rows' members in `labels` order, then
    pi_ref), the rows in order, pi_ref last."""
    results = {}
    for (row, _), e in zip(list(labels) + [("pi_ref", 0)], evals):
        results.setdefault(row_names[row], []).append(e)
    return results


def run_one_table(name: str, config, workdir, resume: bool, *, domain: str, row_names: dict, columns, headers,
                  paper: dict, title: str, note, gifs, curves_title: str) -> dict:
    """An experiment with one table over in-distribution scenes (rt1_planning, rt1_manipulation): checks the domain,
    builds the pipeline, runs the rows, evaluates them and pi_ref, writes the outputs; returns the table's data.

    `row_names` maps the rows (and "pi_ref") to table labels; `columns` are `evaluate`'s names (without "id/");
    `note(wall_s) -> str` is the text under the table; `gifs(frames) -> {name: (frames, live)}`."""
    from emac_jax.experiments import report

    check_domain(name, config, domain)
    cfg_dict = start_run(name, config, workdir, resume)
    t_start = time.perf_counter()
    envs, models, lm_params, pi_ref = build_pipeline(config, workdir)
    state, history, labels = run_rows(config, envs, models, lm_params, pi_ref, workdir, resume=resume)
    params = [params_of(state, i) for i in range(len(labels))] + [pi_ref]
    evals, frames = evaluate(config, envs, models, params, keep_frames=True)
    close_ahead()
    results = results_by_row(labels, evals, row_names)
    cols = [f"id/{c}" for c in columns]
    ours = report.table_rows(results, cols)
    data = {"config": cfg_dict, "labels": labels, "results": results,
            "id": {r: {c.split("/")[1]: v for c, v in vals.items()} for r, vals in ours.items()}}
    md = report.markdown_table(ours, cols, headers, paper=paper, title=title)
    text = md + "\n" + note(time.perf_counter() - t_start)
    write_outputs(workdir, text, data, history, labels, gifs=gifs(frames) if config.eval.gif else {},
                  title=curves_title)
    return data


# ------------------------------------------------------------------------------------------------- stage A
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
    `config.stage_a.expert_rows == "plan"` (`expert_rows`); `kw` as `build_stage_a`'s (a domain's corpus)."""
    lm, metrics = build_stage_a(config, envs, models, workdir, **kw)
    if expert_rows(config) == "all":
        return lm, lm, metrics
    expert, m = build_stage_a(config, envs, models, workdir, rows="plan", **kw)
    return expert, lm, {**metrics, "expert_corpus_rows": m["corpus_rows"], "expert_stage_a_s": m["stage_a_s"]}


def build_stage_a(config, envs: Envs, models: Models, workdir, *, corpus_fn=None, data_key=None,
                  rows: str = "all") -> tuple[Any, dict]:
    """The expert's prior: a corpus of the domain's scripted expert (with random detours), then causal-LM training.

    corpus_fn(key) -> Corpus builds another domain's corpus (default: the tabletop `skill_corpus` of config.env);
    data_key: what else the corpus depends on (e.g. the game files), for its cache key. rows: "all" the corpus's
    rows, "plan" all but its agent rows (`Corpus.kind == AGENT_KIND`; the same cached corpus)."""
    if rows not in EXPERT_ROWS:
        raise ValueError(f"build_stage_a: rows={rows!r}; valid: {', '.join(map(repr, EXPERT_ROWS))}.")
    a = config.stage_a
    t0 = time.perf_counter()
    agent = agent_rows_spec(config, envs)
    # the corpus does not depend on which of its rows the expert trains on (expert_rows): one corpus for both LMs
    a_key = {k: v for k, v in config_to_dict(a).items() if k != "expert_rows"}
    key = cache_key({"env": config_to_dict(config.env), "stage_a": a_key, "seed": config.seed,
                     "espec": config_to_dict(envs.espec.prompt_shapes()),
                     **({} if agent is None else {"agent": config_to_dict(agent)}),
                     **({} if data_key is None else {"data": data_key})})
    path = pathlib.Path(workdir) / "stages" / f"corpus-{key}.npz"
    if path.exists():  # the corpus is a function of the config: built once
        corpus = Corpus.load(path)
    else:
        if corpus_fn is None:
            text_only = _env(config, tuple(config.env.id_objects), render=False)  # the corpus needs no camera
            corpus_fn = lambda k: skill_corpus(text_only, envs.world, envs.espec, k, num_envs=a.num_envs,  # noqa
                                               num_steps=a.num_steps, epsilon=a.epsilon, agent_spec=agent)
        corpus = corpus_fn(jax.random.key(config.seed + 11))
        path.parent.mkdir(parents=True, exist_ok=True)
        corpus.save(path)
    if rows == "plan":
        corpus = corpus.select(np.asarray(corpus.kind) != AGENT_KIND)
    pcfg = PretrainConfig(lm=models.lm.config, steps=a.steps, batch_size=a.batch_size,
                          learning_rate=a.learning_rate, warmup_steps=a.warmup_steps, seed=config.seed,
                          length_bucket=a.get("length_bucket", 0))
    params = pretrain_lm(pcfg, corpus, workdir=pathlib.Path(workdir) / "stages",
                         desc="stage A (LM)" if rows == "all" else "stage A (expert LM, plan rows)")
    return params, {"corpus_rows": len(corpus), "stage_a_s": round(time.perf_counter() - t0, 1)}


# -------------------------------------------------------------------------------------- stages B (+VQA), C
def _vqa_tuning(config, envs: Envs, models: Models, params, workdir):
    """Embodied-VQA question-answer pairs (labels from physics) through the frozen LM, vision side trainable (none
    for a domain without questions: `params` unchanged)."""
    b = config.stage_b
    if not vqa_families(config):
        return params, {}
    _AHEAD.wait(_vqa_job("id", b.vqa_scenes, b.vqa_per_scene))
    data = vqa.vqa_dataset(envs.train, jax.random.key(config.seed + 21), b.vqa_scenes, b.vqa_per_scene)
    examples, valid = vqa.vqa_examples(envs.world.space, data)
    n = examples.tokens.shape[0]
    tx = optim.adamw(b.learning_rate, b.vqa_steps, b.vqa_steps // 10, weight_decay=0.0, clip_norm=1.0)
    model = models.vlm

    def example_fn(d, key):
        ex_, ok = d
        w = ok.astype(jnp.float32)
        idx = jax.random.choice(key, n, (b.batch_size,), p=w / jnp.maximum(w.sum(), 1.0))
        return jax.tree.map(lambda x: x[idx], ex_), ok[idx]

    init_fn, step_fn = stages._make_step(model, tx, example_fn)
    cfg = stages.stage_b_config(steps=b.vqa_steps, batch_size=b.batch_size, learning_rate=b.learning_rate,
                                warmup_steps=b.vqa_steps // 10, seed=config.seed)
    parts = {"model": config_to_dict(models.vlm_config), "vqa": [b.vqa_scenes, b.vqa_per_scene],
             "params": stages.params_fingerprint(params)}
    out, metrics, loaded, _ = stages._run("stage_b_vqa", cfg, parts, init_fn, step_fn, params, (examples, valid),
                                          pathlib.Path(workdir) / "stages", True)
    return out, metrics


def build_vision(config, envs: Envs, models: Models, lm_params, workdir) -> tuple[Any, dict]:
    """Stage B (captions, then VQA pairs) and stage C (behaviour cloning): pi_ref, with the stage-A LM inside."""
    _, params = init_vlm(models.vlm_config, jax.random.key(config.seed + 3))
    params = stages.with_lm_params(params, lm_params)
    b, c = config.stage_b, config.stage_c
    root = pathlib.Path(workdir) / "stages"
    _AHEAD.wait(_rollout_job(b.num_envs, b.num_steps))
    sb = stages.build_stage_b(envs.train, models.vlm, params, envs.spec,
                              stages.stage_b_config(steps=b.steps, batch_size=b.batch_size, num_envs=b.num_envs,
                                                    num_steps=b.num_steps, learning_rate=b.learning_rate,
                                                    warmup_steps=b.steps // 10, seed=config.seed), root)
    params, vqa_metrics = _vqa_tuning(config, envs, models, sb.params, workdir)
    _AHEAD.wait(_rollout_job(c.num_envs, c.num_steps))
    sc = stages.build_stage_c(envs.train, models.vlm, params, envs.spec,
                              stages.stage_c_config(steps=c.steps, batch_size=c.batch_size, num_envs=c.num_envs,
                                                    num_steps=c.num_steps, learning_rate=c.learning_rate,
                                                    trainable=c.trainable, warmup_steps=c.steps // 10,
                                                    seed=config.seed), root)
    metrics = {"caption_loss": sb.metrics.get("caption_loss"), "vqa_loss": vqa_metrics.get("loss"),
               "demo_logprob_start": sc.metrics.get("demo_logprob_start"),
               "demo_logprob": sc.metrics.get("demo_logprob")}
    return sc.params, metrics


# ------------------------------------------------------------------------------------------------ EMAC+
def emac_cfg(config, loss: str | None = None):
    """The EMAC+ step's config (`train.emac.emac_config`) of an experiment config; `config.emac.horizon` (skills or
    commands per episode) when set, else the env's own limit; `loss` (else `config.emac.loss`, else "dpo"); the DPO
    options of `configs.DPO_OPTIONS` and the update's of `configs.UPDATE_OPTIONS` where the config has them."""
    e = config.emac
    loss = _loss(config, loss)
    extra = {"horizon": e.horizon} if e.get("horizon") is not None else {}
    # configs made before they were keys: defaults
    extra.update({k: e[k] for k in (*DPO_OPTIONS, *UPDATE_OPTIONS) if e.get(k) is not None})
    return emac_config(num_envs=e.num_envs, iterations=e.iterations, epochs=e.epochs, batch_size=e.batch_size,
                       num_batches=e.num_batches, buffer_capacity=e.buffer_capacity, beta=e.beta,
                       learning_rate=e.learning_rate, warmup_steps=e.warmup_steps, history_len=e.history_len,
                       lora_steps=e.lora_steps, lora_lr=e.lora_lr, loss=loss, **extra)


def _loss(config, loss: str | None = None) -> str:
    return loss or config.emac.get("loss", "dpo")


def row_loss(config, row: str) -> str:
    """The loss a row trains with: its own (`ROWS[row]["loss"]`, e.g. the CE row's), else `config.emac.loss`, else
    DPO."""
    return _loss(config, ROWS.get(row, {}).get("loss"))


def run_rows(config, envs: Envs, models: Models, lm_params, pi_ref, workdir, *, resume: bool = False):
    """EMAC+ for every row x seed, one vmapped program per loss (`ROWS[row]["loss"]`: DPO unless "ce"); returns
    (stacked EmacState [R * S] in row order, history, labels)."""
    members = row_members(config)
    losses = list(dict.fromkeys(row_loss(config, m["row"]) for m in members))
    if len(losses) <= 1:
        state, history = run_members(config, envs, models, lm_params, pi_ref, workdir, members, resume=resume,
                                     loss=losses[0] if losses else None)
        return state, history, [(m["row"], m["seed"]) for m in members]
    states, histories, order = [], [], []
    for loss in losses:
        group = [m for m in members if row_loss(config, m["row"]) == loss]
        st, hist = run_members(config, envs, models, lm_params, pi_ref, workdir, group, resume=resume, loss=loss,
                               subdir="emac" if loss == "dpo" else f"emac_{loss}")
        states.append(st)
        histories.append(hist)
        order += group
    # back to the order of row_members: row-major, as one program would have stacked them
    perm = np.asarray([order.index(m) for m in members])
    state = jax.tree.map(lambda *x: jnp.concatenate(x)[perm], *states)
    history = [{k: np.concatenate([np.atleast_1d(np.asarray(h[k])) for h in its])[perm]
                if np.ndim(its[0][k]) else its[0][k] for k in its[0]} for its in zip(*histories)]
    return state, history, [(m["row"], m["seed"]) for m in members]


def run_members(config, envs: Envs, models: Models, lm_params, pi_ref, workdir, members, *, resume: bool = False,
                subdir: str = "emac", loss: str | None = None):
    """EMAC+ for every member as one vmapped program: (stacked EmacState [M], history), the history every iteration's
    metrics of the run (a resumed run's too, the earlier ones read back from its metrics.jsonl).

    A member is `dict(label=str, row=one of ROWS, seed=int, hyper={EmacState.with_hyper keys})`: rows, seeds and
    value hyperparameters are values of the state, so any mix of them is the same compiled step."""
    jstep, make_state = members_program(config, envs, models, lm_params, pi_ref, members, loss=loss)
    stacked = make_state()
    names = list(dict.fromkeys(m["label"] for m in members))
    # the program compiled ahead, if it is this config's, members' and loss's
    aot = _AHEAD.take("emac", (config_to_dict(config), members, _loss(config, loss)))

    def step_fn(state, key):
        # the executable compiled ahead (no second trace of the step: that alone took ~50 s here); should the state
        # not be what it was compiled for, the jitted step traces and compiles (or loads) its own
        nonlocal aot
        if aot is not None:
            try:
                return aot(state, key)
            except (TypeError, ValueError) as e:
                print(f"compile-ahead: the EMAC+ executable does not take this state ({e}); compiling it here.",
                      flush=True)
                aot = None
        return jstep(state, key)

    def summary(it, mets):
        parts = []
        for name in names:
            idx = [i for i, m in enumerate(members) if m["label"] == name]
            parts.append(f"{name} {np.mean([mets['success'][i] for i in idx]):.2f}")
        extra = (f"dpo acc {np.mean(mets['dpo/accuracies']):.2f}, verified replans "
                 f"{np.sum(mets['replans/verified']):.0f}")
        return f"iteration {it + 1}: train success " + ", ".join(parts) + f" | {extra} | {mets['time_s']:.1f}s"

    rundir = pathlib.Path(workdir) / subdir
    state, _ = run(step_fn, stacked, key=jax.random.key(config.seed + 5), iterations=config.emac.iterations,
                   workdir=rundir, config=config_to_dict(config), resume=resume, desc="EMAC+", summary=summary,
                   jit=False)
    # the whole run's metrics: `run` returns only the iterations of this call (none, for a resumed run whose EMAC+ had
    # finished); its metrics.jsonl holds every iteration, those before the restart and those of this call
    return state, read_metrics(rundir)


def members_program(config, envs: Envs, models: Models, lm_params, pi_ref, members, *, loss: str | None = None):
    """`(step, make_state)`: the jitted EMAC+ iteration of all `members` at once (`step(state, key)`, the stacked
    state donated) and `make_state(lm=lm_params, vlm=pi_ref) -> stacked EmacState [M]`. The step uses `lm_params`
    and `pi_ref` only through the state, so they may be abstract: `jax.eval_shape(make_state, lm, vlm)` then gives
    the state's shapes."""
    for m in members:
        if m["row"] not in ROWS:
            raise ValueError(f"unknown row {m['row']!r}; valid: {', '.join(ROWS)}.")
    if not jax.config.jax_threefry_partitionable:
        raise ValueError("members_program: each member's key is a split of the iteration key by its row and seed "
                         "(member_key_index), which needs jax_threefry_partitionable (JAX's default); turn it on.")
    ecfg = emac_cfg(config, loss)
    init, step = make_emac(ecfg, envs.train, vlm=(models.vlm, pi_ref), expert=(models.lm, lm_params),
                           world=envs.world, expert_spec=envs.espec)
    vstep = jax.vmap(step)

    def make_state(lm=lm_params, vlm=pi_ref, demos=None):
        random_lm = models.lm.init(jax.random.key(config.seed + 99), jnp.ones((1, 8), jnp.int32))["params"]
        if demos is None and ecfg.demo_batch:
            demos = stage_c_demos(config, envs, models, vlm)
        states = []
        for m in members:
            spec = ROWS[m["row"]]
            st = init(jax.random.key(1000 * m["seed"] + config.seed), lm if spec["pretrained"] else random_lm,
                      vlm_params=vlm, demo_data=demos)
            st = st.with_switches(replan=spec["replan"], expert_finetune=spec["expert_finetune"])
            states.append(st.with_hyper(**m.get("hyper", {})))
        return jax.tree.map(lambda *x: jnp.stack(x), *states)

    ids = jnp.asarray([member_key_index(m) for m in members], jnp.int32)
    top = int(ids.max()) + 1

    def batched(state, key):
        return vstep(state, jax.random.split(key, top)[ids])

    return jax.jit(batched, donate_argnums=0), make_state


def stage_c_demos(config, envs: Envs, models: Models, params):
    """The demonstrations stage C cloned pi_ref from (the privileged expert acting, `stages.collect_demos` with
    stage C's key and sizes; `params` only fill the policy's unused branch), as EMAC+'s replayed identical pairs
    (`train.emac.demo_pairs`)."""
    c = config.stage_c
    traj = stages.collect_demos(envs.train, models.vlm, envs.spec, params, jax.random.key(config.seed),
                                num_envs=c.num_envs, num_steps=c.num_steps)
    return demo_pairs(envs.spec, traj)


def member_key_index(member: dict) -> int:
    """Which of an iteration key's splits a member's EMAC+ step takes: a function of its row and seed only
    (`seed * len(ROWS) + ROWS position`), so a member runs the same whatever else runs beside it: seed 0 of a
    `--config.seeds=3` run is the 1-seed run, a row added or dropped leaves the others as they were, and a sweep's
    settings share each seed's keys (common random numbers; the value hyperparameters are what differs). Splits
    of one key do not depend on their number (JAX's partitionable threefry, its default), so `split(key, N)[j]` is
    the same for every N > j."""
    return int(member["seed"]) * len(ROWS) + list(ROWS).index(member["row"])


# ------------------------------------------------------------------------------------------ compiling ahead
_AHEAD = CompileAhead(enabled=False)  # the jobs of the last build_pipeline (see compile_ahead)


def close_ahead() -> None:
    """Ends the compile-ahead worker of the last `build_pipeline` (its jobs not started are dropped) and prints
    how long its jobs compiled."""
    if _AHEAD.seconds:
        done = ", ".join(f"{k} {v:.0f} s" for k, v in _AHEAD.seconds.items())
        print(f"compiled ahead on a background thread: {done}", flush=True)
    _AHEAD.close()


def _rollout_job(num_envs: int, num_steps: int) -> str:
    return f"rollout {num_envs}x{num_steps}"


def _vqa_job(split: str, scenes: int, per_scene: int) -> str:
    return f"vqa {split} {min(256, scenes)}x{per_scene}"


def row_members(config) -> list[dict]:
    """The EMAC+ members of `run_rows`: every row of `config.rows` x `config.seeds` seeds."""
    return [dict(label=r, row=r, seed=s, hyper={}) for r in tuple(config.rows) for s in range(config.seeds)]


def compile_ahead(config, envs: Envs, models: Models) -> CompileAhead:
    """Queues the compilation of the programs stages B, C, EMAC+ and the evaluation will run, in the order they are
    needed, on a background thread (`_ahead.CompileAhead`): they compile while stage A runs. The stages wait for
    their program's job before its first call, which then loads it from the persistent compilation cache (the
    EMAC+ step: calls the job's executable). Only with `config.compile_ahead` (the configs' default: more than 2
    cores) and the cache on (`EMAC_JAX_CACHE=0` turns both off)."""
    global _AHEAD
    _AHEAD.close()
    _AHEAD = ahead = CompileAhead.start(bool(config.get("compile_ahead", False)))
    if not ahead.enabled:
        return ahead
    key = jax.random.key(0)
    lm = jax.eval_shape(lambda k: models.lm.init(k, jnp.ones((1, 8), jnp.int32))["params"], key)
    vlm = jax.eval_shape(lambda k, p: stages.with_lm_params(init_vlm(models.vlm_config, k)[1], p), key, lm)
    b, c, ev = config.stage_b, config.stage_c, config.eval
    shapes = dict.fromkeys([(b.num_envs, b.num_steps), (c.num_envs, c.num_steps),
                            (ev.num_envs, config.env.max_skill_steps)])
    for n, t in shapes:
        ahead.submit(_rollout_job(n, t), lambda n=n, t=t: stages.compile_rollout(
            envs.train, models.vlm, envs.spec, vlm, num_envs=n, num_steps=t))
    questions = bool(vqa_families(config))
    if questions:
        ahead.submit(_vqa_job("id", b.vqa_scenes, b.vqa_per_scene),
                     lambda: vqa.compile_vqa_dataset(envs.train, b.vqa_scenes, b.vqa_per_scene))

    # the EMAC+ program run_rows runs first: its first loss group's (all rows, unless one is trained with CE)
    members = row_members(config)
    loss = row_loss(config, members[0]["row"]) if members else _loss(config)
    members = [m for m in members if row_loss(config, m["row"]) == loss]

    def emac_job():
        jstep, make_state = members_program(config, envs, models, lm, vlm, members, loss=loss)
        return jstep.lower(jax.eval_shape(make_state, lm, vlm), key).compile()

    ahead.submit("emac", emac_job, key=(config_to_dict(config), members, loss))
    if questions and _vqa_job("id", ev.vqa_scenes, ev.vqa_per_scene) not in ahead:
        ahead.submit(_vqa_job("id", ev.vqa_scenes, ev.vqa_per_scene),
                     lambda: vqa.compile_vqa_dataset(envs.train, ev.vqa_scenes, ev.vqa_per_scene))
    balanced = eval_families(config, 0) is not None
    if balanced:  # the evaluation's resets set the task families (the other stages' resets draw them)
        ahead.submit("reset id", lambda: stages.compile_reset(envs.train, num_envs=ev.num_envs, families=True))
    if envs.ood is not None:
        ahead.submit("reset ood", lambda: stages.compile_reset(envs.ood, num_envs=ev.num_envs, families=balanced))
        if questions:
            ahead.submit(_vqa_job("ood", ev.vqa_scenes, ev.vqa_per_scene),
                         lambda: vqa.compile_vqa_dataset(envs.ood, ev.vqa_scenes, ev.vqa_per_scene))
    return ahead


# ------------------------------------------------------------------------------------------------ evaluation
def task_families(senv, obs_task: jax.Array) -> np.ndarray:
    """int[...]: the task family (`FAMILY_NAMES` order: tamp 0 p1, 1 p2; push 0-2 tasks 1-3) of each task token row
    `int32[..., TASK_LEN]`."""
    table = np.asarray(senv.tasks.tokens)
    flat = np.asarray(obs_task).reshape(-1, table.shape[1])
    ids = np.array([int(np.flatnonzero((table == row).all(1))[0]) for row in flat])
    return np.asarray(senv.tasks.rows)[ids, 0].reshape(np.asarray(obs_task).shape[:-1])


def eval_families(config, round_: int) -> jax.Array | None:
    """int32[eval.num_envs]: the task family of each episode of evaluation round `round_`, in turn across the
    rounds (tamp p1, p2, p1, ...; push tasks 1-3), so that every family gets as many episodes (within one) and
    each agent is scored on the same scenes and tasks; None for a domain with one family (manipulation), whose
    resets then draw as in the other stages."""
    n = len(FAMILY_NAMES[domain_of(config)])
    if n < 2:
        return None
    e = config.eval.num_envs
    return jnp.asarray((np.arange(e) + round_ * e) % n, jnp.int32)


def params_of(state, i):
    """The full VLM params of row-seed `i` of a stacked EmacState."""
    vs = jax.tree.map(lambda x: x[i], state.vlm)
    return optim.combine(vs.trainable, vs.frozen)


def evaluate(config, envs: Envs, models: Models, params_list, *, keep_frames: bool = False) -> list[dict]:
    """Per params: task success (%) per family (tamp: p1, p2; push: task1-task3; manipulation: skill) and VQA
    accuracy (%) per question family of the domain (tamp: q1-q4; manipulation: affordance, failure_detection; push:
    none), as `{split}/{name}` on in-distribution scenes ("id") and, when the config has them, out-of-distribution
    ones ("ood"). The episodes' task families take turns (`eval_families`): each family gets as many episodes, in
    the same scenes and tasks for every agent."""
    from tqdm.auto import tqdm

    ev = config.eval
    out = [dict() for _ in params_list]
    frames = {}
    domain = domain_of(config)
    fams = vqa_families(config)
    acc_fn = jax.jit(lambda p, b: vqa.batch_accuracy(models.vlm, p, envs.world.space, b, fams))
    splits = (("id", envs.train),) + ((("ood", envs.ood),) if envs.ood is not None else ())
    bar = tqdm(total=len(splits) * len(params_list) * ev.rounds, desc="evaluation", unit="rollout",
               dynamic_ncols=True)
    for split, senv in splits:
        bar.set_postfix(split=split)
        vbatch = None
        if fams:
            _AHEAD.wait(_vqa_job(split, ev.vqa_scenes, ev.vqa_per_scene))
            vbatch = vqa.vqa_dataset(senv, jax.random.key(config.seed + 31), ev.vqa_scenes, ev.vqa_per_scene)
        _AHEAD.wait(_rollout_job(ev.num_envs, config.env.max_skill_steps))
        _AHEAD.wait(f"reset {split}")
        for i, p in enumerate(params_list):
            fam, won = [], []
            # several fresh batches through envs.train's compiled rollout (the one stages B, C use); the ood
            # scenes differ only in layout, so they start from senv's resets (init_env) in that same rollout
            for r in range(ev.rounds):
                t = stages.rollout(envs.train, models.vlm, envs.spec, p, jax.random.key(config.seed + 41 + r),
                                   jnp.int32(stages.MODES["policy"]), num_envs=ev.num_envs,
                                   num_steps=config.env.max_skill_steps, init_env=senv,
                                   families=eval_families(config, r))
                bar.update(1)
                fam.append(task_families(senv, np.asarray(t.obs.task[:, 0])))
                won.append(np.asarray(t.won))
                if r == 0:
                    first, fam0, won0 = t, fam[0], won[0]
            fam, won = np.concatenate(fam), np.concatenate(won)
            for f, name in enumerate(FAMILY_NAMES[domain]):
                m = fam == f
                out[i][f"{split}/{name}"] = float(100 * won[m].mean()) if m.any() else float("nan")
                # the episodes' outcomes in scene order (the same scenes for every agent: paired comparisons)
                out[i][f"{split}/{name}/won"] = won[m].astype(int).tolist()
            acc = acc_fn(p, vbatch) if fams else {}
            for k, v in acc.items():
                out[i][f"{split}/{k}"] = float(100 * v)
            if keep_frames and i == 0 and split == "id":
                for f in range(len(FAMILY_NAMES[domain])):
                    idx = np.flatnonzero(fam0 == f)
                    if idx.size:
                        j = int(idx[0])
                        frames[f] = (np.asarray(first.obs.image[j]), np.asarray(first.live[j]), bool(won0[j]))
    bar.close()
    return (out, frames) if keep_frames else out

