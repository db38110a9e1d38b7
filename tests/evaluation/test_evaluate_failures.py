"""How failed episodes failed, counted per arm (tasks that name their failure modes: the belt)."""

from crdagger.evaluation.evaluate import EvalResult


def test_the_failure_mix_counts_named_failures_most_frequent_first():
    r = EvalResult("base", ("a", "b"), [], [])
    r.failures = [None, "slippage", "missed slotting", "slippage", None]
    assert r.failure_mix() == {"slippage": 2, "missed slotting": 1}
    assert list(r.failure_mix()) == ["slippage", "missed slotting"]
    assert EvalResult("base", ("a",), [], []).failure_mix() == {}
