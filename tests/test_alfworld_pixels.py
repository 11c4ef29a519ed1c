"""Pixels inside the step (egocentric glyph render) and the observation-noise functions."""

from __future__ import annotations

import glob
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emac_jax.envs import noise
from emac_jax.envs.alfworld.render import _DIGITS, _digit_bit

DATA = os.environ.get("ALFWORLD_DATA")
needs_data = pytest.mark.skipif(not DATA, reason="ALFWORLD_DATA is not set")


def test_digit_font_bits():
    for d in range(10):
        got = np.array([[bool(_digit_bit(jnp.int32(d), jnp.int32(u), jnp.int32(v))) for u in range(3)]
                        for v in range(5)])
        want = np.array([[(_DIGITS[d, v] >> (2 - u)) & 1 for u in range(3)] for v in range(5)], bool)
        np.testing.assert_array_equal(got, want)


def _img(seed=0, size=64):
    return jax.random.randint(jax.random.PRNGKey(seed), (size, size, 3), 0, 256).astype(jnp.uint8)


def test_noise_rate_zero_is_identity_and_rate_one_changes():
    img = _img()
    key = jax.random.PRNGKey(1)
    for fn in (noise.crop, noise.enlarge, noise.random_patch, noise.noisy_image):
        np.testing.assert_array_equal(fn(key, img, 0.0), img)
        assert not np.array_equal(np.asarray(fn(key, img, 1.0)), np.asarray(img))


def test_noisy_image_and_noisy_observation_chain_crop_enlarge_patch_on_their_keys():
    # both keep their random streams: noisy_image splits its key in 3, noisy_observation in 4 (the 4th: the text)
    from emac_jax.envs.core import Observation

    img, key = _img(5), jax.random.PRNGKey(9)
    chain = lambda k, r: noise.random_patch(k[2], noise.enlarge(k[1], noise.crop(k[0], img, r[0]), r[1]), r[2])  # noqa
    np.testing.assert_array_equal(noise.noisy_image(key, img, 0.7), chain(jax.random.split(key, 3), (0.7,) * 3))
    obs = Observation(image=img, text=jnp.arange(1, 9, dtype=jnp.int32), text_len=jnp.int32(8),
                      task=jnp.zeros((4,), jnp.int32), task_len=jnp.int32(0), admissible=jnp.ones((3,), bool))
    out = noise.noisy_observation(key, obs, vocab_size=20, crop_rate=0.9, enlarge_rate=0.5, patch_rate=0.8)
    np.testing.assert_array_equal(out.image, chain(jax.random.split(key, 4), (0.9, 0.5, 0.8)))
    np.testing.assert_array_equal(out.text, obs.text)  # text_rate 0: exact


def test_crop_blacks_out_outside_a_window():
    img = jnp.full((64, 64, 3), 200, jnp.uint8)
    out = np.asarray(noise.crop(jax.random.PRNGKey(3), img, 1.0, min_keep=0.5, max_keep=0.5))
    kept = (out > 0).all(-1)
    ys, xs = np.nonzero(kept)
    assert kept.sum() == (ys.max() - ys.min() + 1) * (xs.max() - xs.min() + 1)  # one rectangle
    assert abs(kept.sum() - 32 * 32) <= 2 * 33
    assert set(np.unique(out)) <= {0, 200}


def test_enlarge_by_two_repeats_pixels_in_2x2_blocks():
    img = _img(2)
    out = np.asarray(noise.enlarge(jax.random.PRNGKey(4), img, 1.0, min_zoom=2.0, max_zoom=2.0))
    src = np.asarray(img)
    # every output row/column pair maps to a source pixel: rows come in runs of 2 of the same source row
    same_as_next = [(out[y] == out[y + 1]).all() for y in range(63)]
    assert sum(same_as_next) >= 31
    assert all(any((out[y, x] == src).all(-1).ravel()) for y in range(0, 64, 9) for x in range(0, 64, 9))


def test_patch_changes_only_one_square():
    img = jnp.zeros((100, 100, 3), jnp.uint8)
    out = np.asarray(noise.random_patch(jax.random.PRNGKey(5), img, 1.0, frac=0.3))
    changed = (out != 0).any(-1)
    ys, xs = np.nonzero(changed)
    assert ys.max() - ys.min() < 30 and xs.max() - xs.min() < 30
    assert changed.sum() > 0.9 * 30 * 30


def test_replace_tokens_rate_and_padding():
    toks = jnp.arange(1, 401, dtype=jnp.int32) % 50 + 1
    toks = jnp.concatenate([toks, jnp.zeros(112, jnp.int32)])
    out = np.asarray(noise.replace_tokens(jax.random.PRNGKey(6), toks, 400, 0.3, 500))
    assert (out[400:] == 0).all() and (out[:400] > 0).all()
    frac = (out[:400] != np.asarray(toks[:400])).mean()
    assert 0.22 < frac < 0.38
    np.testing.assert_array_equal(noise.replace_tokens(jax.random.PRNGKey(6), toks, 400, 0.0, 500), toks)


@needs_data
def test_render_shows_state_changes_and_jit_matches():
    from emac_jax.envs.alfworld import AlfworldEnv, Limits, load_games
    from emac_jax.envs.alfworld.expert import privileged_policy
    from emac_jax.envs.alfworld.render import render_image

    path = sorted(glob.glob(os.path.join(DATA, "json_2.1.1", "valid_seen", "look_at_obj_in_light-*", "*",
                                         "game.tw-pddl")))[0]
    for size in (64, 224):
        games = load_games([path], Limits(image_size=size))
        env = AlfworldEnv(games)
        scene = env.scene(0)
        state = env.reset_to(scene)
        assert state.obs.image.shape == (size, size, 3) and state.obs.image.dtype == jnp.uint8
        step = jax.jit(env.step)
        imgs = [np.asarray(state.obs.image)]
        for _ in range(6):
            state = step(state, privileged_policy(scene, state.pipeline_state.game, env.layout))
            imgs.append(np.asarray(state.obs.image))
            gs = state.pipeline_state.game
            np.testing.assert_array_equal(render_image(scene, gs, size=size), imgs[-1])  # no-jit == jit
            if bool(gs.won):
                break
        assert bool(state.pipeline_state.game.won)
        # the lamp glows once switched on: the pixel at the glow centre is yellow
        y, x = int(0.06 * size), int(0.1 * size)
        assert tuple(imgs[-1][y, x]) == (255, 242, 77) and tuple(imgs[0][y, x]) != (255, 242, 77)
        # holding something draws a glyph in the hand box
        hand = lambda im: im[int(0.86 * size):int(0.98 * size), int(0.76 * size):int(0.97 * size)]  # noqa: E731
        assert len(np.unique(hand(imgs[-1]).reshape(-1, 3), axis=0)) > 1
        assert len(np.unique(hand(imgs[0]).reshape(-1, 3), axis=0)) == 1
        assert all(not np.array_equal(a, b) for a, b in zip(imgs[:2], imgs[1:3]))
