"""EMAC+'s compiled iteration (train.emac) on a tiny TAMP scene: one jit, values checked, resume, switches, no retrace.

One compilation of the step serves every test here (module fixture); the scene and the models are the smallest
that still exercise every part: 2 blocks, 16 px camera, 2 skills per episode, the tiny VLM and a tiny expert LM
(`emac_jax.testing.tiny_emac`).
"""

import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emac_jax.testing import DISCRETE_METRICS, tiny_emac
from emac_jax.train.emac import emac_config, make_emac, validate_config
from emac_jax.train.loop import run


@pytest.fixture(scope="module")
def setup():
    config, senv, kw = tiny_emac("tiny")
    init, step = make_emac(config, senv, **kw)
    traces = []

    def counted(state, key):
        traces.append(1)
        return step(state, key)

    jstep, jinit = jax.jit(counted), jax.jit(init)
    state0 = jinit(jax.random.key(1))
    return dict(init=init, jinit=jinit, step=jstep, state0=state0, traces=traces, config=config, env=senv, kw=kw)


def _leaves_equal(a, b):
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_step_updates_what_trains_and_nothing_else(setup):
    s0 = setup["state0"]
    s1, m = setup["step"](s0, jax.random.key(2))
    m = jax.device_get(m)
    assert all(np.isfinite(v) for v in m.values()), m
    assert 0 <= m["success"] <= 1 and 0 <= m["invalid"] <= 1
    # D holds exactly the live steps of the rollout (2 envs x 2 skills at most)
    assert 1 <= m["buffer/size"] <= setup["config"].num_envs * setup["config"].horizon
    assert int(s1.buffer.size) == int(m["buffer/size"]) and int(s1.iteration) == 1
    # the projection moved; every frozen VLM leaf and M_l's base weights are bit-identical
    assert not _leaves_equal(s1.vlm.trainable, s0.vlm.trainable)
    assert _leaves_equal(s1.vlm.frozen, s0.vlm.frozen)
    assert _leaves_equal(s1.vlm.ref_trainable, s0.vlm.ref_trainable)
    assert _leaves_equal(s1.lm_params, s0.lm_params)
    # verified replans are a subset of the failed episodes
    assert m["replans/verified"] <= m["replans/failed"] <= setup["config"].num_envs
    # DPO's implicit rewards (TRL's rewards/chosen, rewards/rejected): their difference is the margin; by the second
    # iteration the projection has moved away from pi_ref on both
    m2 = jax.device_get(setup["step"](s1, jax.random.key(3))[1])
    for mm in (m, m2):
        np.testing.assert_allclose(mm["dpo/chosen"] - mm["dpo/rejected"], mm["dpo/margins"], rtol=1e-4, atol=1e-6)
    assert abs(m2["dpo/chosen"]) > 1e-4 and abs(m2["dpo/rejected"]) > 1e-4, m2


def test_switches_are_values_frozen_llm_keeps_adapters(setup):
    frozen = setup["state0"].with_switches(expert_finetune=False, replan=False)
    s1, m = setup["step"](frozen, jax.random.key(3))
    assert _leaves_equal(s1.adapters, frozen.adapters)
    assert float(m["replans/verified"]) == 0.0 and int(jnp.sum(s1.memory.count)) == 0
    assert len(setup["traces"]) == 1  # the same compiled step served both settings


def test_value_hyperparameters_take_effect_in_the_same_compiled_step(setup):
    s0, key = setup["state0"], jax.random.key(4)
    base, _ = setup["step"](s0, key)
    doubled, _ = setup["step"](s0.with_hyper(lr_scale=2.0), key)
    delta = lambda s: [np.asarray(a) - np.asarray(b)  # noqa: E731
                       for a, b in zip(jax.tree.leaves(s.vlm.trainable), jax.tree.leaves(s0.vlm.trainable))]
    # the same rollout and minibatches; AdamW's first update is linear in the learning rate (no weight decay here)
    # (2 envs x 2 skills fill at most one minibatch of 4: the second is masked out, so there is one update)
    assert any(np.any(d != 0) for d in delta(base))
    for d1, d2 in zip(delta(base), delta(doubled)):
        np.testing.assert_allclose(d2, 2.0 * d1, rtol=1e-3, atol=1e-6)
    # beta scales the DPO margins, which are 0 while the policy equals its reference (s0's step: the loss is log 2
    # whatever beta); one update on (`base`), they are not, and beta changes the loss
    _, m_beta = setup["step"](base.with_hyper(beta=1.0), jax.random.key(5))
    _, m_base = setup["step"](base, jax.random.key(5))
    assert abs(float(m_beta["policy/loss"]) - float(m_base["policy/loss"])) > 1e-6, (m_beta, m_base)
    assert len(setup["traces"]) == 1
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['gamma'\]"):
        s0.with_hyper(gamma=1.0)
    with pytest.raises(ValueError, match=r"visual_noise=1.5 must be a rate"):
        s0.with_hyper(visual_noise=1.5)


