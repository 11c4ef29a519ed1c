"""The paper's Table 4 (RT-1 mobile manipulation): failure detection and affordance prediction, for EMAC+.

    python -m emac_jax.experiments.rt1_manipulation                          # CPU-scaled default (preset "cpu")
    python -m emac_jax.experiments.rt1_manipulation --config.preset=gpu      # one GPU
    python -m emac_jax.experiments.rt1_manipulation --workdir runs/x --resume

The pipeline of `rt1_tamp` (stages A-C built once and cached, then EMAC+ rows x seeds as one vmapped program) on
the manipulation scene (3 blocks, 2 cans, a bowl, a drawer), whose tasks are the paper's seven RT-1 skills. The
VLM is then asked, about fresh scenes, the paper's two questions with labels from physics: affordance ("can the
policy do <skill> here?") and failure detection ("was <skill> executed successfully?"); the table also gives the
skill success of each agent. Rows: EMAC+ (pre-trained, fine-tuned on the task with the expert's feedback, LLM not
frozen), EMAC+ (frozen LLM), and the BC start pi_ref (pre-trained, no task fine-tuning, frozen LLM: the setting of
the paper's abla-1). The run directory holds `config.json`, `emac/metrics.jsonl`, `table.md` / `table.json`,
`curves.png`, `skill.gif` and the checkpoints.
"""

from __future__ import annotations

import pathlib

from emac_jax.experiments.report import ONE_TABLE_ROW_NAMES

PAPER = {  # Table 4 of the paper, as %: failure detection, affordance (skill success is not reported there)
    "EMAC+": (88.0, 94.0, None),
    "EMAC+ (abla-1: pre-trained, no task fine-tuning, frozen LLM)": (70.0, 64.0, None),
    "EMAC+ (abla-2: pre-trained, no task fine-tuning, LLM not frozen)": (72.0, 59.0, None),
}
ROW_NAMES = ONE_TABLE_ROW_NAMES
COLUMNS = ("failure_detection", "affordance", "skill")
HEADERS = ("failure detection (%)", "affordance (%)", "skill success (%)")


def check(config) -> None:
    """The config's values, checked before anything is built or deleted (a ValueError names the bad key)."""
    from emac_jax.experiments import harness

    harness.check_domain("rt1_manipulation", config, "manipulation")
    harness.check_config(config)


def main(config, workdir: pathlib.Path, resume: bool) -> dict:
    from emac_jax.experiments import harness

    def note(wall):
        return (f"\nOurs: mean ± 95% CI over {config.seeds} seed(s) (preset {config.preset}), accuracy of the VLM's "
                f"yes/no answers on fresh scenes (labels from physics) and the success of its own skill episodes. "
                f"The paper's rows are its Table 4 (reported as fractions; shown here as %). Wall time "
                f"{wall / 60:.1f} min.")

    return harness.run_one_table(
        "rt1_manipulation", config, workdir, resume, domain="manipulation", row_names=ROW_NAMES, columns=COLUMNS,
        headers=HEADERS, paper=PAPER, title="RT-1 mobile manipulation (Table 4)", note=note,
        gifs=lambda frames: {"skill": frames[0][:2]} if 0 in frames else {},
        curves_title="RT-1 manipulation: EMAC+ training")


def cli(argv=None) -> None:
    from emac_jax.experiments.cli import run_cli
    from emac_jax.experiments.configs import rt1_manipulation as configs

    run_cli("rt1_manipulation", configs.get_config, main, argv, workdir="runs/rt1_manipulation", check=check)


if __name__ == "__main__":
    cli()
