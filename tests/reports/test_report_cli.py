"""``crdagger report ...`` through typer's CliRunner: defaults from the workspace, explicit
stores, --json, missing inputs, and one run logged into a real sqlite MLflow store."""

from __future__ import annotations

import json

import pytest
from _report_data import (
    BASE_SPEED,
    correction_episode,
    demo_episodes,
    eval_episode,
    write_store,
    ws_store,
)
from textutil import plain
from typer.testing import CliRunner

from crdagger.cli.main import app

runner = CliRunner()


def _ok(args):
    r = runner.invoke(app, ["report", *args])
    assert r.exit_code == 0, r.output
    return r


def _err(args, *needles, code=2):
    r = runner.invoke(app, ["report", *args])
    assert r.exit_code == code, r.output
    text = plain(r.output)
    for n in needles:
        assert n in text, (n, r.output)
    assert "Traceback" not in r.output
    return r


@pytest.fixture
def filled(workspace):
    """demos, delta and take-over corrections (separate stores), an evaluation store."""
    ws_store(workspace, "demos", 1, demo_episodes())
    ws_store(workspace, "corrections", 2, [correction_episode("delta", s) for s in (0, 1)])
    ws_store(
        workspace, "corrections", 3, [correction_episode("takeover", s, spike=True) for s in (0, 1)]
    )
    ws_store(workspace, "evaluations", 4, [eval_episode("base", {"a": True, "b": False})] * 2)
    return workspace


def test_velocity_smoothness_defaults_json(filled):
    d = json.loads(_ok(["velocity-smoothness", "--json", "--no-track"]).stdout)
    assert d["report"] == "velocity-smoothness" and d["task"] == "gear-insert"
    assert d["modes"]["delta"]["end"]["mean_post_m_s"] == pytest.approx(BASE_SPEED)
    assert d["ratio_mean_post_takeover_to_delta"]["end"] > 3
    out = filled / "reports" / "velocity-smoothness"
    assert d["out"] == str(out)
    assert (out / "velocity-smoothness.png").stat().st_size > 20_000
    assert {"summary.csv", "events.csv", "traces.csv", "summary.json"} <= {
        p.name for p in out.iterdir()
    }
    roles = {i["role"]: i["path"] for i in d["inputs"]} if "inputs" in d else None
    assert roles is None  # --json prints the numeric summary, lineage lives in summary.json
    saved = json.loads((out / "summary.json").read_text())
    assert [i["role"] for i in saved["inputs"]] == ["delta", "takeover"]
    assert d["run_id"] is None


def test_every_report_runs_from_defaults_with_a_table(filled, tmp_path):
    for name in ("velocity-smoothness", "distribution-shift", "stagewise", "tracking-error"):
        out = tmp_path / name
        r = _ok([name, "--no-track", "--out", str(out)])
        assert f"gear-insert: {name}" in r.output
        assert (out / f"{name}.png").is_file() and (out / "summary.json").is_file()
    d = json.loads(_ok(["stagewise", "--json", "--no-track", "--out", str(tmp_path / "s")]).stdout)
    assert d["tasks"]["gear-insert"]["base"]["stages"]["a"]["rate"] == 1.0
    assert d["tasks"]["gear-insert"]["base"]["stages"]["b"]["successes"] == 0


def test_explicit_stores_and_labels(tmp_path, workspace):
    a = write_store(tmp_path / "a.zarr", [eval_episode("ckpt-123", {"s": True})])
    b = write_store(tmp_path / "b.zarr", [eval_episode("ckpt-456", {"s": False})] * 2)
    d = json.loads(
        _ok(
            [
                "stagewise",
                "--eval",
                str(a),
                "--eval",
                str(b),
                "--label",
                "base",
                "--label",
                "residual",
                "--json",
                "--no-track",
                "--out",
                str(tmp_path / "o"),
            ]
        ).stdout
    )
    assert set(d["tasks"]["gear-insert"]) == {"base", "residual"}
    assert d["tasks"]["gear-insert"]["residual"]["n"] == 2
    again = write_store(tmp_path / "c.zarr", [eval_episode("ckpt-123", {"s": False})] * 3)
    args = ["stagewise", "--eval", str(a), "--eval", str(again), "--json", "--no-track", "--out"]
    pooled = json.loads(_ok([*args, str(tmp_path / "p")]).stdout)["tasks"]["gear-insert"]
    latest = json.loads(_ok([*args, str(tmp_path / "l"), "--latest-per-method"]).stdout)
    assert pooled["ckpt-123"]["n"] == 4
    assert latest["tasks"]["gear-insert"]["ckpt-123"]["n"] == 3
    dl = write_store(tmp_path / "d.zarr", [correction_episode("delta")])
    tk = write_store(tmp_path / "t.zarr", [correction_episode("takeover", spike=True)])
    d = json.loads(
        _ok(
            [
                "velocity-smoothness",
                "--delta",
                str(dl),
                "--takeover",
                str(tk),
                "--json",
                "--no-track",
                "--out",
                str(tmp_path / "v"),
            ]
        ).stdout
    )
    assert d["modes"]["takeover"]["all"]["n_events"] == 2


