"""Plants for dcmjax behind one interface (`envs.base`): the reduced-order model
(`envs.lip`) and the MJX humanoid (`envs.humanoid`). `envs.make(name, **config)`
builds one."""

from envs.base import NAMES, Info, Metrics, Plant, State, default_config, make
