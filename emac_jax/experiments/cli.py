"""The experiments' shared command line: an ml_collections config (preset from `--config.preset`), `--workdir`,
`--resume`, parsed by absl with the argv given (so tests and notebooks can call `cli([...])`)."""

from __future__ import annotations

import logging
import os
import pathlib
import sys

from emac_jax.experiments.validate import flat_items


log = logging.getLogger("emac_jax.experiments")

LOG_ENV = "EMAC_JAX_LOG"  # the experiments' log level: DEBUG, INFO (default), WARNING, ERROR
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


class _Stderr(logging.StreamHandler):
    """A stream handler on whatever `sys.stderr` is when it writes (tests and notebooks swap it)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _):
        pass


def configure_logging(name: str) -> None:
    """The experiments' status lines go through `logging` (the "emac_jax" loggers, at `$EMAC_JAX_LOG`, default
    INFO), printed with the time on stderr beside the progress bars; a program that configured logging itself (a
    handler on the root logger: a notebook's, pytest's) keeps its own. Other libraries' loggers stay at WARNING."""
    level = os.environ.get(LOG_ENV, "INFO").upper()
    if level not in LOG_LEVELS:
        raise SystemExit(f"{name}: {LOG_ENV}={os.environ[LOG_ENV]!r}; valid: {', '.join(LOG_LEVELS)}.")
    logging.getLogger("emac_jax").setLevel(level)
    root = logging.getLogger()
    if not root.handlers:
        handler = _Stderr()
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s", "%H:%M:%S"))
        root.addHandler(handler)


def value_from_argv(argv, key: str, default: str) -> str:
    """The value a command line gives `--config.<key>` (`--config.<key>=<v>` or `--config.<key> <v>`), else
    `default`: for the keys that pick the config itself (the preset, a world) before it is parsed."""
    for i, a in enumerate(argv):
        if a.startswith(f"--config.{key}="):
            return a.split("=", 1)[1]
        if a == f"--config.{key}" and i + 1 < len(argv):
            return argv[i + 1]
    return default


def preset_from_argv(argv) -> str:
    return value_from_argv(argv, "preset", "cpu")


HELP_FLAGS = ("-h", "--help", "--helpshort", "--helpfull")


def _command_flags(workdir: str, extra: dict | None, runs: bool) -> list[tuple[str, str, object, str]]:
    """(name, absl kind, default, help) of the command's own flags, beside `--config.*`: what `run_cli` defines and
    what `--help` lists."""
    out = [("workdir", "string", workdir, "run directory"), ("resume", "bool", False, "continue the run in --workdir")]
    if runs:
        out.append(("overwrite", "bool", False, "start the EMAC+ runs in --workdir again (their checkpoints and "
                    "metrics are deleted; the cached stages are kept)"))
    return out + [(flag, "string" if isinstance(default, str) else "integer", default, help_)
                  for flag, (default, help_) in (extra or {}).items()]


def help_text(config, main, command_flags) -> str:
    """What `--help` prints: the experiment's docstring, its flags (`_command_flags`), and every config key with its
    value under the chosen preset (each one a `--config.<key>=<value>` override)."""
    doc = (sys.modules[main.__module__].__doc__ or "").strip()
    meta = {"string": "=<str>", "integer": "=<int>", "bool": ""}
    lines = [doc, "", "Flags:"]
    for flag, kind, default, help_ in command_flags:
        shown = "=<dir>" if flag == "workdir" else meta[kind]
        lines.append(f"  {f'--{flag}{shown}':<24} {help_}" + ("" if kind == "bool" else f" (default: {default!r})"))
    lines += ["  --config.preset=<name>   the scale, picked first: cpu (default), gpu, paper",
              "  --config.<key>=<value>   any key below",
              "", f"Config keys (preset {config.preset}):"]
    keys = list(flat_items(config))
    width = max(len(k) for k, _ in keys)
    lines += [f"  {k.ljust(width)}  {v!r}" for k, v in keys]
    return "\n".join(lines)


def _json_value(v):
    import json

    return json.loads(json.dumps(v))  # tuples -> lists, as config.json holds them


