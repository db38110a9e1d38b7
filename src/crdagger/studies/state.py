"""``state.json`` of a study directory (a pipeline or an ablation): its config, its MLflow
parent run, every finished step's outputs and the failures — written atomically after each
step, so an interrupted study resumes where it stopped."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class StudyState:
    directory: Path
    config: dict[str, Any]
    parent_run_id: str | None = None
    outputs: dict[str, dict] = field(default_factory=dict)
    """step or job -> {"path": ..., "run_id": ..., "summary": {...}, ...}"""
    failed: dict[str, str] = field(default_factory=dict)
    inputs: dict[str, str | None] = field(default_factory=dict)
    """The stores and checkpoints the study started from (an ablation's base, demos and
    corrections), so a resume reads the same ones even after newer ones appear."""

    @property
    def file(self) -> Path:
        return self.directory / "state.json"

    def save(self) -> None:
        doc = {
            "config": self.config,
            "parent_run_id": self.parent_run_id,
            "outputs": self.outputs,
            "failed": self.failed,
            "inputs": self.inputs,
        }
        tmp = self.file.with_suffix(".tmp")
        tmp.write_text(json.dumps(doc, indent=2, default=str))
        tmp.replace(self.file)

    @classmethod
    def load(cls, directory: Path):
        d = json.loads((Path(directory) / "state.json").read_text())
        return cls(
            directory=Path(directory),
            config=d["config"],
            parent_run_id=d.get("parent_run_id"),
            outputs=d.get("outputs", {}),
            failed=d.get("failed", {}),
            inputs=d.get("inputs", {}),
        )
