"""`HumanoidEnv(differentiable=True)`: one constraint-solver iteration per physics step, so
that reverse mode can run through MJX (the gradients: tests/test_tune_humanoid.py, forward
mode, and tests/test_tune.py, reverse mode on the reduced-order model)."""

from envs import humanoid
from envs.humanoid import model as humanoid_model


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