def test_missing_inputs_name_the_step_to_run(workspace, tmp_path):
    _err(
        ["velocity-smoothness", "--no-track"],
        "no corrections store for task 'gear-insert'",
        "crdagger collect --mode delta --task gear-insert",
    )
    ws_store(workspace, "corrections", 2, [correction_episode("delta")])
    _err(
        ["velocity-smoothness", "--no-track"],
        "holds take-over episodes",
        "crdagger collect --mode takeover --task gear-insert",
    )
    _err(["distribution-shift", "--no-track"], "no demos store", "crdagger collect --mode expert")
    _err(["stagewise", "--no-track"], "no evaluations store", "crdagger eval --task gear-insert")
    _err(
        ["tracking-error", "--task", "book-flip", "--no-track"],
        "no corrections store for task 'book-flip'",
    )


def test_bad_inputs_give_clear_errors(workspace, tmp_path):
    tk = write_store(tmp_path / "t.zarr", [correction_episode("takeover")])
    _err(
        ["velocity-smoothness", "--delta", str(tk), "--takeover", str(tk), "--no-track"],
        "no episodes with correction_mode 'delta'",
        "takeover ×1",
    )
    _err(["tracking-error", "--store", str(tmp_path / "nope.zarr"), "--no-track"], "does not exist")
    _err(["stagewise", "--label", "x", "--no-track"], "--label names --eval stores")
    _err(
        [
            "velocity-smoothness",
            "--delta",
            str(tk),
            "--takeover",
            str(tk),
            "--post-s",
            "9",
            "--no-track",
        ],
        "post_s",
    )
    _err(["distribution-shift", "--points", "1"], "greater than or equal to 2")  # typer's check
    ws_store(workspace, "demos", 1, demo_episodes())
    _err(
        [
            "distribution-shift",
            "--takeover",
            str(tk),
            "--delta",
            str(tk),
            "--no-track",
            "--out",
            "/proc/nope/x",
        ],
        "no episodes with correction_mode 'delta'",
    )


def test_unwritable_out_dir(filled):
    _err(["stagewise", "--no-track", "--out", "/proc/nope/x"], "cannot write /proc/nope/x")


def test_report_is_logged_as_an_mlflow_run(filled, tmp_path, monkeypatch):
    uri = f"sqlite:///{tmp_path / 'mlflow' / 'mlflow.db'}"
    (tmp_path / "mlflow").mkdir()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.delenv("CRDAGGER_NO_TRACK")
    d = json.loads(_ok(["stagewise", "--json"]).stdout)
    assert d["run_id"]
    from crdagger.tracking import MlflowTracker

    client = MlflowTracker(uri, on_unavailable="raise").client()
    run = client.get_run(d["run_id"])
    assert run.info.status == "FINISHED"
    assert run.data.tags["crdagger.step"] == "report"
    assert run.data.tags["crdagger.task"] == "gear-insert"
    assert run.data.tags["crdagger.output.report"] == str(filled / "reports" / "stagewise")
    assert run.data.params["report"] == "stagewise"
    assert run.data.metrics["report.tasks.gear-insert.base.stages.a.rate"] == 1.0
    arts = {a.path for a in client.list_artifacts(d["run_id"])}
    assert {"stagewise.png", "stagewise.csv", "summary.json"} <= arts
    assert [i.dataset.name for i in run.inputs.dataset_inputs] == ["evaluation"]


def test_stagewise_table_tells_the_arms_apart_at_80_columns(workspace):
    # a real run of the command (its own terminal width): the base and base + residual of one
    # `crdagger eval --residual` store, every cell whole at 80 columns
    import os
    import subprocess
    import sys

    base = "base-20261214T230743435820Z"
    res = f"{base}+compliant-residual-20261214T231502123456Z"
    stages = ("aligned_over_axis", "started_on_axis", "fully_seated")
    ws_store(
        workspace,
        "evaluations",
        1,
        [eval_episode(base, dict.fromkeys(stages, False))] * 2
        + [eval_episode(res, dict.fromkeys(stages, True))] * 3,
    )
    env = {**os.environ, "COLUMNS": "80", "CRDAGGER_NO_TRACK": "1"}
    r = subprocess.run(
        [sys.executable, "-m", "crdagger.cli.main", "report", "stagewise"],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert max(len(line) for line in lines) <= 80
    assert "…" not in r.stdout  # nothing truncated
    rows = [[c.strip() for c in line.strip("│").split("│")] for line in lines if line[:1] == "│"]
    assert [r[0] for r in rows] == ["base", "", "", "base + compliant residual", "", ""]
    assert [r[1] for r in rows] == [*stages, *stages]  # one line each: no cell wrapped
    assert [r[2] for r in rows] == ["0/2 = 0%"] * 3 + ["3/3 = 100%"] * 3


@pytest.mark.parametrize("name", ["velocity-smoothness", "distribution-shift", "tracking-error"])
def test_every_report_table_is_whole_at_80_columns(filled, name):
    # a real run of the command in its own terminal width: nine columns of velocity-smoothness
    # were cut to "0.05…" and "episo…" before
    import os
    import subprocess
    import sys

    env = {**os.environ, "COLUMNS": "80", "CRDAGGER_NO_TRACK": "1"}
    r = subprocess.run(
        [sys.executable, "-m", "crdagger.cli.main", "report", name],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    table = [line for line in r.stdout.splitlines() if line[:1] in "┏┃┡│└"]
    assert table and max(len(line) for line in table) <= 80
    assert "…" not in r.stdout