def test_resume_is_bit_identical_and_no_retrace(setup, tmp_path):
    key = jax.random.key(7)
    full, hist = run(setup["step"], setup["state0"], key=key, iterations=4, progress=False, jit=False)
    run(setup["step"], setup["state0"], key=key, iterations=2, workdir=tmp_path, progress=False, jit=False)
    resumed, rest = run(setup["step"], setup["state0"], key=key, iterations=4, workdir=tmp_path, resume=True,
                        progress=False, jit=False)
    assert _leaves_equal(full, resumed)
    strip = lambda rows: [{k: v for k, v in r.items() if k != "time_s"} for r in rows]  # noqa: E731
    assert strip(hist[2:]) == strip(rest)
    assert len(setup["traces"]) == 1


def test_vmapped_seeds_and_settings_sharded_over_4_devices_equal_their_solo_runs(setup, tmp_path):
    """4 members (seeds and settings) of a sharded `jax.vmap(step)` over 4 fake CPU devices equal their solo runs.
    The solo runs are this module's compiled step; the sharded run needs a fresh process (XLA reads
    `--xla_force_host_platform_device_count` when JAX starts): `tests/_emac_devices_check.py`, which reads the members
    and the solo outputs from a file."""
    check = _module(pathlib.Path(__file__).with_name("_emac_devices_check.py"))
    states, keys = check.members(setup["jinit"])
    solo = [jax.device_get(setup["step"](s, k)) for s, k in zip(states, keys)]
    check.save(tmp_path / "members.npz", states, keys, solo)
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip())
    out = subprocess.run([sys.executable, check.__file__, str(tmp_path / "members.npz")], env=env,
                         capture_output=True, text=True, timeout=1500)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-6000:]
    assert out.stdout.strip().splitlines()[-1].startswith("OK"), out.stdout
    assert len(setup["traces"]) == 1  # the members' settings are values: the module's one compiled step ran them


def _module(path: pathlib.Path):
    """The Python file at `path`, imported as a module of its name."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _host_loop():
    return _module(pathlib.Path(__file__).resolve().parents[1] / "experiments" / "benchmarks" / "host_loop.py")


def test_host_loop_is_the_same_run_and_times_its_parts(setup):
    """`make_emac_host_loop` (experiments/benchmarks/host_loop.py, the baseline of emac_step.py) calls the fused
    step's pieces one environment at a time: from one state and key it reaches the same run; `timings=` fills one
    entry per part."""
    host_loop = _host_loop()
    make_emac_host_loop, HOST_LOOP_PARTS = host_loop.make_emac_host_loop, host_loop.HOST_LOOP_PARTS
    s0, key = setup["state0"], jax.random.key(2)
    _, host = make_emac_host_loop(setup["config"], setup["env"], **setup["kw"])
    fused, mf = setup["step"](s0, key)
    plain, mh = host(s0, key)
    timings = {}
    timed, mt = host(s0, key, timings=timings)
    mf, mh, mt = jax.device_get((mf, mh, mt))
    for k in DISCRETE_METRICS:
        assert mh[k] == pytest.approx(mf[k], abs=1e-6), k
    for a, b in zip(jax.tree.leaves(fused.vlm.trainable), jax.tree.leaves(plain.vlm.trainable)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-5)
    assert _leaves_equal(timed, plain) and mt == mh  # timing changes nothing
    assert set(timings) == set(HOST_LOOP_PARTS) and all(v > 0 for v in timings.values()), timings


def test_bad_config_fails_before_compiling():
    with pytest.raises(ValueError, match=r"num_envs=0 must be a positive int"):
        validate_config(emac_config(num_envs=0))
    with pytest.raises(ValueError, match=r"loss='kl' must be one of"):
        validate_config(emac_config(loss="kl"))
    with pytest.raises(ValueError, match=r"visual_noise=1.5 must be a rate"):
        validate_config(emac_config(visual_noise=1.5))
    with pytest.raises(ValueError, match=r"dpo_loss_type='kto' must be one of \('sigmoid', 'hinge'"):
        validate_config(emac_config(dpo_loss_type="kto"))
    with pytest.raises(ValueError, match=r"label_smoothing=0.5 must be in \[0, 0.5\)"):
        validate_config(emac_config(label_smoothing=0.5))
    with pytest.raises(ValueError, match=r"nll_weight=-1.0 must be a finite number >= 0"):
        validate_config(emac_config(nll_weight=-1.0))
    with pytest.raises(ValueError, match=r"warmup_steps=99 must be an int in \[0, iterations"):
        validate_config(emac_config(warmup_steps=99))
    with pytest.raises(TypeError):  # ml_collections' own type lock names the key
        emac_config(num_envs="eight")
