"""The base models EMAC+ starts from: shipped with the package (trained on a GPU by `experiments.pretrain`) or trained
from nothing on this machine (stages A-C, `--config.base=scratch`).

    python -m emac_jax.experiments.rt1_tamp                        # --config.base=shipped, where the world has one
    python -m emac_jax.experiments.rt1_tamp --config.base=scratch  # stages A-C from nothing (how the shipped ones
                                                                   # were made, at the gpu preset's scale)

A world's shipped base models live in `emac_jax/pretrained/<world>/`: `card.json` (the command, commit and config
that trained them, the data sizes, steps and measured metrics, the sha256 of every file) beside `expert/` (the LM
expert M_l) and `vlm/` (pi_ref, the VLM after stage C, its frozen LM inside), each a `hub.save_params` folder in
bfloat16. Loading checks, before anything is built, every file's sha256 against the card and the running config's
fingerprint (the models' configs, the scene layout and the prompt formats) against the one the weights were trained
with: a damaged file or another config raises `CheckpointError` naming the file or the keys, and the fix.
`EMAC_JAX_PRETRAINED=<folder>` reads the `<world>/` folders from another place (your own `pretrain` outputs; the
test suite points it at an empty folder). A run directory records the folder and the card's sha256 it started over
(`base_models.json`): a `--resume` that would load another card is refused (`harness.check_base_models`).
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib

import numpy as np

from emac_jax.hub import CheckpointError

BASES = ("shipped", "scratch")
# the package's shipped base models; `$EMAC_JAX_PRETRAINED` names another folder of `<world>/` folders (the test
# suite points it at an empty one: its tiny models train from nothing unless a test names the shipped ones)
PACKAGE_ROOT = pathlib.Path(__file__).resolve().parents[1] / "pretrained"
ROOT = pathlib.Path(os.environ.get("EMAC_JAX_PRETRAINED") or PACKAGE_ROOT)
CARD = "card.json"
# what a run directory records of the base models it was started over (`identity`; `harness.start_run`)
RECORD = "base_models.json"
PARTS = ("expert", "vlm")
# the config keys the shipped weights fix (their values are the card's `arch`; the presets take them by default)
ARCH_KEYS = ("model.vision", "model.lm", "env.image_size")
# the scene keys a VLM trained on rendered scenes depends on (the skills' timings are not among them)
SCENE_KEYS = ("domain", "num_objects", "id_objects", "stack_prob", "image_size")


def shipped_dir(world: str) -> pathlib.Path:
    """The folder of `world`'s shipped base models (`emac_jax/pretrained/<world>`)."""
    return ROOT / world


def read_card(world: str, root: pathlib.Path | None = None) -> dict | None:
    """`world`'s model card (`<root or ROOT>/<world>/card.json`) as a dict, None when the world ships none; an
    unreadable card raises `CheckpointError` naming it."""
    path = (ROOT if root is None else pathlib.Path(root)) / world / CARD
    if not path.is_file():
        return None
    try:
        card = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path} is not a readable model card ({e}); restore it (git checkout -- {path}).")
    for k in ("arch", "fingerprint", "files"):
        if k not in card:
            raise CheckpointError(f"{path} has no {k!r} entry: it is no model card of experiments.pretrain.")
    return card


def set_default_base(c, world: str, preset: str, arch: dict) -> None:
    """Sets `c.base` and the architecture keys (`ARCH_KEYS`) of an experiment config: "shipped" with the card's
    architecture where `world` ships base models (the "paper" preset excepted), else "scratch" with `arch` (the
    preset's own, `{key: value}` over `ARCH_KEYS`)."""
    card = read_card(world) if preset != "paper" else None
    values = dict(arch) if card is None else card["arch"]
    with c.unlocked():
        c.base = "scratch" if card is None else "shipped"
        for key in ARCH_KEYS:
            section, leaf = key.split(".")
            c[section][leaf] = values[key]


def base_of(config) -> str:
    """`config.base` (absent: "scratch"); a ValueError names the valid values."""
    base = config.get("base", "scratch")
    if base not in BASES:
        raise ValueError(f"config.base={base!r}; valid: {', '.join(map(repr, BASES))}.")
    return base


def world_of(config) -> str:
    """The world whose base models an experiment config uses: `config.env.domain` (tamp, push, manipulation,
    alfworld; absent: tamp)."""
    return config.env.get("domain", "tamp")


def fingerprint(config, envs, models) -> dict:
    """What the base models fix: the LM's and the VLM's configs, the scene layout the VLM was trained on, the expert's
    and the agent's prompt formats."""
    from emac_jax.train.checkpoint import config_to_dict

    env = {k: config.env[k] for k in SCENE_KEYS if k in config.env}
    return json.loads(json.dumps({
        "lm": config_to_dict(models.lm.config), "vlm": config_to_dict(models.vlm_config), "env": config_to_dict(env),
        "expert_prompts": config_to_dict(envs.espec.prompt_shapes()), "agent": config_to_dict(envs.spec)}))


