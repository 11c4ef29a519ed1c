"""Experiment configs: `get_config(preset)` per experiment, presets "cpu" (the default), "gpu" and "paper"."""

PRESETS = ("cpu", "gpu", "paper")


def _check_preset(name: str, preset: str) -> bool:
    """Whether `preset` is a GPU one; a ValueError names the experiment and the valid presets."""
    if preset not in PRESETS:
        raise ValueError(f"{name}: unknown preset {preset!r}; valid: {', '.join(PRESETS)}.")
    return preset != "cpu"


def base_config(name: str, preset: str):
    """`(config, big)`: a config with the keys every experiment has (preset, seed, seeds: 1 on "cpu", 3 otherwise)
    and whether the preset is a GPU one; a ValueError names the experiment and the valid presets."""
    import ml_collections

    big = _check_preset(name, preset)
    c = ml_collections.ConfigDict()
    c.preset = preset
    c.seed = 0
    c.seeds = 3 if big else 1  # EMAC+ runs per row, vmapped in one program
    return c, big


def from_rt1_tamp(name: str, preset: str):
    """`(config, big)`: rt1_tamp's config of `preset`, for an experiment (`name`) that changes some of its keys."""
    from emac_jax.experiments.configs import rt1_tamp

    big = _check_preset(name, preset)
    return rt1_tamp.get_config(preset), big
