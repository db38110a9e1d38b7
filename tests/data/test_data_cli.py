"""The `crdagger data ...` and `crdagger decompose` commands through typer's CliRunner."""

from __future__ import annotations

import json

import pytest
import typer
from textutil import plain
from typer.testing import CliRunner

from crdagger.cli import data as data_cli
from crdagger.cli.decompose import decompose

runner = CliRunner()


@pytest.fixture
def decompose_app() -> typer.Typer:
    app = typer.Typer()
    app.command()(decompose)
    return app


def _ok(result):
    assert result.exit_code == 0, result.output
    return result


def _bad(result, code, *needles):
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output
    flat = plain(result.output)
    for n in needles:
        assert n in flat, result.output
    return result


def test_info(make_store):
    store = make_store(3, obs_width=2)
    out = _ok(runner.invoke(data_cli.app, ["info", str(store.path), "--json"]))
    info = json.loads(out.stdout)
    assert info["episodes"] == 3 and info["success_rate"] == 1.0 and info["modes"] == {"delta": 3}
    assert info["streams"]["robot"]["rate_hz"] == pytest.approx(500.0)
    assert info["streams"]["obs"]["rate_hz"] == pytest.approx(10.0)
    assert info["streams"]["buttons"]["events_per_episode"] == 2.0
    assert info["streams"]["residual"]["episodes"] == 0 and info["bytes"] > 0
    text = _ok(runner.invoke(data_cli.app, ["info", str(store.path)])).output
    assert "streams" in text and "500.0" in text and "delta" in text


def test_bad_paths_fail_cleanly(tmp_path):
    missing = tmp_path / "missing.zarr"
    for cmd in (["info", str(missing)], ["plot", str(missing), "--episode", "0"]):
        _bad(runner.invoke(data_cli.app, cmd), 2, "does not exist")
    _bad(runner.invoke(data_cli.app, ["validate", str(missing)]), 1, "does not exist")
    (tmp_path / "plain").mkdir()
    _bad(runner.invoke(data_cli.app, ["info", str(tmp_path / "plain")]), 2, "not an episode store")
    _bad(
        runner.invoke(data_cli.app, ["export", str(missing), "--out", str(tmp_path / "x.zarr")]),
        2,
        "does not exist",
    )


def test_validate_ok_and_problems(make_store):
    store = make_store(2)
    res = _ok(runner.invoke(data_cli.app, ["validate", str(store.path)]))
    assert "ok" in res.output
    (store.episode_dir(1) / "robot" / "pose_ref" / "c" / "0" / "0").unlink()
    res = _bad(runner.invoke(data_cli.app, ["validate", str(store.path), "--json"]), 1)
    report = json.loads(res.stdout)
    assert report["bad_episodes"] == [1]
    assert (
        report["problems"][0]["stream"] == "robot" and report["problems"][0]["field"] == "pose_ref"
    )
    res = _bad(runner.invoke(data_cli.app, ["validate", str(store.path)]), 1, "pose_ref")


def test_merge(make_store, tmp_path):
    a = make_store(1, name="a.zarr", task="gear")
    b = make_store(2, name="b.zarr", task="book")
    out = tmp_path / "c.zarr"
    _bad(
        runner.invoke(data_cli.app, ["merge", str(a.path), str(b.path), "--out", str(out)]),
        2,
        "--allow-mixed-tasks",
    )
    res = _ok(
        runner.invoke(
            data_cli.app,
            ["merge", str(a.path), str(b.path), "--out", str(out), "--allow-mixed-tasks", "--json"],
        )
    )
    assert json.loads(res.stdout) == {"out": str(out), "episodes": 3, "task": "mixed"}
    _bad(
        runner.invoke(data_cli.app, ["merge", str(a.path), "--out", str(out)]), 2, "already exists"
    )


def test_plot_default_and_explicit(make_store, tmp_path, monkeypatch):
    store = make_store(2)
    monkeypatch.chdir(tmp_path)
    _ok(runner.invoke(data_cli.app, ["plot", str(store.path), "--episode", "1"]))
    png = tmp_path / "reports" / "s-episode-1.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    _ok(
        runner.invoke(
            data_cli.app, ["plot", str(store.path), "-e", "0", "--out", str(tmp_path / "p.png")]
        )
    )
    assert (tmp_path / "p.png").stat().st_size > 10_000
    _bad(
        runner.invoke(data_cli.app, ["plot", str(store.path), "--episode", "9"]), 2, "no episode 9"
    )


