"""The EMAC+ members of an experiment: the paper's rows x seeds (x value hyperparameters) as one vmapped program.

    state, history, labels = run_rows(config, envs, models, lm_params, pi_ref, workdir)

Rows (the paper's Table 2): `emac` (EMAC+), `abla` (M_l without stage A: a randomly initialised LM, LoRA still
on), `frozen_llm` (M_l never fine-tuned: no step 6), `ce` (token cross-entropy instead of DPO: a second program,
the loss being static); beside them the perfect-teacher control `oracle` (EMAC+ with the world's privileged
scripted expert labelling every pair: the teacher is a value, so it shares the rows' program).
"""

from __future__ import annotations

import logging
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from emac_jax import optim
from emac_jax.experiments.pipeline import Envs, Models, replay_pool
from emac_jax.train.checkpoint import config_to_dict
from emac_jax.train.emac import emac_config, make_emac
from emac_jax.train.loop import read_metrics, run

log = logging.getLogger("emac_jax.experiments")


ROWS = {
    "emac": dict(pretrained=True, replan=True, expert_finetune=True),
    "abla": dict(pretrained=False, replan=True, expert_finetune=True),
    "frozen_llm": dict(pretrained=True, replan=True, expert_finetune=False),
    # EMAC+ with token cross-entropy instead of DPO (the paper's "w/ CE loss"); the loss is static, so these rows
    # are a second compiled program (run_rows groups the rows by loss)
    "ce": dict(pretrained=True, replan=True, expert_finetune=True, loss="ce"),
    # EMAC+ with a perfect teacher: the privileged scripted expert labels the pairs (the rest is EMAC+'s)
    "oracle": dict(pretrained=True, replan=True, expert_finetune=True, teacher="oracle"),
}


def row_teacher(config, row: str) -> str:
    """Who labels a row's pairs: its own (`ROWS[row]["teacher"]`, the oracle row's), else `config.emac.teacher`."""
    return ROWS.get(row, {}).get("teacher") or config.get("emac", {}).get("teacher", "lm")


# keys of an experiment's `emac` section that the experiment reads, not the EMAC+ step: VQA answers on new scenes
# among the demonstrations it replays (`pipeline.replay_pool`)
EXPERIMENT_KEYS = ("vqa_replay",)


def emac_cfg(config, loss: str | None = None):
    """The EMAC+ step's config (`train.emac.emac_config`) of an experiment config: every key of `config.emac` (a
    key set to None keeps emac_config's default: `horizon` None is the env's own limit), the loss `loss` (else
    `config.emac.loss`, else "dpo"). A key emac_config does not know is refused with its name; the experiment's own
    keys (`EXPERIMENT_KEYS`) are checked here."""
    values = {k: v for k, v in config.emac.items() if v is not None and k not in EXPERIMENT_KEYS}
    values["loss"] = loss_of(config, loss)
    cfg = emac_config(**values)
    n = config.emac.get("vqa_replay", 0)
    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
        raise ValueError(f"emac config: vqa_replay={n!r} must be an int >= 0.")
    if n and not cfg.demo_batch:
        raise ValueError(f"emac config: vqa_replay={n} puts VQA answers among the replayed demonstrations, but "
                         "demo_batch=0 replays none; set --config.emac.demo_batch (e.g. 16) or vqa_replay=0.")
    return cfg


def loss_of(config, loss: str | None = None) -> str:
    """`loss`, else `config.emac.loss`, else "dpo"."""
    return loss or config.emac.get("loss", "dpo")


def row_loss(config, row: str) -> str:
    """The loss a row trains with: its own (`ROWS[row]["loss"]`, e.g. the CE row's), else `config.emac.loss`, else
    DPO."""
    return loss_of(config, ROWS.get(row, {}).get("loss"))


def row_members(config) -> list[dict]:
    """The EMAC+ members of `run_rows`: every row of `config.rows` x `config.seeds` seeds."""
    return [dict(label=r, row=r, seed=s, hyper={}) for r in tuple(config.rows) for s in range(config.seeds)]


