"""Gradients through the MJX humanoid (issue 4 §9): `HumanoidEnv(differentiable=True)`.

`jax.grad` of a standing-push loss with respect to the DCM law's gains runs
through `wholebody.balance` and MJX's contact solver, and agrees with central
differences. The loss: the mean over the horizon of |ξ − ξ_r|² (x-y), in cm².
"""

import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from dcmjax import tracking, wholebody
from envs import humanoid, humanoid_model, lip, push

HORIZON = 0.3  # s: 37 control steps; the compile time does not depend on it
PUSH = 40.0    # N forward on the pelvis, from t = 0 for 0.25 s
# XLA's backend optimisations off: on CPU the grad compiles about 20 % faster
# (77 s against 100 s) and runs as fast; the loss agrees to 1e-6.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
NAMES = [f"{field}_{axis}" for field in (*tracking.PIGains._fields, "k_d") for axis in "xyz"]
TUNED = [NAMES.index(n) for n in ("k_xi_x", "k_xi_y", "k_int_x", "k_int_y", "k_d_x", "k_d_y")]
MAIN = [NAMES.index(n) for n in ("k_xi_x", "k_int_x", "k_d_x")]
# Central-difference step: 2 % of each gain. The loss is smooth in the gains
# (10 % steps agree as well), so the truncation error is small; the float32
# closed loop carries noise of ~1e-5 of the loss, which below ~0.3 % steps
# makes k_int's difference quotient err by several per cent.
RELATIVE_STEP = 0.02


@pytest.fixture(scope="module")
def grad():
  """One compile of value_and_grad of the loss over the flat (PIGains, k_d); float32."""
  with jax.enable_x64(False):
    env = humanoid.HumanoidEnv(differentiable=True)
    pi, dob = tracking.paper_pi_gains(), tracking.paper_dob_params()
    flat, unravel = ravel_pytree((pi, dob.k_d))
    scenario = lip.quiet_stance(push.push(PUSH, 0.0, 0.0, 0.25))

    def loss(params):
      pi, k_d = unravel(params)
      out = wholebody.balance(env, scenario, pi, dob._replace(k_d=k_d), HORIZON)
      error = (out["xi"] - out["xi_ref"])[:, :2]
      return 1e4 * jnp.mean(jnp.sum(error**2, axis=-1))

    start = time.perf_counter()
    compiled = jax.jit(jax.value_and_grad(loss)).lower(flat).compile(FAST_COMPILE)
    compile_s = time.perf_counter() - start
    value, gradient = jax.block_until_ready(compiled(flat))
    start = time.perf_counter()
    jax.block_until_ready(compiled(flat))
    print(f"\ngrad of the {HORIZON} s loss: lower + compile {compile_s:.0f} s, "
          f"run {time.perf_counter() - start:.2f} s; loss {float(value):.4f} cm²")
  return compiled, np.asarray(flat), float(value), np.asarray(gradient)


def test_the_flag_sets_one_solver_iteration_and_the_default_keeps_the_models():
  model = humanoid_model.load_model()
  own = model.opt.iterations
  assert own > 1
  env = humanoid.HumanoidEnv(model)
  assert not env.differentiable
  assert env.model.opt.iterations == own and env.mjx_model.opt.iterations == own
  diff = humanoid.HumanoidEnv(model, differentiable=True)
  assert diff.differentiable
  assert diff.model.opt.iterations == 1 and diff.mjx_model.opt.iterations == 1
  assert diff.mjx_model.opt.ls_iterations == model.opt.ls_iterations
  assert model.opt.iterations == own  # the model passed in is left as it is


def test_the_gradient_is_finite_and_stiffer_gains_lower_the_error(grad):
  _, flat, value, g = grad
  print("\n" + ", ".join(f"{n} {x:.4g}" for n, x in zip(NAMES, g)))
  assert np.isfinite(value) and value > 0
  assert np.all(np.isfinite(g)), dict(zip(NAMES, g))
  # Raising the forward DCM gain, its integral gain or the DOB's gain lowers
  # the DCM error under a forward push.
  assert np.all(g[MAIN] < 0), dict(zip(NAMES, g))


def test_the_gradient_agrees_with_central_differences(grad):
  compiled, flat, _, g = grad
  loss = lambda p: float(compiled(np.asarray(p, np.float32))[0])
  cd = np.zeros_like(g)
  for i in TUNED:
    h = RELATIVE_STEP * abs(flat[i])
    e = np.zeros_like(flat)
    e[i] = h
    cd[i] = (loss(flat + e) - loss(flat - e)) / (2 * h)
  cosine = g[TUNED] @ cd[TUNED] / (np.linalg.norm(g[TUNED]) * np.linalg.norm(cd[TUNED]))
  # Along the gradient: the directional derivative is |g|.
  u = g / np.linalg.norm(g)
  s = RELATIVE_STEP * np.linalg.norm(flat)
  directional = (loss(flat + s * u) - loss(flat - s * u)) / (2 * s)
  print(f"\ncentral differences: cosine {cosine:.6f}; along the gradient {directional:.5g} "
        f"against |g| {np.linalg.norm(g):.5g}; "
        + ", ".join(f"{NAMES[i]} {cd[i]:.4g} (autodiff {g[i]:.4g})" for i in MAIN))
  assert cosine >= 0.99
  np.testing.assert_allclose(cd[MAIN], g[MAIN], rtol=0.05)
  np.testing.assert_allclose(directional, np.linalg.norm(g), rtol=0.01)
