"""The interactive update on a fixed batch, with a perfect teacher: does it install the teacher's actions without
losing what pi_ref already did right?

    python experiments/update_control.py --workdir runs/rt1_tamp              # the default run's cached stages
    python experiments/update_control.py --workdir runs/rt1_tamp --states 32 --updates 64
    python experiments/update_control.py --workdir runs/rt1_tamp --updates 300 --fit_only 1   # can CE fit the batch?
    python experiments/update_control.py --workdir runs/rt1_tamp --states 256 --settings 5,10,11,13  # larger learners
    python experiments/update_control.py --workdir runs/rt1_tamp --settings none --perturb 0.01,0.03  # no learning

pi_ref (the run's stage C) acts greedily in `--states` fresh TAMP scenes for an episode each; every live step is a
state, labelled by the privileged scripted expert (the oracle). The steps of the first half of the scenes are the
fixed training batch (pairs: chosen = the oracle's command, rejected = pi_ref's own; `--pairs failed`: only the
states of the episodes pi_ref lost, as `--config.emac.pairs=failed`); the other half are held out.
Each setting of the update (`train.emac.make_policy_update`, the function the EMAC+ step runs on each minibatch:
DPO or CE, the NLL mix, stage C's demonstrations replayed, the trust region) takes `--updates` minibatch updates
on the training batch, then pi_theta decodes greedily on every state again. Printed per setting: on the training
states, where the greedy command now goes (the oracle's, pi_ref's old one when it differed, a third command); on
the held-out states, the agreement with the oracle and how much of pi_ref's correct behaviour survives (of the
held-out states where pi_ref chose the oracle's command, the fraction still chosen); the projection's relative
movement, the update's loss (its first and last tenth of updates), and the mean VQA accuracy in distribution (the
evaluation's held-out questions) after the updates: what acting costs seeing (the settings "VQA kept" replay
`VQA_REPLAY` answers on new scenes among the demonstrations, `--config.emac.vqa_replay`). `--perturb` moves pi_ref's
projection in a random direction by each relative norm instead (no learning): what a move of an update's size does
to the greedy commands by itself. Pass the same `--config.*` overrides as the run whose stages you read (a missing
stage is built).
"""

from __future__ import annotations

import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

