"""The MJX internals the humanoid needs, in one place, each with the reason.

mujoco-mjx 3.17.0's public API (`mujoco.mjx`) has `jac` and `full_m`, and
the humanoid uses them through here too, so that this file is the one that
knows MJX's version. What it lacks:

- `jac_dot`: the time derivative of a point's Jacobian (for J̇ q̇, the drift
  of a contact point). MJX computes it in `mujoco.mjx._src.support.jac_dot`,
  which has no public alias.
- the dense mass matrix of MJX-Warp data: `mjx.full_m` decides dense or sparse
  from the model's options, while MJX-Warp always stores MuJoCo's sparse lower
  triangle in `Data._impl.M`; `full_m` here reads the layout off the array.
- MJX-Warp's contact-buffer size (`Data._impl.naconmax`) and its per-step
  overflow warnings (`Option._impl.warn_overflow`), which have no public
  setter.

Also relied on, by behaviour rather than by name: MJX's constraint solver
(`mujoco.mjx._src.solver.solve`) makes exactly one Newton step when
`opt.iterations == 1` (a Python test at trace time) and otherwise iterates
in a `jax.lax.while_loop`, which reverse mode cannot differentiate; see
`envs.humanoid.env.HumanoidEnv(differentiable=True)`.
"""

import jax.numpy as jnp
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import support as _support


def jac(m: mjx.Model, d: mjx.Data, point, body):
  """(jacp, jacr), each (nv, 3): the Jacobians of a world point fixed to `body`."""
  return mjx.jac(m, d, point, body)


def jac_dot(m: mjx.Model, d: mjx.Data, point, body):
  """(jacp_dot, jacr_dot), each (nv, 3): the time derivatives of the point's Jacobians."""
  return _support.jac_dot(m, d, point, body)


def full_m(m: mjx.Model, d: mjx.Data):
  """The dense (nv, nv) joint-space inertia M from either implementation's data.

  MJX-JAX holds it dense for small models; MJX-Warp (and MJX-JAX for large
  ones) hold MuJoCo's sparse lower triangle (nM,), `M_rownnz` entries a row
  at columns `M_colind`, which is scattered here into both triangles.
  """
  M = d._impl.M
  if M.shape == (m.nv, m.nv):
    return M
  rows = np.repeat(np.arange(m.nv), np.asarray(m.M_rownnz))
  lower = jnp.zeros((m.nv, m.nv), M.dtype).at[rows, np.asarray(m.M_colind)].set(M.reshape(-1))
  return lower + jnp.tril(lower, -1).T


def warp_contacts_per_world(model) -> int:
  """MuJoCo Warp's default contact-buffer size for one world of `model` (an MjModel)."""
  return int(mjx.make_data(model, impl="warp")._impl.naconmax)


def quiet_iteration_limits(mjx_model):
  """MJX-Warp's model without its per-step warnings that the constraint solver or its
  line search reached the model's iteration limit (tens of thousands of lines a sweep):
  MJX-JAX runs the same fixed iterations silently. Overflows, which drop contacts or
  constraints, still warn."""
  import mujoco.mjx.third_party.mujoco_warp as mjw
  limits = int(mjw.OverflowType.ITERATIONS | mjw.OverflowType.LS_ITERATIONS)
  impl = mjx_model.opt._impl
  return mjx_model.replace(opt=mjx_model.opt.replace(
      _impl=impl.replace(warn_overflow=int(impl.warn_overflow) & ~limits)))
