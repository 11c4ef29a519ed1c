"""Experiment configs: `get_config(preset)` per experiment, presets "cpu" (the default), "gpu" and "paper"."""

PRESETS = ("cpu", "gpu", "paper")
# The DPO options of every experiment's `emac` config (`train.emac.emac_config`'s; EMAC+'s paper uses plain DPO):
# dpo_loss_type in sigmoid, hinge, ipo, robust; label_smoothing (conservative DPO); nll_weight adds the NLL of the
# expert's command to the loss (RPO; EMMA's mix_ratio), against DPO lowering every command's likelihood.
DPO_OPTIONS = dict(dpo_loss_type="sigmoid", label_smoothing=0.0, nll_weight=0.0)
# the interactive update's anchors and controls (`train.emac.emac_config`): who labels the pairs, which steps give
# pairs, stage C's demonstrations replayed in every minibatch, the trust region on the projection; vqa_replay: VQA
# answers on new scenes among the replayed demonstrations (`pipeline.replay_pool`; the experiment's key); trainable:
# what the update trains (the paper: the projection; `nn.vlm.TRAINABLE_PARTS`)
UPDATE_OPTIONS = dict(teacher="lm", pairs="all", demo_batch=0, demo_weight=1.0, trust_region=0.0, track_ref=False,
                      vqa_replay=0, trainable="projection")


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
    c = rt1_tamp.get_config(preset)
    c.emac.update(rt1_tamp.PLAIN)  # (the bounded update was chosen on TAMP: these worlds keep the paper's until measured)
    return c, big
