"""The update-method study's contact-blind arm (issue 13 item 4): planned as the residual method
with ``base_action = False``; every other arm's job is exactly what it was."""

from __future__ import annotations

from crdagger.studies.ablate import StudyContext, plan_jobs
from crdagger.studies.specs import AblationConfig
from crdagger.training.request import ResidualOptions


def _jobs(variants=None):
    c = StudyContext(
        task="gear-insert",
        directory="/tmp/x",
        base="/m/base",
        demos="/s/demos.zarr",
        corrections="/s/corr.zarr",
    )
    return {
        j.name: j for j in plan_jobs(AblationConfig(study="update-method", variants=variants), c)
    }


def test_the_blind_arm_is_the_residual_without_the_base_action():
    jobs = _jobs()
    blind, residual = jobs["residual-no-base-action-s0"], jobs["residual-s0"]
    assert blind.params["method"] == "residual" and blind.deps == residual.deps
    assert blind.params["options"] == {**residual.params["options"], "base_action": False}
    assert "base_action" not in residual.params["options"]
    assert (
        ResidualOptions.from_dict(
            {k: v for k, v in blind.params["options"].items() if k != "lookahead_ms"}
        ).base_action
        is False
    )
    # the existing arms are planned as before the new variant (same jobs, same parameters)
    before = _jobs(["compliant-residual", "residual", "retrain", "finetune", "finetune-kl"])
    for name, job in before.items():
        assert jobs[name] == job, name
