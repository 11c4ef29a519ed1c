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

from emac_jax.experiments.report import ONE_TABLE_ROW_NAMES

PAPER = {  # Table 3 of the paper: success (%) on tasks 1, 2, 3
    "EMAC+": (60.0, 42.5, 30.2),
    "EMAC+ (abla-1: pre-trained, no task fine-tuning, frozen LLM)": (20.0, 10.2, 12.4),
    "EMAC+ (abla-2: pre-trained, no task fine-tuning, LLM not frozen)": (30.0, 14.8, 22.6),
}
ROW_NAMES = ONE_TABLE_ROW_NAMES
COLUMNS = ("task1", "task2", "task3")
HEADERS = ("task 1 (%)", "task 2 (%)", "task 3 (%)")


def check(config) -> None:
    """The config's values, checked before anything is built or deleted (a ValueError names the bad key)."""
    from emac_jax.experiments import harness

    harness.check_domain("rt1_planning", config, "push")
    harness.check_config(config)


def main(config, workdir: pathlib.Path, resume: bool) -> dict:
    from emac_jax.experiments import harness

    def note(wall):
        e = config.env
        return (f"\nOurs: mean ± 95% CI over {config.seeds} seed(s) (preset {config.preset}: {e.num_objects} blocks, "
                f"episodes of {e.max_skill_steps} skills, {config.stage_c.num_envs} demonstrations for stage C), "
                f"success of the VLM's own episodes on {config.eval.num_envs * config.eval.rounds} fresh scenes, the "
                f"three tasks in turn (as many episodes of each). The paper's rows are its Table 3 (Language-Table "
                f"scenes, 10 demonstrations per task). Wall time {wall / 60:.1f} min.")

    return harness.run_one_table(
        "rt1_planning", config, workdir, resume, domain="push", row_names=ROW_NAMES, columns=COLUMNS,
        headers=HEADERS, paper=PAPER, title="RT-1 planning, long-horizon pushing (Table 3)", note=note,
        gifs=lambda frames: {f"task{f + 1}": (imgs, live) for f, (imgs, live, _) in frames.items()},
        curves_title="RT-1 planning: EMAC+ training")


def cli(argv=None) -> None:
    from emac_jax.experiments.cli import run_cli
    from emac_jax.experiments.configs import rt1_planning as configs

    run_cli("rt1_planning", configs.get_config, main, argv, workdir="runs/rt1_planning", check=check)


if __name__ == "__main__":
    cli()