# VQA answers on new scenes among the replayed demonstrations, where a setting keeps VQA (`pipeline.replay_pool`)
VQA_REPLAY = 256
# the projection and the VLM's LM's transformer layers (`nn.vlm.PARTS`; the method never trains them)
LM_LAYERS = "projection+lm"
# (name, emac config overrides on top of the paper's plain update `PLAIN`, the trainable part: a name of
# `nn.vlm.TRAINABLE_PARTS`): the paper's plain update (lr 1e-3, plain DPO), the anchors one at a time, the bounded
# update (lr 3e-4, NLL, demonstrations, trust region), CE (DAgger on the oracle's labels); then larger learners than
# the method's linear projection (the vision tower too, which the method never trains; the Q-Former's top block, the
# whole Q-Former): whether the frozen features can express the labels at all, and whether what a larger learner fits
# carries to held-out states
SETTINGS = (
    ("dpo lr 1e-3 (default)", dict(learning_rate=1e-3), "projection"),
    ("dpo lr 1e-4", dict(learning_rate=1e-4), "projection"),
    ("dpo lr 1e-3 + nll 1", dict(learning_rate=1e-3, nll_weight=1.0), "projection"),
    ("dpo lr 1e-3 + nll 1 + demos", dict(learning_rate=1e-3, nll_weight=1.0, demo_batch=16), "projection"),
    ("dpo lr 3e-4 + nll 1 + demos + tr 0.05 (bounded)", dict(learning_rate=3e-4, nll_weight=1.0, demo_batch=16,
                                                            trust_region=0.05), "projection"),
    ("ce lr 1e-3", dict(loss="ce", learning_rate=1e-3), "projection"),
    ("ce lr 1e-3 + demos + tr 0.05", dict(loss="ce", learning_rate=1e-3, demo_batch=16, trust_region=0.05),
     "projection"),
    ("dpo lr 3e-4 + nll 1 + demos & vqa + tr 0.05 (bounded, VQA kept)",
     dict(learning_rate=3e-4, nll_weight=1.0, demo_batch=16, trust_region=0.05, vqa_replay=VQA_REPLAY), "projection"),
    ("dpo lr 1e-3 + nll 1 + demos & vqa", dict(learning_rate=1e-3, nll_weight=1.0, demo_batch=16,
                                             vqa_replay=VQA_REPLAY), "projection"),
    ("ce lr 1e-3, vision tower trainable (diagnostic)", dict(loss="ce", learning_rate=1e-3), "vision"),
    ("ce lr 1e-3, q-former top block trainable", dict(loss="ce", learning_rate=1e-3), "qformer_top"),
    ("ce lr 1e-3, q-former trainable", dict(loss="ce", learning_rate=1e-3), "projection+qformer"),
    ("dpo lr 3e-4 + nll 1 + demos & vqa, q-former top block trainable",
     dict(learning_rate=3e-4, nll_weight=1.0, demo_batch=16, vqa_replay=VQA_REPLAY), "qformer_top"),
    ("dpo lr 3e-4 + nll 1 + demos & vqa, q-former trainable",
     dict(learning_rate=3e-4, nll_weight=1.0, demo_batch=16, vqa_replay=VQA_REPLAY), "projection+qformer"),
    ("ce lr 1e-3 + demos & vqa, q-former trainable",
     dict(loss="ce", learning_rate=1e-3, demo_batch=16, vqa_replay=VQA_REPLAY), "projection+qformer"),
    ("dpo lr 1e-3 + nll 1, q-former top block trainable", dict(learning_rate=1e-3, nll_weight=1.0), "qformer_top"),
    ("dpo lr 1e-3 + nll 1 + demos & vqa, q-former top block trainable",
     dict(learning_rate=1e-3, nll_weight=1.0, demo_batch=16, vqa_replay=VQA_REPLAY), "qformer_top"),
    ("ce lr 3e-4", dict(loss="ce", learning_rate=3e-4), "projection"),
    ("ce lr 1e-4", dict(loss="ce", learning_rate=1e-4), "projection"),
    ("ce lr 3e-5", dict(loss="ce", learning_rate=3e-5), "projection"),
    # the learner at the decision: the projection and the frozen LM's transformer layers (not its embeddings or head)
    ("ce lr 1e-4, projection + LM layers trainable (diagnostic)", dict(loss="ce", learning_rate=1e-4), LM_LAYERS),
    ("ce lr 1e-4 + demos & vqa, projection + LM layers trainable (diagnostic)",
     dict(loss="ce", learning_rate=1e-4, demo_batch=16, vqa_replay=VQA_REPLAY), LM_LAYERS),
    ("dpo lr 1e-4 + nll 1 + demos & vqa, projection + LM layers trainable (diagnostic)",
     dict(learning_rate=1e-4, nll_weight=1.0, demo_batch=16, vqa_replay=VQA_REPLAY), LM_LAYERS),
)


def states_of(traj):
    """The live steps of a flat `ro.Trajectory` (numpy boolean index)."""
    live = np.asarray(traj.live)
    return jax.tree.map(lambda x: x[live], traj)


