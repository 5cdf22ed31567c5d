"""mbplan: sampling-based planning and model-based RL over black-box models.

The spine is: task -> model -> rollout -> planner -> MPC -> agent. See the documentation site
(``python -m mkdocs serve``) or ``docs/``.
"""

from mbplan import models, tasks
from mbplan.buffer import ReplayBuffer
from mbplan.mpc import MPC, BatchMPC
from mbplan.planners import CEM, ICEM, MPPI, BatchPlanResult, Planner, RandomShooting, cem_refit, mppi_weights
from mbplan.rollout import Rollout, RolloutCost, SequenceRolloutCost, TrajectorySampler, rollout_states
from mbplan.settings import TaskSettings
from mbplan.tasks import Task, make_task, register
from mbplan.types import IterationStats, PlanningError, PlanResult

__version__ = "0.2.0"

__all__ = [
    "BatchMPC",
    "BatchPlanResult",
    "CEM",
    "ICEM",
    "MPC",
    "MPPI",
    "IterationStats",
    "PlanResult",
    "Planner",
    "PlanningError",
    "RandomShooting",
    "ReplayBuffer",
    "Rollout",
    "RolloutCost",
    "SequenceRolloutCost",
    "Task",
    "TaskSettings",
    "TrajectorySampler",
    "cem_refit",
    "make_task",
    "mppi_weights",
    "register",
    "rollout_states",
    "models",
    "tasks",
]
