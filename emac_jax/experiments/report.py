"""What experiments write and print: tables (markdown, JSON, the terminal), learning curves, episode GIFs.

Numbers are means over seeds with a 95% confidence interval (Student's t over the seeds; none for one seed). The
difference of an agent to its BC start is paired (both played the same scenes) and its interval comes from a
bootstrap over seeds and over the shared scenes (`paired_difference`).
"""

from __future__ import annotations

import json
import math
import pathlib
from typing import Sequence

import numpy as np

# the row labels of the one-table tabletop experiments (rt1_planning, rt1_manipulation)
ONE_TABLE_ROW_NAMES = {"emac": "EMAC+", "abla": "EMAC+ (abla: no LM pretraining)", "frozen_llm": "EMAC+ (frozen LLM)",
                       "ce": "EMAC+ w/ CE loss", "oracle": "EMAC+ (oracle teacher)",
                       "pi_ref": "BC start (pi_ref; the abla-1 setting)"}

__all__ = ["mean_ci", "paired_difference", "difference_rows", "difference_table", "table_rows", "markdown_table",
           "write_table", "plot_curves", "write_gif"]

# two-sided 97.5% quantiles of Student's t for 1..30 degrees of freedom
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
         2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def mean_ci(values: Sequence[float]) -> tuple[float, float]:
    """(mean, half-width of the 95% confidence interval; 0 for fewer than two finite values)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], np.float64)
    if v.size == 0:
        return float("nan"), 0.0
    if v.size == 1:
        return float(v[0]), 0.0
    t = _T975[min(v.size - 1, len(_T975)) - 1]
    return float(v.mean()), float(t * v.std(ddof=1) / math.sqrt(v.size))


def paired_difference(agent: Sequence[Sequence[float]], base: Sequence[float], *, resamples: int = 4000,
                      seed: int = 0) -> tuple[float, float, float, int]:
    """(mean, lower, upper, episodes) of the paired difference in success, in points (%), of an agent to a base.

    `agent`: one outcome vector per seed (0/1 per episode, the episodes in the same scene order as `base`'s: each
    seed of the agent played the scenes the base played). The mean is over seeds of each seed's mean difference;
    the 95% interval is a percentile bootstrap that resamples the seeds and, once for all of them, the scenes (the
    same scenes for agent and base: the pairing is kept), so it holds both sources of variance and counts a scene once
    however many seeds played it."""
    b = np.asarray(base, np.float64)
    runs = [np.asarray(a, np.float64) for a in agent]
    if not runs or any(a.shape != b.shape for a in runs):
        raise ValueError(f"paired_difference: every seed's outcomes must have the base's {b.size} episodes; got "
                         f"{[a.size for a in runs]}.")
    d = np.stack(runs) - b
    if b.size == 0:
        return float("nan"), float("nan"), float("nan"), 0
    rng = np.random.default_rng(seed)
    s, n = d.shape
    seeds = rng.integers(0, s, (resamples, s))
    # the scenes are shared by every seed (and by the base): one draw of scenes per resample, for all seeds alike, so
    # that seeds which play the same scenes alike do not count as independent episodes
    scenes = rng.integers(0, n, (resamples, n))
    boot = d[seeds[:, :, None], scenes[:, None, :]].mean(axis=(1, 2))
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return float(100 * d.mean()), float(100 * lo), float(100 * hi), int(s * n)


def difference_rows(outcomes: dict[str, list[dict]], base: str, columns: Sequence[str]) -> dict[str, dict]:
    """{row: {column: paired_difference(...)}} of every row but `base` against `base`, from
    {row: [one {column: 0/1 outcomes per episode} per seed]}; columns missing from a row are left out, and a row
    with none of them (one that played no paired episode, e.g. a text-only agent) too."""
    ref = outcomes[base][0]
    out = {}
    for row, runs in outcomes.items():
        if row == base:
            continue
        cells = {c: paired_difference([r[c] for r in runs], ref[c]) for c in columns
                 if c in ref and all(c in r for r in runs)}
        if cells:
            out[row] = cells
    return out


def difference_table(diffs: dict[str, dict], columns: Sequence[str], headers: Sequence[str], *, base: str,
                     title: str = "") -> str:
    """A markdown table of `difference_rows`: each cell `+d [lo, hi]` in points, with the episodes per seed x seeds
    under it; a cell whose whole interval is above zero is bold."""
    lines = [f"**{title}**", ""] if title else []
    lines.append("| agent - " + base + " | " + " | ".join(headers) + " |")
    lines.append("|---|" + "---|" * len(headers))
    for row, cells in diffs.items():
        parts = []
        for c in columns:
            if c not in cells or not math.isfinite(cells[c][0]):
                parts.append("-")
                continue
            m, lo, hi, _ = cells[c]
            cell = f"{m:+.1f} [{lo:+.1f}, {hi:+.1f}]"
            parts.append(f"**{cell}**" if lo > 0 else cell)
        lines.append(f"| {row} | " + " | ".join(parts) + " |")
    n = {c: cells[c][3] for cells in diffs.values() for c in columns if c in cells}
    if n:
        counts = ", ".join(f"{h} {n[c]}" for c, h in zip(columns, headers) if c in n)
        lines += ["", f"Paired difference in points (mean [95% interval]) over {counts} episodes (seeds x scenes)."]
    return "\n".join(lines)


def table_rows(results: dict[str, list[dict]], columns: Sequence[str]) -> dict[str, dict[str, tuple[float, float]]]:
    """{row: {column: (mean, ci)}} from {row: [one dict per seed]}."""
    return {row: {c: mean_ci([r.get(c, float("nan")) for r in runs]) for c in columns}
            for row, runs in results.items()}


def _cell(m: float, ci: float) -> str:
    if not math.isfinite(m):
        return "-"
    return f"{m:.1f}" if ci == 0 else f"{m:.1f} ± {ci:.1f}"


def markdown_table(ours: dict[str, dict[str, tuple[float, float]]], columns: Sequence[str], headers: Sequence[str],
                   *, paper: dict[str, Sequence[float]] | None = None, title: str = "") -> str:
    """A markdown table of our rows (mean ± 95% CI) with the paper's rows beside them, labelled as the paper's."""
    lines = []
    if title:
        lines += [f"**{title}**", ""]
    lines.append("| agent | " + " | ".join(headers) + " |")
    lines.append("|---|" + "---|" * len(headers))
    for row, vals in ours.items():
        lines.append(f"| {row} (ours) | " + " | ".join(_cell(*vals[c]) for c in columns) + " |")
    for row, vals in (paper or {}).items():
        lines.append(f"| {row} (paper) | " + " | ".join("-" if v is None else f"{v:.1f}" for v in vals) + " |")
    return "\n".join(lines)


def write_table(path_stem, markdown: str, data: dict) -> None:
    """`<stem>.md` and `<stem>.json`."""
    p = pathlib.Path(path_stem)
    p.with_suffix(".md").write_text(markdown + "\n")
    p.with_suffix(".json").write_text(json.dumps(data, indent=1, default=float) + "\n")


def plot_curves(path, history: list[dict], labels: Sequence[tuple[str, int]], keys: Sequence[str], *,
                title: str = "") -> None:
    """One panel per metric key: its value per iteration, mean over seeds per row (shaded: min-max)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(dict.fromkeys(r for r, _ in labels))
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.2), squeeze=False)
    its = [h["iteration"] + 1 for h in history]
    for ax, key in zip(axes[0], keys):
        for row in rows:
            idx = [i for i, (r, _) in enumerate(labels) if r == row]
            vals = np.array([[np.asarray(h[key])[i] for i in idx] for h in history], np.float64)
            if vals.size == 0:
                continue
            ax.plot(its, vals.mean(1), marker="o", label=row)
            if vals.shape[1] > 1:
                ax.fill_between(its, vals.min(1), vals.max(1), alpha=0.2)
        ax.set_xlabel("EMAC+ iteration")
        ax.set_title(key)
        ax.grid(alpha=0.3)
    if axes[0][0].get_legend_handles_labels()[0]:  # no history (a run with no iterations): no empty legend
        axes[0][0].legend()
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_lines(path, x: Sequence[float], series: dict, *, xlabel: str, ylabel: str, title: str = "") -> None:
    """One panel: each `series` entry ({label: values, one per x; shorter lists stop early}) as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    for label, vals in series.items():
        ax.plot(list(x)[: len(vals)], vals, marker="o", label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_gif(path, frames: np.ndarray, *, scale: int = 4, ms: int = 500) -> None:
    """An animated GIF of uint8[T, H, W, 3] frames, nearest-neighbour upscaled `scale` times."""
    from PIL import Image

    frames = np.asarray(frames, np.uint8)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] == 0:
        raise ValueError(f"write_gif: frames of shape {frames.shape}; expected uint8[T >= 1, H, W, 3].")
    big = frames.repeat(scale, axis=1).repeat(scale, axis=2)
    imgs = [Image.fromarray(f) for f in big]
    imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=ms, loop=0)
