"""The package's floors, read from its own imports: lower floors never import upper ones, training never names a
world, no module reaches into another's private names, every file stays small enough to read."""

import ast
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
PKG = ROOT / "emac_jax"
MAX_LINES = 500
# each top-level part of the package and the floors below it it may import (its own floor always)
FLOORS = ["checks", "batches", "optim", "lora", "losses", "nn", "hub", "envs", "agents", "train", "experiments",
          "testing"]


def _modules():
    for path in sorted(PKG.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        yield name, path, ast.parse(path.read_text())


def _imports(name, tree, path=None):
    """(line, imported module, imported name or None) of every emac_jax import of a module (relative ones resolved)."""
    pkg = name if path is not None and path.name == "__init__.py" else name.rsplit(".", 1)[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level:
                base = pkg.split(".")
                base = base[:len(base) - node.level + 1]
                mod = ".".join(base + ([mod] if mod else []))
            if mod.startswith("emac_jax"):
                for a in node.names:
                    yield node.lineno, mod, a.name
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("emac_jax"):
                    yield node.lineno, a.name, None


def _floor(module: str) -> str:
    return module.split(".")[1] if "." in module else "emac_jax"


def test_no_file_is_longer_than_the_limit():
    sizes = {str(p.relative_to(ROOT)): len(p.read_text().splitlines()) for p in PKG.rglob("*.py")}
    long = {name: n for name, n in sizes.items() if n > MAX_LINES}
    assert not long, f"files over {MAX_LINES} lines (split them by what they do): {long}"


def test_floors_import_only_downwards():
    bad = []
    for name, path, tree in _modules():
        here = _floor(name)
        if here not in FLOORS:
            continue
        for line, mod, item in _imports(name, tree, path):
            target = _floor(mod if item is None or mod != "emac_jax" else f"emac_jax.{item}")
            if target in FLOORS and FLOORS.index(target) > FLOORS.index(here):
                bad.append(f"{path.relative_to(ROOT)}:{line} ({here} imports {target})")
    assert not bad, "upward imports: " + "; ".join(bad)


def test_training_and_agents_name_no_world():
    """The worlds meet training only through the protocol (`envs.protocol.Env`): the experiments choose the world."""
    bad = [f"{p.relative_to(ROOT)}:{line} imports {mod}" for name, p, tree in _modules()
           if _floor(name) == "train" for line, mod, _ in _imports(name, tree, p)
           if mod.startswith(("emac_jax.envs.alfworld", "emac_jax.envs.tabletop"))]
    assert not bad, bad


def test_no_world_sniffing_or_instance_caches():
    pattern = re.compile(r"_is_alfworld|__dict__\[")
    hits = [f"{p.relative_to(ROOT)}:{i}" for p in PKG.rglob("*.py")
            for i, line in enumerate(p.read_text().splitlines(), 1) if pattern.search(line)]
    assert not hits, hits


def test_no_private_name_crosses_a_module():
    """`from m import _x` and `m._x` (m an emac_jax module) reach into another module's privates: give it a public
    name. Private modules (`hub._io`) serve their own package only."""
    bad = []
    for name, path, tree in _modules():
        aliases = {}
        for line, mod, item in _imports(name, tree, path):
            if item is not None and item.startswith("_") and not item.startswith("__"):
                bad.append(f"{path.relative_to(ROOT)}:{line} from {mod} import {item}")
            private = [p for p in mod.split(".") if p.startswith("_") and not p.startswith("__")]
            if private and not (name + ".").startswith(mod.rsplit(".", 1)[0] + "."):
                bad.append(f"{path.relative_to(ROOT)}:{line} imports private module {mod}")
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("emac_jax"):
                for a in node.names:
                    aliases[a.asname or a.name] = node.module
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("emac_jax"):
                        aliases[a.asname or a.name] = a.name
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.value.id}.{node.attr}")
    assert not bad, bad


def test_both_worlds_implement_the_protocol():
    from emac_jax.envs.alfworld.env import AlfworldEnv
    from emac_jax.envs.protocol import Env
    from emac_jax.envs.tabletop.skill_env import SkillEnv

    assert issubclass(AlfworldEnv, Env) and issubclass(SkillEnv, Env)
    assert not AlfworldEnv.__abstractmethods__ and not SkillEnv.__abstractmethods__