def member_key_index(member: dict) -> int:
    """Which of an iteration key's splits a member's EMAC+ step takes: a function of its row and seed only
    (`seed * len(ROWS) + ROWS position`), so a member runs the same whatever else runs beside it: seed 0 of a
    `--config.seeds=3` run is the 1-seed run, a row added or dropped leaves the others as they were, and a sweep's
    settings share each seed's keys (common random numbers; the value hyperparameters are what differs). Splits
    of one key do not depend on their number (JAX's partitionable threefry, its default), so `split(key, N)[j]` is
    the same for every N > j."""
    return int(member["seed"]) * len(ROWS) + list(ROWS).index(member["row"])


def loss_subdir(config, loss: str) -> str:
    """The folder of `workdir` that `run_rows` gives the EMAC+ program of `loss`: "emac" when every row trains with
    one loss, else "emac" for DPO's and "emac_<loss>" for the others'."""
    several = len({row_loss(config, m["row"]) for m in row_members(config)}) > 1
    return f"emac_{loss}" if several and loss != "dpo" else "emac"


def run_rows(config, envs: Envs, models: Models, lm_params, pi_ref, workdir, *, resume: bool = False):
    """EMAC+ for every row x seed, one vmapped program per loss (`ROWS[row]["loss"]`: DPO unless "ce"); returns
    (stacked EmacState [R * S] in row order, history, labels)."""
    members = row_members(config)
    losses = list(dict.fromkeys(row_loss(config, m["row"]) for m in members))
    if len(losses) <= 1:
        state, history = run_members(config, envs, models, lm_params, pi_ref, workdir, members, resume=resume,
                                     loss=losses[0] if losses else None)
        return state, history, [(m["row"], m["seed"]) for m in members]
    states, histories, order = [], [], []
    for loss in losses:
        group = [m for m in members if row_loss(config, m["row"]) == loss]
        st, hist = run_members(config, envs, models, lm_params, pi_ref, workdir, group, resume=resume, loss=loss,
                               subdir=loss_subdir(config, loss))
        states.append(st)
        histories.append(hist)
        order += group
    # back to the order of row_members: row-major, as one program would have stacked them
    perm = np.asarray([order.index(m) for m in members])
    state = jax.tree.map(lambda *x: jnp.concatenate(x)[perm], *states)
    history = [{k: np.concatenate([np.atleast_1d(np.asarray(h[k])) for h in its])[perm]
                if np.ndim(its[0][k]) else its[0][k] for k in its[0]} for its in zip(*histories)]
    return state, history, [(m["row"], m["seed"]) for m in members]


def run_members(config, envs: Envs, models: Models, lm_params, pi_ref, workdir, members, *, resume: bool = False,
                subdir: str = "emac", loss: str | None = None):
    """EMAC+ for every member as one vmapped program: (stacked EmacState [M], history), the history every iteration's
    metrics of the run (a resumed run's too, the earlier ones read back from its metrics.jsonl).

    A member is `dict(label=str, row=one of ROWS, seed=int, hyper={EmacState.with_hyper keys})`: rows, seeds and
    value hyperparameters are values of the state, so any mix of them is the same compiled step."""
    jstep, make_state = members_program(config, envs, models, lm_params, pi_ref, members, loss=loss)
    stacked = make_state()
    names = list(dict.fromkeys(m["label"] for m in members))
    # the program compiled ahead, if it is this config's, members' and loss's
    aot = models.ahead.take("emac", (config_to_dict(config), members, loss_of(config, loss)))

    def step_fn(state, key):
        # the executable compiled ahead (no second trace of the step: that alone took ~50 s here); should the state
        # not be what it was compiled for, the jitted step traces and compiles (or loads) its own
        nonlocal aot
        if aot is not None:
            try:
                return aot(state, key)
            except (TypeError, ValueError) as e:
                print(f"compile-ahead: the EMAC+ executable does not take this state ({e}); compiling it here.",
                      flush=True)
                aot = None
        return jstep(state, key)

    def summary(it, mets):
        parts = []
        for name in names:
            idx = [i for i, m in enumerate(members) if m["label"] == name]
            parts.append(f"{name} {np.mean([mets['success'][i] for i in idx]):.2f}")
        extra = (f"dpo acc {np.mean(mets['dpo/accuracies']):.2f}, verified replans "
                 f"{np.sum(mets['replans/verified']):.0f}")
        return f"iteration {it + 1}: train success " + ", ".join(parts) + f" | {extra} | {mets['time_s']:.1f}s"

    rundir = pathlib.Path(workdir) / subdir
    log.info("EMAC+: %d run(s) (%s) x %d iterations in one program; the first iteration %s", len(members),
             ", ".join(names), config.emac.iterations,
             "runs the program compiled ahead" if aot is not None else "compiles it (minutes on a CPU, once: cached)")
    state, _ = run(step_fn, stacked, key=jax.random.key(config.seed + 5), iterations=config.emac.iterations,
                   workdir=rundir, config=config_to_dict(config), resume=resume, desc="EMAC+", summary=summary,
                   jit=False)
    # the whole run's metrics: `run` returns only the iterations of this call (none, for a resumed run whose EMAC+ had
    # finished); its metrics.jsonl holds every iteration, those before the restart and those of this call
    return state, read_metrics(rundir)


