"""``crdagger``: one CLI for the whole CR-DAgger lifecycle.

Command groups are registered here as they land; each lives in its own module.
"""

from __future__ import annotations

import typer

from crdagger.cli import (
    ablate,
    collect,
    control,
    dagger,
    data,
    decompose,
    evaluate,
    pipeline,
    report,
    runs,
    tasks,
    train,
)

app = typer.Typer(
    name="crdagger",
    help="Compliant Residual DAgger: collect delta corrections, train residual policies, "
    "run the paper's studies.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
# The lifecycle, in order, then the tools around it.
app.command("collect")(collect.collect)
app.command("decompose")(decompose.decompose)
app.command("train")(train.train)
app.command("eval")(evaluate.eval_command)
app.command("dagger")(dagger.dagger)
app.command("ablate")(ablate.ablate)
app.add_typer(report.app, name="report")
app.command("pipeline")(pipeline.pipeline)
app.add_typer(runs.app, name="runs")
app.command("ui")(runs.ui)
app.add_typer(control.app, name="control")
app.add_typer(tasks.app, name="tasks")
app.add_typer(data.app, name="data")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
