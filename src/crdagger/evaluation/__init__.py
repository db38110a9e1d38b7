"""Evaluation: rollouts over a task's fixed, seeded test cases; stage-wise success with
Wilson 95% intervals; a matched base-policy arm."""

from crdagger.evaluation.evaluate import (
    EvalConfig,
    EvalResult,
    evaluate,
    evaluate_arms,
    stagewise_table,
)

__all__ = ["EvalConfig", "EvalResult", "evaluate", "evaluate_arms", "stagewise_table"]
