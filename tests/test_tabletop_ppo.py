"""Brax's PPO trains on the low-level tabletop env (reach the target block): a smoke-plus-improvement test."""

import functools

import jax
import numpy as np
import pytest

pytest.importorskip("brax")
from brax.training.agents.ppo import train as ppo  # noqa: E402

from emac_jax import compat  # noqa: E402
from emac_jax.envs import tabletop  # noqa: E402


def test_the_compat_replacement_matches_what_jax_returned():
    """`emac_jax.compat.device_put_replicated`: a leading axis of one copy per device, entry i on device i."""
    devices = jax.local_devices()
    x = {"a": np.arange(6.0).reshape(2, 3), "b": np.int32(7)}
    y = compat.device_put_replicated(x, devices)
    assert y["a"].shape == (len(devices), 2, 3) and y["b"].shape == (len(devices),)
    np.testing.assert_array_equal(np.asarray(y["a"][0]), x["a"])
    assert {s.device for s in y["a"].addressable_shards} == set(devices)
    with pytest.raises(ValueError, match="`devices` is empty"):
        compat.device_put_replicated(x, [])
    assert hasattr(jax, "device_put_replicated")  # installed by importing emac_jax.envs.tabletop (or jax's own)


def test_ppo_improves_reach_reward():
    """Brax's own PPO, imported and called as its docs do, nothing patched by the test."""
    env = tabletop.make(
        "push", num_objects=1, n_substeps=1, action_scale=0.03, reward=dict(reach=1.0, push=0.0, lift=0.0, success=0.0)
    )
    rewards = []

    def progress(step, metrics):
        rewards.append(float(metrics["eval/episode_reward"]))

    train = functools.partial(
        ppo.train,
        num_timesteps=8_192,
        num_evals=2,
        episode_length=16,
        num_envs=16,
        batch_size=16,
        num_minibatches=4,
        unroll_length=8,
        num_updates_per_batch=4,
        learning_rate=3e-3,
        entropy_cost=1e-3,
        discounting=0.9,
        num_eval_envs=8,
        normalize_observations=True,
        reward_scaling=10.0,
        seed=0,
        use_pmap_on_reset=False,
    )
    _, params, _ = train(environment=env, progress_fn=progress)
    print("PPO eval episode rewards:", rewards)
    assert len(rewards) >= 2 and all(np.isfinite(rewards))
    # Random policy first, trained policy last: the summed -distance gets clearly better.
    assert rewards[-1] > rewards[0] + 0.2 * abs(rewards[0]), rewards
    del params
