"""The update-method study's base-with-force arm (issue 13 item 3, the paper's extra belt
baseline): a new base of the study base's architecture plus the wrench window, trained from
scratch on the base's demos alone, so it waits for no collection."""

from __future__ import annotations

import pytest

from crdagger.policies.diffusion import FORCE_OBS
from crdagger.studies.ablate import StudyContext, plan_jobs
from crdagger.studies.ablate.plans import _needs
from crdagger.studies.specs import AblationConfig

CTX = StudyContext(
    task="belt-assembly",
    directory="/tmp/x",
    base="/m/base",
    demos="/s/demos.zarr",
    corrections="/s/corr.zarr",
    base_model={"horizon": 16, "down_dims": [64, 128]},
)


def test_the_force_base_is_a_new_base_on_the_demos_with_the_wrench_window():
    jobs = {j.name: j for j in plan_jobs(AblationConfig(study="update-method"), CTX)}
    job = jobs["force-base-s0"]
    assert job.kind == "train-eval" and job.variant == "force-base" and job.deps == ()
    assert job.params["method"] == "base" and job.params["data"] == ["/s/demos.zarr"]
    assert job.params["model"] == {"horizon": 16, "down_dims": [64, 128], **FORCE_OBS}
    assert FORCE_OBS["force_window"] > 0
    # the retrain arm reads demos and corrections, the force base the demos only
    assert jobs["retrain-s0"].params["data"] == ["/s/demos.zarr", "@labels-whole-episode.store"]


@pytest.mark.parametrize(
    "variants, demos",
    [(["force-base"], True), (["retrain"], True), (["compliant-residual", "residual"], False)],
)
def test_the_study_reads_the_demos_only_for_the_arms_that_train_a_base(variants, demos):
    assert _needs(AblationConfig(study="update-method", variants=variants))[0] is demos
