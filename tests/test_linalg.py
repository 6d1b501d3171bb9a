"""The whole-body controller's unrolled solves (`envs.humanoid.linalg`) against numpy's
LAPACK: the square solve, and the equality-constrained least squares against its KKT
system and its optimality conditions by an SVD null space."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.humanoid import linalg

N, M = 21, 18  # the humanoid's dofs and its inverse dynamics' equalities


def test_small_solve_pivots_as_lapack():
  """The contact QP's 6 × 6 solve, against numpy's, where a pivot must be chosen (a zero
  leading entry) and on a batch under vmap."""
  rng = np.random.default_rng(7)
  a = rng.normal(size=(50, 6, 6))
  a[:, 0, 0] = 0.0
  b = rng.normal(size=(50, 6))
  x = np.asarray(jax.jit(jax.vmap(linalg.small_solve))(jnp.asarray(a), jnp.asarray(b)))
  np.testing.assert_allclose(x, np.linalg.solve(a, b[..., None])[..., 0], rtol=1e-9, atol=1e-9)


def problems(rng, batch, n=N, m=M):
  """Random (H, g, E, e) scaled as the humanoid's: H diagonal over six decades (1e-6 where
  only the regularisation weighs a dof), plus a rank-3 block; E's rows over two decades,
  its first entries zero in half the problems so that a pivot must be chosen."""
  diag = 10.0 ** rng.uniform(-6, 0, size=(batch, n))
  J = rng.normal(size=(batch, 3, n))
  H = diag[:, :, None] * np.eye(n) + np.einsum("bki,bkj->bij", J, J)
  E = rng.normal(size=(batch, m, n)) * 10.0 ** rng.uniform(-1, 1, size=(batch, m, 1))
  E[: batch // 2, :, 0] = 0.0
  return H, rng.normal(size=(batch, n)), E, rng.normal(size=(batch, m))


def kkt(H, g, E, e):
  m = E.shape[0]
  K = np.block([[H, E.T], [E, np.zeros((m, m))]])
  return np.linalg.solve(K, np.concatenate([g, e]))[:H.shape[0]]


@pytest.fixture(scope="module")
def equality_qp():
  return jax.jit(jax.vmap(linalg.equality_qp))


def test_equality_qp_matches_the_kkt_system_in_float64(equality_qp):
  rng = np.random.default_rng(0)
  H, g, E, e = problems(rng, 64)
  with jax.enable_x64(True):
    x = np.asarray(equality_qp(*map(jnp.asarray, (H, g, E, e))))
  for i in range(len(x)):
    ref = kkt(H[i], g[i], E[i], e[i])
    np.testing.assert_allclose(x[i], ref, rtol=1e-7, atol=1e-7 * np.abs(ref).max())
    # Optimality, by an independent null space: E x = e and Z'(H x − g) = 0.
    Z = np.linalg.svd(E[i])[2][M:].T
    np.testing.assert_allclose(E[i] @ x[i], e[i], atol=1e-9 * np.abs(E[i]).sum(1).max())
    np.testing.assert_allclose(Z.T @ (H[i] @ x[i] - g[i]), 0.0,
                               atol=1e-8 * np.abs(H[i]).max() * np.abs(x[i]).max())


def test_equality_qp_in_float32_is_as_accurate_as_lapack_on_the_kkt_system(equality_qp):
  """float32, against float64: the null-space solve's errors, relative to the solution,
  are no larger than those of float32 LAPACK on the full KKT system (median and worst of
  256 problems, within 2×)."""
  rng = np.random.default_rng(1)
  H, g, E, e = problems(rng, 256)
  x = np.asarray(equality_qp(*(jnp.asarray(a, jnp.float32) for a in (H, g, E, e))))
  dense = jax.jit(jax.vmap(lambda H, g, E, e: jnp.linalg.solve(
      jnp.block([[H, E.T], [E, jnp.zeros((M, M), H.dtype)]]), jnp.concatenate([g, e]))[:N]))
  y = np.asarray(dense(*(jnp.asarray(a, jnp.float32) for a in (H, g, E, e))))
  ref = np.stack([kkt(*p) for p in zip(H, g, E, e)])
  ours = np.abs(x - ref).max(1) / np.abs(ref).max(1)
  lapack = np.abs(y - ref).max(1) / np.abs(ref).max(1)
  assert np.all(np.isfinite(x))
  assert np.median(ours) <= 2 * np.median(lapack), (np.median(ours), np.median(lapack))
  assert ours.max() <= 2 * lapack.max(), (ours.max(), lapack.max())


def test_equality_qp_derivatives_match_the_kkt_systems_and_central_differences():
  """float64, along a random direction in (H, g, E, e), H's symmetric: forward mode
  against forward mode through `jnp.linalg.solve` on the KKT system and against central
  differences; reverse mode against forward mode (⟨ū, J v⟩ = ⟨Jᵀū, v⟩)."""
  rng = np.random.default_rng(3)
  with jax.enable_x64(True):
    point = tuple(jnp.asarray(a[0]) for a in problems(rng, 1))
    S = rng.normal(size=(N, N))
    direction = (jnp.asarray(S + S.T),) + tuple(
        jnp.asarray(rng.normal(size=a.shape)) for a in point[1:])
    dense = lambda H, g, E, e: jnp.linalg.solve(
        jnp.block([[H, E.T], [E, jnp.zeros((M, M), H.dtype)]]), jnp.concatenate([g, e]))[:N]
    u = jnp.asarray(rng.normal(size=N))
    h = 1e-6

    @jax.jit
    def derivatives(point, direction, u):
      dx = jax.jvp(linalg.equality_qp, point, direction)[1]
      at = lambda s: linalg.equality_qp(*(p + s * d for p, d in zip(point, direction)))
      grads = jax.grad(lambda *p: u @ linalg.equality_qp(*p), argnums=(0, 1, 2, 3))(*point)
      return (dx, jax.jvp(dense, point, direction)[1], (at(h) - at(-h)) / (2 * h),
              sum(jnp.sum(a * b) for a, b in zip(grads, direction)))

    dx, dx_dense, central, reverse = derivatives(point, direction, u)
    np.testing.assert_allclose(dx, dx_dense, atol=1e-10 * np.abs(dx_dense).max())
    np.testing.assert_allclose(dx, central, atol=1e-6 * np.abs(dx).max())
    np.testing.assert_allclose(reverse, u @ dx, rtol=1e-10)


def test_equality_qp_with_as_many_equalities_as_unknowns_solves_them():
  rng = np.random.default_rng(2)
  E, e = rng.normal(size=(6, 6)), rng.normal(size=6)
  with jax.enable_x64(True):
    x = np.asarray(jax.jit(linalg.equality_qp)(jnp.eye(6), jnp.zeros(6), jnp.asarray(E),
                                               jnp.asarray(e)))
  np.testing.assert_allclose(x, np.linalg.solve(E, e), rtol=1e-10)


@pytest.mark.parametrize("shapes, match", [
    (((21, 21), (21,), (22, 21), (22,)), r"0 < m ≤ n"),
    (((21, 20), (21,), (18, 21), (18,)), r"H \(21, 20\)"),
    (((21, 21), (21,), (18, 21), (17,)), r"e \(17,\)"),
])
def test_equality_qp_names_a_bad_shape(shapes, match):
  with pytest.raises(ValueError, match=match):
    linalg.equality_qp(*(jnp.zeros(s) for s in shapes))
