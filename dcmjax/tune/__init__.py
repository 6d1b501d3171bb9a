"""Gain tuning through differentiable push-recovery rollouts.

`make_loss(model)` gives `(loss, params0)`: `loss(params)` is a pure scalar
function of a `Gains` pytree in natural units (1/s, Hz, N, m, as the
`ControllerParams` fields), its main term a capture margin, and `params0`
the paper's gains. `fit` descends its gradient (optax Adam in log space);
`cma_es` (evosax) and `random_search` are the zeroth-order baselines on the
same rollout budget, `compare` runs all three over seeds; `run` (`dcmjax
tune`) tunes, judges on a held-out map and writes gains.json, result.json and
figures; `load_gains` reads a gains.json onto a `ControllerParams`; `check`
judges gains on the held-out map of the true closed loop, and
`surrogate_ranking` checks that the loss ranks gains as that map does.

The modules: `problem` (scenarios, plant, settings), `loss` (the loss and its
forward-mode gradient), `params` (gains by name), `space` (the search
space), `optimise` (Adam with the trigger-margin search, CMA-ES, random
search), `check`, `run` and `cli`.
"""

from dcmjax.tune.check import (CHECK_HORIZON, MAP_DIRECTIONS, MAP_MAGNITUDES, MAP_STREAM, check,
                               check_gains_file, heldout_map, spearman, surrogate_ranking)
from dcmjax.tune.cli import add_parser
from dcmjax.tune.loss import (evaluate, loss_and_grad, make_loss, objective, simulate,
                              terms_at, total)
from dcmjax.tune.optimise import History, baseline, cma_es, fit, random_search
from dcmjax.tune.params import (TUNED, Gains, as_gains, from_controller, gains_dict, load_gains,
                                names, paper_gains, to_controller)
from dcmjax.tune.problem import (DEFAULTS, LossConfig, Problem, PushDistribution, Terms, Weights,
                                 make_problem, model_defaults, sample_pushes,
                                 scenarios_from_pushes)
from dcmjax.tune.run import compare, run
from dcmjax.tune.space import BOUNDS, EVENT_ONLY, Space, search_space
