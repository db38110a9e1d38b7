import json
import subprocess
import sys

from textutil import plain
from typer.testing import CliRunner

from crdagger.cli.main import app

runner = CliRunner()


def test_step_response_json_and_png(tmp_path):
    out = tmp_path / "step.png"
    r = runner.invoke(
        app,
        [
            "control",
            "step-response",
            "--axis",
            "y",
            "--force",
            "4",
            "--duration",
            "0.8",
            "--out",
            str(out),
            "--json",
        ],
    )
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["summary"]["expected_deflection"] == 0.004
    assert abs(d["summary"]["commanded"]["steady_state"] - 0.004) < 1e-4
    assert len(d["t_s"]) == len(d["measured"]) == 400
    assert out.stat().st_size > 10_000


def test_step_response_gain_override_and_table(tmp_path):
    r = runner.invoke(
        app,
        [
            "control",
            "step-response",
            "--stiffness",
            "500",
            "--stiffness",
            "70",
            "--law",
            "eq1",
            "--duration",
            "1.0",
            "--out",
            str(tmp_path / "s.png"),
        ],
    )
    assert r.exit_code == 0, r.output
    assert "steady state" in r.output and "10" in r.output  # 5 N / 500 N/m = 10 mm


def test_tracking_error_json(tmp_path):
    r = runner.invoke(
        app, ["control", "tracking-error", "--out", str(tmp_path / "t.png"), "--json"]
    )
    assert r.exit_code == 0, r.output
    rows = {
        (x["law"], x["lookahead_s"] > 0): x["max_error_mm"] for x in json.loads(r.stdout)["rows"]
    }
    assert rows[("eq2", True)] < rows[("eq1", False)]


def test_bad_inputs_give_clear_errors(tmp_path):
    for args, msg in [
        (["control", "step-response", "--axis", "w"], "unknown axis"),
        (["control", "step-response", "--law", "eq9"], "unknown law"),
        (["control", "step-response", "--damping", "0", "--damping", "5"], "damping must be > 0"),
        (
            ["control", "step-response", "--stiffness", "-5", "--stiffness", "70"],
            "stiffness must be >= 0",
        ),
        (["control", "tracking-error", "--latency-ms", "-3"], "latency_s"),
        (
            ["control", "step-response", "--out", "/proc/nope/x.png", "--duration", "0.1"],
            "cannot write",
        ),
    ]:
        r = runner.invoke(app, args)
        assert r.exit_code != 0, args
        assert msg in plain(r.output), (args, r.output)
        assert "Traceback" not in r.output


def test_cli_servo_defaults_mirror_servo_config():
    from crdagger.cli.control import _SERVO
    from crdagger.sim.robot import ServoConfig

    assert (_SERVO.latency_s, _SERVO.lag_s) == (ServoConfig().latency_s, ServoConfig().lag_s)


def test_help_imports_no_heavy_packages():
    code = (
        "import sys, time; t=time.perf_counter()\n"
        "from crdagger.cli.main import app\n"
        "from typer.testing import CliRunner\n"
        "r = CliRunner().invoke(app, ['--help'])\n"
        "assert r.exit_code == 0\n"
        "heavy = [m for m in ('torch', 'mujoco', 'mlflow', 'zarr', 'matplotlib') if m in sys.modules]\n"
        "print(heavy, time.perf_counter() - t)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    heavy, _seconds = out.rsplit(" ", 1)
    # The speed itself (~0.3 s here) follows from importing none of these; timing it in a test
    # would flake on a loaded machine.
    assert heavy == "[]", heavy
