"""What every experiment does around the pipeline: check the config, start the run directory, build the pipeline
(compiling ahead on a background thread), write the outputs; and the one-table experiments' whole driver.

    cfg_dict = start_run("rt1_tamp", config, workdir, resume)
    envs, models, lm_params, pi_ref = build_pipeline(config, workdir)
    ...                                                         # members.run_rows, evaluation.evaluate
    close_ahead(models)
    write_outputs(workdir, text, data, history, labels, title=..., gifs=...)
"""

from __future__ import annotations

import logging
import pathlib
import time

import jax
import jax.numpy as jnp

from emac_jax.agents import vqa
from emac_jax.experiments import base_models
from emac_jax.experiments.ahead import CompileAhead
from emac_jax.experiments.evaluation import episodes_job, eval_families, eval_record, evaluate, results_by_row
from emac_jax.experiments.members import (emac_cfg, loss_of, loss_subdir, members_program, params_of, row_loss,
                                          row_members, run_rows)
from emac_jax.experiments.pipeline import (Envs, Models, build_lms, build_models, build_vision, domain_of,
                                           expert_kwargs, expert_rows, jax_setup, make_envs, rollout_job,
                                           vqa_families, vqa_job)
from emac_jax.experiments.validate import check_experiment, check_workdir
from emac_jax.nn import init_vlm
from emac_jax.train import rollout as ro
from emac_jax.train import stages
from emac_jax.train.checkpoint import Checkpointer, CheckpointDamagedError, config_to_dict
from emac_jax.train.emac import validate_config

log = logging.getLogger("emac_jax.experiments")


def run_configs(config, check=None) -> tuple:
    """The configs a run builds from: `config`, or every config in `check` (e.g. a sweep's groups)."""
    return (config,) if check is None else tuple(check)


