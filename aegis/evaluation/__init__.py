"""Evaluation on the tasks' environments: FR, CRR and returns per initial budget (paper §5.1)."""

from aegis.evaluation.plots import plot_budgets
from aegis.evaluation.policy import Policy
from aegis.evaluation.report import BudgetSummary, EpisodeResults, EvaluationReport, reward_return_range
from aegis.evaluation.rollout import evaluate

__all__ = ["BudgetSummary", "EpisodeResults", "EvaluationReport", "Policy", "evaluate",
           "plot_budgets", "reward_return_range"]
