import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emac_jax.agents.tokens import SPECIALS, TokenSpace, pack


def test_token_space_layout():
    s = TokenSpace(env_vocab=10, max_steps=4)
    assert s.vocab_size == 10 + len(SPECIALS) + 4
    assert s.id("<bos>") == 10 and s.id("<eos>") == 11
    assert int(s.step(1)) == 10 + len(SPECIALS) and int(s.step(4)) == s.vocab_size - 1
    assert int(s.step(9)) == s.vocab_size - 1  # clipped
    assert np.asarray(s.is_step(jnp.array([9, 10, int(s.step(2))]))).tolist() == [False, False, True]
    with pytest.raises(KeyError, match="valid: <bos>"):
        s.id("<nope>")


def test_decode_round_trip():
    s = TokenSpace(env_vocab=5, max_steps=3)
    words = ["<pad>", "go", "to", "cab", "1"]
    toks = [s.id("<plan>"), int(s.step(1)), 1, 2, 3, 4, int(s.step(2)), 1, 2, 0, 0, s.id("<eos>")]
    text = s.decode(toks, lambda t: " ".join(words[i] for i in t))
    assert text == "<plan> step 1: go to cab 1 step 2: go to <eos>"


def test_pack_values_jit_and_vmap():
    a, b = jnp.array([1, 2, 3, 0]), jnp.array([7, 8, 9])
    out, n, over = jax.jit(lambda x, y, k: pack([(x, k), (jnp.array([5]), None), (y, 2)], 8))(a, b, 3)
    assert out.tolist() == [1, 2, 3, 5, 7, 8, 0, 0] and int(n) == 6 and not bool(over)
    out, n, over = pack([(a, 4), (b, 3)], 5)
    assert out.tolist() == [1, 2, 3, 0, 7] and int(n) == 5 and bool(over)
    ks = jnp.array([0, 1, 2])
    rows = jax.vmap(lambda k: pack([(a, k), (b, 3)], 6)[0])(ks)
    loop = np.stack([np.asarray(pack([(a, int(k)), (b, 3)], 6)[0]) for k in ks])
    np.testing.assert_array_equal(rows, loop)


def test_pack_bad_input():
    with pytest.raises(ValueError, match="piece 0 has tokens of shape"):
        pack([(jnp.zeros((2, 3), jnp.int32), 1)], 4)
    with pytest.raises(ValueError, match="pieces is empty"):
        pack([], 4)
