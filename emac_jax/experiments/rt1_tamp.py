"""The paper's Table 2 (RT-1 TAMP): embodied VQA q1-q4 and planning p1, p2, for EMAC+ and its ablations.

    python -m emac_jax.experiments.rt1_tamp                          # CPU-scaled default (preset "cpu")
    python -m emac_jax.experiments.rt1_tamp --config.preset=gpu      # one GPU
    python -m emac_jax.experiments.rt1_tamp --workdir runs/x --resume

Everything it needs is built on first use and cached under the run directory (stage A: the expert LM's prior on
scripted-expert plans; stage B: vision-language alignment on captions and VQA pairs; stage C: behaviour cloning,
pi_ref), then EMAC+ runs for the rows of Table 2 -- EMAC+, "abla" (no LM pretraining), "frozen LLM" -- x seeds as
one vmapped program, and every row is evaluated on fresh in-distribution (3-5 blocks) and out-of-distribution (6-8)
scenes. The run directory holds `config.json`, `emac/metrics.jsonl` (+ TensorBoard), `table.md` / `table.json`,
`curves.png`, `p1.gif` / `p2.gif` (one evaluation episode of EMAC+ per planning task) and the checkpoints.
"""

from __future__ import annotations

import json
import pathlib
import time

PAPER = {  # Table 2 of the paper: q1, q2, q3, q4, p1, p2 (%)
    "EMAC+": (98.2, 98.4, 100.0, 91.6, 90.5, 88.4),
    "EMAC+ (abla)": (92.2, 90.4, 88.3, 82.4, 74.6, 72.2),
    "EMAC+ (frozen LLM)": (88.4, 82.9, 82.5, 79.4, 81.6, 75.3),
}
ROW_NAMES = {"emac": "EMAC+", "abla": "EMAC+ (abla)", "frozen_llm": "EMAC+ (frozen LLM)", "pi_ref": "BC start (pi_ref)"}
COLUMNS = ("q1", "q2", "q3", "q4", "p1", "p2")


def _compilation_cache() -> None:
    """JAX's persistent compilation cache (`$EMAC_JAX_CACHE`, default ~/.cache/emac_jax/xla): a second run, a
    `--resume` or another experiment over the same scenes reuses the compiled programs instead of compiling again."""
    import os

    import jax

    path = os.environ.get("EMAC_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "emac_jax", "xla"))
    if path and path != "0":
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


def main(config, workdir: pathlib.Path, resume: bool) -> dict:
    import jax

    from emac_jax.experiments import _tabletop as tt
    from emac_jax.experiments import report
    from emac_jax.train.checkpoint import config_to_dict
    from emac_jax.train.emac import validate_config

    validate_config(tt.emac_cfg(config))  # before anything compiles
    _compilation_cache()
    if config.seeds < 1:
        raise ValueError(f"config.seeds={config.seeds} must be >= 1.")
    workdir.mkdir(parents=True, exist_ok=True)
    saved = workdir / "config.json"
    cfg_dict = config_to_dict(config)
    if saved.exists() and resume and json.loads(saved.read_text()) != json.loads(json.dumps(cfg_dict)):
        raise ValueError(f"{workdir} was run with another config ({saved}); drop --resume or pick a new --workdir.")
    saved.write_text(json.dumps(cfg_dict, indent=1) + "\n")
    t_start = time.perf_counter()
    print(f"rt1_tamp: preset {config.preset}, devices {jax.devices()}, run directory {workdir}", flush=True)

    envs = tt.make_envs(config)
    models = tt.build_models(config, envs)
    lm_params, a_metrics = tt.build_stage_a(config, envs, models, workdir)
    print(f"stage A done: {a_metrics}", flush=True)
    pi_ref, v_metrics = tt.build_vision(config, envs, models, lm_params, workdir)
    print(f"stages B, C done: {v_metrics}", flush=True)
    state, history, labels = tt.run_rows(config, envs, models, lm_params, pi_ref, workdir, resume=resume)

    print("evaluating ...", flush=True)
    params = [tt.params_of(state, i) for i in range(len(labels))]
    evals, frames = tt.evaluate(config, envs, models, params, keep_frames=True)
    ref_eval = tt.evaluate(config, envs, models, [pi_ref])[0]
    results = {}
    for (row, _), e in zip(labels, evals):
        results.setdefault(ROW_NAMES[row], []).append(e)
    results[ROW_NAMES["pi_ref"]] = [ref_eval]
    md, data = [], {"config": cfg_dict, "labels": labels, "results": results}
    for split, title in (("id", "in distribution (3-5 blocks)"), ("ood", "out of distribution (6-8 blocks)")):
        cols = [f"{split}/{c}" for c in COLUMNS]
        ours = report.table_rows(results, cols)
        data[split] = {r: {c.split("/")[1]: v for c, v in vals.items()} for r, vals in ours.items()}
        md.append(report.markdown_table(ours, cols, [f"{c} (%)" for c in COLUMNS],
                                        paper=PAPER if split == "id" else None, title=f"RT-1 TAMP, {title}"))
    wall = time.perf_counter() - t_start
    note = (f"\nOurs: mean ± 95% CI over {config.seeds} seed(s) (preset {config.preset}); the paper's rows are the "
            f"numbers printed in its Table 2 (one setting, not split by distribution). Wall time {wall / 60:.1f} min.")
    text = "\n\n".join(md) + "\n" + note
    report.write_table(workdir / "table", text, data)
    report.plot_curves(workdir / "curves.png", history, labels,
                       ["success", "expert_agreement", "dpo/accuracies", "replans/verified"],
                       title="RT-1 TAMP: EMAC+ training (in-distribution scenes)")
    if config.eval.gif:
        for f, (imgs, live, won) in frames.items():
            n = int(live.sum()) + 1
            report.write_gif(workdir / f"p{f + 1}.gif", imgs[: min(n, imgs.shape[0])])
    print("\n" + text, flush=True)
    print(f"\nwrote {workdir}/table.md, table.json, curves.png" + (", p1.gif, p2.gif" if frames else ""), flush=True)
    return data


def cli(argv=None) -> None:
    from emac_jax.experiments._cli import run_cli
    from emac_jax.experiments.configs import rt1_tamp as configs

    run_cli("rt1_tamp", configs.get_config, main, argv, workdir="runs/rt1_tamp")


if __name__ == "__main__":
    cli()
