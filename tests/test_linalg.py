"""The filter's small-matrix arithmetic (ppjax/_model/linalg.py) against NumPy, in float64 and float32, under vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppjax._compat import enable_x64
from ppjax._model.linalg import inv3_spd, matmul, spd_solve, symmetrize

DTYPES = [np.float64, np.float32]
TOL = {np.float64: 1e-12, np.float32: 2e-5}


@pytest.fixture(autouse=True)
def _x64():
    with enable_x64(True):
        yield


def _spd(rng, n, dtype):
    a = rng.normal(size=(n, n))
    return (a @ a.T + n * np.eye(n)).astype(dtype)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize(
    "shapes", [((4, 3), (3, 5)), ((3,), (3, 5)), ((4, 3), (3,)), ((6,), (6,)), ((9, 9), (9, 9))]
)
def test_matmul_equals_numpy(dtype, shapes):
    rng = np.random.default_rng(0)
    a, b = (rng.normal(size=s).astype(dtype) for s in shapes)
    got = np.asarray(matmul(jnp.asarray(a), jnp.asarray(b)))
    want = a.astype(np.float64) @ b.astype(np.float64)
    assert got.shape == want.shape and got.dtype == dtype
    np.testing.assert_allclose(got, want, rtol=TOL[dtype], atol=TOL[dtype])


def test_matmul_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="inner dimensions"):
        matmul(jnp.ones((2, 3)), jnp.ones((4, 2)))


@pytest.mark.parametrize("dtype", DTYPES)
def test_batched_products_and_solves(dtype):
    """Under vmap (the batched filter's use) every helper equals NumPy row by row."""
    rng = np.random.default_rng(1)
    n = 16
    a = rng.normal(size=(n, 6, 6)).astype(dtype)
    p = np.stack([_spd(rng, 6, dtype) for _ in range(n)])
    s3 = np.stack([_spd(rng, 3, dtype) for _ in range(n)])
    s4 = np.stack([_spd(rng, 4, dtype) for _ in range(n)])
    b4 = rng.normal(size=(n, 4, 2)).astype(dtype)

    apa = jax.vmap(lambda a, p: symmetrize(matmul(matmul(a, p), a.T)))(a, p)
    inv, det = jax.vmap(inv3_spd)(s3)
    sol = jax.vmap(spd_solve)(s4, b4)

    f64 = lambda x: np.asarray(x, np.float64)
    tol = TOL[dtype]
    want = np.einsum("nij,njk,nlk->nil", f64(a), f64(p), f64(a))
    np.testing.assert_allclose(f64(apa), want, rtol=tol * 10, atol=tol * 100)
    np.testing.assert_allclose(f64(inv), np.linalg.inv(f64(s3)), rtol=tol * 10, atol=tol)
    np.testing.assert_allclose(f64(det), np.linalg.det(f64(s3)), rtol=tol * 10)
    np.testing.assert_allclose(f64(sol), np.linalg.solve(f64(s4), f64(b4)), rtol=tol * 10, atol=tol * 10)
