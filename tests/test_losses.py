"""emac_jax.losses against hand-worked numbers and an independent numpy implementation."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

from emac_jax import losses


# ---------------------------------------------------------------- numpy reference (independent implementation)
def np_log_sigmoid(x):
    x = np.asarray(x, np.float64)
    return np.where(x >= 0, -np.log1p(np.exp(-x)), x - np.log1p(np.exp(x)))


def np_dpo(pc, pr, rc, rr, beta, loss_type, eps, keep=None):
    d = (np.asarray(pc, np.float64) - rc) - (np.asarray(pr, np.float64) - rr)
    z = beta * d
    per = {
        "sigmoid": -(1 - eps) * np_log_sigmoid(z) - eps * np_log_sigmoid(-z),
        "hinge": np.maximum(0.0, 1 - z),
        "ipo": (d - 1 / (2 * beta)) ** 2,
        "robust": (-(1 - eps) * np_log_sigmoid(z) + eps * np_log_sigmoid(-z)) / (1 - 2 * eps),
    }[loss_type]
    keep = np.ones_like(per) if keep is None else np.asarray(keep, np.float64)
    return float((per * keep).sum() / max(keep.sum(), 1.0))


def np_seq_logprobs(logits, tokens, mask, average=False):
    logits = np.asarray(logits, np.float64)
    b, t, _ = logits.shape
    out = np.zeros(b)
    for i in range(b):
        total, n = 0.0, 0
        for j in range(1, t):
            if mask[i, j]:
                row = logits[i, j - 1]
                lse = row.max() + np.log(np.exp(row - row.max()).sum())
                total += row[tokens[i, j]] - lse
                n += 1
        out[i] = total / max(n, 1) if average else total
    return out


# ---------------------------------------------------------------- hand-worked numbers
def test_dpo_sigmoid_hand_worked():
    # d = (-1 - -2) - (-3 - -1) = 1 + 2 = 3; z = 0.1 * 3 = 0.3; loss = -log sigmoid(0.3) = log(1 + e^-0.3)
    loss, m = losses.dpo_loss(jnp.array([-1.0]), jnp.array([-3.0]), jnp.array([-2.0]), jnp.array([-1.0]), beta=0.1)
    assert float(loss) == pytest.approx(math.log1p(math.exp(-0.3)), rel=1e-6)
    assert float(m["rewards/chosen"]) == pytest.approx(0.1)
    assert float(m["rewards/rejected"]) == pytest.approx(-0.2)
    assert float(m["rewards/margins"]) == pytest.approx(0.3)
    assert float(m["rewards/accuracies"]) == 1.0
    assert float(m["logps/chosen"]) == -1.0 and float(m["logps/rejected"]) == -3.0
    assert float(m["pairs/masked"]) == 0.0


def test_dpo_zero_margin_is_log2():
    z = jnp.zeros(3)
    loss, m = losses.dpo_loss(z, z, z, z)
    assert float(loss) == pytest.approx(math.log(2.0), rel=1e-6)
    assert float(m["rewards/accuracies"]) == 0.0  # strict >, as TRL


@pytest.mark.parametrize(
    "loss_type,eps,expected",
    [
        # d = 3, beta = 0.5 -> z = 1.5
        ("sigmoid", 0.0, math.log1p(math.exp(-1.5))),
        ("sigmoid", 0.2, 0.8 * math.log1p(math.exp(-1.5)) + 0.2 * math.log1p(math.exp(1.5))),
        ("hinge", 0.0, 0.0),  # relu(1 - 1.5)
        ("ipo", 0.0, (3 - 1 / (2 * 0.5)) ** 2),  # (3 - 1)^2 = 4
        ("robust", 0.2, (0.8 * math.log1p(math.exp(-1.5)) - 0.2 * math.log1p(math.exp(1.5))) / 0.6),
    ],
)
def test_each_loss_type_hand_worked(loss_type, eps, expected):
    loss, _ = losses.dpo_loss(jnp.array([-1.0]), jnp.array([-3.0]), jnp.array([-2.0]), jnp.array([-1.0]),
                              beta=0.5, loss_type=loss_type, label_smoothing=eps)
    assert float(loss) == pytest.approx(expected, rel=1e-5, abs=1e-7)


def test_hinge_active_region():
    # d = 1, beta = 0.5 -> z = 0.5, relu(0.5) = 0.5
    loss, _ = losses.dpo_loss(jnp.array([0.0]), jnp.array([-1.0]), jnp.array([0.0]), jnp.array([0.0]),
                              beta=0.5, loss_type="hinge")
    assert float(loss) == pytest.approx(0.5)


@settings(max_examples=25, deadline=None)
@given(
    st.lists(st.floats(-50, 0), min_size=4, max_size=4),
    st.sampled_from(losses.LOSS_TYPES),
    st.floats(0.01, 2.0),
    st.floats(0.0, 0.45),
    st.integers(1, 6),
    st.integers(0, 10_000),
)
def test_dpo_against_numpy(vals, loss_type, beta, eps, batch, seed):
    rng = np.random.default_rng(seed)
    arrs = [rng.uniform(-60, 0, batch).astype(np.float32) + v for v in vals]
    keep = rng.random(batch) > 0.3
    got, _ = losses.dpo_loss(*map(jnp.asarray, arrs), beta=beta, loss_type=loss_type, label_smoothing=eps,
                             pair_mask=jnp.asarray(keep))
    want = np_dpo(*arrs, beta, loss_type, eps, keep)
    np.testing.assert_allclose(float(got), want, rtol=2e-4, atol=2e-4)


def test_pair_mask_and_nll_term():
    pc, pr, rc, rr = (jnp.array(x) for x in ([-1.0, -5.0], [-3.0, -5.0], [-2.0, -4.0], [-1.0, -4.0]))
    nll = jnp.array([2.0, 4.0])
    loss, m = losses.dpo_loss(pc, pr, rc, rr, beta=0.1, chosen_nll=nll, nll_weight=0.5,
                              pair_mask=jnp.array([True, False]))
    # preference over pair 0 only; NLL over both pairs: 0.5 * mean(2, 4) = 1.5
    assert float(loss) == pytest.approx(math.log1p(math.exp(-0.3)) + 1.5, rel=1e-6)
    assert float(m["pairs/masked"]) == 1.0
    assert float(m["loss/nll"]) == pytest.approx(3.0)
    assert float(m["rewards/chosen"]) == pytest.approx(0.1)  # over kept pairs only


def test_all_pairs_masked_is_finite_and_nll_only():
    x = jnp.array([-1.0, jnp.inf])  # a non-finite value in a masked pair must not leak
    loss, m = losses.dpo_loss(x, x, x, x, chosen_nll=jnp.array([1.0, 3.0]), nll_weight=1.0,
                              pair_mask=jnp.zeros(2, bool))
    assert float(loss) == pytest.approx(2.0)
    assert all(np.isfinite(float(v)) for v in m.values())


def test_extreme_inputs_finite_with_finite_grads():
    big = jnp.array([1e30, -1e30, 1e4, -1e4], jnp.float32)
    z = jnp.zeros(4)
    for lt in ("sigmoid", "robust", "hinge"):
        loss, _ = losses.dpo_loss(big, -big, z, z, loss_type=lt, label_smoothing=0.1)
        assert np.isfinite(float(loss)), lt
        g = jax.grad(lambda a: losses.dpo_loss(a, -a, z, z, loss_type=lt, label_smoothing=0.1)[0])(big)
        assert np.all(np.isfinite(np.asarray(g))), lt


def test_dpo_grads_check():
    rng = np.random.default_rng(0)
    args = [jnp.asarray(rng.normal(size=3), jnp.float32) for _ in range(4)]
    for lt in losses.LOSS_TYPES:
        f = lambda a, b, c, d: losses.dpo_loss(a, b, c, d, beta=0.7, loss_type=lt, label_smoothing=0.1)[0]  # noqa
        check_grads(f, args, order=1, modes=("rev",), atol=5e-2, rtol=5e-2)


def test_dpo_under_jit_and_vmap():
    rng = np.random.default_rng(1)
    a = [jnp.asarray(rng.normal(size=(5, 3)), jnp.float32) for _ in range(4)]
    f = lambda *x: losses.dpo_loss(*x, beta=0.3)[0]  # noqa
    vm = jax.jit(jax.vmap(f))(*a)
    loop = np.array([float(f(*(x[i] for x in a))) for i in range(5)])
    np.testing.assert_allclose(np.asarray(vm), loop, rtol=1e-6)


def test_invalid_loss_type_lists_valid():
    z = jnp.zeros(2)
    with pytest.raises(ValueError, match="sigmoid, hinge, ipo, robust"):
        losses.dpo_loss(z, z, z, z, loss_type="kto")


def test_dpo_bad_shapes_name_the_argument():
    z = jnp.zeros(4)
    with pytest.raises(ValueError, match="policy_rejected_logps.*float\\[B\\]"):
        losses.dpo_loss(z, jnp.zeros((4, 2)), z, z)
    with pytest.raises(ValueError, match="reference_chosen_logps"):
        losses.dpo_loss(z, z, jnp.zeros(3), z)
    with pytest.raises(ValueError, match="pair_mask"):
        losses.dpo_loss(z, z, z, z, pair_mask=jnp.ones(3, bool))
    with pytest.raises(ValueError, match="chosen_nll"):
        losses.dpo_loss(z, z, z, z, nll_weight=0.5)
    with pytest.raises(ValueError, match="dtype"):
        losses.dpo_loss(jnp.zeros(4, jnp.int32), z, z, z)
    with pytest.raises(ValueError, match="label_smoothing"):
        losses.dpo_loss(z, z, z, z, label_smoothing=0.5)


# ---------------------------------------------------------------- sequence log-probs, CE, plan NLL
def _lm_case(seed=0, b=3, t=7, v=11):
    rng = np.random.default_rng(seed)
    logits = rng.normal(size=(b, t, v)).astype(np.float32) * 3
    tokens = rng.integers(0, v, size=(b, t)).astype(np.int32)
    mask = rng.random((b, t)) > 0.4
    return logits, tokens, mask


def test_sequence_logprobs_hand_worked():
    # V = 2, logits at t = 0 are [0, log 3] -> p(token 1) = 3/4; t = 1 scores token 0 with logits [0, 0] -> 1/2
    logits = jnp.array([[[0.0, math.log(3.0)], [0.0, 0.0], [5.0, 5.0]]])
    tokens = jnp.array([[0, 1, 0]])
    mask = jnp.array([[True, True, True]])  # mask[:, 0] is ignored
    got = losses.sequence_logprobs(logits, tokens, mask)
    assert float(got[0]) == pytest.approx(math.log(0.75) + math.log(0.5), rel=1e-6)
    avg = losses.sequence_logprobs(logits, tokens, mask, average=True)
    assert float(avg[0]) == pytest.approx((math.log(0.75) + math.log(0.5)) / 2, rel=1e-6)


@pytest.mark.parametrize("average", [False, True])
def test_sequence_logprobs_against_numpy(average):
    logits, tokens, mask = _lm_case()
    got = losses.sequence_logprobs(jnp.asarray(logits), jnp.asarray(tokens), jnp.asarray(mask), average=average)
    np.testing.assert_allclose(np.asarray(got), np_seq_logprobs(logits, tokens, mask, average), rtol=1e-5)


def test_sequence_logprobs_bf16_logits_and_extremes():
    logits, tokens, mask = _lm_case()
    got = losses.sequence_logprobs(jnp.asarray(logits, jnp.bfloat16), jnp.asarray(tokens), jnp.asarray(mask))
    assert got.dtype == jnp.float32
    extreme = jnp.asarray(logits) * 1e6
    assert np.all(np.isfinite(np.asarray(losses.sequence_logprobs(extreme, jnp.asarray(tokens), jnp.asarray(mask)))))
    empty = losses.sequence_logprobs(jnp.asarray(logits), jnp.asarray(tokens), jnp.zeros_like(mask), average=True)
    np.testing.assert_array_equal(np.asarray(empty), 0.0)


def test_token_ce_and_plan_nll_against_numpy():
    logits, tokens, mask = _lm_case(seed=3)
    lp = np.zeros(tokens.shape)
    for i in range(tokens.shape[0]):
        for j in range(tokens.shape[1]):
            row = logits[i, j].astype(np.float64)
            lp[i, j] = row[tokens[i, j]] - (row.max() + np.log(np.exp(row - row.max()).sum()))
    ce = losses.token_cross_entropy(jnp.asarray(logits), jnp.asarray(tokens), jnp.asarray(mask))
    np.testing.assert_allclose(float(ce), -(lp * mask).sum() / mask.sum(), rtol=1e-5)
    nll = losses.plan_nll(jnp.asarray(logits), jnp.asarray(tokens), jnp.asarray(mask))
    np.testing.assert_allclose(float(nll), np.mean(-(lp * mask).sum(-1)), rtol=1e-5)
    avg = losses.plan_nll(jnp.asarray(logits), jnp.asarray(tokens), jnp.asarray(mask), average=True)
    np.testing.assert_allclose(float(avg), np.mean(-(lp * mask).sum(-1) / np.maximum(mask.sum(-1), 1)), rtol=1e-5)
    # shift=True on the unshifted sequence equals aligned on the shifted arrays, and equals -sequence_logprobs
    sh = losses.plan_nll(jnp.asarray(logits), jnp.asarray(tokens), jnp.asarray(mask), shift=True)
    seq = losses.sequence_logprobs(jnp.asarray(logits), jnp.asarray(tokens), jnp.asarray(mask))
    np.testing.assert_allclose(float(sh), float(-jnp.mean(seq)), rtol=1e-5)


def test_ce_all_masked_is_zero_and_grads():
    logits, tokens, mask = _lm_case(seed=4, b=2, t=4, v=5)
    assert float(losses.token_cross_entropy(jnp.asarray(logits), jnp.asarray(tokens), jnp.zeros_like(mask))) == 0.0
    assert float(losses.plan_nll(jnp.asarray(logits), jnp.asarray(tokens), jnp.zeros_like(mask))) == 0.0
    for f in (losses.token_cross_entropy, losses.plan_nll):
        check_grads(lambda lg: f(lg, jnp.asarray(tokens), jnp.asarray(mask)), [jnp.asarray(logits, jnp.float32)],
                    order=1, modes=("rev",), atol=5e-2, rtol=5e-2)
    check_grads(lambda lg: losses.sequence_logprobs(lg, jnp.asarray(tokens), jnp.asarray(mask), average=True),
                [jnp.asarray(logits)], order=1, modes=("rev",), atol=5e-2, rtol=5e-2)


def test_lm_loss_bad_input():
    logits, tokens, mask = _lm_case()
    with pytest.raises(ValueError, match="`tokens` has shape \\(3, 6\\); expected int\\[B, T\\]"):
        losses.sequence_logprobs(jnp.asarray(logits), jnp.asarray(tokens[:, :6]), jnp.asarray(mask))
    with pytest.raises(ValueError, match="`logits` has shape"):
        losses.sequence_logprobs(jnp.asarray(logits[0]), jnp.asarray(tokens), jnp.asarray(mask))
    with pytest.raises(ValueError, match="`targets` has dtype float32"):
        losses.token_cross_entropy(jnp.asarray(logits), jnp.asarray(tokens, jnp.float32), jnp.asarray(mask))
    with pytest.raises(ValueError, match="`mask` has shape"):
        losses.plan_nll(jnp.asarray(logits), jnp.asarray(tokens), jnp.asarray(mask[:2]))
