"""Evaluation on the tasks' environments: FR, CRR and returns per initial budget (paper §5.1).

A bottom-layer package: it may import `aegis.data`, `aegis.envs`, `aegis.learner.budget` and the
helpers, nothing from `aegis.run` up.
"""

from aegis.evaluation.plots import plot_budgets
from aegis.evaluation.policy import Policy
from aegis.evaluation.report import BudgetSummary, EpisodeResults, EvaluationReport, reward_return_range
from aegis.evaluation.rollout import evaluate

__all__ = ["BudgetSummary", "EpisodeResults", "EvaluationReport", "Policy", "evaluate",
           "plot_budgets", "reward_return_range"]