def differing_keys(config, saved: dict) -> list[tuple[str, object, object]]:
    """`(key, value in config, value in saved)` of every leaf where a ConfigDict and a saved config dict (a run's
    `config.json`) differ, in the config's key order (keys only one side has included, the other side None)."""
    ours = {k: _json_value(v) for k, v in flat_items(config)}
    theirs = {k: _json_value(v) for k, v in flat_items(saved)}
    return [(k, ours.get(k), theirs.get(k)) for k in list(ours) + [k for k in theirs if k not in ours]
            if ours.get(k) != theirs.get(k)]


def config_keys_in(argv) -> set[str]:
    """The config keys a command line sets (`--config.<key>=<value>` or `--config.<key> <value>`)."""
    return {a[len("--config."):].split("=", 1)[0] for a in argv if a.startswith("--config.")}


def resumed_config(name: str, get_config, given, workdir, keys=None):
    """The config a `--resume` continues: the run's own `workdir/config.json`, loaded into its preset's ConfigDict.
    Keys set on the command line (`keys`, from `config_keys_in(argv)`; default: where `given` differs from its
    preset's defaults) may only repeat the saved values; otherwise a SystemExit names each such key with both
    values. `given` itself when the run has no config.json."""
    import json

    path = pathlib.Path(workdir) / "config.json"
    if not path.is_file():
        return given
    try:
        saved = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SystemExit(f"{name}: {path} is not a readable config ({e}); drop --resume to start the run again.")
    if keys is None:
        keys = {k for k, _, _ in differing_keys(given, get_config(given.preset).to_dict())}
    keys = set(keys)
    clash = [(k, a, b) for k, a, b in differing_keys(given, saved)
             if any(k == g or k.startswith(g + ".") for g in keys)]
    if clash:
        said = "; ".join(f"{k}: {a!r} on the command line, {b!r} in the run" for k, a, b in clash)
        raise SystemExit(f"{name}: --resume continues the run in {workdir} with its own config ({path}), but the "
                         f"command line sets other values: {said}. Drop those flags to continue the run as it was, "
                         "or pick a new --workdir for the new values.")
    config = get_config(saved.get("preset", given.preset))
    for key, value in flat_items(saved):
        *parents, leaf = key.split(".")
        node = config
        for part in parents:
            node = node[part]
        if leaf in node and isinstance(node[leaf], tuple) and isinstance(value, list):
            value = tuple(tuple(x) if isinstance(x, list) else x for x in value)
        with node.unlocked():
            node[leaf] = value
    return config


def held_runs(workdir) -> list[pathlib.Path]:
    """The EMAC+ runs a run directory holds: every folder outside `stages/` (whose cached pretraining stages any
    later run may reuse) with a finished checkpoint, a `checkpoints/<step>` folder (orbax renames a save's
    temporary folder to its step number when the save completes; a run killed during its first save holds none)."""
    root = pathlib.Path(workdir)
    if not root.is_dir():
        return []
    return sorted(c.parent for c in root.rglob("checkpoints")
                  if c.is_dir() and "stages" not in c.relative_to(root).parts
                  and any(x.is_dir() and x.name.isdigit() for x in c.iterdir()))


def _fresh_start(name: str, workdir, resume: bool, overwrite: bool) -> None:
    """Before anything is built: a run directory that already holds EMAC+ runs needs --resume (continue them) or
    --overwrite (delete them, keep the cached stages); the message names the runs and the choices."""
    import shutil

    if resume and overwrite:
        raise SystemExit(f"{name}: --resume continues the runs in --workdir and --overwrite deletes them: pass one.")
    held = held_runs(workdir)
    if not held or resume:
        return
    if not overwrite:
        names = ", ".join(str(d.relative_to(workdir)) + "/" for d in held)
        raise SystemExit(f"{name}: {workdir} already holds EMAC+ runs ({names}). Pass --resume to continue them, "
                         "--overwrite to start them again (the stages cached there are kept and reused), or another "
                         "--workdir.")
    for d in held:
        shutil.rmtree(d)
    log.info("%s: --overwrite: removed %s (cached stages kept)", name, ", ".join(str(d) for d in held))


