"""Brax's PPO trains on the low-level tabletop env (reach the target block): a smoke-plus-improvement test."""

import functools
import warnings

import jax
import numpy as np
import pytest

pytest.importorskip("brax")
from brax.training.agents.ppo import train as ppo  # noqa: E402

from emac_jax.envs import tabletop  # noqa: E402


def _is_removed():
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            jax.device_put_replicated  # noqa: B018
        return False
    except AttributeError:
        return True


def _device_put_replicated(x, devices):
    """jax 0.10 removed `jax.device_put_replicated`, which brax 0.14.2's PPO still calls once."""
    return jax.device_put(jax.tree.map(lambda a: np.stack([np.asarray(a)] * len(devices)), x), devices[0])


def test_ppo_improves_reach_reward(monkeypatch):
    if _is_removed():
        monkeypatch.setattr(jax, "device_put_replicated", _device_put_replicated, raising=False)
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
