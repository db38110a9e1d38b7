import json

import numpy as np
import pytest
from scipy.stats import binomtest
from typer.testing import CliRunner

from crdagger.cli.main import app
from crdagger.evaluation import EvalConfig, evaluate, stagewise_table
from crdagger.evaluation.evaluate import plan
from crdagger.runtime.policies import PolicySpec
from crdagger.sim.tasks import get_task


def test_wilson_table_matches_scipy():
    res = [{"a": True, "b": True}, {"a": True, "b": False}, {"a": False, "b": False}]
    tab = stagewise_table(res, ("a", "b"), "x")
    ci = binomtest(2, 3).proportion_ci(method="wilson")
    row = tab[tab.stage == "a"].iloc[0]
    assert (row.success, row.n) == (2, 3)
    assert row.ci_low == pytest.approx(ci.low) and row.ci_high == pytest.approx(ci.high)


def test_every_method_meets_the_same_cases_and_seeds():
    task = get_task("gear-insert")
    a = plan(task, EvalConfig(seed=3))
    b = plan(task, EvalConfig(seed=3))
    assert [(c.index, s) for c, s in a] == [(c.index, s) for c, s in b]
    assert [c.index for c, _ in a] == list(range(len(task.test_cases())))
    fresh = plan(task, EvalConfig(seed=3, case_seed=9))
    assert [c.seed for c, _ in fresh] != [c.seed for c, _ in a]


def test_evaluation_is_deterministic_and_parallel_equals_serial():
    task = get_task("gear-insert")
    spec = PolicySpec("degraded-expert")
    serial = evaluate(task, spec, EvalConfig(episodes=4, seed=1))
    parallel = evaluate(task, spec, EvalConfig(episodes=4, seed=1, workers=2))
    assert serial.results == parallel.results and serial.case_index == parallel.case_index == [
        0,
        1,
        2,
        3,
    ]


def test_eval_cli_json_and_bad_input(tmp_path, monkeypatch):
    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    r = CliRunner().invoke(
        app,
        [
            "eval",
            "--task",
            "gear-insert",
            "--policy",
            "degraded-expert",
            "--episodes",
            "2",
            "--workers",
            "1",
            "--no-track",
            "--json",
        ],
    )
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["episodes"] == 2 and d["arms"][0]["label"] == "degraded-expert"
    assert [s["stage"] for s in d["arms"][0]["stages"]] == list(get_task("gear-insert").stages)
    r = CliRunner().invoke(app, ["eval", "--task", "gear-insert", "--no-track"])
    assert r.exit_code == 2 and "crdagger train --method base --task gear-insert" in r.output
    r = CliRunner().invoke(
        app, ["eval", "--task", "gear-insert", "--policy", "degraded-expert", "--batch", "0"]
    )
    assert r.exit_code == 2 and "batch must be >= 1" in " ".join(r.output.split())
    r = CliRunner().invoke(
        app,
        [
            "eval",
            "--task",
            "gear-insert",
            "--policy",
            "degraded-expert",
            "--residual",
            "latest",
            "--no-track",
        ],
    )
    assert r.exit_code == 2 and "compliant-residual" in r.output
    assert np.isfinite(d["arms"][0]["success_rate"])
