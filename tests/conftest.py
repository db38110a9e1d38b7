"""Suite-wide isolation: nothing a test runs writes into the checkout's data/ or reports/."""

import os

import pytest

# Ray (the `ray` extra) binds the machine's outward address on Linux; its "no cluster" mode keeps
# every Ray process of the tests on 127.0.0.1. Token auth, a local ray.init's default, set for
# every Ray of the tests alike (a `ray start` head and its drivers). Both are read when ray is
# imported, so they are set before any test.
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
os.environ.setdefault("RAY_AUTH_MODE", "token")


@pytest.fixture(autouse=True)
def _isolated_workspace(tmp_path_factory, monkeypatch):
    """Every test gets the same throwaway workspace (tests that need their own set
    ``CRDAGGER_HOME`` themselves); the MLflow store under it is created once per session."""
    home = tmp_path_factory.getbasetemp() / "workspace"
    home.mkdir(exist_ok=True)
    monkeypatch.setenv("CRDAGGER_HOME", str(home))
    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "true")
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)


@pytest.fixture
def analysis_script(monkeypatch, capsys):
    """Run ``experiments/analysis/NAME ARG...`` as a script; returns its printed lines."""
    import runpy
    from pathlib import Path

    def run(name: str, *args) -> list[str]:
        path = Path(__file__).parents[1] / "experiments" / "analysis" / name
        monkeypatch.setattr("sys.argv", [str(path), *map(str, args)])
        capsys.readouterr()
        runpy.run_path(str(path), run_name="__main__")
        return capsys.readouterr().out.splitlines()

    return run


@pytest.fixture(scope="session")
def gl():
    """An offscreen GL context (MUJOCO_GL=egl or osmesa); skips, saying so, where there is none."""
    from crdagger.sim.camera import get_renderer

    try:
        get_renderer()
    except RuntimeError as e:
        pytest.skip(f"no offscreen GL context on this machine (MUJOCO_GL): {e}")