def check_config(config, check=None) -> None:
    """Raises a ValueError naming the bad key for `config` (and every config in `check`, e.g. a sweep's groups).
    Cheap: builds nothing. The command line calls it before `--overwrite` deletes anything."""
    for c in run_configs(config, check):
        check_experiment(c)
        validate_config(emac_cfg(c))
        expert_kwargs(c)
        expert_rows(c)
        world = base_models.world_of(c)
        if base_models.base_of(c) == "shipped" and base_models.read_card(world) is None:
            raise ValueError(f"config.base='shipped' but the package ships no base models of {world} "
                             f"({base_models.shipped_dir(world)}): pass --config.base=scratch.")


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
    on the compilation cache and writes `workdir/config.json` and `workdir/base_models.json` (refusing `--resume`
    into a run made with another config or over other base models, `check_base_models`; with `--resume`, checking
    the EMAC+ runs' checkpoints first: `check_checkpoints`). Returns the config as a dict."""
    import json

    check_config(config, check)
    check_workdir(workdir)
    precision = jax_setup()
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    saved = workdir / "config.json"
    cfg_dict = config_to_dict(config)
    if saved.exists() and resume and json.loads(saved.read_text()) != json.loads(json.dumps(cfg_dict)):
        from emac_jax.experiments.cli import differing_keys

        diff = "; ".join(f"{k}: {a!r} here, {b!r} in the run" for k, a, b in
                         differing_keys(config, json.loads(saved.read_text())))
        raise ValueError(f"{workdir} was run with another config ({saved}: {diff}); resume with the run's own config "
                         "(the command line's --resume loads it) or pick a new --workdir.")
    bases = check_base_models(name, workdir, run_configs(config, check), resume)
    if resume:
        check_checkpoints(name, workdir)
    saved.write_text(json.dumps(cfg_dict, indent=1) + "\n")
    record = workdir / base_models.RECORD
    if bases:
        record.write_text(json.dumps(bases, indent=1) + "\n")
    else:  # (scratch: a record left by a shipped run's --overwrite goes)
        record.unlink(missing_ok=True)
    log.info("%s: preset %s, devices %s, matmul precision %s, run directory %s", name, config.preset, jax.devices(),
             precision, workdir)
    return cfg_dict


def check_base_models(name: str, workdir, configs, resume: bool) -> dict:
    """The shipped base models `configs` load (`base_models.identity`); on `--resume`, checked against the ones the
    run was started over (`workdir/base_models.json`). The folder is no config key: a resume with another (or no)
    `$EMAC_JAX_PRETRAINED` passed the config check and silently continued checkpoints trained over another base. A
    ValueError names both cards and the fix; a run made before the record existed is warned about (and recorded)."""
    import json

    bases = base_models.identity(configs)
    record = pathlib.Path(workdir) / base_models.RECORD
    if not resume or not bases:
        return bases
    try:
        ran = json.loads(record.read_text()) if record.is_file() else None
    except (json.JSONDecodeError, UnicodeDecodeError):
        ran = None
    if not isinstance(ran, dict):
        if (pathlib.Path(workdir) / "config.json").exists():
            log.warning("%s: %s records no base models (a run made before the record, or a damaged one): resuming "
                        "over %s, which cannot be checked against the ones the run was started over", name, record,
                        ", ".join(f"{w} ({b['folder']})" for w, b in bases.items()))
        return bases
    for world, now in bases.items():
        was = ran.get(world)
        if not isinstance(was, dict) or was.get("card_sha256") == now["card_sha256"]:
            continue  # (a world the run did not record: its config differed, refused before this)
        old = pathlib.Path(str(was.get("folder", "?")))
        pkg = base_models.PACKAGE_ROOT.resolve()
        if old.parent == pkg and pathlib.Path(now["folder"]).parent == pkg:
            fix = ("check out the commit whose emac_jax/pretrained/ the run used (the package's base models have a "
                   "new version since)")
        elif old.parent == pkg:
            fix = "unset EMAC_JAX_PRETRAINED (the run used the package's own)"
        else:
            fix = f"set EMAC_JAX_PRETRAINED={old.parent} (the folder the run used)"
        raise ValueError(f"{name}: {workdir} was run over other base models of {world} ({record}: card "
                         f"{old / base_models.CARD}, sha256 {str(was.get('card_sha256'))[:16]}...) than would be "
                         f"loaded now ({now['folder']}/{base_models.CARD}, sha256 {now['card_sha256'][:16]}...): its "
                         f"checkpoints were trained over those. To resume, {fix}; or start a new --workdir (or "
                         "--overwrite: its EMAC+ runs start again).")
    return bases


def check_checkpoints(name: str, workdir) -> None:
    """On `--resume`, before any stage is built: every EMAC+ run in `workdir` (`cli.held_runs`) has an intact step to
    continue from. A damaged newer step is skipped with a warning and moved aside (`Checkpointer.latest_step`), so
    the run then resumes from the step before it; a run with no intact step raises `CheckpointDamagedError` naming
    it and the fix. (Found only at its restore, after the stages, this cost minutes of rebuilding first.) The cached
    stages' checkpoints are checked when each stage loads (`stages.run_stage`), which rebuilds a damaged one."""
    from emac_jax.experiments.cli import held_runs

    for run in held_runs(workdir):
        try:
            with Checkpointer(run / "checkpoints") as ckpt:
                ckpt.latest_step()
        except CheckpointDamagedError as e:
            raise CheckpointDamagedError(f"{name}: {e} For this experiment: --overwrite in place of --resume starts "
                                         "its EMAC+ runs again, keeping the cached stages.") from None


def build_pipeline(config, workdir):
    """Scenes, models, stage A (the expert's prior) and stages B, C (pi_ref), each built once and cached:
    `(envs, models, lm_params, pi_ref)`."""
    log.info("building the scenes (MuJoCo MJX, %d px) and the models (vision %s, LM %s)", config.env.image_size,
             config.model.vision, config.model.lm)
    envs = make_envs(config)
    models = build_models(config, envs)
    compile_ahead(config, envs, models, workdir=workdir)
    lm_params, vlm_lm, a_metrics = build_lms(config, envs, models, workdir)
    log.info("stage A done: %s", a_metrics)
    pi_ref, v_metrics = build_vision(config, envs, models, vlm_lm, workdir)
    log.info("stages B, C done: %s", v_metrics)
    return envs, models, lm_params, pi_ref


def compile_ahead(config, envs: Envs, models: Models, emac: bool = True, workdir=None) -> CompileAhead:
    """Queues the compilation of the programs stages B, C, EMAC+ and the evaluation will run, in the order they are
    needed, on a background thread (`ahead.CompileAhead`): they compile while stage A runs. The stages wait for
    their program's job before its first call, which then loads it from the persistent compilation cache (the
    EMAC+ step: calls the job's executable). Only with `config.compile_ahead` (the configs' default: more than 2
    cores) and the cache on (`EMAC_JAX_CACHE=0` turns both off). `emac=False` leaves out the EMAC+ step (the
    pretrain command runs none), as does a `workdir` whose EMAC+ run has all its iterations (a `--resume` that only
    evaluates: compiling the step it never runs cost a resumed gpu-preset run 3 of its 6 minutes)."""
    models.ahead.close()
    models.ahead = ahead = CompileAhead.start(bool(config.get("compile_ahead", False)))
    if not ahead.enabled:
        return ahead
    key = jax.random.key(0)
    lm = jax.eval_shape(lambda k: models.lm.init(k, jnp.ones((1, 8), jnp.int32))["params"], key)
    vlm = jax.eval_shape(lambda k, p: stages.with_lm_params(init_vlm(models.vlm_config, k)[1], p), key, lm)
    b, c, ev = config.stage_b, config.stage_c, config.eval
    for n, t in dict.fromkeys([(b.num_envs, b.num_steps), (c.num_envs, c.num_steps)]):
        ahead.submit(rollout_job(n, t), lambda n=n, t=t: ro.compile_rollout(
            envs.train, models.vlm, envs.spec, vlm, num_envs=n, num_steps=t))
    episodes, t = ev.rounds * ev.num_envs, config.env.max_skill_steps
    ahead.submit(episodes_job(episodes, ev.num_envs, t), lambda: ro.compile_episodes(
        envs.train, models.vlm, envs.spec, vlm, episodes=episodes, slots=ev.num_envs, num_steps=t,
        record=eval_record(config)))
    questions = bool(vqa_families(config))
    if questions and not b.get("vqa_fresh", False):  # a fixed pool of stage B's questions (fresh: in its step)
        ahead.submit(vqa_job("id", b.vqa_scenes, b.vqa_per_scene),
                     lambda: vqa.compile_vqa_dataset(envs.train, b.vqa_scenes, b.vqa_per_scene))

    # the EMAC+ program run_rows runs first: its first loss group's (all rows, unless one is trained with CE)
    members = row_members(config)
    loss = row_loss(config, members[0]["row"]) if members else loss_of(config)
    members = [m for m in members if row_loss(config, m["row"]) == loss]

    def emac_job():
        jstep, make_state = members_program(config, envs, models, lm, vlm, members, loss=loss)
        return jstep.lower(jax.eval_shape(make_state, lm, vlm), key).compile()

    if emac and not emac_finished(config, workdir, loss_subdir(config, loss)):
        ahead.submit("emac", emac_job, key=(config_to_dict(config), members, loss))
    if questions and vqa_job("id", ev.vqa_scenes, ev.vqa_per_scene) not in ahead:
        ahead.submit(vqa_job("id", ev.vqa_scenes, ev.vqa_per_scene),
                     lambda: vqa.compile_vqa_dataset(envs.train, ev.vqa_scenes, ev.vqa_per_scene))
    balanced = eval_families(config, 0) is not None
    if balanced:  # the evaluation's resets set the task families (the other stages' resets draw them)
        ahead.submit("reset id", lambda: ro.compile_reset(envs.train, num_envs=ev.num_envs, families=True))
    if envs.ood is not None:
        ahead.submit("reset ood", lambda: ro.compile_reset(envs.ood, num_envs=ev.num_envs, families=balanced))
        if questions:
            ahead.submit(vqa_job("ood", ev.vqa_scenes, ev.vqa_per_scene),
                         lambda: vqa.compile_vqa_dataset(envs.ood, ev.vqa_scenes, ev.vqa_per_scene))
    return ahead


def emac_finished(config, workdir, subdir: str = "emac") -> bool:
    """Whether `workdir/subdir` holds an EMAC+ run checkpointed after all of `config.emac.iterations`."""
    if workdir is None:
        return False
    directory = pathlib.Path(workdir) / subdir / "checkpoints"
    if not directory.is_dir():
        return False
    with Checkpointer(directory) as ckpt:
        last = ckpt.latest_step()
    return last is not None and last >= config.emac.iterations


def close_ahead(models: Models) -> None:
    """Ends the compile-ahead worker of `models` (`compile_ahead`) (its jobs not started are dropped) and prints
    how long its jobs compiled."""
    if models.ahead.seconds:
        done = ", ".join(f"{k} {v:.0f} s" for k, v in models.ahead.seconds.items())
        log.info("compiled ahead on a background thread: %s", done)
    models.ahead.close()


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
    close_ahead(models)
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
