"""The paper's experiments as one-command modules (`python -m emac_jax.experiments.<name>`).

    rt1_tamp          Table 2: embodied VQA q1-q4 and planning p1, p2 in the MJX TAMP domain (the main job)
    rt1_planning      Table 3: the three long-horizon pushing tasks, few-shot, in the MJX pushing domain
    rt1_manipulation  Table 4: failure detection, affordance and skill success in the MJX manipulation domain
    alfworld          Table 1: success and average steps per task type on the ALFWorld twin's real games
    sweep             grids of settings x seeds over the rt1_tamp pipeline, one vmapped program per shape group

Each module reads an `ml_collections` config from `emac_jax/experiments/configs/` (also reachable as
`experiments/configs/` at the repository's top level), overridable on the command line (`--config.key=value`),
validated before anything compiles, and writes a run directory (config, metrics JSONL, tables as markdown and JSON,
plots, a GIF per planning task, checkpoints; `--resume` continues it).
"""
