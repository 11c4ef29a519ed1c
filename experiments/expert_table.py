"""The paper's "LLM agent planning in the textual world" table for our expert M_l (Table `llm_trial_agent`).

For each domain: build (or load) the corpus and the stage-A LM, let the expert act closed loop in the text world on a
fixed set of episodes (trial 1), then one round of retrospective feedback (first failing step, replan with the
environment's feedback, execute it, keep the verified ones in memory P) and LoRA (Eq. 3, rank 8 on q/v) on the
verified replans, and replay the same episodes (trial 2, with memory P in the prompt). Per task type: errors
(failed episodes) and trials (episodes), before -> after.

    python experiments/expert_table.py --quick               # this CPU (the TAMP text world)

(ALFWorld: not here yet. `python -m emac_jax.experiments.alfworld` reports the stage-A expert acting in the text
world, per task type, as its "text-only expert" row; the second trial with feedback and LoRA is not run there.)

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

from emac_jax import lora, optim  # noqa: E402
from emac_jax.agents import expert as ex  # noqa: E402
from emac_jax.agents.corpus import Corpus, tamp_corpus  # noqa: E402
from emac_jax.agents.finetune import make_finetune_step  # noqa: E402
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


def lora_round(model, params, spec, retro, *, steps: int, lr: float, seed: int = 0):
    """LoRA rank 8 on q_proj/v_proj, `steps` AdamW steps (warm-up, linear decay) on the verified replans."""
    adapters = lora.lora_init(jax.random.key(seed), params, rank=8, alpha=16, targets=r"(q_proj|v_proj)")
    batch = ex.retro_batch(retro)
    if float(jnp.sum(batch.weight)) == 0:
        return adapters, {}
    tx = optim.adamw(lr, total_steps=steps, warmup_steps=max(steps // 10, 1), weight_decay=0.0)
    step = jax.jit(make_finetune_step(model, tx), donate_argnums=(0, 1))
    opt_state = tx.init(adapters)
    m = {}
    for _ in range(steps):
        adapters, opt_state, m = step(adapters, opt_state, batch, params)
    return adapters, {k: float(v) for k, v in m.items()}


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
    senv = tabletop.make_skill_env("tamp", render=False)
    world = TextWorld.for_tabletop(senv)
    spec = ex.ExpertSpec(world.space, prompt_len=256, plan_len=64, memory_len=80, replan_steps=8)
    ccfg = dict(num_envs=args.corpus_envs, num_steps=6, epsilon=0.3, extra_tasks=3, memory_prob=0.3, seed=args.seed,
                spec=repr(spec))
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
    adapters, lm = lora_round(model, params, spec, retro, steps=args.lora_steps, lr=args.lora_lr)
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
    print_table(f"TAMP text world (LM {args.lm}, {args.lm_steps} steps; {args.episodes} episodes of {T} skills; "
                f"{time.time() - t0:.0f}s)", rows)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small corpus, short training, few episodes")
    ap.add_argument("--workdir", default="runs/expert_table")
    ap.add_argument("--lm", default="expert", choices=["tiny", "expert", "small"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="write the rows as JSON here")
    args = ap.parse_args()
    q = args.quick
    args.corpus_envs = 32 if q else 128
    args.lm_steps = 200 if q else 800
    args.episodes = 24 if q else 128
    args.episode_steps = 8 if q else 12
    args.lora_steps = 30
    args.lora_lr = 1e-3
    workdir = pathlib.Path(args.workdir)
    rows = {"tamp": tamp(args, workdir)}
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
