"""The paper's Table 1 (ALFWorld): success and average steps per task type, EMAC+ beside its ablations.

    python -m emac_jax.experiments.alfworld                              # CPU-scaled default (preset "cpu")
    python -m emac_jax.experiments.alfworld --config.preset=gpu          # one GPU
    python -m emac_jax.experiments.alfworld --workdir runs/x --resume

Needs `ALFWORLD_DATA` (the folder holding `json_2.1.1/`). The pipeline of the tabletop experiments on the ALFWorld
twin (`envs.alfworld`, real games): stage A trains the expert M_l on the searching expert's plans in the text
world (`agents.alfworld_corpus.alfworld_corpus`), stage B aligns the VLM's vision with the text observations (captions),
stage C clones the privileged expert in the visual world (pi_ref), then EMAC+ (Algorithm 1) trains the rows, all
seeds of one loss in one vmapped program, on the `train_split` games (default `valid_train`).

Evaluation: every game of the table's split once, 30 commands at most (EMMA's episodes), on ALFWorld's 134
out-of-distribution games when `$ALFWORLD_DATA` holds `valid_unseen`, else on `valid_seen` (the output says which),
and on `generated_per_type` new games of each task type (`envs.alfworld.generator`, a second table). Rows: EMAC+,
EMAC+ w/ CE loss, EMAC+ w/o LLM re-planning (the paper's: no Eq. 3 fine-tune of the expert), the BC-only VLM (pi_ref,
EMAC+'s start) and the text-only expert (stage A's M_l acting in the text world, no pixels). Success (%) and average
steps (a failed episode counts 30) per task type; the paper's Table 1 rows (EMAC+, EMMA, Reflexion) beside ours.
The run directory holds `config.json`, `emac/metrics.jsonl` (and `emac_ce/` for the CE row), `table.md` /
`table.json`, `curves.png`, one GIF per task type (an EMAC+ evaluation episode) and the checkpoints.

The robustness figure (`robustness.png` and a table): average success against the noise rate
(`config.eval.noise_rates`, 0 to 0.5) on `config.eval.noise_games` games of the split, EMAC+ and the BC-only VLM
under visual noise (crop, enlarge, random patch), the text-only expert under token noise. The expert-vs-EMAC+ curve
(`expert_curve.png`): the text-only expert over `config.eval.expert_trials` trials of those games (memory P and a
LoRA round between trials) beside EMAC+'s training success per iteration.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

log = logging.getLogger("emac_jax.experiments")


TYPES = {  # task folder prefix -> the paper's column
    "pick_and_place_simple": "Pick", "pick_clean_then_place_in_recep": "Clean",
    "pick_heat_then_place_in_recep": "Heat", "pick_cool_then_place_in_recep": "Cool",
    "look_at_obj_in_light": "Look", "pick_two_obj_and_place": "Pick2",
}
COLUMNS = ("avg",) + tuple(TYPES.values())
PAPER = {  # Table 1 of the paper: success rate (%) per task type (average steps are beside them in the paper)
    "EMAC+": (88.0, 79.0, 93.0, 90.0, 90.0, 88.0, 74.0),
    "EMMA": (82.0, 71.0, 94.0, 85.0, 83.0, 88.0, 67.0),
    "Reflexion (text world)": (91.0, 96.0, 100.0, 81.0, 83.0, 94.0, 88.0),
}
PAPER_STEPS = {
    "EMAC+": (17.5, 17.3, 15.5, 18.8, 18.3, 16.6, 21.0),
    "EMMA": (19.5, 19.3, 17.5, 19.6, 19.9, 19.6, 22.4),
    "Reflexion (text world)": (18.7, 17.4, 17.0, 19.4, 21.6, 16.9, 21.6),
}
ROW_NAMES = {"emac": "EMAC+", "ce": "EMAC+ w/ CE loss", "frozen_llm": "EMAC+ w/o LLM re-planning",
             "abla": "EMAC+ (abla: no LM pretraining)", "oracle": "EMAC+ (oracle teacher: the privileged expert)",
             "pi_ref": "BC-only VLM (pi_ref)",
             "text_expert": "text-only expert M_l (stage A)"}


@dataclasses.dataclass
class Games:
    train: object  # GameSet EMAC+ and stages B, C play
    evals: dict    # {split name: GameSet} the table's games
    all: object    # GameSet of every game (one vocabulary)
    paths: dict    # {name: [paths]}


def load_splits(config, workdir) -> Games:
    """The train games, the table's games (`configs.alfworld.eval_split`) and generated ones, in one `load_games`
    call (one vocabulary: one LM for all), split into sets."""
    from emac_jax.envs.alfworld import Limits, filtered_games, load_games
    from emac_jax.envs.alfworld.data import balanced_games as cut
    from emac_jax.envs.alfworld.generator import TASK_TYPES, write_game
    from emac_jax.experiments.configs.alfworld import eval_split

    d = config.data
    train = cut(filtered_games(None, d.train_split), d.max_train_games)
    split = eval_split(config)
    evals = {split: cut(filtered_games(None, split), d.max_eval_games)}
    if d.generated_per_type:
        folder = pathlib.Path(workdir) / "generated_games"
        evals["generated"] = [write_game(str(folder), 10_000 + s, t, train[0]) for t in TASK_TYPES
                              for s in range(d.generated_per_type)]
    paths = {"train": train, **evals}
    flat = [p for ps in paths.values() for p in ps]
    games = load_games(flat, Limits(image_size=config.env.image_size))
    sets, start = {}, 0
    for name, ps in paths.items():
        sets[name] = games.subset(np.arange(start, start + len(ps)))
        start += len(ps)
    return Games(train=sets["train"], evals={k: sets[k] for k in evals}, all=games, paths=paths)


def make_envs(config, games: Games):
    from emac_jax.agents import policy as pol
    from emac_jax.agents.textworld import TextWorld
    from emac_jax.envs.alfworld import AlfworldEnv
    from emac_jax.experiments import pipeline

    train = AlfworldEnv(games.train)
    # step markers for the longest plan: a replan from the corpus' last step, stage_a.plan_steps (<= 16) ahead
    world = TextWorld.for_alfworld(games.all, max_steps=max(config.env.max_steps, config.stage_a.num_steps) + 16)
    spec = pol.PolicySpec.for_env(train, world.space, history_len=config.emac.history_len)
    return pipeline.Envs(train=train, ood=None, world=world, spec=spec, espec=pipeline.expert_spec(config, world.space))


def task_types(games) -> list[str]:
    from emac_jax.envs.alfworld import task_type_of

    return [TYPES.get(task_type_of(i.path), task_type_of(i.path)) for i in games.infos]


def _chunks(env, games, size: int) -> list:
    """Start states of every game once, in chunks of `size` (the last padded with game 0): [(states, real count)].
    One compiled reset per env serves every set and chunk (the scenes are its arguments)."""
    from emac_jax.envs.alfworld.env import jit_reset_batch

    n, out = len(games), []
    for lo in range(0, n, size):
        idx = np.where(np.arange(lo, lo + size) < n, np.arange(lo, lo + size), 0)
        out.append((jit_reset_batch(env, jax.tree.map(lambda x: x[jnp.asarray(idx)], games.scenes)),
                    int(min(size, n - lo))))
    return out


def stage_a_lms(config, envs, models, games: Games, workdir):
    """Stage A on ALFWorld: the searching expert's plans on the train games (`agents.alfworld_corpus.alfworld_corpus`), then
    causal-LM training; cached under `workdir/stages` by the config and the train games (other scripts, e.g.
    `experiments/expert_table.py`, reuse a run's LM by pointing at its workdir). Returns (the expert's params, the
    VLM's LM params, metrics): one LM unless `config.stage_a.expert_rows="plan"` (`pipeline.build_lms`)."""
    from emac_jax.agents.alfworld_corpus import alfworld_corpus
    from emac_jax.experiments import pipeline

    a = config.stage_a

    def corpus_fn(key):
        return alfworld_corpus(envs.train, envs.world, envs.espec, key, num_envs=a.num_envs, num_steps=a.num_steps,
                               epsilon=a.epsilon, plan_steps=a.plan_steps,
                               agent_spec=pipeline.agent_rows_spec(config, envs))

    data_key = [os.path.realpath(p) for p in games.paths["train"]]  # any spelling of $ALFWORLD_DATA: one cache entry
    return pipeline.build_lms(config, envs, models, workdir, corpus_fn=corpus_fn, data_key=data_key)


def stage_a(config, envs, models, games: Games, workdir):
    """The expert's LM of `stage_a_lms` and the metrics: (params, metrics)."""
    expert, _, metrics = stage_a_lms(config, envs, models, games, workdir)
    return expert, metrics


def per_type(types, won, steps) -> dict:
    """{column: success %} and {column/steps: mean steps} over the episodes (avg: over all episodes)."""
    out = {}
    types = np.asarray(types)
    for col in COLUMNS:
        m = np.ones(len(types), bool) if col == "avg" else types == col
        out[col] = float(100 * np.mean(won[m])) if m.any() else float("nan")
        out[f"{col}/steps"] = float(np.mean(steps[m])) if m.any() else float("nan")
    return out


def evaluate(config, envs, models, params_list, games: Games, *, keep_frames: bool = False, visual_noise=None,
             progress: bool = True):
    """Per params: success and average steps per task type on every game of each evaluation set (the VLM's greedy
    episodes of `config.env.max_steps` commands), as `{set}/{column}` and `{set}/{column}/steps`. `visual_noise`:
    the VLM sees its images under the paper's noise at this rate (`ro.rollout`)."""
    from tqdm.auto import tqdm

    from emac_jax.train import rollout as ro

    size, T = config.stage_c.num_envs, config.env.max_steps
    out = [dict() for _ in params_list]
    frames = {}
    total = sum(-(-len(g) // size) for g in games.evals.values()) * len(params_list)
    bar = tqdm(total=total, desc="evaluation", unit="rollout", dynamic_ncols=True, disable=not progress)
    for name, gs in games.evals.items():
        types = task_types(gs)
        bar.set_postfix(games=name)
        starts = _chunks(envs.train, gs, size)  # the same start states for every agent
        for i, p in enumerate(params_list):
            won, steps = [], []
            for c, (init, real) in enumerate(starts):
                t = ro.rollout(envs.train, models.vlm, envs.spec, p, jax.random.key(config.seed + 41),
                               jnp.int32(ro.MODES["policy"]), num_envs=size, num_steps=T, init_state=init,
                               visual_noise=visual_noise, fallback=config.eval.get("fallback", "invalid"))
                bar.update(1)
                won.append(np.asarray(t.won)[:real]), steps.append(np.asarray(t.steps)[:real])
                if keep_frames and i == 0 and name == next(iter(games.evals)):
                    for j in range(real):
                        ty = types[c * size + j]
                        if ty not in frames:
                            frames[ty] = (np.asarray(t.obs.image[j]), np.asarray(t.live[j]))
            won = np.concatenate(won)
            out[i].update({f"{name}/{k}": v for k, v in per_type(types, won, np.concatenate(steps)).items()})
            out[i][f"{name}/avg/won"] = won.astype(int).tolist()  # per game, for the paired difference
    bar.close()
    return (out, frames) if keep_frames else out


def evaluate_text_expert(config, envs, models, lm_params, games: Games) -> dict:
    """The text-only expert: stage A's M_l acting closed loop in the text world (the twin's text observations, no
    pixels, no memory), greedy, on the same games: `{set}/{column}` success and `{set}/{column}/steps`."""
    return text_expert_trials(config, envs, models, lm_params, games, trials=1)[0]["results"]


@functools.partial(jax.jit, static_argnames=("env", "lm", "spec", "world", "num_steps", "retro"))
def _expert_chunk(env, lm, spec, world, params, adapters, entries, states, keys, text_noise, *, num_steps: int,
                  retro: bool):
    """The text-only expert on a batch of games (vmapped `run_expert`): (won, steps taken, and with `retro` the
    `Retrospection` of every episode, else None). One program per env, model, spec and batch; the adapters, the
    memory entries and the noise rate (None: no noise ops) are arguments."""
    from emac_jax.agents import expert as ex
    cmds = env.command_table

    def one(e, state, k):
        traj = ex.run_expert(lm, params, adapters, spec, world, env.step, state, e, k, num_steps, commands_fn=cmds,
                             text_noise=text_noise)
        r = (ex.retrospect(lm, params, adapters, spec, world, env.step, traj, e, jax.random.fold_in(k, 1),
                           commands_fn=cmds) if retro else None)
        return traj.success, jnp.sum(traj.live).astype(jnp.int32), r

    return jax.vmap(one)(entries, states, keys)


def text_expert_trials(config, envs, models, lm_params, games: Games, *, trials: int, lora_steps: int = 0,
                       lora_lr: float = 1e-3, text_noise: float | None = None, seed: int | None = None,
                       progress: bool = True) -> list[dict]:
    """The text-only expert over `trials` trials of every evaluation game (Reflexion's protocol; the paper's
    "LLM agent planning in the textual world"): trial 1 as `evaluate_text_expert`; after each trial, retrospective
    feedback on every failed episode (first failing step, a replan with the environment's feedback, executed in
    the twin and kept only if it wins), the verified replans pushed into memory P (per game, 3 at most, FIFO; the
    next trial's prompts show them) and, with `lora_steps > 0`, one LoRA round (Eq. 3, rank 8 on q/v) on them.
    `text_noise`: the rate of random token replacement in what the expert reads (the robustness figure).

    Returns one dict per trial: `results` ({set}/{column} as `evaluate_text_expert`), `won` and `steps`
    ({set: per-game arrays}), and for every trial but the last `failed` / `verified` (replans per set),
    `verified_games` ({set: bool per game, its replan won}) and `lora` (the round's last metrics)."""
    from tqdm.auto import tqdm

    from emac_jax import lora
    from emac_jax.agents import expert as ex
    from emac_jax.agents.finetune import finetune_adapters
    from emac_jax.agents.memory import gather
    from emac_jax.envs.alfworld import AlfworldEnv
    from emac_jax.train.emac import emac_config

    if trials < 1:
        raise ValueError(f"text_expert_trials: trials must be >= 1 (got {trials}).")
    if text_noise is not None and not 0.0 <= text_noise <= 1.0:
        raise ValueError(f"text_expert_trials: text_noise must be a rate in [0, 1] (got {text_noise!r}).")
    env = AlfworldEnv(envs.train.games, render=False)  # equal to any other text env of these games: one compile
    size, T = config.stage_c.num_envs, config.env.max_steps
    spec, world, lm = envs.espec, envs.world, models.lm
    key = jax.random.key(config.seed + 51 if seed is None else seed)
    rate = None if text_noise is None else jnp.float32(text_noise)
    run = functools.partial(_expert_chunk, env, lm, spec, world, lm_params, num_steps=T)
    d = emac_config()  # the adapters EMAC+'s expert fine-tunes (rank 8 on q/v)
    adapters = lora.lora_init(jax.random.key(0), lm_params, rank=d.lora_rank, alpha=d.lora_alpha,
                              targets=d.lora_targets)
    memory = {name: spec.memory(len(gs)) for name, gs in games.evals.items()}
    starts = {name: _chunks(env, gs, size) for name, gs in games.evals.items()}
    out = []
    bar = tqdm(total=trials * sum(len(c) for c in starts.values()), desc="text-only expert", unit="rollout",
               dynamic_ncols=True, disable=not progress)
    for trial in range(trials):
        last = trial == trials - 1
        rec = {"results": {}, "won": {}, "steps": {}}
        retros = {name: [] for name in games.evals}  # this trial's retrospections per set (real games only)
        for name, gs in games.evals.items():
            won, steps = [], []
            for c, (init, real) in enumerate(starts[name]):
                ids = jnp.asarray(np.minimum(np.arange(c * size, (c + 1) * size), len(gs) - 1))
                ks = jax.random.split(jax.random.fold_in(key, trial), size)
                w, n, r = run(adapters, gather(memory[name], ids), init, ks, rate, retro=not last)
                if not last:
                    r = jax.tree.map(lambda x: x[:real], r)  # the padded slots are no games
                    memory[name] = ex.push_retrospection(memory[name], ids[:real], r)
                    retros[name].append(r)
                won.append(np.asarray(w)[:real]), steps.append(np.asarray(n)[:real])
                bar.update(1)
            won, steps = np.concatenate(won), np.concatenate(steps)
            steps = np.where(won, steps, T)
            rec["won"][name], rec["steps"][name] = won, steps
            rec["results"].update({f"{name}/{k}": v for k, v in per_type(task_types(gs), won, steps).items()})
        if not last:
            rec["failed"] = {n: sum(int(r.failed.sum()) for r in rs) for n, rs in retros.items()}
            rec["verified_games"] = {n: np.concatenate([np.asarray(r.verified, bool) for r in rs]) if rs
                                     else np.zeros(0, bool) for n, rs in retros.items()}
            rec["verified"] = {n: int(v.sum()) for n, v in rec["verified_games"].items()}
            rec["lora"] = {}
            if lora_steps:
                every = [r for rs in retros.values() for r in rs]
                batch = ex.retro_batch(jax.tree.map(lambda *x: jnp.concatenate(x), *every))
                adapters, rec["lora"] = finetune_adapters(lm, lm_params, adapters, batch, steps=lora_steps,
                                                          learning_rate=lora_lr)
        out.append(rec)
    bar.close()
    return out


def noise_games(config, games: Games) -> Games:
    """The robustness figure's and the expert curve's games: `config.eval.noise_games` of the table's split, the
    task types taking turns (0: all of them)."""
    from emac_jax.envs.alfworld.data import balanced_games
    from emac_jax.experiments.configs.alfworld import eval_split

    split = eval_split(config)
    paths = games.paths[split]
    keep = balanced_games(paths, config.eval.noise_games)
    pos = {p: i for i, p in enumerate(paths)}
    return dataclasses.replace(games, evals={split: games.evals[split].subset([pos[p] for p in keep])})


def robustness(config, envs, models, agents: dict, lm_params, games: Games) -> dict:
    """The paper's robustness figure: average success (%) against the noise rate (`config.eval.noise_rates`) on
    `noise_games`: each VLM agent of `agents` ({name: params}) under visual noise (crop, enlarge, random patch,
    each w.p. the rate), the text-only expert under token noise (each token of what it reads replaced w.p. the
    rate). One compiled program per agent kind serves every rate."""
    from tqdm.auto import tqdm

    sub = noise_games(config, games)
    (split,) = sub.evals
    rates = [float(r) for r in config.eval.noise_rates]
    out = {"rates": rates, "games": len(sub.evals[split]), "split": split,
           "series": {f"{n} (visual noise)": [] for n in agents}}
    out["series"][ROW_NAMES["text_expert"] + " (token noise)"] = []
    names = list(out["series"])
    for rate in tqdm(rates, desc="robustness", unit="rate", dynamic_ncols=True):
        res = evaluate(config, envs, models, list(agents.values()), sub, visual_noise=rate, progress=False)
        for n, r in zip(names, res):
            out["series"][n].append(r[f"{split}/avg"])
        text = text_expert_trials(config, envs, models, lm_params, sub, trials=1, text_noise=rate, progress=False)
        out["series"][names[-1]].append(text[0]["results"][f"{split}/avg"])
    return out


def expert_curve(config, envs, models, lm_params, games: Games, history, members) -> dict:
    """The appendix's expert-vs-EMAC+ figure: the text-only expert's success (%) over `config.eval.expert_trials`
    trials of `noise_games` (memory P of verified replans and a LoRA round of `config.emac.lora_steps` between
    trials, as EMAC+'s expert gets) beside EMAC+'s training success per iteration (its own episodes on the train
    games, mean over the row's seeds: `members`, their indices in the history's per-member arrays)."""
    sub = noise_games(config, games)
    (split,) = sub.evals
    trials = text_expert_trials(config, envs, models, lm_params, sub, trials=config.eval.expert_trials,
                                lora_steps=config.emac.lora_steps, lora_lr=config.emac.lora_lr)
    return {"split": split, "games": len(sub.evals[split]),
            "expert": [t["results"][f"{split}/avg"] for t in trials],
            "verified": [sum(t["verified"].values()) for t in trials[:-1]],
            "emac": [float(100 * np.mean(np.asarray(h["success"])[members])) for h in history]}


def _series_table(corner: str, x, series: dict) -> str:
    """A markdown table: one row per series ({label: values}), one column per x."""
    head = f"| {corner} | ".replace("|  |", "| |") + " | ".join(f"{v:g}" for v in x) + " |"
    rows = [f"| {n} | " + " | ".join(f"{v:.1f}" for v in vals) + " |" for n, vals in series.items()]
    return "\n".join([head, "|---|" + "---|" * len(x)] + rows)


def _noise_outputs(workdir, rob: dict | None, curve: dict | None) -> str:
    """robustness.png / expert_curve.png and their markdown tables."""
    from emac_jax.experiments import report

    parts = []
    if rob:
        report.plot_lines(pathlib.Path(workdir) / "robustness.png", rob["rates"], rob["series"], xlabel="noise rate",
                          ylabel="success (%)", title=f"Robustness ({rob['games']} {rob['split']} games)")
        parts.append(f"### Success (%) vs noise rate ({rob['games']} {rob['split']} games; robustness.png)\n\n"
                     + _series_table("agent", rob["rates"], rob["series"]))
    if curve:
        k = max(len(curve["expert"]), len(curve["emac"]))
        series = {f"text-only expert, trial k ({curve['games']} {curve['split']} games)": curve["expert"],
                  "EMAC+, iteration k (its training episodes)": curve["emac"]}
        report.plot_lines(pathlib.Path(workdir) / "expert_curve.png", list(range(1, k + 1)), series,
                          xlabel="trial / EMAC+ iteration", ylabel="success (%)", title="Expert vs EMAC+")
        parts.append("### The expert over trials beside EMAC+ over iterations (success %; expert_curve.png)\n\n"
                     + _series_table("", range(1, k + 1), series)
                     + f"\n\nVerified replans kept between the expert's trials: {curve['verified']}.")
    return "\n\n".join(parts)


def _tables(results: dict, sets, split: str) -> str:
    from emac_jax.experiments import report

    heads = ("avg.",) + COLUMNS[1:]
    parts = []
    for name in sets:
        where = ("ALFWorld's out-of-distribution games" if name == "valid_unseen" else
                 "generated games (envs.alfworld.generator)" if name == "generated" else f"ALFWorld's {name} games")
        cols = [f"{name}/{c}" for c in COLUMNS]
        ours = report.table_rows(results, cols)
        paper = PAPER if name == split else None
        parts.append(report.markdown_table(ours, cols, [f"{h} (%)" for h in heads], paper=paper,
                                           title=f"ALFWorld success per task type: {where}"))
        cols = [f"{name}/{c}/steps" for c in COLUMNS]
        steps = report.table_rows(results, cols)
        parts.append(report.markdown_table(steps, cols, [f"{h} steps" for h in heads],
                                           paper=PAPER_STEPS if name == split else None,
                                           title=f"Average steps (30 = never solved): {where}"))
    return "\n\n".join(parts)


def check(config) -> None:
    """The config's values and the data folder, checked before anything is built or deleted (a ValueError names the
    bad key)."""
    from emac_jax.experiments import harness, members, pipeline

    if pipeline.domain_of(config) != "alfworld":
        raise ValueError(f"config.env.domain={pipeline.domain_of(config)!r}; this experiment is ALFWorld's "
                         "(rt1_tamp, rt1_planning, rt1_manipulation are the tabletop ones).")
    for r in config.rows:
        if r not in members.ROWS:
            raise ValueError(f"unknown row {r!r} in config.rows; valid: {', '.join(members.ROWS)}.")
    e = config.eval
    if any(not 0.0 <= float(r) <= 1.0 for r in e.noise_rates) or e.noise_games < 0 or e.expert_trials < 0:
        raise ValueError(f"config.eval.noise_rates={tuple(e.noise_rates)} must be rates in [0, 1], "
                         f"noise_games={e.noise_games} and expert_trials={e.expert_trials} >= 0 (0 skips the curve).")
    from emac_jax.agents.policy import FALLBACKS

    if e.get("fallback", "invalid") not in FALLBACKS:
        raise ValueError(f"config.eval.fallback={e.fallback!r}; valid: {', '.join(FALLBACKS)}.")
    from emac_jax.envs.alfworld import data_root, filtered_games

    harness.check_config(config)
    data_root()  # a clear error when ALFWORLD_DATA is unset or wrong
    from emac_jax.experiments.configs.alfworld import eval_split

    for split in dict.fromkeys((config.data.train_split, eval_split(config))):  # empty splits, unreadable files
        filtered_games(None, split)


def main(config, workdir: pathlib.Path, resume: bool) -> dict:
    from emac_jax.experiments import evaluation, harness, members, pipeline, report
    from emac_jax.experiments.configs.alfworld import eval_split

    check(config)  # before anything compiles
    cfg_dict = harness.start_run("alfworld", config, workdir, resume)
    t_start = time.perf_counter()
    games = load_splits(config, workdir)
    split = eval_split(config)
    log.info("games: %d to train on (%s), %s", len(games.train), config.data.train_split,
             ", ".join(f"{len(g)} to evaluate on ({k})" for k, g in games.evals.items()))
    envs = make_envs(config, games)
    models = pipeline.build_models(config, envs)
    lm_params, vlm_lm, a_metrics = stage_a_lms(config, envs, models, games, workdir)
    log.info("stage A done: %s", a_metrics)
    pi_ref, v_metrics = pipeline.build_vision(config, envs, models, vlm_lm, workdir)
    log.info("stages B, C done: %s", v_metrics)
    state, history, labels = members.run_rows(config, envs, models, lm_params, pi_ref, workdir, resume=resume)
    params = [members.params_of(state, i) for i in range(len(labels))] + [pi_ref]
    evals, frames = evaluate(config, envs, models, params, games, keep_frames=True)
    results = evaluation.results_by_row(labels, evals, ROW_NAMES)
    if config.eval.text_expert:
        results[ROW_NAMES["text_expert"]] = [evaluate_text_expert(config, envs, models, lm_params, games)]
    rob = curve = None
    row = "emac" if ("emac", 0) in labels else labels[0][0]  # the figures' EMAC+ row (its seeds: members)
    members = [i for i, (r, _) in enumerate(labels) if r == row]
    if config.eval.noise_rates:
        agents = {ROW_NAMES[row]: params[members[0]], ROW_NAMES["pi_ref"]: pi_ref}
        rob = robustness(config, envs, models, agents, lm_params, games)
    if config.eval.expert_trials:
        curve = expert_curve(config, envs, models, lm_params, games, history, members)
    # the paired difference of every VLM row to the BC start, game by game (every agent played the same games)
    cols = [f"{name}/avg" for name in games.evals]
    diffs = report.difference_rows(evaluation.outcomes_by_row(results, cols), ROW_NAMES["pi_ref"], cols)
    wall = time.perf_counter() - t_start
    text = _tables(results, games.evals, split) + "\n\n" + report.difference_table(
        diffs, cols, list(games.evals), base=ROW_NAMES["pi_ref"],
        title="ALFWorld: success minus the BC-only VLM's, paired (all task types)") + (
        f"\n\nOurs: mean ± 95% CI over {config.seeds} seed(s) (preset {config.preset}); EMAC+ trained on "
        f"{len(games.train)} {config.data.train_split} games; every evaluation game once, greedy, "
        f"{config.env.max_steps} commands at most. The paper's rows are its Table 1 (on ALFWorld's "
        f"out-of-distribution games{'' if split == 'valid_unseen' else '; ours here are on ' + split}). "
        f"Wall time {wall / 60:.1f} min.")
    extra = _noise_outputs(workdir, rob, curve)
    text += f"\n\n{extra}" if extra else ""
    data = {"config": cfg_dict, "labels": labels, "results": results, "eval_split": split,
            "difference_to_pi_ref": diffs,
            "games": {k: len(v) for k, v in games.paths.items()}, "robustness": rob, "expert_curve": curve}
    gifs = {f"episode_{ty.lower()}": fr for ty, fr in frames.items()} if config.eval.gif else {}
    harness.write_outputs(workdir, text, data, history, labels, gifs=gifs, title="ALFWorld: EMAC+ training")
    return data


def cli(argv=None) -> None:
    from emac_jax.experiments.cli import run_cli
    from emac_jax.experiments.configs import alfworld as configs

    run_cli("alfworld", configs.get_config, main, argv, workdir="runs/alfworld", check=check)


if __name__ == "__main__":
    cli()
