"""The MJX humanoid plant: the model (`model`), its physics (`env`), the whole-body
controller (`wholebody`) and the plant of the `envs.base` interface (`plant`)."""

from envs.humanoid.env import IMPLS, HumanoidEnv, PhysicsState, com_state
from envs.humanoid.plant import HumanoidPlant, default_config, make
