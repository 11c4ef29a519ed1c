"""Experiment configs: `get_config(preset)` per experiment, presets "cpu" (the default), "gpu" and "paper"."""

PRESETS = ("cpu", "gpu", "paper")


def base_config(name: str, preset: str):
    """`(config, big)`: a config with the keys every experiment has (preset, seed, seeds: 1 on "cpu", 3 otherwise)
    and whether the preset is a GPU one; a ValueError names the experiment and the valid presets."""
    import ml_collections

    if preset not in PRESETS:
        raise ValueError(f"{name}: unknown preset {preset!r}; valid: {', '.join(PRESETS)}.")
    big = preset != "cpu"
    c = ml_collections.ConfigDict()
    c.preset = preset
    c.seed = 0
    c.seeds = 3 if big else 1  # EMAC+ runs per row, vmapped in one program
    return c, big

