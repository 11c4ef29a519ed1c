"""Stage B's embodied-VQA tuning (`experiments.pipeline.vqa_tuning`): fresh scenes every step, or a fixed pool."""

import jax
import numpy as np
import pytest

from emac_jax.experiments import pipeline
from emac_jax.nn import init_vlm
from emac_jax.experiments.configs import rt1_tamp as configs
from emac_jax.train import stages


@pytest.fixture(scope="module")
def setup():
    c = configs.get_config("cpu")
    c.stage_b.vqa_steps, c.stage_b.vqa_batch_size = 2, 8
    envs = pipeline.make_envs(c)
    models = pipeline.build_models(c, envs)
    import jax.numpy as jnp

    lm = models.lm.init(jax.random.key(0), jnp.ones((1, 8), jnp.int32))["params"]
    _, params = init_vlm(models.vlm_config, jax.random.key(1))
    return c, envs, models, stages.with_lm_params(params, lm)


@pytest.mark.parametrize("fresh", [True, False])
def test_vqa_tuning_draws_new_scenes_every_step_or_samples_the_pool(setup, tmp_path, monkeypatch, fresh):
    c, envs, models, params = setup
    c.stage_b.vqa_fresh = fresh
    seen = {}
    make_step, run_stage = stages.make_step, stages.run_stage

    def spy_make_step(model, tx, example_fn):
        seen["example_fn"] = example_fn
        return make_step(model, tx, example_fn)

    def spy_run_stage(name, cfg, parts, init_fn, step_fn, p, data, workdir, progress):
        seen.update(parts=parts, data=data, batch_size=cfg.batch_size)
        return run_stage(name, cfg, parts, init_fn, step_fn, p, data, workdir, False)

    monkeypatch.setattr(stages, "make_step", spy_make_step)
    monkeypatch.setattr(stages, "run_stage", spy_run_stage)
    out, metrics = pipeline.vqa_tuning(c, envs, models, params, tmp_path)
    assert np.isfinite(metrics["loss"]) and metrics["tokens"] > 0
    moved = [p for p, q in zip(jax.tree.leaves(out["projection"]), jax.tree.leaves(params["projection"]))
             if not np.allclose(p, q)]
    assert moved and all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(out["lm"]),
                                                             jax.tree.leaves(params["lm"])))  # the LM stays frozen
    draw = jax.jit(lambda k: seen["example_fn"](seen["data"], k))
    (ex1, ok1), (ex2, _) = (draw(jax.random.key(k)) for k in (1, 2))
    if fresh:  # no pool: each step's key makes its own scenes, 8 questions = 2 scenes x 4
        assert seen["data"] is None and seen["parts"]["vqa"] == ["fresh", 2, 4] and "env" in seen["parts"]
        assert ex1.image.shape[0] == 8 and seen["batch_size"] == 8
        assert not np.array_equal(np.asarray(ex1.image), np.asarray(ex2.image))
    else:  # the pool of vqa_scenes scenes, sampled by index: every drawn image is one of the pool's
        pool = np.asarray(seen["data"][0].image)
        assert pool.shape[0] == c.stage_b.vqa_scenes * c.stage_b.vqa_per_scene
        assert seen["parts"]["vqa"] == [c.stage_b.vqa_scenes, c.stage_b.vqa_per_scene]
        assert all(any(np.array_equal(i, q) for q in pool) for i in np.asarray(ex1.image))
    assert bool(np.asarray(ok1).any())
