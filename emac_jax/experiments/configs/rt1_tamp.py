"""Config of `python -m emac_jax.experiments.rt1_tamp` (the paper's Table 2, RT-1 TAMP).

    python -m emac_jax.experiments.rt1_tamp                              # preset "cpu": this 2-core CPU
    python -m emac_jax.experiments.rt1_tamp --config.preset=gpu          # larger models and batches, one GPU
    python -m emac_jax.experiments.rt1_tamp --config.emac.iterations=8 --config.seeds=3

`--config.preset` picks the scale first; every other `--config.*` flag then overrides single values.
"""

from __future__ import annotations

import os

import ml_collections

from emac_jax.experiments import base_models
from emac_jax.experiments.configs import (  # noqa: F401 (PRESETS: re-exported)
    DPO_OPTIONS, PRESETS, UPDATE_OPTIONS, base_config)


# The interactive update of the main job, chosen by measurement (results/rt1_tamp.md): the paper's plain DPO on the
# projection alone at lr 1e-3 sent most states to a third command and lost 24-29 points of p1 / p2 (Run 22); bounded
# (lr 3e-4, a 5% trust region) it stayed at its BC start, unable to fit the teacher's commands on its own states.
# This update trains the VLM's LM layers with the projection (`nn.vlm.TRAINABLE_PARTS`) at lr 1e-4, with the chosen
# command's NLL and stage C's demonstrations and VQA answers on new scenes replayed in every minibatch; on the gpu
# preset (about 480 new states a seed per iteration) it beat the BC start by +8.9 / +10.9 points of p1 / p2 in
# distribution with the LM teacher, 3 seeds, both 95% intervals above zero (Run 24). The paper's update:
# --config.emac.learning_rate=1e-3 --config.emac.nll_weight=0 --config.emac.demo_batch=0
# --config.emac.vqa_replay=0 --config.emac.trainable=projection (what rt1_planning and rt1_manipulation run: `PLAIN`).
BOUNDED = dict(learning_rate=1e-4, nll_weight=1.0, demo_batch=16, trust_region=0.0, vqa_replay=256,
               trainable="projection+lm")
PLAIN = dict(learning_rate=1e-3, nll_weight=0.0, demo_batch=0, trust_region=0.0, vqa_replay=0, trainable="projection")


def preset_arch(preset: str) -> dict:
    """The models of a preset without shipped base models (`base_models.ARCH_KEYS`): the VLM's vision side, the LM
    and the image size."""
    big = preset != "cpu"
    return {"model.vision": {"cpu": "tiny", "gpu": "small", "paper": "paper"}[preset],
            "model.lm": "small" if big else "expert", "env.image_size": {"cpu": 32, "gpu": 64, "paper": 224}[preset]}


