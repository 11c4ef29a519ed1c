"""CPU-scaled sweeps: a grid of settings x seeds, compiled as one vmapped EMAC+ program where shapes allow.

    python -m emac_jax.experiments.sweep                                        # DPO beta in {0.05, 0.1, 0.5} x 3 seeds
    python -m emac_jax.experiments.sweep --config.grid="emac.visual_noise=0,0.25,0.5;row=emac,frozen_llm"
    python -m emac_jax.experiments.sweep --config.grid="emac.beta=0.1,0.5;emac.epochs=1,2" --workdir runs/s2

The pipeline is RT-1 TAMP's (`rt1_tamp`): stages A-C built once and cached, then EMAC+ for every setting x seed,
then the evaluation of every run on fresh in- and out-of-distribution scenes. Settings of value keys (DPO beta,
the learning rates, the noise rates, the row: `EmacState.hyper` and the switches) are members of one vmapped
program; every setting of static keys (anything else: sizes, epochs, the loss, ...) is a group with its own
compilation. The run directory gets `sweep.md` / `sweep.json` (mean and 95% CI over seeds per setting, every
metric of Table 2 in and out of distribution), `sweep.png` (`plot_metric` per setting with its CI) and, per
group, the EMAC+ metrics and checkpoints (`group-<i>/`).
"""

from __future__ import annotations

import itertools
import logging
import pathlib
import time

log = logging.getLogger("emac_jax.experiments")


VALUE_KEYS = ("emac.beta", "emac.learning_rate", "emac.lora_lr", "emac.visual_noise", "emac.text_noise",
              "emac.nll_weight", "emac.demo_weight", "emac.trust_region", "row")
# value keys taken as they are (`EmacState.with_hyper`'s names), >= 0
_DIRECT = ("nll_weight", "demo_weight", "trust_region")
COLUMNS = ("q1", "q2", "q3", "q4", "p1", "p2")


def _parse_value(text: str, like):
    """`text` as the type of `like` (the config's current value); bools accept true/false/1/0."""
    if isinstance(like, bool):
        if text.lower() in ("true", "1", "yes"):
            return True
        if text.lower() in ("false", "0", "no"):
            return False
        raise ValueError(f"not a bool: {text!r}")
    if isinstance(like, int):
        return int(text)
    if isinstance(like, float):
        return float(text)
    if isinstance(like, tuple):
        return tuple(type(like[0])(t) for t in text.split(":")) if like else tuple(text.split(":"))
    return text


def _lookup(config, key: str):
    node = config
    for part in key.split("."):
        if not hasattr(node, "keys") or part not in node:
            raise ValueError(f"sweep grid: {key!r} is not a key of the config (see configs/rt1_tamp.py); value keys: "
                             f"{', '.join(VALUE_KEYS)}.")
        node = node[part]
    return node


def parse_grid(text: str, config) -> dict[str, list]:
    """{key: [values]} from `key=v1,v2;key2=...`; values typed as the config's (value keys: floats, `row`: names).

    Raises a ValueError naming the part that is malformed, the key that does not exist, or the value that does
    not parse."""
    from emac_jax.experiments.members import ROWS

    grid: dict[str, list] = {}
    parts = [p.strip() for p in text.split(";") if p.strip()]
    if not parts:
        raise ValueError("sweep grid is empty: pass --config.grid='key=v1,v2[;key2=...]', e.g. 'emac.beta=0.05,0.1'.")
    for part in parts:
        if "=" not in part:
            raise ValueError(f"sweep grid: {part!r} has no '='; write key=v1,v2.")
        key, _, vals = part.partition("=")
        key = key.strip()
        raw = [v.strip() for v in vals.split(",") if v.strip()]
        if not raw:
            raise ValueError(f"sweep grid: {key!r} has no values.")
        if key in grid:
            raise ValueError(f"sweep grid: {key!r} appears twice.")
        if key == "row":
            bad = [v for v in raw if v not in ROWS]
            if bad:
                raise ValueError(f"sweep grid: row {bad[0]!r} is unknown; rows: {', '.join(ROWS)}.")
            grid[key] = raw
            continue
        if key in ("emac.visual_noise", "emac.text_noise"):
            like = 0.0
        else:
            like = _lookup(config, key)
        try:
            values = [_parse_value(v, like) for v in raw]
        except ValueError as e:
            raise ValueError(f"sweep grid: a value of {key!r} does not parse as {type(like).__name__}: {e}") from None
        if key in ("emac.visual_noise", "emac.text_noise") and not all(0.0 <= v <= 1.0 for v in values):
            raise ValueError(f"sweep grid: {key} values must be rates in [0, 1]; got {values}.")
        if key in ("emac.beta", "emac.learning_rate", "emac.lora_lr") and not all(v > 0 for v in values):
            raise ValueError(f"sweep grid: {key} values must be > 0; got {values}.")
        if key in tuple(f"emac.{k}" for k in _DIRECT) and not all(v >= 0 for v in values):
            raise ValueError(f"sweep grid: {key} values must be >= 0; got {values}.")
        grid[key] = values
    return grid


