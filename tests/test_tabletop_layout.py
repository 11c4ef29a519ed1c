"""Random TAMP layouts: every block can end up under another (no object is privileged by its index)."""

import jax
import jax.numpy as jnp
import numpy as np

from emac_jax.envs.tabletop import domains, layout, scene


def test_stacking_is_symmetric_over_blocks():
    spec = domains.scene_spec("tamp", num_objects=2)
    model, info = scene.build_scene(spec)
    cfg = domains.default_config("tamp")
    cfg.unlock()
    cfg.min_objects = cfg.max_objects = 2
    cfg.stack_prob = 1.0
    cfg.lock()
    sample = jax.jit(jax.vmap(lambda k: layout.sample_layout(k, jnp.asarray(model.qpos0), info, cfg)[0]))
    qpos = np.asarray(sample(jax.random.split(jax.random.key(0), 256)))
    z = qpos[:, np.asarray(info.obj_qadr) + 2]  # height of each block's centre
    red_on_top, red_below = np.sum(z[:, 0] > z[:, 1] + 0.01), np.sum(z[:, 1] > z[:, 0] + 0.01)
    # with stack_prob 1 the second block placed always goes on the first; which one is first is uniform
    assert red_on_top + red_below == 256
    assert 90 <= red_below <= 166 and 90 <= red_on_top <= 166, (red_on_top, red_below)
