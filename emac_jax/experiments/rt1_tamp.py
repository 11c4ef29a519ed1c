"""The paper's Table 2 (RT-1 TAMP): embodied VQA q1-q4 and planning p1, p2, for EMAC+ and its ablations.

    python -m emac_jax.experiments.rt1_tamp                          # CPU-scaled default (preset "cpu")
    python -m emac_jax.experiments.rt1_tamp --config.preset=gpu      # one GPU
    python -m emac_jax.experiments.rt1_tamp --workdir runs/x --resume
    python -m emac_jax.experiments.rt1_tamp --config.emac.beta=0.5 --overwrite  # EMAC+ again on the cached stages

Everything it needs is built on first use and cached under the run directory (stage A: the expert LM's prior on
scripted-expert plans; stage B: vision-language alignment on captions and VQA pairs; stage C: behaviour cloning,
pi_ref), then EMAC+ runs for the rows of Table 2 -- EMAC+, "abla" (no LM pretraining), "frozen LLM" -- x seeds as
one vmapped program, and every row is evaluated on fresh in-distribution (3-5 blocks) and out-of-distribution (6-8)
scenes. The run directory holds `config.json`, `emac/metrics.jsonl` (+ TensorBoard), `table.md` / `table.json`,
`curves.png`, `p1.gif` / `p2.gif` (one evaluation episode of EMAC+ per planning task) and the checkpoints.
"""

from __future__ import annotations

import pathlib
import time

PAPER = {  # Table 2 of the paper: q1, q2, q3, q4, p1, p2 (%)
    "EMAC+": (98.2, 98.4, 100.0, 91.6, 90.5, 88.4),
    "EMAC+ (abla)": (92.2, 90.4, 88.3, 82.4, 74.6, 72.2),
    "EMAC+ (frozen LLM)": (88.4, 82.9, 82.5, 79.4, 81.6, 75.3),
}
ROW_NAMES = {"emac": "EMAC+", "abla": "EMAC+ (abla)", "frozen_llm": "EMAC+ (frozen LLM)", "ce": "EMAC+ w/ CE loss",
             "oracle": "EMAC+ (oracle teacher)", "pi_ref": "BC start (pi_ref)"}
COLUMNS = ("q1", "q2", "q3", "q4", "p1", "p2")


def check(config) -> None:
    """The config's values, checked before anything is built or deleted (a ValueError names the bad key)."""
    from emac_jax.experiments import harness

    harness.check_domain("rt1_tamp", config, "tamp")
    harness.check_config(config)


def main(config, workdir: pathlib.Path, resume: bool) -> dict:
    from emac_jax.experiments import evaluation, harness, members, report

    harness.check_domain("rt1_tamp", config, "tamp")
    cfg_dict = harness.start_run("rt1_tamp", config, workdir, resume)
    t_start = time.perf_counter()
    envs, models, lm_params, pi_ref = harness.build_pipeline(config, workdir)
    state, history, labels = members.run_rows(config, envs, models, lm_params, pi_ref, workdir, resume=resume)

    params = [members.params_of(state, i) for i in range(len(labels))] + [pi_ref]
    evals, frames = evaluation.evaluate(config, envs, models, params, keep_frames=True)
    harness.close_ahead(models)
    results = evaluation.results_by_row(labels, evals, ROW_NAMES)
    md, data = [], {"config": cfg_dict, "labels": labels, "results": results}
    for split, title in (("id", "in distribution (3-5 blocks)"), ("ood", "out of distribution (6-8 blocks)")):
        cols = [f"{split}/{c}" for c in COLUMNS]
        ours = report.table_rows(results, cols)
        data[split] = {r: {c.split("/")[1]: v for c, v in vals.items()} for r, vals in ours.items()}
        md.append(report.markdown_table(ours, cols, [f"{c} (%)" for c in COLUMNS],
                                        paper=PAPER if split == "id" else None, title=f"RT-1 TAMP, {title}"))
    # the paired difference of every row to its BC start, on the planning columns (the same scenes for every agent)
    plan = [f"{split}/{c}" for split in ("id", "ood") for c in ("p1", "p2")]
    diffs = report.difference_rows(evaluation.outcomes_by_row(results, plan), ROW_NAMES["pi_ref"], plan)
    data["difference_to_pi_ref"] = diffs
    md.append(report.difference_table(diffs, plan, ["p1 id", "p2 id", "p1 ood", "p2 ood"], base=ROW_NAMES["pi_ref"],
                                      title="RT-1 TAMP: success minus the BC start's, paired"))
    wall = time.perf_counter() - t_start
    note = (f"\nOurs: mean ± 95% CI over {config.seeds} seed(s) (preset {config.preset}); the paper's rows are the "
            f"numbers printed in its Table 2 (one setting, not split by distribution). Wall time {wall / 60:.1f} min.")
    text = "\n\n".join(md) + "\n" + note
    gifs = {f"p{f + 1}": (imgs, live) for f, (imgs, live, _) in frames.items()} if config.eval.gif else {}
    harness.write_outputs(workdir, text, data, history, labels, gifs=gifs,
                          title="RT-1 TAMP: EMAC+ training (in-distribution scenes)")
    return data


def cli(argv=None) -> None:
    from emac_jax.experiments.cli import run_cli
    from emac_jax.experiments.configs import rt1_tamp as configs

    run_cli("rt1_tamp", configs.get_config, main, argv, workdir="runs/rt1_tamp", check=check)


if __name__ == "__main__":
    cli()
