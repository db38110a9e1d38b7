import json

import pytest
from textutil import plain
from typer.testing import CliRunner

from crdagger.cli.main import app
from crdagger.sim.tasks import TASKS

runner = CliRunner()


def test_tasks_list_json():
    r = runner.invoke(app, ["tasks", "list", "--json"])
    assert r.exit_code == 0, r.output
    rows = {d["name"]: d for d in json.loads(r.stdout)}
    assert set(rows) == set(TASKS)
    assert rows["book-flip"]["stages"] == ["inserted_under", "rotated_up", "standing"]
    assert rows["gear-insert"]["test_cases"] == 20
    assert rows["belt-assembly"]["test_cases"] == 32 and len(rows["belt-assembly"]["stages"]) == 4
    # every task states how fast it simulated (issue 13 item 5, issue 14): steps/s and wall
    for name, row in rows.items():
        assert "physics steps/s" in row["measured_speed"] and " wall " in row["measured_speed"], (
            name
        )


@pytest.mark.parametrize(
    "args, message",
    [
        (["tasks", "show", "peg", "--out", "{tmp}/a.png"], "valid tasks: " + ", ".join(TASKS)),
        (
            ["tasks", "show", "belt-assembly", "--case", "32", "--out", "{tmp}/a.png"],
            "valid: 0..31",
        ),
        (["tasks", "show", "book-flip", "--case", "20", "--out", "{tmp}/a.png"], "valid: 0..19"),
        (["tasks", "show", "book-flip", "--out", "{tmp}/missing/a.png"], "does not exist"),
        (["tasks", "show", "book-flip", "--out", "{tmp}/a.txt"], ".png"),
        (["collect", "--task", "peg", "--out", "{tmp}/s"], "valid tasks"),
        (
            ["collect", "--task", "book-flip", "--mode", "teleport", "--out", "{tmp}/s"],
            "valid: expert, none, delta, takeover, offline",
        ),
        (["tasks", "replay", "{tmp}/nostore", "--out", "{tmp}/c.gif"], "does not exist"),
    ],
)
def test_clear_errors(tmp_path, args, message):
    r = runner.invoke(app, [a.format(tmp=tmp_path) for a in args])
    assert r.exit_code == 2
    assert message in plain(r.output)


def test_show_collect_replay(tmp_path):
    png = tmp_path / "scene.png"
    r = runner.invoke(app, ["tasks", "show", "gear-insert", "--case", "3", "--out", str(png)])
    if r.exit_code != 0 and "rendering failed" in r.output:
        pytest.skip("no offscreen GL here")
    assert r.exit_code == 0, r.output
    assert png.stat().st_size > 1000
    store = tmp_path / "gear"
    r = runner.invoke(
        app,
        [
            "collect",
            "--mode",
            "expert",
            "--task",
            "gear-insert",
            "--episodes",
            "1",
            "--out",
            str(store),
            "--json",
        ],
    )
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["stages"]["fully_seated"]["success"] == 1 and d["episode_ids"] == [0]
    r = runner.invoke(
        app, ["tasks", "replay", str(store), "--episode", "5", "--out", str(tmp_path / "c.gif")]
    )
    assert r.exit_code == 2 and "valid: 0..0" in r.output
    clip = tmp_path / "c.gif"
    r = runner.invoke(
        app,
        [
            "tasks",
            "replay",
            str(store),
            "--episode",
            "0",
            "--out",
            str(clip),
            "--fps",
            "5",
            "--width",
            "96",
            "--height",
            "72",
        ],
    )
    assert r.exit_code == 0, r.output
    assert clip.stat().st_size > 1000


def test_show_renders_a_belt_case(tmp_path):
    png = tmp_path / "belt.png"
    r = runner.invoke(app, ["tasks", "show", "belt-assembly", "--case", "31", "--out", str(png)])
    if r.exit_code != 0 and "rendering failed" in r.output:
        pytest.skip("no offscreen GL here")
    assert r.exit_code == 0, r.output
    assert png.stat().st_size > 1000
    assert "physics steps/s" in plain(r.output)


def test_tasks_speed_times_the_expert(tmp_path):
    r = CliRunner().invoke(
        app, ["tasks", "speed", "gear-insert-nomesh", "--episodes", "1", "--json"]
    )
    assert r.exit_code == 0, r.output
    (row,) = json.loads(r.stdout)["episodes"]
    assert row["success"] and row["sim_s"] > 1.0
    # 500 Hz control, one physics step per tick on this task: the two rates agree.
    assert row["physics_hz"] == pytest.approx(row["control_hz"])
    assert row["realtime_factor"] == pytest.approx(row["sim_s"] / row["wall_s"])
    r = CliRunner().invoke(app, ["tasks", "speed", "gear-insert-nomesh", "--episodes", "0"])
    assert r.exit_code == 2 and "episodes must be in 1..20" in plain(r.output)