def get_config(preset: str = "cpu") -> ml_collections.ConfigDict:
    c, big = base_config("rt1_tamp", preset)
    # compile the programs of stages B, C, EMAC+ and the evaluation on a background thread while stage A runs
    # (through the persistent compilation cache: EMAC_JAX_CACHE=0 turns both off). On by default only with more
    # than 2 cores: on this project's 2-core CPU the compiling thread slowed the other stages as much as it saved
    # (main job 19.0 / 21.0 min with it, 20.6 without; experiments/results/rt1_tamp.md, Run 5)
    c.compile_ahead = (os.cpu_count() or 1) > 2

    # The scenes: one MJX model of 8 blocks; an episode places 3-5 (in distribution) or 6-8 (out of distribution).
    c.env = ml_collections.ConfigDict(dict(
        num_objects=8, id_objects=(3, 5), ood_objects=(6, 8), stack_prob=0.4,
        image_size=0,  # (set with the models below)
        max_skill_steps=6, settle=6 if not big else 10,  # control steps of rest after each skill's 96
    ))
    # The models: the VLM's vision side by preset; the LM (the expert M_l and the VLM's frozen LM) from stage A.
    # ("paper": the paper's ViT-L/14 at 224 px and BERT-base Q-Former; the LM stays a small one trained here, since no
    # 7B weights can be downloaded: load real ones with emac_jax.hub for the paper's LLM.)
    c.model = ml_collections.ConfigDict(dict(vision="", lm=""))
    # The base models (`experiments.base_models`): "shipped", the default where emac_jax/pretrained/tamp holds them
    # (trained on a GPU by experiments.pretrain; no stage A-C runs, and their architecture -- model.vision,
    # model.lm, env.image_size -- is the card's), or "scratch": stages A-C from nothing (at the shipped
    # architecture unless those keys are set; the CPU-sized models: model.vision=tiny, env.image_size=32).
    base_models.set_default_base(c, "tamp", preset, preset_arch(preset))
    # The expert M_l's retrospection (agents.expert.ExpertSpec fields; the prompts keep ExpertSpec's shapes): a failed
    # episode's replan is verified by executing its own skills open loop (the paper's reading), one try. Closed-loop,
    # sampled replans (ALFWorld's config): --config.expert.replan_closed=True --config.expert.replan_samples=4.
    c.expert = ml_collections.ConfigDict(dict(replan_steps=8, replan_closed=False, replan_samples=1,
                                              replan_temperature=1.0))
    # Stage A: the expert's prior from scripted-expert corpora (agents.corpus.tamp_corpus). agent_rows: the corpus
    # also holds the VLM agent's format (task + own history, `<act>` -> the expert's skill), so the frozen LM inside
    # the VLM answers its prompt with a skill; without them pi_ref said no skill on 48 of 48 steps (results, Run 8).
    # scene_prefix: the agent rows read the scene code (envs.tabletop.text.scene_code, 2 tokens per block) where the
    # VLM has its 16 visual tokens, so the frozen LM acts from the scene, not from the task alone (pi_ref picked the
    # task's block even when it was covered: results/rt1_tamp.md, Run 19); vqa_rows: that many VQA questions per
    # state answered from the code (pipeline.scene_prefix).
    # expert_rows: "all", the expert is that LM; "plan", the expert is a second LM trained on the plan rows only
    # (twice stage A's time; pipeline.build_lms). vlm_steps: 0, the VLM's frozen LM is that LM; N, a second LM
    # trained N steps on the same corpus (a frozen LM trained long leaves the vision side less to move:
    # pipeline.vlm_lm_steps).
    c.stage_a = ml_collections.ConfigDict(dict(num_envs=256 if big else 32, num_steps=6, epsilon=0.3,
                                               steps=2000 if big else 200, batch_size=64 if big else 16,
                                               learning_rate=2e-3, warmup_steps=20, agent_rows=True,
                                               expert_rows="all", vlm_steps=0, scene_prefix=False, vqa_rows=0,
                                               # a folder of <world>/ base-model folders (pretrain's --config.out
                                               # parent): stage A's LM read from its expert in place of training
                                               # ("": stage A runs; pipeline.build_lms)
                                               init_from="",
                                               # code_vqa_steps: steps of embodied VQA read from the scene code of
                                               # code_vqa_scenes new scenes (x 4 questions, after 0..code_vqa_skills
                                               # random skills) beside code_vqa_replay corpus rows, the LM's input
                                               # embeddings frozen, after stage A (scene_code.code_vqa_tuning; 0:
                                               # none; needs scene_prefix)
                                               code_vqa_steps=0, code_vqa_scenes=64, code_vqa_replay=64,
                                               code_vqa_skills=2, code_vqa_lr=3e-4))
    # Stage B: alignment (captions) + embodied-VQA question-answer pairs, the vision side trains.
    # (stages B, C and the in-distribution evaluation share one compiled rollout: keep num_envs and num_steps equal)
    # vqa_fresh: every VQA step draws vqa_batch_size / vqa_per_scene new scenes inside the step (no pool to
    # memorise); False: the steps sample a fixed pool of vqa_scenes scenes. Measured on an H100 (results/vqa.md):
    # the small vision side at 64 px, 20,000 fresh steps of 256 questions, answers q1-q4 of held-out scenes 97.9 /
    # 85.6 / 88.2 / 97.6% in 270 s; on the fixed pool of 512 scenes (the old gpu preset) it stayed at chance.
    c.stage_b = ml_collections.ConfigDict(dict(steps=1000 if big else 60, batch_size=64 if big else 16,
                                               num_envs=64 if big else 8, num_steps=6, learning_rate=1e-3,
                                               vqa_fresh=True, vqa_batch_size=256 if big else 16,
                                               vqa_scenes=512 if big else 32, vqa_per_scene=4,
                                               vqa_steps=20000 if big else 60,
                                               # scene-code alignment (with stage_a.scene_prefix): steps of
                                               # align_batch scenes after 0..align_skills random skills, new
                                               # ones or from a pool of align_pool made once, with align_fresh
                                               # new reset scenes beside the pool's in every step
                                               # (pipeline.scene_alignment; 0: none)
                                               align_steps=0, align_batch=64 if big else 16, align_pool=0,
                                               align_skills=2, align_fresh=0,
                                               # a folder of hub.save_params: the whole VLM (its LM too) read from
                                               # there in place of stage B's captions and VQA ("": stage B runs)
                                               init_from=""))
    # Stage C: behaviour cloning on expert demonstrations (pi_ref).
    c.stage_c = ml_collections.ConfigDict(dict(steps=1000 if big else 100, batch_size=64 if big else 16,
                                               num_envs=64 if big else 8, num_steps=6, learning_rate=1e-3,
                                               trainable="projection",
                                               # VQA answers on fresh scenes in every minibatch beside the
                                               # demonstrations (0: none), so that cloning on the projection keeps
                                               # stage B's answers (results/vqa.md)
                                               vqa_replay=0,
                                               # the scene-code alignment beside the cloning (with
                                               # stage_a.scene_prefix), weighted, on align_batch fresh scenes
                                               # after 0..align_skills random skills (0: off)
                                               align_weight=0.0, align_batch=64 if big else 16, align_skills=0))
    # EMAC+ (Algorithm 1): `emac_jax.train.emac.emac_config` keys, with the bounded, anchored update (`BOUNDED`); the gpu
    # preset gathers 128 scenes a seed per iteration into a D of 8,192 states (Run 24; at 64 and 4,096 it was Run 22's).
    # The CPU default: 5 iterations of 16 scenes, about 300 states a seed, 8 minibatches of 32 pairs per epoch (with
    # 3 iterations of 4 scenes, 36-54 states, even a perfect teacher moved nothing: results/rt1_tamp.md, Runs 25-27).
    c.emac = ml_collections.ConfigDict({
        **dict(iterations=10 if big else 5, num_envs=128 if big else 16, epochs=2, batch_size=64 if big else 32,
               num_batches=8, buffer_capacity=8192 if big else 512, beta=0.1, warmup_steps=2,
               history_len=2, lora_steps=4, lora_lr=1e-3),
        **DPO_OPTIONS, **UPDATE_OPTIONS, **BOUNDED,
    })
    # Evaluation: rounds x num_envs fresh scenes per distribution, the planning families (p1, p2) in turn (as many
    # episodes of each: evaluation.eval_families); VQA questions per family. The CPU default: 64 episodes per family
    # and distribution (one episode: 1.6 points; 16 rounds of 8 scenes, played on 8 slots of one compiled work queue,
    # rollout.run_episodes).
    # (vqa_scenes: as stage B's, or both >= 256, so that both share one compiled question sampler: vqa_dataset
    # samples in chunks of min(256, scenes))
    c.eval = ml_collections.ConfigDict(dict(num_envs=64 if big else 8, rounds=4 if big else 16,
                                            vqa_scenes=256 if big else 32, vqa_per_scene=4, gif=True))
    c.rows = ("emac", "abla", "frozen_llm")
    return c
