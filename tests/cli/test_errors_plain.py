"""Error messages reach the user as typed: no rich markup eaten, no wrapping at the terminal width."""

from typer.testing import CliRunner

from crdagger.cli.main import app

runner = CliRunner()


def test_brackets_in_a_path_survive(tmp_path):
    r = runner.invoke(app, ["data", "info", str(tmp_path / "run[red].zarr")])
    assert r.exit_code == 2
    assert "run[red].zarr" in r.output


def test_a_long_error_is_one_line_at_any_width(tmp_path, monkeypatch):
    monkeypatch.setenv("COLUMNS", "40")
    deep = tmp_path / ("a-rather-long-directory-name-" * 4) / "nostore"
    r = runner.invoke(app, ["data", "info", str(deep)])
    assert r.exit_code == 2
    line = next(x for x in r.output.splitlines() if x.startswith("error:"))
    assert str(deep) in line and "does not exist" in line


def test_printed_paths_keep_their_brackets(tmp_path):
    # Not only errors: what a command prints on success is not read as markup either.
    from crdagger.data.store import EpisodeStore
    from crdagger.data.synthetic import synthetic_episode

    store = tmp_path / "run[red].zarr"
    with EpisodeStore.create(store, task="synthetic").writer() as w:
        w.append(synthetic_episode(seed=0, task="synthetic"))
    r = runner.invoke(app, ["data", "validate", str(store)])
    assert r.exit_code == 0, r.output
    assert "run[red].zarr" in r.output