def members_program(config, envs: Envs, models: Models, lm_params, pi_ref, members, *, loss: str | None = None):
    """`(step, make_state)`: the jitted EMAC+ iteration of all `members` at once (`step(state, key)`, the stacked
    state donated) and `make_state(lm=lm_params, vlm=pi_ref) -> stacked EmacState [M]`. The step uses `lm_params`
    and `pi_ref` only through the state, so they may be abstract: `jax.eval_shape(make_state, lm, vlm)` then gives
    the state's shapes."""
    for m in members:
        if m["row"] not in ROWS:
            raise ValueError(f"unknown row {m['row']!r}; valid: {', '.join(ROWS)}.")
    if not jax.config.jax_threefry_partitionable:
        raise ValueError("members_program: each member's key is a split of the iteration key by its row and seed "
                         "(member_key_index), which needs jax_threefry_partitionable (JAX's default); turn it on.")
    ecfg = emac_cfg(config, loss)
    # one program computes every teacher its members' rows need (the state's value picks each member's)
    names = tuple(dict.fromkeys(row_teacher(config, m["row"]) for m in members)) or (ecfg.teacher,)
    ecfg.teacher, ecfg.teachers = names[0], names[1:]
    init, step = make_emac(ecfg, envs.train, vlm=(models.vlm, pi_ref), expert=(models.lm, lm_params),
                           world=envs.world, expert_spec=envs.espec)
    vstep = jax.vmap(step)

    def make_state(lm=lm_params, vlm=pi_ref, demos=None):
        random_lm = models.lm.init(jax.random.key(config.seed + 99), jnp.ones((1, 8), jnp.int32))["params"]
        if demos is None and ecfg.demo_batch:
            demos = replay_pool(config, envs, models, vlm)
        states = []
        for m in members:
            spec = ROWS[m["row"]]
            st = init(jax.random.key(1000 * m["seed"] + config.seed), lm if spec["pretrained"] else random_lm,
                      vlm_params=vlm, demo_data=demos)
            st = st.with_switches(replan=spec["replan"], expert_finetune=spec["expert_finetune"],
                                  teacher=row_teacher(config, m["row"]))
            states.append(st.with_hyper(**m.get("hyper", {})))
        return jax.tree.map(lambda *x: jnp.stack(x), *states)

    ids = jnp.asarray([member_key_index(m) for m in members], jnp.int32)
    top = int(ids.max()) + 1

    def batched(state, key):
        return vstep(state, jax.random.split(key, top)[ids])

    return jax.jit(batched, donate_argnums=0), make_state


def params_of(state, i):
    """The full VLM params of row-seed `i` of a stacked EmacState."""
    vs = jax.tree.map(lambda x: x[i], state.vlm)
    return optim.combine(vs.trainable, vs.frozen)
