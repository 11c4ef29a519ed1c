"""The evaluation every tabletop experiment reports: task success per family and embodied-VQA accuracy, in and out
of distribution, every agent on the same scenes and tasks (paired), and the per-row views of the results."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from emac_jax.agents import vqa
from emac_jax.experiments.pipeline import FAMILY_NAMES, Envs, Models, domain_of, vqa_families, vqa_job
from emac_jax.train import rollout as ro

def task_families(senv, obs_task: jax.Array) -> np.ndarray:
    """int[...]: the task family (`FAMILY_NAMES` order: tamp 0 p1, 1 p2; push 0-2 tasks 1-3) of each task token row
    `int32[..., TASK_LEN]`."""
    table = np.asarray(senv.tasks.tokens)
    flat = np.asarray(obs_task).reshape(-1, table.shape[1])
    ids = np.array([int(np.flatnonzero((table == row).all(1))[0]) for row in flat])
    return np.asarray(senv.tasks.rows)[ids, 0].reshape(np.asarray(obs_task).shape[:-1])


def eval_families(config, round_: int) -> jax.Array | None:
    """int32[eval.num_envs]: the task family of each episode of evaluation round `round_`, in turn across the
    rounds (tamp p1, p2, p1, ...; push tasks 1-3), so that every family gets as many episodes (within one) and
    each agent is scored on the same scenes and tasks; None for a domain with one family (manipulation), whose
    resets then draw as in the other stages."""
    n = len(FAMILY_NAMES[domain_of(config)])
    if n < 2:
        return None
    e = config.eval.num_envs
    return jnp.asarray((np.arange(e) + round_ * e) % n, jnp.int32)


def episodes_job(episodes: int, slots: int, num_steps: int) -> str:
    """The name of the compile-ahead job of `rollout.run_episodes` (the evaluation's program) of this size."""
    return f"episodes {episodes} on {slots}x{num_steps}"


def eval_record(config) -> int:
    """How many of the evaluation's first episodes `evaluate` records frames of: one per task family (they take
    turns), for the GIFs of one episode a family."""
    return min(len(FAMILY_NAMES[domain_of(config)]), config.eval.rounds * config.eval.num_envs)


def _splits(envs: Envs) -> tuple:
    """(name, env) of the evaluation's splits: in distribution ("id") and, when the config has them, out of it."""
    return (("id", envs.train),) + ((("ood", envs.ood),) if envs.ood is not None else ())


@functools.partial(jax.jit, static_argnums=(2, 3, 4))
def _accuracy(params, batch, vlm, space, fams):
    """vqa.batch_accuracy, jitted once per model, token space and families (`evaluate` and `vqa_accuracy` share it)."""
    return vqa.batch_accuracy(vlm, params, space, batch, fams)


def _vqa_batch(config, models: Models, split: str, senv):
    """The evaluation's VQA questions on `split`'s held-out scenes (the same for every agent and every call)."""
    ev = config.eval
    models.ahead.wait(vqa_job(split, ev.vqa_scenes, ev.vqa_per_scene))
    return vqa.vqa_dataset(senv, jax.random.key(config.seed + 31), ev.vqa_scenes, ev.vqa_per_scene)


def vqa_accuracy(config, envs: Envs, models: Models, params) -> dict:
    """VQA accuracy (%) of one VLM per question family, `{split}/{family}`, on the questions `evaluate` asks (the
    same held-out scenes), without the episodes: e.g. a VLM between stages B and C. Empty for a domain without
    VQA (push)."""
    fams = vqa_families(config)
    if not fams:
        return {}
    return {f"{split}/{k}": float(100 * v) for split, senv in _splits(envs)
            for k, v in _accuracy(params, _vqa_batch(config, models, split, senv), models.vlm, envs.world.space,
                                  fams).items()}


def evaluate(config, envs: Envs, models: Models, params_list, *, keep_frames: bool = False) -> list[dict]:
    """Per params: task success (%) per family (tamp: p1, p2; push: task1-task3; manipulation: skill) and VQA
    accuracy (%) per question family of the domain (tamp: q1-q4; manipulation: affordance, failure_detection; push:
    none), as `{split}/{name}` on in-distribution scenes ("id") and, when the config has them, out-of-distribution
    ones ("ood"). The episodes' task families take turns (`eval_families`): each family gets as many episodes, in
    the same scenes and tasks for every agent."""
    from tqdm.auto import tqdm

    ev = config.eval
    out = [dict() for _ in params_list]
    frames = {}
    domain = domain_of(config)
    fams = vqa_families(config)
    splits = _splits(envs)
    bar = tqdm(total=len(splits) * len(params_list), desc="evaluation", unit="agent", dynamic_ncols=True)
    for split, senv in splits:
        bar.set_postfix(split=split, episodes=ev.rounds * ev.num_envs)
        vbatch = _vqa_batch(config, models, split, senv) if fams else None
        models.ahead.wait(episodes_job(ev.rounds * ev.num_envs, ev.num_envs, config.env.max_skill_steps))
        models.ahead.wait(f"reset {split}")
        # the rounds' scenes (`rollout`'s resets under each round's key), made once for every agent; the ood scenes
        # differ only in layout, so they start from senv's resets and run in envs.train's compiled program
        keys = [jax.random.key(config.seed + 41 + r) for r in range(ev.rounds)]
        rows = [eval_families(config, r) for r in range(ev.rounds)]
        pool = ro.reset_pool(senv, keys, None if rows[0] is None else rows, num_envs=ev.num_envs)
        fam = task_families(senv, np.asarray(pool.obs.task))
        record = eval_record(config)
        for i, p in enumerate(params_list):
            eps = ro.run_episodes(envs.train, models.vlm, envs.spec, p, pool, jax.random.key(config.seed + 41),
                                  ro.MODES["policy"], slots=ev.num_envs, num_steps=config.env.max_skill_steps,
                                  record=record)
            won = np.asarray(eps.won)
            bar.update(1)
            for f, name in enumerate(FAMILY_NAMES[domain]):
                m = fam == f
                out[i][f"{split}/{name}"] = float(100 * won[m].mean()) if m.any() else float("nan")
                # the episodes' outcomes in scene order (the same scenes for every agent: paired comparisons)
                out[i][f"{split}/{name}/won"] = won[m].astype(int).tolist()
            acc = _accuracy(p, vbatch, models.vlm, envs.world.space, fams) if fams else {}
            for k, v in acc.items():
                out[i][f"{split}/{k}"] = float(100 * v)
            if keep_frames and i == 0 and split == "id":
                for j in range(record):
                    frames.setdefault(int(fam[j]), (np.asarray(eps.image[j]), np.asarray(eps.live[j]), bool(won[j])))
    bar.close()
    return (out, frames) if keep_frames else out


def results_by_row(labels, evals, row_names: dict) -> dict:
    """`{table label: [one evaluation per seed]}` of `evaluate`'s list (the rows' members in `labels` order, then
    pi_ref), the rows in order, pi_ref last."""
    results = {}
    for (row, _), e in zip(list(labels) + [("pi_ref", 0)], evals):
        results.setdefault(row_names[row], []).append(e)
    return results


def outcomes_by_row(results: dict, columns) -> dict:
    """`{row: [{column: 0/1 per episode} per seed]}` of `results_by_row`'s result (`evaluate`'s `<column>/won`
    lists), for `report.difference_rows`."""
    return {row: [{c: r[f"{c}/won"] for c in columns if f"{c}/won" in r} for r in runs]
            for row, runs in results.items()}