def main(config, workdir, resume: bool = False, *, states: int = 32, updates: int = 64, batch_size: int = 16,
         seed: int = 5, fit_only: int = 0, settings: str = "", pairs: str = "all", perturb: str = "") -> dict:
    from emac_jax.agents import policy as pol
    from emac_jax.experiments import evaluation, harness, members, pipeline
    from emac_jax.experiments.configs.rt1_tamp import PLAIN
    from emac_jax.nn.vlm import PROJECTION
    from emac_jax.optim import combine, partition
    from emac_jax.train import rollout as ro
    from emac_jax.train.emac import Hyper, make_policy_update
    from emac_jax.train.policy_update import fit_fixed_batch

    del resume
    chosen = pick_settings(settings, fit_only)
    if pairs not in ("all", "failed"):
        raise ValueError(f"update_control: --pairs={pairs!r} must be 'all' or 'failed'.")
    pipeline.jax_setup()  # the compilation cache; full float32 on an accelerator, as the experiments
    envs, models, _, pi_ref = harness.build_pipeline(config, workdir)
    steps = config.env.max_skill_steps
    full = ro.rollout(envs.train, models.vlm, envs.spec, pi_ref, jax.random.key(seed),
                      jnp.int32(ro.MODES["policy"]), num_envs=states, num_steps=steps)
    traj = full.flat()
    scene = np.repeat(np.arange(states), steps)[np.asarray(traj.live)]
    won = np.asarray(full.won)[scene]  # (each state's episode: won by pi_ref)
    data = states_of(traj)
    train, held = scene < states // 2, scene >= states // 2
    ct, cl = envs.train.command_table()
    spec = envs.spec
    star_len = data.expert_len
    said_len = jax.vmap(pol.tokens_length)(data.action_tokens)
    prefs = jax.vmap(lambda o, h, hl, c, cn, r, rn: pol.preference_example(spec, o, h, hl, c, cn, r, rn))(
        data.obs, data.history, data.history_len, data.expert_tokens, star_len, data.action_tokens, said_len)
    oracle, old = np.asarray(data.expert_action), np.asarray(data.action)
    demos = pipeline.stage_c_demos(config, envs, models, pi_ref)
    with_vqa = config.copy_and_resolve_references()
    with_vqa.emac.vqa_replay = VQA_REPLAY
    pools = {0: demos, VQA_REPLAY: pipeline.replay_pool(with_vqa, envs, models, pi_ref, demos)}

    def vqa_id(params):  # the mean VQA accuracy (%) in distribution, on the evaluation's held-out questions
        acc = evaluation.vqa_accuracy(config, envs, models, params)
        vals = [v for k, v in acc.items() if k.startswith("id/")]
        return float(np.mean(vals)) if vals else float("nan")

    @jax.jit
    def greedy(params):
        return jax.vmap(lambda o, h, hl: pol.act(models.vlm, params, spec, o, h, hl, ct, cl, jax.random.key(0))[0])(
            data.obs, data.history, data.history_len)

    again = np.asarray(greedy(pi_ref))
    if not np.array_equal(again, old):  # (an accelerator's kernels differ by batch shape: a near tie may flip)
        print(f"greedy decoding of pi_ref on the states alone differs from the rollout's on "
              f"{100 * np.mean(again != old):.2f}% of them; pi_ref's commands below are the former (the updates' "
              "decoding)", flush=True)
        if np.mean(again != old) > 0.02:
            raise AssertionError("greedy decoding of pi_ref is not the rollout's on more than 2% of the states")
        old = again
    idx_train = np.flatnonzero(train & (~won if pairs == "failed" else True))
    print(f"{int(train.sum())} training states, {int(held.sum())} held out; pi_ref agrees with the oracle on "
          f"{100 * np.mean(old[train] == oracle[train]):.1f}% / {100 * np.mean(old[held] == oracle[held]):.1f}%; "
          f"pi_ref won {100 * np.mean(np.asarray(full.won)):.1f}% of the scenes, and "
          f"{100 * np.mean(won[train & (old != oracle)]):.1f}% of the training states where it differs from the "
          f"oracle are in won episodes; the update trains on {idx_train.size} states (--pairs={pairs})", flush=True)
    table = np.asarray(envs.train.dictionary.table)
    kinds = disagreements(table, old, oracle)
    print("where pi_ref differs from the oracle (% of those states): "
          + ", ".join(f"{k} {v:.1f}" for k, v in kinds.items()), flush=True)
    rows = {}
    for name, over, part in chosen:
        t0 = time.perf_counter()
        cfg = members.emac_cfg(config).unlock()
        over = {**PLAIN, **over}  # every setting from the paper's plain update, whatever the config's default
        pool = pools[over.pop("vqa_replay")]
        cfg.update(iterations=1, epochs=updates, num_batches=1, batch_size=batch_size, warmup_steps=updates // 10,
                   **over)
        cfg.lock()
        init, update = make_policy_update(cfg, models.vlm, trainable=part)
        hp = Hyper.from_config(cfg)

        vs, ms = fit_fixed_batch(update, init(pi_ref), prefs, hp, jax.random.key(seed + 1), updates=updates,
                                 batch_size=batch_size, rows=idx_train, anchors=pool if cfg.demo_batch else None,
                                 anchor_batch=cfg.demo_batch)
        moves, losses = ms["movement"], ms["loss"]
        new = np.asarray(greedy(vs.params))
        rows[name] = {
            "trainable": part, **agreement(new, old, oracle, train, held, won, table),
            "movement": float(np.asarray(moves)[-1]),
            # the update's loss: the mean of its first and of its last tenth of updates
            "loss first": float(np.mean(np.asarray(losses)[: max(updates // 10, 1)])),
            "loss last": float(np.mean(np.asarray(losses)[-max(updates // 10, 1):])),
            "vqa id": vqa_id(vs.params),
        }
        print(f"{name}: " + ", ".join(f"{k} {v:.3g}" for k, v in rows[name].items() if k != "trainable")
              + f" ({time.perf_counter() - t0:.0f} s)", flush=True)
    # random directions: pi_ref's projection moved by Gaussian noise of each relative norm (no learning): how many
    # greedy commands a move of that size changes by itself
    proj, frozen = partition(pi_ref, PROJECTION)  # (one direction, scaled to each norm)
    leaves, tree = jax.tree.flatten(proj)
    keys = jax.random.split(jax.random.key(seed + 7), len(leaves))
    noise = jax.tree.unflatten(tree, [jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves)])
    unit = optax.tree.norm(proj) / optax.tree.norm(noise)
    for eps in [float(e) for e in perturb.split(",") if e.strip()]:
        scale = eps * unit
        new = np.asarray(greedy(combine(jax.tree.map(lambda x, n: x + scale * n, proj, noise), frozen)))
        name = f"random direction, movement {eps:g}"
        rows[name] = {"trainable": PROJECTION, **agreement(new, old, oracle, train, held, won, table), "movement": eps}
        print(f"{name}: " + ", ".join(f"{k} {v:.3g}" for k, v in rows[name].items() if k != "trainable"), flush=True)
    at_start = agreement(old, old, oracle, train, held, won, table)
    start = {**{k: at_start[k] for k in ("train/oracle", "held/oracle", "held/oracle, lost episodes")},
             "vqa id": vqa_id(pi_ref)}
    cols = [k for k in next(iter(rows.values())) if k != "trainable"]
    lines = ["| setting | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols),
             "| pi_ref (start) | " + " | ".join(f"{start[c]:.1f}" if c in start else "-" for c in cols) + " |"]
    lines += [f"| {name} | " + " | ".join(f"{r[c]:.3g}" if c in r else "-" for c in cols) + " |"
              for name, r in rows.items()]
    print("\n" + "\n".join(lines), flush=True)
    return {"start": start, "settings": rows, "train_states": int(train.sum()), "held_states": int(held.sum())}


def agreement(new, old, oracle, train, held, won, table) -> dict:
    """Where the greedy commands `new` go, in %: on the training states (the oracle's, pi_ref's old one where it
    differed, a third command, of which no command at all or the oracle's skill elsewhere), on the held-out ones
    (the oracle's; of those pi_ref had right, still right; on the states of episodes pi_ref lost: `won` False)."""
    tr = lambda m: float(100 * np.mean(m[train]))  # noqa: E731
    pct = lambda m, where: float(100 * np.mean(m[where])) if where.any() else float("nan")  # noqa: E731
    third = (new != oracle) & (new != old)
    return {"train/oracle": tr(new == oracle),
            "train/old (where it differed)": pct(new == old, train & (old != oracle)),
            "train/third": tr(third), "train/no command": tr(new < 0),
            "train/other place": tr(third & same_place(table, new, oracle)),
            "held/oracle": pct(new == oracle, held), "held/kept right": pct(new == oracle, held & (old == oracle)),
            "held/oracle, lost episodes": pct(new == oracle, held & ~won)}


def same_place(table: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """bool[N]: commands `a` and `b` (dictionary ids, -1 none) differ and are the same skill on the same block, with
    another second argument (a table region, a destination)."""
    ra, rb = table[np.maximum(a, 0)], table[np.maximum(b, 0)]
    return (a >= 0) & (b >= 0) & (a != b) & (ra[:, 0] == rb[:, 0]) & (ra[:, 1] == rb[:, 1])


def disagreements(table: np.ndarray, old: np.ndarray, oracle: np.ndarray) -> dict:
    """What pi_ref's command is where it differs from the oracle's, in % of those states: the same skill on the same
    block with another second argument (a table region or destination: often as good, the oracle's choice among
    equals), a pick of another block, another skill, or no command. `table`: the dictionary's int32[A, 3] rows
    (kind, a, b)."""
    from emac_jax.envs.tabletop import skills

    d = old != oracle
    if not d.any():
        return {}
    o, a = table[oracle[d]], table[np.maximum(old[d], 0)]
    none = old[d] < 0
    same = same_place(table, old[d], oracle[d])
    pick = ~none & ~same & (o[:, 0] == skills.K["pick"]) & (a[:, 0] == skills.K["pick"])
    other = ~none & ~same & ~pick
    return {"same skill and block, other place": 100 * same.mean(), "another block picked": 100 * pick.mean(),
            "another skill": 100 * other.mean(), "no command": 100 * none.mean()}


def pick_settings(settings: str, fit_only: int = 0) -> list:
    """The `SETTINGS` a run measures: `settings` a comma-separated list of their indices ("": all); `fit_only`: only
    plain CE (can the batch be fit at all, by each trainable part?); "none": no setting (with --perturb)."""
    if settings.strip() == "none":
        return []
    if settings.strip():
        try:
            idx = [int(i) for i in settings.split(",")]
        except ValueError:
            idx = [-1]
        if any(not 0 <= i < len(SETTINGS) for i in idx):
            raise ValueError(f"update_control: --settings={settings!r} must be comma-separated indices in "
                             f"[0, {len(SETTINGS)}): " + "; ".join(f"{i} {s[0]}" for i, s in enumerate(SETTINGS)))
        out = [SETTINGS[i] for i in idx]
    else:
        out = list(SETTINGS)
    return [s for s in out if not fit_only or (s[1].get("loss") == "ce" and len(s[1]) == 2)]


def cli(argv=None) -> dict:
    from emac_jax.experiments.cli import run_cli
    from emac_jax.experiments.configs.rt1_tamp import get_config

    return run_cli("update_control", get_config, main, argv, workdir="runs/rt1_tamp",
                   extra={"states": (32, "scenes pi_ref plays (half train, half held out)"),
                          "updates": (64, "minibatch updates per setting"),
                          "batch_size": (16, "pairs per minibatch"), "seed": (5, "the scenes' key"),
                          "fit_only": (0, "1: only plain CE, with each trainable part (can the batch be fit at all?)"),
                          "settings": ("", "comma-separated indices of the settings to run ('': all; 'none')"),
                          "pairs": ("all", "the training states: 'all', or only those of episodes pi_ref lost "
                                           "('failed', EMMA's; as --config.emac.pairs)"),
                          "perturb": ("", "comma-separated relative norms: pi_ref's projection moved in a random "
                                          "direction by each, no learning (how many greedy commands a move of that "
                                          "size changes by itself)")},
                   runs=False)


if __name__ == "__main__":
    cli()
