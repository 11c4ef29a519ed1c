"""`emac_jax.compat`'s CPU lowering of a batched Cholesky: LAPACK's factors one matrix at a time, the same bits as
jaxlib's lowering of each matrix alone, failures as NaN in their own matrix only."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from emac_jax import compat  # noqa: E402


def _spd(rng, shape, n):
    a = rng.standard_normal(shape + (n, n)).astype(np.float32)
    return a @ np.swapaxes(a, -1, -2) + n * np.eye(n, dtype=np.float32)


def test_batched_cholesky_is_one_lapack_call_per_matrix():
    assert compat.per_matrix_cholesky()  # this jax has the hooks (a newer one may not: then jaxlib's stays)
    x = _spd(np.random.default_rng(0), (3, 2), 7)
    x[1, 0] = -np.eye(7, dtype=np.float32)  # not positive definite: NaN, in that matrix only
    chol = jax.jit(jnp.linalg.cholesky)
    out = np.asarray(chol(x))
    one = np.stack([np.asarray(chol(m)) for m in x.reshape(-1, 7, 7)]).reshape(x.shape)  # unbatched: jaxlib's
    np.testing.assert_array_equal(out, one)
    assert np.isnan(out[1, 0][np.tril_indices(7)]).all()
    assert not np.isnan(np.delete(out.reshape(-1, 7, 7), 2, axis=0)).any()
    ok = np.delete(x.reshape(-1, 7, 7), 2, axis=0)
    np.testing.assert_allclose(np.delete(out.reshape(-1, 7, 7), 2, axis=0), np.linalg.cholesky(ok), rtol=1e-5,
                               atol=1e-5)
    assert "while" in chol.lower(x).as_text() and "while" not in chol.lower(x[0, 0]).as_text()
    # vmap, as MJX's solver is batched over scenes, and the gradient (the primitive's own JVP rule)
    f = jax.jit(jax.vmap(lambda m: jnp.sum(jnp.linalg.cholesky(m))))
    np.testing.assert_allclose(np.asarray(f(x[0])), np.linalg.cholesky(x[0]).sum((-1, -2)), rtol=1e-5)
    g = jax.grad(lambda m: jnp.sum(jnp.linalg.cholesky(m)))(jnp.asarray(x[2]))
    assert g.shape == x[2].shape and np.isfinite(np.asarray(g)).all()