def setting_label(setting: dict) -> str:
    return ", ".join(f"{k.split('.')[-1]}={v}" for k, v in setting.items()) or "base"


def plan(grid: dict[str, list], config, seeds: int) -> list[dict]:
    """The groups of the sweep: one per combination of static settings, each `{"static": {key: value},
    "members": [{label, row, seed, hyper, setting}]}` with every combination of value settings x seeds."""
    static_keys = [k for k in grid if k not in VALUE_KEYS]
    value_keys = [k for k in grid if k in VALUE_KEYS]
    groups = []
    for sv in itertools.product(*[grid[k] for k in static_keys]):
        static = dict(zip(static_keys, sv))
        members = []
        for vv in itertools.product(*[grid[k] for k in value_keys]):
            values = dict(zip(value_keys, vv))
            setting = {**static, **values}
            hyper = {}
            if "emac.beta" in values:
                hyper["beta"] = values["emac.beta"]
            if "emac.learning_rate" in values:
                hyper["lr_scale"] = values["emac.learning_rate"] / config.emac.learning_rate
            if "emac.lora_lr" in values:
                hyper["lora_lr_scale"] = values["emac.lora_lr"] / config.emac.lora_lr
            for k in ("visual_noise", "text_noise", *_DIRECT):
                if f"emac.{k}" in values:
                    hyper[k] = values[f"emac.{k}"]
            row = values.get("row", tuple(config.rows)[0])
            for s in range(seeds):
                members.append(dict(label=setting_label(setting), row=row, seed=s, hyper=hyper, setting=setting))
        groups.append(dict(static=static, members=members))
    return groups


def group_config(config, static: dict):
    """A copy of `config` with the group's static settings."""
    c = config.copy_and_resolve_references()
    for key, value in static.items():
        *path, last = key.split(".")
        node = c
        for p in path:
            node = node[p]
        node[last] = value
    return c


def summarize(groups: list[dict], evals: list[list[dict]]) -> tuple[dict, dict]:
    """({setting label: {column: (mean, ci)}}, {label: setting}) over seeds, from each group's member evaluations."""
    from emac_jax.experiments import report

    results, settings = {}, {}
    for g, ev in zip(groups, evals):
        for m, e in zip(g["members"], ev):
            results.setdefault(m["label"], []).append(e)
            settings[m["label"]] = m["setting"]
    cols = [f"{split}/{c}" for split in ("id", "ood") for c in COLUMNS]
    return report.table_rows(results, cols), settings


def markdown(table: dict, seeds: int, wall_min: float, groups: int, members: int) -> str:
    from emac_jax.experiments import report

    out = []
    for split, title in (("id", "in distribution (3-5 blocks)"), ("ood", "out of distribution (6-8 blocks)")):
        cols = [f"{split}/{c}" for c in COLUMNS]
        out.append(report.markdown_table({k: {c: v[c] for c in cols} for k, v in table.items()}, cols,
                                         [f"{c} (%)" for c in COLUMNS], title=f"sweep, {title}"))
    note = (f"\nMean ± 95% CI over {seeds} seed(s) per setting; {members} EMAC+ runs in {groups} compiled "
            f"program(s). Wall time {wall_min:.1f} min.")
    return "\n\n".join(out).replace("| agent |", "| setting |") + "\n" + note


