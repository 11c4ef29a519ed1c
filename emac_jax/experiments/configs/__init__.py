"""Experiment configs: `get_config(preset)` per experiment, presets "cpu" (the default), "gpu" and "paper"."""
