"""The paper's Table 1 (ALFWorld): success and average steps per task type, EMAC+ beside its ablations.

    python -m emac_jax.experiments.alfworld                              # CPU-scaled default (preset "cpu")
    python -m emac_jax.experiments.alfworld --config.preset=gpu          # one GPU
    python -m emac_jax.experiments.alfworld --workdir runs/x --resume

Needs `ALFWORLD_DATA` (the folder holding `json_2.1.1/`). The pipeline of the tabletop experiments on the ALFWorld
twin (`envs.alfworld`, real games): stage A trains the expert M_l on the searching expert's plans in the text
world (`agents.corpus.alfworld_corpus`), stage B aligns the VLM's vision with the text observations (captions),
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

Not done here yet: the robustness figure (success vs noise rate; `emac_config(visual_noise=..., text_noise=...)`
and `envs.alfworld.noise` are the pieces) and the expert-vs-EMAC+ curve over trials.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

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
             "abla": "EMAC+ (abla: no LM pretraining)", "pi_ref": "BC-only VLM (pi_ref)",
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
    from emac_jax.agents import expert as ex
    from emac_jax.agents import policy as pol
    from emac_jax.agents.textworld import TextWorld
    from emac_jax.envs.alfworld import AlfworldEnv
    from emac_jax.experiments._tabletop import Envs

    train = AlfworldEnv(games.train)
    # step markers for the longest plan: a replan from the corpus' last step, plan_steps (12) ahead
    world = TextWorld.for_alfworld(games.all, max_steps=max(config.env.max_steps, config.stage_a.num_steps) + 16)
    spec = pol.PolicySpec.for_env(train, world.space, history_len=config.emac.history_len)
    espec = ex.ExpertSpec(world.space, **config.expert.to_dict())
    return Envs(train=train, ood=None, world=world, spec=spec, espec=espec)


def task_types(games) -> list[str]:
    from emac_jax.envs.alfworld import task_type_of

    return [TYPES.get(task_type_of(i.path), task_type_of(i.path)) for i in games.infos]


def _chunks(env, games, size: int) -> list:
    """Start states of every game once, in chunks of `size` (the last padded with game 0): [(states, real count)].
    One compiled reset per env serves every set and chunk (the scenes are its arguments)."""
    n, out = len(games), []
    for lo in range(0, n, size):
        idx = np.where(np.arange(lo, lo + size) < n, np.arange(lo, lo + size), 0)
        out.append((_reset_games(env, jax.tree.map(lambda x: x[jnp.asarray(idx)], games.scenes)),
                    int(min(size, n - lo))))
    return out


@functools.partial(jax.jit, static_argnums=0)
def _reset_games(env, scenes):
    """The start states of a batch of scenes; compiled once per env (static) and batch shape."""
    return jax.vmap(env.reset_to)(scenes)


def per_type(types, won, steps) -> dict:
    """{column: success %} and {column/steps: mean steps} over the episodes (avg: over all episodes)."""
    out = {}
    types = np.asarray(types)
    for col in COLUMNS:
        m = np.ones(len(types), bool) if col == "avg" else types == col
        out[col] = float(100 * np.mean(won[m])) if m.any() else float("nan")
        out[f"{col}/steps"] = float(np.mean(steps[m])) if m.any() else float("nan")
    return out


def evaluate(config, envs, models, params_list, games: Games, *, keep_frames: bool = False):
    """Per params: success and average steps per task type on every game of each evaluation set (the VLM's greedy
    episodes of `config.env.max_steps` commands), as `{set}/{column}` and `{set}/{column}/steps`."""
    from tqdm.auto import tqdm

    from emac_jax.train import stages

    size, T = config.stage_c.num_envs, config.env.max_steps
    out = [dict() for _ in params_list]
    frames = {}
    total = sum(-(-len(g) // size) for g in games.evals.values()) * len(params_list)
    bar = tqdm(total=total, desc="evaluation", unit="rollout", dynamic_ncols=True)
    for name, gs in games.evals.items():
        types = task_types(gs)
        bar.set_postfix(games=name)
        starts = _chunks(envs.train, gs, size)  # the same start states for every agent
        for i, p in enumerate(params_list):
            won, steps = [], []
            for c, (init, real) in enumerate(starts):
                t = stages.rollout(envs.train, models.vlm, envs.spec, p, jax.random.key(config.seed + 41),
                                   jnp.int32(stages.MODES["policy"]), num_envs=size, num_steps=T, init_state=init)
                bar.update(1)
                won.append(np.asarray(t.won)[:real]), steps.append(np.asarray(t.steps)[:real])
                if keep_frames and i == 0 and name == next(iter(games.evals)):
                    for j in range(real):
                        ty = types[c * size + j]
                        if ty not in frames:
                            frames[ty] = (np.asarray(t.obs.image[j]), np.asarray(t.live[j]))
            res = per_type(types, np.concatenate(won), np.concatenate(steps))
            out[i].update({f"{name}/{k}": v for k, v in res.items()})
    bar.close()
    return (out, frames) if keep_frames else out


def evaluate_text_expert(config, envs, models, lm_params, games: Games) -> dict:
    """The text-only expert: stage A's M_l acting closed loop in the text world (the twin's text observations, no
    pixels, no memory), greedy, on the same games."""
    from emac_jax.agents import expert as ex
    from emac_jax.agents.policy import command_table
    from emac_jax.envs.alfworld import AlfworldEnv

    env = AlfworldEnv(envs.train.games, render=False)
    size, T = config.stage_c.num_envs, config.env.max_steps

    def one(state, key):
        traj = ex.run_expert(models.lm, lm_params, None, envs.espec, envs.world, env.step, state, None, key, T,
                             commands_fn=lambda s: command_table(env, s))
        return traj.success, jnp.sum(traj.live).astype(jnp.int32)

    from tqdm.auto import tqdm

    run = jax.jit(jax.vmap(one))
    out = {}
    bar = tqdm(total=sum(-(-len(g) // size) for g in games.evals.values()), desc="text-only expert",
               unit="rollout", dynamic_ncols=True)
    for name, gs in games.evals.items():
        won, steps = [], []
        for init, real in _chunks(env, gs, size):
            w, s = run(init, jax.random.split(jax.random.key(config.seed + 51), size))
            won.append(np.asarray(w)[:real]), steps.append(np.asarray(s)[:real])
            bar.update(1)
        won, steps = np.concatenate(won), np.concatenate(steps)
        steps = np.where(won, steps, T)
        out.update({f"{name}/{k}": v for k, v in per_type(task_types(gs), won, steps).items()})
    bar.close()
    return out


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


def main(config, workdir: pathlib.Path, resume: bool) -> dict:
    from emac_jax.experiments import _tabletop as tt
    from emac_jax.experiments.configs.alfworld import eval_split

    if tt.domain_of(config) != "alfworld":
        raise ValueError(f"alfworld: config.env.domain={tt.domain_of(config)!r}; this experiment is ALFWorld's "
                         "(rt1_tamp, rt1_planning, rt1_manipulation are the tabletop ones).")
    for r in config.rows:
        if r not in tt.ROWS:
            raise ValueError(f"alfworld: unknown row {r!r} in config.rows; valid: {', '.join(tt.ROWS)}.")
    from emac_jax.envs.alfworld import data_root

    data_root()  # a clear error when ALFWORLD_DATA is unset or wrong, before anything compiles
    cfg_dict = tt.start_run("alfworld", config, workdir, resume)
    t_start = time.perf_counter()
    games = load_splits(config, workdir)
    split = eval_split(config)
    print(f"games: {len(games.train)} to train on ({config.data.train_split}), "
          + ", ".join(f"{len(g)} to evaluate on ({k})" for k, g in games.evals.items()), flush=True)
    envs = make_envs(config, games)
    models = tt.build_models(config, envs)
    a = config.stage_a

    def corpus_fn(key):
        from emac_jax.agents.corpus import alfworld_corpus

        return alfworld_corpus(envs.train, envs.world, envs.espec, key, num_envs=a.num_envs, num_steps=a.num_steps,
                               epsilon=a.epsilon)

    lm_params, a_metrics = tt.build_stage_a(config, envs, models, workdir, corpus_fn=corpus_fn,
                                            data_key=games.paths["train"])
    print(f"stage A done: {a_metrics}", flush=True)
    pi_ref, v_metrics = tt.build_vision(config, envs, models, lm_params, workdir)
    print(f"stages B, C done: {v_metrics}", flush=True)
    state, history, labels = tt.run_rows(config, envs, models, lm_params, pi_ref, workdir, resume=resume)
    params = [tt.params_of(state, i) for i in range(len(labels))] + [pi_ref]
    evals, frames = evaluate(config, envs, models, params, games, keep_frames=True)
    results = tt.results_by_row(labels, evals, ROW_NAMES)
    if config.eval.text_expert:
        results[ROW_NAMES["text_expert"]] = [evaluate_text_expert(config, envs, models, lm_params, games)]
    wall = time.perf_counter() - t_start
    text = _tables(results, games.evals, split) + (
        f"\n\nOurs: mean ± 95% CI over {config.seeds} seed(s) (preset {config.preset}); EMAC+ trained on "
        f"{len(games.train)} {config.data.train_split} games; every evaluation game once, greedy, "
        f"{config.env.max_steps} commands at most. The paper's rows are its Table 1 (on ALFWorld's "
        f"out-of-distribution games{'' if split == 'valid_unseen' else '; ours here are on ' + split}). "
        f"Wall time {wall / 60:.1f} min.")
    data = {"config": cfg_dict, "labels": labels, "results": results, "eval_split": split,
            "games": {k: len(v) for k, v in games.paths.items()}}
    gifs = {f"episode_{ty.lower()}": fr for ty, fr in frames.items()} if config.eval.gif else {}
    tt.write_outputs(workdir, text, data, history, labels, gifs=gifs, title="ALFWorld: EMAC+ training")
    return data


def cli(argv=None) -> None:
    from emac_jax.experiments._cli import run_cli
    from emac_jax.experiments.configs import alfworld as configs

    run_cli("alfworld", configs.get_config, main, argv, workdir="runs/alfworld")


if __name__ == "__main__":
    cli()
