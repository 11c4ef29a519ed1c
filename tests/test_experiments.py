"""The experiments' command line, configs and reports (no compilation: these fail or finish before any)."""

import math
import pathlib

import numpy as np
import pytest

from emac_jax.experiments import report, rt1_tamp
from emac_jax.experiments.configs import rt1_tamp as configs

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_configs_are_reachable_from_the_top_level_folder():
    assert (ROOT / "experiments" / "configs" / "rt1_tamp.py").resolve() == pathlib.Path(configs.__file__).resolve()


@pytest.mark.parametrize("preset", configs.PRESETS)
def test_presets_share_one_rollout_shape(preset):
    c = configs.get_config(preset)
    # stages B, C and the in-distribution evaluation compile one rollout only if these agree
    assert c.stage_b.num_envs == c.stage_c.num_envs == c.eval.num_envs
    assert c.stage_b.num_steps == c.stage_c.num_steps == c.env.max_skill_steps
    assert set(c.rows) == {"emac", "abla", "frozen_llm"}


def test_bad_values_fail_before_compiling(tmp_path):
    with pytest.raises(ValueError, match=r"emac config: num_envs=0 must be a positive int"):
        rt1_tamp.cli(["rt1_tamp", "--config.emac.num_envs=0", f"--workdir={tmp_path}"])
    with pytest.raises(SystemExit, match=r"config.emac.num_envs"):
        rt1_tamp.cli(["rt1_tamp", "--config.emac.num_envs=eight", f"--workdir={tmp_path}"])
    with pytest.raises(ValueError, match=r"unknown preset 'huge'"):
        rt1_tamp.cli(["rt1_tamp", "--config.preset=huge"])
    assert not (tmp_path / "stages").exists()


def test_mean_ci_hand_worked():
    m, ci = report.mean_ci([1.0, 2.0, 3.0])
    assert m == 2.0 and math.isclose(ci, 4.303 / math.sqrt(3), rel_tol=1e-9)
    assert report.mean_ci([5.0]) == (5.0, 0.0)
    assert report.mean_ci([float("nan"), 4.0]) == (4.0, 0.0)


def test_markdown_table_and_gif(tmp_path):
    ours = report.table_rows({"EMAC+": [{"a": 50.0, "b": 10.0}, {"a": 70.0, "b": 10.0}]}, ["a", "b"])
    md = report.markdown_table(ours, ["a", "b"], ["a (%)", "b (%)"], paper={"EMAC+": (90.5, None)})
    lines = md.splitlines()
    assert lines[0] == "| agent | a (%) | b (%) |"
    assert lines[2] == f"| EMAC+ (ours) | 60.0 ± {12.706 * math.sqrt(200) / math.sqrt(2):.1f} | 10.0 |"
    assert lines[3] == "| EMAC+ (paper) | 90.5 | - |"
    frames = np.zeros((3, 4, 4, 3), np.uint8)
    frames[1] = 255
    report.write_gif(tmp_path / "x.gif", frames, scale=2)
    from PIL import Image

    with Image.open(tmp_path / "x.gif") as im:
        assert im.n_frames == 3 and im.size == (8, 8)
    with pytest.raises(ValueError, match="expected uint8"):
        report.write_gif(tmp_path / "y.gif", np.zeros((0, 4, 4, 3), np.uint8))
