"""Config of `python -m emac_jax.experiments.alfworld` (the paper's Table 1, ALFWorld, and its ablations).

    python -m emac_jax.experiments.alfworld                              # preset "cpu": this 2-core CPU
    python -m emac_jax.experiments.alfworld --config.preset=gpu          # larger models and batches, one GPU
    python -m emac_jax.experiments.alfworld --config.data.max_eval_games=24 --config.emac.iterations=2

Needs `ALFWORLD_DATA` (the folder holding `json_2.1.1/`). `--config.preset` picks the scale first; every other
`--config.*` flag then overrides single values.
"""

from __future__ import annotations

import os

import ml_collections

from emac_jax.experiments import base_models
from emac_jax.experiments.configs import (  # noqa: F401 (PRESETS: re-exported)
    DPO_OPTIONS, PRESETS, UPDATE_OPTIONS, base_config)


def get_config(preset: str = "cpu") -> ml_collections.ConfigDict:
    c, big = base_config("alfworld", preset)
    c.compile_ahead = False  # (the tabletop experiments' background compiler; not used here)
    # The games: EMAC+ trains on `train_split`; the table is on ALFWorld's 134 out-of-distribution games
    # (valid_unseen) when $ALFWORLD_DATA has them, else on valid_seen; plus `generated_per_type` new games of each
    # task type (envs.alfworld.generator), reported as their own table. 0 = every game of the split.
    c.data = ml_collections.ConfigDict(dict(train_split="valid_train", eval_split="auto",
                                            max_train_games=0, max_eval_games=0,
                                            generated_per_type=2 if not big else 10))
    c.env = ml_collections.ConfigDict(dict(domain="alfworld", image_size={"cpu": 64, "gpu": 64, "paper": 224}[preset],
                                           max_steps=30))  # EMMA's 30-step episodes
    c.model = ml_collections.ConfigDict(dict(vision={"cpu": "tiny", "gpu": "small", "paper": "paper"}[preset],
                                             lm="small" if big else "expert"))
    # the base models: shipped ones where emac_jax/pretrained/alfworld holds them (`experiments.base_models`), else
    # "scratch" (stages A-C on valid_train and generated games)
    base_models.set_default_base(c, "alfworld", preset, {"model.vision": c.model.vision, "model.lm": c.model.lm,
                                                         "env.image_size": c.env.image_size})
    # The expert's prompt (agents.expert.ExpertSpec). Measured on 20 valid_seen games: the intro (it lists every
    # receptacle) 119 tokens, observations up to 177 (median 13), tasks up to 21, commands up to 15 (median 7); the
    # searching expert wins in 4-13 commands. ALFWorld is partially observable: the prompt shows the episode's last
    # history_len commands (ReAct's interaction so far, commands only), ~8 tokens each. Plans of plan_len = 40
    # tokens: about 4 commands. fail_on_cycle: retrospection's failing step is the first return to where the
    # episode was (every ALFWorld command the expert picks executes; its failures are going back and forth).
    # Replans are verified closed loop (a 4-command plan rarely reaches the goal; after its steps the expert goes
    # on, replan_steps commands in all) and tried replan_samples times (greedy, then sampled): measured on 16
    # valid_seen games, 1 of 14 failed episodes verified (0 with one open-loop try of 12 steps).
    c.expert = ml_collections.ConfigDict(dict(prompt_len=256, plan_len=40, memory_len=48, feedback_len=12,
                                              memory_plan_len=32, max_candidates=8, replan_steps=16, history_len=8,
                                              fail_on_cycle=True, replan_closed=True, replan_samples=4,
                                              replan_temperature=1.0))
    # Stage A: the expert's prior from the searching expert's plans (agents.alfworld_corpus.alfworld_corpus): num_envs
    # episodes of num_steps commands (epsilon: random detours), each row's target the searching expert's next
    # plan_steps commands. The plan's later commands name places the prompt cannot know (where the objects turn
    # out to be), so short plans put the loss on the next command, which the prompt does decide. length_bucket:
    # batches of rows of similar length, cut to a multiple of 32 tokens (rows are 80 to 300 tokens long).
    # agent_rows: also the VLM agent's format (task + own history, `<act>` -> the privileged expert's command), so
    # the frozen LM inside the VLM answers its prompt with a command. expert_rows: "all", the expert is that LM;
    # "plan", the expert is a second LM trained on the plan rows only (twice stage A's time; pipeline.build_lms).
    c.stage_a = ml_collections.ConfigDict(dict(num_envs=2048 if big else 1024, num_steps=30, epsilon=0.2,
                                               plan_steps=4, steps=4000 if big else 2000,
                                               batch_size=64 if big else 16, learning_rate=2e-3, warmup_steps=20,
                                               length_bucket=32, agent_rows=True, expert_rows="all",
                                               vlm_steps=0))
    # Stage B: captions of the egocentric image with the text observation; stage C: cloning the expert. (Stages B,
    # C and the evaluation share one compiled rollout: keep num_envs equal and num_steps = env.max_steps.)
    c.stage_b = ml_collections.ConfigDict(dict(steps=1000 if big else 60, batch_size=64 if big else 16,
                                               num_envs=64 if big else 16, num_steps=30, learning_rate=1e-3,
                                               vqa_scenes=0, vqa_per_scene=0, vqa_steps=0))
    c.stage_c = ml_collections.ConfigDict(dict(steps=1000 if big else 100, batch_size=64 if big else 16,
                                               num_envs=64 if big else 16, num_steps=30, learning_rate=1e-3,
                                               trainable="projection"))
    # EMAC+ (Algorithm 1): `emac_jax.train.emac.emac_config` keys; horizon: commands per training episode.
    c.emac = ml_collections.ConfigDict(dict(
        iterations=10 if big else 3, num_envs=64 if big else 4, horizon=30 if big else 12, epochs=2,
        batch_size=64 if big else 16, num_batches=4, buffer_capacity=4096 if big else 512, beta=0.1,
        learning_rate=1e-3, warmup_steps=2, history_len=2, lora_steps=4, lora_lr=1e-3,
        **DPO_OPTIONS, **UPDATE_OPTIONS,
    ))
    # The robustness figure (success vs noise rate; () skips it) and the expert-vs-EMAC+ curve (0 skips it), both on
    # noise_games of the split (the task types taking turns; 0: all). CPU: 16 games, ~5 min for both.
    # fallback: what a VLM agent's command that names no command does in the evaluation (`policy.act`): "invalid"
    # (the twin answers "Nothing happens."), or "nearest" (the admissible command it scores highest among the 8
    # that share the most tokens with what it said).
    c.eval = ml_collections.ConfigDict(dict(text_expert=True, gif=True, noise_rates=(0.0, 0.1, 0.2, 0.3, 0.4, 0.5),
                                            noise_games=0 if big else 16, expert_trials=5 if big else 3,
                                            fallback="invalid"))
    # rows: EMAC+, w/ CE loss, w/o LLM re-planning (no Eq. 3 fine-tune); the BC start and the text-only expert are
    # evaluated beside them
    c.rows = ("emac", "ce", "frozen_llm")
    return c


def eval_split(config) -> str:
    """The split the table is on: config.data.eval_split, or with "auto" valid_unseen when $ALFWORLD_DATA has it,
    else valid_seen."""
    s = config.data.eval_split
    if s != "auto":
        return s
    root = os.environ.get("ALFWORLD_DATA", "")
    return "valid_unseen" if os.path.isdir(os.path.join(root, "json_2.1.1", "valid_unseen")) else "valid_seen"