def sha256(path: pathlib.Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def identity(configs) -> dict:
    """`{world: {"folder", "card_sha256"}}` of the shipped base models `configs` load (scratch ones: none), as a run
    directory records them (`RECORD`): the config does not fix them (`$EMAC_JAX_PRETRAINED` picks the folder), so a
    `--resume` over other ones would continue checkpoints trained over another base. The card holds every file's
    sha256 (checked at loading): hashing it alone names them all, cheaply."""
    out = {}
    for c in configs:
        if base_of(c) == "shipped":
            folder = shipped_dir(world_of(c)).resolve()
            out[world_of(c)] = {"folder": str(folder), "card_sha256": sha256(folder / CARD)}
    return out


def verify(world: str, config, envs, models, root: pathlib.Path | None = None) -> dict:
    """`world`'s card after checking its files' sha256 and the running config's fingerprint; `CheckpointError`
    names the damaged file or each differing key (both values) and the fix."""
    folder = (ROOT if root is None else pathlib.Path(root)) / world
    card = read_card(world, root)
    if card is None:
        raise CheckpointError(f"config.base='shipped' but {folder} holds no shipped base models ({CARD}): pass "
                              "--config.base=scratch (stages A-C from nothing), or train and write them with "
                              f"python -m emac_jax.experiments.pretrain --config.world={world} --config.preset=gpu.")
    for rel, want in card["files"].items():
        path = folder / rel
        if not path.is_file():
            raise CheckpointError(f"{path} is missing (named by {folder / CARD}); restore it "
                                  f"(git checkout -- {path}) or pass --config.base=scratch.")
        got = sha256(path)
        if got != want:
            raise CheckpointError(f"{path} has sha256 {got[:16]}... but {folder / CARD} says {want[:16]}...: the file "
                                  f"is damaged or was replaced; restore it (git checkout -- {path}) or pass "
                                  "--config.base=scratch.")
    from emac_jax.experiments.cli import differing_keys

    diff = differing_keys(fingerprint(config, envs, models), card["fingerprint"])
    if diff:
        said = "; ".join(f"{k}: {a!r} here, {b!r} shipped" for k, a, b in diff[:6])
        arch = ", ".join(f"--config.{k}={v!r}" for k, v in card["arch"].items())
        raise CheckpointError(f"the shipped base models of {world} ({folder}) were trained with another config "
                              f"({len(diff)} difference(s): {said}). Run with their architecture ({arch}) and "
                              "the preset's scenes and prompts, or pass --config.base=scratch.")
    return card


def template(models, part: str):
    """The abstract parameter tree (shapes and dtypes, nothing computed) of `part`: "expert" (the LM) or "vlm"."""
    import jax
    import jax.numpy as jnp

    from emac_jax.nn import init_vlm

    key = jax.random.key(0)
    if part == "expert":
        return jax.eval_shape(lambda k: models.lm.init(k, jnp.ones((1, 8), jnp.int32))["params"], key)
    return jax.eval_shape(lambda k: init_vlm(models.vlm_config, k)[1], key)


def load_shipped(config, envs, models, root: pathlib.Path | None = None, parts=PARTS) -> tuple:
    """`(*params of each of parts, card)` of the config's world (default: expert, pi_ref), verified (`verify`) and
    loaded in float32 (only the parts asked for are read)."""
    from emac_jax.hub import load_params

    world = world_of(config)
    card = verify(world, config, envs, models, root)
    folder = (ROOT if root is None else pathlib.Path(root)) / world
    return (*(load_params(folder / part, template(models, part)) for part in parts), card)


def bf16_round(params):
    """`params` rounded to bfloat16 and back (what the shipped files hold; the card's metrics are measured on it)."""
    import jax
    import jax.numpy as jnp

    return jax.tree.map(lambda x: jnp.asarray(x, jnp.bfloat16).astype(x.dtype), params)


def write_base(folder, config, envs, models, expert, vlm, *, card: dict) -> dict:
    """Writes `expert/` and `vlm/` (bfloat16 safetensors, `hub.save_params`) and `card.json` into `folder`:
    `card` plus the architecture, the fingerprint and every file's sha256. Returns the card written."""
    import ml_dtypes

    from emac_jax.hub import save_params
    from emac_jax.train.checkpoint import config_to_dict

    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for part, params in (("expert", expert), ("vlm", vlm)):
        cfg = {"part": part, "model": config_to_dict(models.lm.config if part == "expert" else models.vlm_config)}
        save_params(folder / part, params, cfg, dtype=ml_dtypes.bfloat16)
    files = {str(p.relative_to(folder)): sha256(p) for p in sorted(folder.rglob("*"))
             if p.is_file() and p.name != CARD}
    arch = {k: config[k.split(".")[0]][k.split(".")[1]] for k in ARCH_KEYS}
    full = {**card, "arch": arch, "fingerprint": fingerprint(config, envs, models), "files": files,
            "bytes": int(sum((folder / f).stat().st_size for f in files))}
    (folder / CARD).write_text(json.dumps(full, indent=1, sort_keys=False) + "\n")
    return full


def count_params(tree) -> int:
    import jax

    return int(sum(np.size(x) for x in jax.tree.leaves(tree)))