def unknown_key(name: str, config, argv) -> None:
    """Exits naming the first `--config.<key>` of `argv` that is no key of `config`, its full dotted name and the
    nearest keys (ml_collections' own error names only the last part)."""
    import difflib

    leaves = [k for k, _ in flat_items(config)]
    sections = {k.rsplit(".", i)[0] for k in leaves for i in range(1, k.count(".") + 1)}
    for key in sorted(config_keys_in(argv)):
        if key in leaves or key in sections:
            continue
        section, _, last = key.rpartition(".")
        if section and section not in sections:
            near = difflib.get_close_matches(key, leaves, n=3, cutoff=0.6)
            hint = (f"did you mean {', '.join(f'--config.{k}' for k in near)}?" if near else
                    "`--help` lists every key.")
        else:
            dot = f"{section}." if section else ""
            siblings = list(dict.fromkeys(k[len(dot):].split(".")[0] for k in leaves if k.startswith(dot)))
            near = difflib.get_close_matches(last, siblings, n=3, cutoff=0.6)
            hint = (f"did you mean {', '.join(f'--config.{dot}{k}' for k in near)}?" if near else
                    f"the keys of {section or 'the config'}: {', '.join(siblings)}.")
        raise SystemExit(f"{name}: --config.{key} names no key of the config; {hint}")


def run_cli(name: str, get_config, main, argv=None, *, workdir: str, extra: dict | None = None, runs: bool = True,
            check=None):
    """Parses `argv` (default `sys.argv`) and calls `main(config, pathlib.Path(workdir), resume, **extra values)`.

    `extra`: {flag: (default int or str, help)}, integer or string flags of the command beside the config's (e.g. a
    script's episode count). A `--config.<key>` that is no key of the config, or a flag that does not exist, exits
    with the message naming it; `--help` (or `-h`) prints the experiment's docstring, its flags and its config keys,
    and exits.
    `runs`: the command writes EMAC+ runs into the run directory; a directory that already holds some then needs
    `--resume` or `--overwrite`, checked before anything is built (a script that only reads a run's stages passes
    False). `check(config)`: the experiment's validation, run after parsing and before `--overwrite` deletes
    anything (a bad value then costs no run); its ValueError exits with its message."""
    from absl import flags
    from ml_collections import config_flags

    from emac_jax.experiments.validate import check_workdir

    argv = list(sys.argv if argv is None else argv)
    configure_logging(name)
    flags_ = flags.FlagValues()
    try:
        config = get_config(preset_from_argv(argv[1:]))
    except ValueError as e:  # an unknown preset (the message names the experiment)
        raise SystemExit(str(e)) from None
    command_flags = _command_flags(workdir, extra, runs)
    if any(a in HELP_FLAGS for a in argv[1:]):
        print(help_text(config, main, command_flags))
        raise SystemExit(0)
    unknown_key(name, config, argv[1:])
    try:  # the config's overrides are applied here (a key the config lacks was refused just above)
        config_flags.DEFINE_config_dict("config", config, f"{name} config", flag_values=flags_, sys_argv=argv)
    except (AttributeError, KeyError) as e:
        msg = e
        while isinstance(msg, BaseException) and msg.args:  # ml_collections wraps its KeyError's text twice
            msg = msg.args[0]
        raise SystemExit(f"{name}: a --config override names no key of the config: {msg}") from None
    for flag, kind, default, help_ in command_flags:
        getattr(flags, f"DEFINE_{kind}")(flag, default, help_, flag_values=flags_)
    try:
        flags_(argv)
    except flags.Error as e:
        raise SystemExit(f"{name}: {e}") from None
    try:
        check_workdir(flags_.workdir)
    except ValueError as e:
        raise SystemExit(f"{name}: {e}") from None
    config = flags_.config
    if flags_.resume:  # the run's own config; the command line may only repeat it
        config = resumed_config(name, get_config, config, flags_.workdir, config_keys_in(argv[1:]))
    if check is not None:
        try:
            check(config)
        except ValueError as e:
            raise SystemExit(f"{name}: {e}") from None
    if runs:
        _fresh_start(name, pathlib.Path(flags_.workdir), flags_.resume, flags_.overwrite)
    return main(config, pathlib.Path(flags_.workdir), flags_.resume,
                **{flag: flags_[flag].value for flag in (extra or {})})
