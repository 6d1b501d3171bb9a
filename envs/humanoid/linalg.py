"""Small dense solves for the whole-body controller, written out for batches.

Under `vmap` on a CPU, a batched LAPACK call for matrices of a few dozen rows
costs more than its arithmetic; Gaussian elimination unrolled over the columns
is a few dozen elementwise batched operations instead. Both functions here
pivot as LAPACK's getrf does (partial pivoting), so they are as stable.
"""

import jax
import jax.numpy as jnp


def _eliminate(work, steps):
  """`steps` columns of Gaussian elimination with partial pivoting on `work` (r, c),
  unrolled. Returns (the pivot rows, each from its diagonal on, and the trailing block
  (r − steps, c − steps) still to reduce)."""
  rows = work.shape[0]
  pivots = []
  for k in range(steps):
    p = jnp.argmax(jnp.abs(work[:, 0]))
    pivot = work[p]
    work = jnp.where((jnp.arange(rows - k) == p)[:, None], work[0], work)  # row p takes the top's
    pivots.append(pivot)
    work = work[1:, 1:] - (work[1:, 0] / pivot[0])[:, None] * pivot[None, 1:]
  return pivots, work


def small_solve(a, b):
  """x with a x = b, a (n, n) small (the contact QP's 6 × 6): Gaussian elimination with
  partial pivoting, as LAPACK's getrf/getrs, unrolled over the columns."""
  n = a.shape[-1]
  pivots, _ = _eliminate(jnp.concatenate([a, b[:, None]], axis=1), n)  # rows of [U | y]
  x = []  # x_{n−1}, x_{n−2}, ...: back substitution
  for k in reversed(range(n)):
    row = pivots[k]
    rest = row[1:-1] @ jnp.stack(x[::-1]) if x else 0.0
    x.append((row[-1] - rest) / row[0])
  return jnp.stack(x[::-1])


def equality_qp(H, g, E, e):
  """argmin over x of ½ xᵀH x − gᵀx subject to E x = e, by the null-space method.

  H (n, n) symmetric, positive definite on E's null space; g (n,); E (m, n), 0 < m ≤ n, of
  full row rank; e (m,). Gaussian elimination with partial pivoting on [Eᵀ | I] gives
  T = L⁻¹P with T Eᵀ = [U; 0] (P Eᵀ = L U, U (m, m) upper triangular). The last n − m
  rows of T span E's null space, N = T_lowᵀ; x0 = T_upᵀ w with Uᵀ w = e solves E x0 = e;
  then x = x0 + N u, u from the (n − m)-square reduced system Nᵀ H N u = Nᵀ(g − H x0).
  For the humanoid's inverse dynamics (n = 21, m = 18) that is about a third of the
  arithmetic of the (n + m)-square KKT system, and the same pivoting. Its derivative, in
  forward and reverse mode, is the implicit one, on the same factors.
  """
  m, n = E.shape
  if H.shape != (n, n) or g.shape != (n,) or e.shape != (m,) or not 0 < m <= n:
    raise ValueError(f"equality_qp: expected H (n, n), g (n,), E (m, n) with 0 < m ≤ n, e (m,); "
                     f"got H {H.shape}, g {g.shape}, E {E.shape}, e {e.shape}")
  return _equality_qp(H, g, E, e)


def _factor(E):
  """Elimination on [Eᵀ | I]: (pivots, the trailing block), pivots[k] = [U[k, k:] | T[k]]."""
  m, n = E.shape
  return _eliminate(jnp.concatenate([E.T, jnp.eye(n, dtype=E.dtype)], axis=1), m)


def _solve(factors, H, g, e, reduced=small_solve):
  """`equality_qp` on E's factors; `reduced(K, b)` solves the reduced system K u = b."""
  pivots, work = factors
  m = len(pivots)
  w = []  # Uᵀ w = e, forward substitution
  for i in range(m):
    w.append((e[i] - sum(pivots[j][i - j] * w[j] for j in range(i))) / pivots[i][0])
  x0 = jnp.stack(w) @ jnp.stack([row[m - k:] for k, row in enumerate(pivots)])
  if work.shape[0] == 0:  # m = n: E x = e alone fixes x
    return x0
  N = work.T                                                          # (n, n − m)
  return x0 + N @ reduced(N.T @ (H @ N), N.T @ (g - H @ x0))


def _multipliers(pivots, r):
  """λ with Eᵀλ = r, for r in Eᵀ's range: T Eᵀ = [U; 0], so U λ = T_up r (back
  substitution)."""
  m = len(pivots)
  t = [row[m - k:] @ r for k, row in enumerate(pivots)]
  lam = [None] * m
  for k in reversed(range(m)):
    lam[k] = (t[k] - sum(pivots[k][j - k] * lam[j] for j in range(k + 1, m))) / pivots[k][0]
  return jnp.stack(lam)


@jax.custom_jvp
def _equality_qp(H, g, E, e):
  return _solve(_factor(E), H, g, e)


@_equality_qp.defjvp
def _equality_qp_jvp(primals, tangents):
  """The implicit derivative, on the primal's factors. From H x − g + Eᵀλ = 0 and E x = e,
  dx solves the same problem (the same H and E) for g' = dg − dH x − dEᵀλ, e' = de − dE x.
  Linear in the tangents (the reduced system's inverse is formed from primals), so reverse
  mode transposes it. Differentiated through, the elimination's tangents would be a
  second elimination: the humanoid's tuning runs 23 of them, and its forward-mode program
  compiled about 20 s longer (about 140 s against 120 s on 2 cores)."""
  H, g, E, e = primals
  dH, dg, dE, de = tangents
  factors = _factor(E)
  x = _solve(factors, H, g, e)
  lam = _multipliers(factors[0], g - H @ x)

  def inverse(K, b):
    columns = jnp.eye(K.shape[0], dtype=K.dtype)
    return jax.vmap(lambda c: small_solve(K, c), 1, 1)(columns) @ b

  return x, _solve(factors, H, dg - dH @ x - dE.T @ lam, de - dE @ x, reduced=inverse)
