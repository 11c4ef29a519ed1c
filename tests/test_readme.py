"""The README's Python examples run as written, and its test command is the one .ci/run runs."""

import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", README, flags=re.S)


def test_readme_has_examples():
    assert len(BLOCKS) >= 2


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_example_runs(index, capsys):
    exec(compile(BLOCKS[index], f"README.md[python block {index}]", "exec"), {})
    out = capsys.readouterr().out
    if "lm_beam_search" in BLOCKS[index]:
        assert "(2, 5, 8) (2, 5)" in out
    if "dpo_loss" in BLOCKS[index]:
        assert "loss=" in out and "rewards/accuracies" in out


def test_ci_runs_the_readme_test_command():
    command = re.search(r"^(python -m pytest[^\n#]*?)\s*(#|$)", README, flags=re.M).group(1).strip()
    assert command in (ROOT / ".ci" / "run").read_text()


def test_ci_installs_what_the_readme_installs():
    extras = re.search(r'^pip install -e "\.\[([a-z,]+)\]"', README, flags=re.M).group(1)
    assert f'pip install -q -e ".[{extras}]"' in (ROOT / ".ci" / "run").read_text()
