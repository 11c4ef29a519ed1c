"""The paper's "LLM agent planning in the textual world" table for our expert M_l (Table `llm_trial_agent`).

For each domain: build (or load) the corpus and the stage-A LM, let the expert act closed loop in the text world on a
fixed set of episodes (trial 1), then one round of retrospective feedback (first failing step, replan with the
environment's feedback, execute it, keep the verified ones in memory P) and LoRA (Eq. 3, rank 8 on q/v) on the
verified replans, and replay the same episodes (trial 2, with memory P in the prompt). Per task type: errors
(failed episodes) and trials (episodes), before -> after.

    python experiments/expert_table.py --quick                       # this CPU (the TAMP text world)
    ALFWORLD_DATA=../shared/alfworld python experiments/expert_table.py --domain alfworld
                                          # the paper's table: valid_seen and generated ALFWorld games
    ... --domain alfworld --expert-rows plan   # the expert's own LM, without the VLM agent's rows (stage_a)
    python experiments/expert_table.py --tamp-workdir runs/rt1_tamp  # the main job's expert M_l (its stage A)

ALFWorld: the alfworld experiment's stage-A LM (built under --alfworld-workdir, default runs/alfworld, when missing:
~20 min on a 2-core CPU); trial 2 replays every game with its verified replan in memory P and the LoRA adapters.

TAMP: the training env places 3-5 blocks (the corpus); the evaluation env places 3-8, and episodes with 6-8 blocks
are the out-of-distribution rows. Built corpora and LMs are cached under --workdir by their configs.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from emac_jax import lora  # noqa: E402
from emac_jax.agents import expert as ex  # noqa: E402
from emac_jax.agents.corpus import Corpus, tamp_corpus  # noqa: E402
from emac_jax.agents.finetune import finetune_adapters  # noqa: E402
from emac_jax.agents.memory import gather  # noqa: E402
from emac_jax.agents.textworld import TextWorld  # noqa: E402
from emac_jax.nn.decoder import DecoderLM  # noqa: E402
from emac_jax.train.checkpoint import cache_key  # noqa: E402
from emac_jax.train.pretrain_lm import PretrainConfig, expert_lm_config, pretrain_lm  # noqa: E402


def cached_corpus(workdir: pathlib.Path, name: str, config: dict, build) -> Corpus:
    path = workdir / f"corpus-{name}-{cache_key(config)}.npz"
    if path.exists():
        return Corpus.load(path)
    corpus = build()
    workdir.mkdir(parents=True, exist_ok=True)
    corpus.save(path)
    return corpus


def lora_round(model, params, retro, *, steps: int, lr: float, seed: int = 0):
    """LoRA rank 8 on q_proj/v_proj, `steps` AdamW steps (warm-up, linear decay) on the verified replans."""
    adapters = lora.lora_init(jax.random.key(seed), params, rank=8, alpha=16, targets=r"(q_proj|v_proj)")
    if steps == 0:  # memory P only (the adapters start at zero: the base LM)
        return adapters, {}
    return finetune_adapters(model, params, adapters, ex.retro_batch(retro), steps=steps, learning_rate=lr)


def _rows(groups: dict, before, after) -> list[dict]:
    out = []
    for name, mask in groups.items():
        n = int(mask.sum())
        if n:
            out.append({"task": name, "trials": n, "errors_before": int((~before[mask]).sum()),
                        "errors_after": int((~after[mask]).sum())})
    return out


def print_table(title: str, rows: list[dict]) -> None:
    print(f"\n{title}")
    print(f"| {'task':34s} | trials | errors (trial 1) | errors (after feedback + LoRA) | success 1 -> 2 |")
    print(f"|{'-' * 36}|--------|------------------|--------------------------------|----------------|")
    for r in rows:
        s1 = 1 - r["errors_before"] / r["trials"]
        s2 = 1 - r["errors_after"] / r["trials"]
        print(f"| {r['task']:34s} | {r['trials']:6d} | {r['errors_before']:16d} | {r['errors_after']:30d} | "
              f"{s1:5.1%} -> {s2:5.1%} |")


# ---------------------------------------------------------------------------------------------------- TAMP
def tamp(args, workdir: pathlib.Path) -> list[dict]:
    from emac_jax.envs import tabletop
    from emac_jax.envs.tabletop import physics

    t0 = time.time()
    if args.tamp_workdir:  # the main job's expert: rt1_tamp's stage A, ExpertSpec and episode length
        from emac_jax.experiments import pipeline
        from emac_jax.experiments.configs.rt1_tamp import get_config

        c = get_config(args.preset)
        c.stage_a.expert_rows = args.expert_rows
        envs = pipeline.make_envs(c)
        models = pipeline.build_models(c, envs)
        params, _, _ = pipeline.build_lms(c, envs, models, pathlib.Path(args.tamp_workdir))
        senv, world, spec, model, T = envs.train, envs.world, envs.espec, models.lm, c.env.max_skill_steps
        lm_name, steps = f"{c.model.lm}, rt1_tamp's stage A", c.stage_a.steps
        eenv = pipeline.make_env(c, (c.env.id_objects[0], c.env.ood_objects[1]), render=False)
        print(f"[tamp] rt1_tamp's stage A ready ({time.time() - t0:.0f}s)", flush=True)
    else:
        senv = tabletop.make_skill_env("tamp", render=False)
        world = TextWorld.for_tabletop(senv)
        spec = ex.ExpertSpec(world.space, prompt_len=256, plan_len=64, memory_len=80, replan_steps=8)
        ccfg = dict(num_envs=args.corpus_envs, num_steps=6, epsilon=0.3, extra_tasks=3, memory_prob=0.3,
                    seed=args.seed, spec=repr(spec))
        corpus = cached_corpus(workdir, "tamp", ccfg, lambda: tamp_corpus(
            senv, world, spec, jax.random.key(args.seed), num_envs=ccfg["num_envs"], num_steps=6, epsilon=0.3,
            extra_tasks=3, memory_prob=0.3))
        print(f"[tamp] corpus {corpus.tokens.shape} rows by kind {np.bincount(np.asarray(corpus.kind)).tolist()} "
              f"({time.time() - t0:.0f}s)", flush=True)
        cfg = PretrainConfig(lm=expert_lm_config(world.space, args.lm), steps=args.lm_steps, batch_size=16)
        t1 = time.time()
        params = pretrain_lm(cfg, corpus, workdir=workdir, progress=True)
        print(f"[tamp] stage A: {args.lm_steps} steps ({time.time() - t1:.0f}s)", flush=True)
        model = DecoderLM(cfg.lm)
        lm_name, steps = args.lm, args.lm_steps
        eenv = tabletop.make_skill_env("tamp", render=False, min_objects=3, max_objects=8)
        T = args.episode_steps

    def episode(params, adapters, entries, key):
        s0 = eenv.reset(key)
        return ex.run_expert(model, params, adapters, spec, world, eenv.step, s0, entries, key, T)

    keys = jax.random.split(jax.random.key(args.seed + 1), args.episodes)
    run = jax.jit(jax.vmap(episode, in_axes=(None, None, 0, 0)))
    memory = spec.memory(len(senv.tasks.texts))
    adapters0 = lora.lora_init(jax.random.key(0), params, rank=8, alpha=16, targets=r"(q_proj|v_proj)")
    tasks0 = jax.jit(jax.vmap(lambda k: eenv.reset(k).info["task"]))(keys)
    t2 = time.time()
    traj = run(params, adapters0, gather(memory, tasks0), keys)
    print(f"[tamp] trial 1: {args.episodes} episodes ({time.time() - t2:.0f}s)", flush=True)
    t3 = time.time()
    retro = jax.jit(jax.vmap(lambda tr, e, k: ex.retrospect(model, params, None, spec, world, eenv.step, tr, e, k)))(
        traj, gather(memory, tasks0), keys)
    memory = ex.push_retrospection(memory, tasks0, retro)
    adapters, lm = lora_round(model, params, retro, steps=args.lora_steps, lr=args.lora_lr)
    print(f"[tamp] retrospection: {int(retro.failed.sum())} failed, {int(retro.verified.sum())} verified replans; "
          f"LoRA {lm} ({time.time() - t3:.0f}s)", flush=True)
    traj2 = run(params, adapters, gather(memory, tasks0), keys)
    fam = np.asarray(senv.tasks.rows)[np.asarray(tasks0), 0]
    n_obj = np.asarray(jnp.sum(jax.vmap(lambda s: physics.present(s.pipeline_state, eenv.info))(
        jax.tree.map(lambda x: x[:, 0], traj.states)), -1))
    ood = n_obj >= 6
    b, a = np.asarray(traj.success), np.asarray(traj2.success)
    groups = {"p1 grasp (3-5 blocks, in-dist.)": (fam == 0) & ~ood, "p2 stack (3-5 blocks, in-dist.)": (fam == 1) & ~ood,
              "p1 grasp (6-8 blocks, OOD)": (fam == 0) & ood, "p2 stack (6-8 blocks, OOD)": (fam == 1) & ood}
    rows = _rows(groups, b, a)
    print_table(f"TAMP text world (LM {lm_name}, {steps} steps; {args.episodes} episodes of {T} skills; "
                f"{time.time() - t0:.0f}s)", rows)
    return rows


# ------------------------------------------------------------------------------------------------ ALFWorld
def alfworld(args, workdir: pathlib.Path) -> list[dict]:
    """The paper's table itself: errors and trials on ALFWorld's valid_seen games (and on generated games, which
    stand in for the unseen split we do not have), before and after one round of feedback + LoRA. Stage A is the
    alfworld experiment's (same config, same cache): pointing --alfworld-workdir at a finished
    `python -m emac_jax.experiments.alfworld` run reuses its LM."""
    from emac_jax.envs.alfworld import data_root
    from emac_jax.experiments import pipeline
    from emac_jax.experiments import alfworld as alf
    from emac_jax.experiments.configs.alfworld import get_config

    data_root()  # a clear error when ALFWORLD_DATA is unset
    t0 = time.time()
    c = get_config(args.preset)
    c.stage_a.expert_rows = args.expert_rows
    if args.quick:
        c.data.max_eval_games, c.data.generated_per_type = 24, 1
    games = alf.load_splits(c, workdir)
    envs = alf.make_envs(c, games)
    models = pipeline.build_models(c, envs)
    params, _ = alf.stage_a(c, envs, models, games, workdir)
    print(f"[alfworld] stage A ready ({time.time() - t0:.0f}s); "
          + ", ".join(f"{len(g)} {k} games" for k, g in games.evals.items()), flush=True)
    t1 = time.time()
    trials = alf.text_expert_trials(c, envs, models, params, games, trials=2, lora_steps=args.lora_steps,
                                    lora_lr=args.lora_lr)
    first, second = trials
    print(f"[alfworld] retrospection: failed {first['failed']}, verified replans {first['verified']}; LoRA "
          f"{first['lora']} ({time.time() - t1:.0f}s for both trials)", flush=True)
    for name in games.evals:  # does a game's verified replan carry over to its second trial?
        v, w1, w2 = first["verified_games"][name], first["won"][name], second["won"][name]
        print(f"[alfworld] {name}: {int(v.sum())} games with a verified replan, {int(w2[v].sum())} of them won in "
              f"trial 2; of the {int((~w1 & ~v).sum())} other failed games {int(w2[~w1 & ~v].sum())} won; of the "
              f"{int(w1.sum())} won in trial 1 {int(w2[w1].sum())} won again", flush=True)
    rows = []
    for name, gs in games.evals.items():
        types = np.asarray(alf.task_types(gs))
        groups = {f"{name}: {t}": types == t for t in alf.COLUMNS[1:]}
        groups[f"{name}: all"] = np.ones(len(types), bool)
        rows += _rows(groups, first["won"][name], second["won"][name])
    print_table(f"ALFWorld text world (stage-A expert, LM {c.model.lm}; {c.env.max_steps} commands per episode; "
                f"{time.time() - t0:.0f}s)", rows)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--domain", default="tamp", choices=["tamp", "alfworld", "all"])
    ap.add_argument("--quick", action="store_true", help="small corpus, short training, few episodes / games")
    ap.add_argument("--workdir", default="runs/expert_table", help="TAMP: the corpus and LM cache")
    ap.add_argument("--alfworld-workdir", default="runs/alfworld",
                    help="ALFWorld: the stage-A cache (the alfworld experiment's default workdir: its LM is reused)")
    ap.add_argument("--tamp-workdir", default=None,
                    help="TAMP: the main job's expert instead of this script's own: rt1_tamp's stage A from this run "
                         "directory (e.g. runs/rt1_tamp; built there when missing), its ExpertSpec and episode length")
    ap.add_argument("--preset", default="cpu", choices=["cpu", "gpu", "paper"],
                    help="ALFWorld's (and with --tamp-workdir rt1_tamp's) config preset")
    ap.add_argument("--expert-rows", default="all", choices=["all", "plan"],
                    help="ALFWorld's (and with --tamp-workdir rt1_tamp's) config.stage_a.expert_rows: 'plan' reads "
                         "the expert LM trained without the agent rows (built when missing)")
    ap.add_argument("--lm", default="expert", choices=["tiny", "expert", "small"], help="TAMP's LM")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="write the rows as JSON here")
    ap.add_argument("--lora-steps", type=int, default=30,
                    help="AdamW steps of the LoRA round between the trials (0: memory P only, no fine-tune)")
    ap.add_argument("--lora-lr", type=float, default=1e-3,
                    help="peak learning rate of the LoRA round (linear warm-up over a tenth of the steps, then linear "
                         "decay to 0; the paper's ALFWorld row: 2e-4 for 40 epochs)")
    args = ap.parse_args()
    if args.lora_steps < 0:
        ap.error(f"--lora-steps={args.lora_steps} must be >= 0")
    if not args.lora_lr > 0:
        ap.error(f"--lora-lr={args.lora_lr} must be > 0")
    q = args.quick
    args.corpus_envs = 32 if q else 128
    args.lm_steps = 200 if q else 800
    args.episodes = 24 if q else 128
    args.episode_steps = 8 if q else 12
    rows = {}
    if args.domain in ("tamp", "all"):
        rows["tamp"] = tamp(args, pathlib.Path(args.workdir))
    if args.domain in ("alfworld", "all"):
        rows["alfworld"] = alfworld(args, pathlib.Path(args.alfworld_workdir))
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
