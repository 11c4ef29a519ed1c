"""The experiments' shared command line: an ml_collections config (preset from `--config.preset`), `--workdir`,
`--resume`, parsed by absl with the argv given (so tests and notebooks can call `cli([...])`)."""

from __future__ import annotations

import pathlib
import sys


def preset_from_argv(argv) -> str:
    for i, a in enumerate(argv):
        if a.startswith("--config.preset="):
            return a.split("=", 1)[1]
        if a == "--config.preset" and i + 1 < len(argv):
            return argv[i + 1]
    return "cpu"


def run_cli(name: str, get_config, main, argv=None, *, workdir: str):
    """Parses `argv` (default `sys.argv`) and calls `main(config, pathlib.Path(workdir), resume)`."""
    from absl import flags
    from ml_collections import config_flags

    argv = list(sys.argv if argv is None else argv)
    flags_ = flags.FlagValues()
    config_flags.DEFINE_config_dict("config", get_config(preset_from_argv(argv[1:])), f"{name} config",
                                    flag_values=flags_, sys_argv=argv)
    flags.DEFINE_string("workdir", workdir, "run directory", flag_values=flags_)
    flags.DEFINE_bool("resume", False, "continue the run in --workdir", flag_values=flags_)
    try:
        flags_(argv)
    except flags.Error as e:
        raise SystemExit(f"{name}: {e}") from None
    return main(flags_.config, pathlib.Path(flags_.workdir), flags_.resume)