def plot(path, table: dict, metric: str, title: str = "") -> None:
    """`metric` (mean with its 95% CI as an error bar) per setting."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(table)
    if metric not in next(iter(table.values())):
        raise ValueError(f"plot_metric {metric!r} is not a column; columns: {sorted(next(iter(table.values())))}.")
    means = [table[k][metric][0] for k in labels]
    cis = [table[k][metric][1] for k in labels]
    fig, ax = plt.subplots(figsize=(max(4.0, 1.3 * len(labels)), 3.4))
    ax.bar(range(len(labels)), means, yerr=cis, capsize=4, color="#4c72b0")
    ax.set_xticks(range(len(labels)), labels, rotation=20, ha="right")
    ax.set_ylabel(f"{metric} (%)")
    ax.set_title(title or f"sweep: {metric} (mean, 95% CI)")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def check(config) -> None:
    """The grid and every group's config, checked before anything is built or deleted (a ValueError names the bad
    key or value)."""
    from emac_jax.experiments import harness

    groups = plan(parse_grid(config.grid, config), config, config.seeds)
    harness.check_config(config, [group_config(config, g["static"]) for g in groups])


def main(config, workdir: pathlib.Path, resume: bool) -> dict:
    from emac_jax.experiments import evaluation, harness, members, pipeline, report

    grid = parse_grid(config.grid, config)
    groups = plan(grid, config, config.seeds)
    # every group's config is checked before anything compiles; --resume into another sweep's directory is refused
    harness.start_run("sweep", config, workdir, resume, check=[group_config(config, g["static"]) for g in groups])
    t0 = time.perf_counter()
    n_members = sum(len(g["members"]) for g in groups)
    log.info("sweep: %d group(s), %d EMAC+ runs, grid %s", len(groups), n_members, grid)
    evals = []
    for i, g in enumerate(groups):
        gc = group_config(config, g["static"])
        log.info("group %d/%d: %s (%d runs)", i + 1, len(groups), setting_label(g["static"]), len(g["members"]))
        envs = pipeline.make_envs(gc)
        models = pipeline.build_models(gc, envs)
        lm_params, vlm_lm, _ = pipeline.build_lms(gc, envs, models, workdir)
        pi_ref, _ = pipeline.build_vision(gc, envs, models, vlm_lm, workdir)
        state, _ = members.run_members(gc, envs, models, lm_params, pi_ref, workdir, g["members"], resume=resume,
                                       subdir=f"group-{i}")
        params = [members.params_of(state, j) for j in range(len(g["members"]))]
        evals.append(evaluation.evaluate(gc, envs, models, params))
    table, settings = summarize(groups, evals)
    wall = (time.perf_counter() - t0) / 60
    text = markdown(table, config.seeds, wall, len(groups), n_members)
    data = {"grid": grid, "settings": settings, "table": {k: {c: list(v) for c, v in row.items()}
                                                          for k, row in table.items()},
            "runs": [[{"label": m["label"], "seed": m["seed"], **e} for m, e in zip(g["members"], ev)]
                     for g, ev in zip(groups, evals)], "wall_min": wall}
    report.write_table(workdir / "sweep", text, data)
    plot(workdir / "sweep.png", table, config.plot_metric)
    print("\n" + text, flush=True)
    print(f"\nwrote {workdir}/sweep.md, sweep.json, sweep.png", flush=True)
    return data


def cli(argv=None) -> None:
    from emac_jax.experiments.cli import run_cli
    from emac_jax.experiments.configs import sweep as configs

    run_cli("sweep", configs.get_config, main, argv, workdir="runs/sweep", check=check)


if __name__ == "__main__":
    cli()