def test_export(make_store, tmp_path):
    store = make_store(2)
    out = tmp_path / "dp.zarr"
    res = _ok(
        runner.invoke(
            data_cli.app,
            [
                "export",
                str(store.path),
                "--format",
                "diffusion-policy",
                "--out",
                str(out),
                "--json",
                "--no-track",
            ],
        )
    )
    assert json.loads(res.stdout)["steps"] == 42
    _bad(
        runner.invoke(
            data_cli.app,
            ["export", str(store.path), "--format", "rlds", "--out", str(tmp_path / "y")],
        ),
        2,
        "unknown --format",
    )
    _bad(
        runner.invoke(data_cli.app, ["export", str(store.path), "--out", str(out), "--no-track"]),
        2,
        "already exists",
    )


def test_decompose(make_store, decompose_app, tmp_path):
    store = make_store(1, latency_s=0.1, offset_m=(0.003, 0, 0), orientation_rotvec=(0, 0, 0))
    res = _ok(runner.invoke(decompose_app, [str(store.path), "--lookahead-ms", "0"]))
    flat = plain(res.output)
    assert "warning:" in flat and "tracking error 5.0 mm before the correction at 0.80 s" in flat
    res = _ok(runner.invoke(decompose_app, [str(store.path), "--lookahead-ms", "auto", "--json"]))
    report = json.loads(res.stdout)
    assert report["estimated_lookahead"]["lookahead_s"] == pytest.approx(0.1)
    assert report["config"]["lookahead_ms"] == pytest.approx(100.0) and report["warnings"] == []
    res = _ok(
        runner.invoke(
            decompose_app,
            [
                str(store.path),
                "--lookahead-ms",
                "100",
                "--strategy",
                "whole-episode",
                "--out",
                str(tmp_path / "d.zarr"),
            ],
        )
    )
    assert "labels run-" in res.output
    _bad(runner.invoke(decompose_app, [str(store.path), "--lookahead-ms", "soon"]), 2, "'auto'")
    _bad(
        runner.invoke(decompose_app, [str(store.path), "--lookahead-ms", "0", "--strategy", "x"]),
        2,
        "strategy",
    )
    _bad(
        runner.invoke(decompose_app, [str(tmp_path / "nope"), "--lookahead-ms", "0"]),
        2,
        "does not exist",
    )


def test_registered_in_main_app():
    main = pytest.importorskip("crdagger.cli.main")  # other groups may be mid-edit
    res = _ok(runner.invoke(main.app, ["--help"]))
    assert "decompose" in res.output and "data" in res.output


def test_info_prints_label_settings_without_float_noise(make_store, decompose_app):
    store = make_store(1)
    # What `--lookahead-ms auto` gives: a lag estimate in seconds turned back into ms.
    la = 0.052 * 1000.0 - 5.7e-12
    _ok(runner.invoke(decompose_app, [str(store.path), "--lookahead-ms", repr(la)]))
    text = " ".join(_ok(runner.invoke(data_cli.app, ["info", str(store.path)])).output.split())
    assert "look-ahead 52 ms" in text and "wrench window 1 s" in text, text


def test_export_to_an_unwritable_path_is_a_clear_error(make_store, tmp_path):
    # A path under a regular file cannot be created, even by root (chmod would not stop root).
    store = make_store(1)
    (tmp_path / "afile").write_text("x")
    out = tmp_path / "afile" / "dp.zarr"
    _bad(
        runner.invoke(data_cli.app, ["export", str(store.path), "--out", str(out)]),
        2,
        "cannot write",
    )


def test_collect_in_an_unwritable_workspace_is_a_clear_error(tmp_path, monkeypatch):
    from crdagger.cli.main import app

    (tmp_path / "afile").write_text("x")
    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path / "afile"))
    r = runner.invoke(app, ["collect", "--mode", "expert", "--episodes", "1", "--no-track"])
    _bad(r, 2, "cannot create a store under")
