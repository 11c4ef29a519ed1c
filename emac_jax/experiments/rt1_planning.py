"""The paper's Table 3 (RT-1 planning): the three long-horizon pushing tasks, few-shot, for EMAC+.

    python -m emac_jax.experiments.rt1_planning                          # CPU-scaled default (preset "cpu")
    python -m emac_jax.experiments.rt1_planning --config.preset=gpu      # one GPU
    python -m emac_jax.experiments.rt1_planning --workdir runs/x --resume

The pipeline of `rt1_tamp` (stages A-C built once and cached, then EMAC+ rows x seeds as one vmapped program) on
the pushing scene (Language-Table style). Few-shot as the paper: stage C clones about 10 expert demonstrations per
task (`experiments/configs/rt1_planning.py`); stage A's expert prior comes from the pushing expert's plans
(`agents.corpus.push_plan`). Rows: EMAC+ (pre-trained, fine-tuned on the tasks with the expert's feedback, LLM not
frozen), EMAC+ (frozen LLM), and the BC start pi_ref (pre-trained, no task fine-tuning, frozen LLM: the setting of
the paper's abla-1), each evaluated on fresh scenes per task. The run directory holds `config.json`,
`emac/metrics.jsonl`, `table.md` / `table.json`, `curves.png`, `task1.gif` / `task2.gif` / `task3.gif` (one
evaluation episode of EMAC+ per task) and the checkpoints.
"""

from __future__ import annotations

import pathlib
import time

PAPER = {  # Table 3 of the paper: success (%) on tasks 1, 2, 3
    "EMAC+": (60.0, 42.5, 30.2),
    "EMAC+ (abla-1: pre-trained, no task fine-tuning, frozen LLM)": (20.0, 10.2, 12.4),
    "EMAC+ (abla-2: pre-trained, no task fine-tuning, LLM not frozen)": (30.0, 14.8, 22.6),
}
ROW_NAMES = {"emac": "EMAC+", "abla": "EMAC+ (abla: no LM pretraining)", "frozen_llm": "EMAC+ (frozen LLM)",
             "pi_ref": "BC start (pi_ref; the abla-1 setting)"}
COLUMNS = ("task1", "task2", "task3")
HEADERS = ("task 1 (%)", "task 2 (%)", "task 3 (%)")


def main(config, workdir: pathlib.Path, resume: bool) -> dict:
    from emac_jax.experiments import _tabletop as tt
    from emac_jax.experiments import report

    if tt.domain_of(config) != "push":
        raise ValueError(f"rt1_planning: config.env.domain={tt.domain_of(config)!r}; this experiment is the "
                         "pushing domain's (use rt1_tamp for TAMP, rt1_manipulation for manipulation).")
    cfg_dict = tt.start_run("rt1_planning", config, workdir, resume)
    t_start = time.perf_counter()
    envs, models, lm_params, pi_ref = tt.build_pipeline(config, workdir)
    state, history, labels = tt.run_rows(config, envs, models, lm_params, pi_ref, workdir, resume=resume)

    params = [tt.params_of(state, i) for i in range(len(labels))] + [pi_ref]
    evals, frames = tt.evaluate(config, envs, models, params, keep_frames=True)
    tt.close_ahead()
    results = {}
    for (row, _), e in zip(labels + [("pi_ref", 0)], evals):
        results.setdefault(ROW_NAMES[row], []).append(e)
    cols = [f"id/{c}" for c in COLUMNS]
    ours = report.table_rows(results, cols)
    data = {"config": cfg_dict, "labels": labels, "results": results,
            "id": {r: {c.split("/")[1]: v for c, v in vals.items()} for r, vals in ours.items()}}
    md = report.markdown_table(ours, cols, HEADERS, paper=PAPER, title="RT-1 planning, long-horizon pushing (Table 3)")
    wall = time.perf_counter() - t_start
    e = config.env
    note = (f"\nOurs: mean ± 95% CI over {config.seeds} seed(s) (preset {config.preset}: {e.num_objects} blocks, "
            f"episodes of {e.max_skill_steps} skills, {config.stage_c.num_envs} demonstrations for stage C), success "
            f"of the VLM's own episodes on {config.eval.num_envs * config.eval.rounds} fresh scenes, the tasks drawn "
            f"equally often. The paper's rows are its Table 3 (Language-Table scenes, 10 demonstrations per task). "
            f"Wall time {wall / 60:.1f} min.")
    text = md + "\n" + note
    gifs = {f"task{f + 1}": (imgs, live) for f, (imgs, live, _) in frames.items()} if config.eval.gif else {}
    tt.write_outputs(workdir, text, data, history, labels, gifs=gifs, title="RT-1 planning: EMAC+ training")
    return data


def cli(argv=None) -> None:
    from emac_jax.experiments._cli import run_cli
    from emac_jax.experiments.configs import rt1_planning as configs

    run_cli("rt1_planning", configs.get_config, main, argv, workdir="runs/rt1_planning")


if __name__ == "__main__":
    cli()
