"""Tuning natlog's gain by gradient (`bivo tune`, docs/tune.md).

| module      | owns                                                                      |
|-------------|---------------------------------------------------------------------------|
| `surrogate` | one trial's `core.step` rollout with the objective's events relaxed by a temperature |
| `tuner`     | the parameterisation, the batch loss and its gradient, the optax loop      |
| `run`       | `bivo tune`: its `[tune]` table, fresh batches, the exact evaluation       |

The simulator's rules are not touched: the surrogate runs `core.step` as it is and relaxes
only what the objective reads from it.
"""

from .surrogate import ESTIMATORS, TERMS, exact_terms, objective, penalty, surrogate_rollout, trial_terms
from .tuner import (Surrogate, TrialBatch, descend, from_unconstrained, gain_ratio, make_optimizer, prepare_batch,
                    to_unconstrained)

__all__ = ["ESTIMATORS", "TERMS", "Surrogate", "TrialBatch", "descend", "exact_terms", "from_unconstrained",
           "gain_ratio", "make_optimizer", "objective", "penalty", "prepare_batch", "surrogate_rollout",
           "to_unconstrained", "trial_terms"]
