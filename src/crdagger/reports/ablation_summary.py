"""The tables of one finished ablation: per arm × seed × stage, and per arm pooled over seeds.

Pure functions over the arms' recorded outcomes (what ``crdagger ablate`` keeps in its
``state.json`` for every evaluated arm), so the tables can be rebuilt from a study directory
without rerunning or reopening a store. Each outcome is a mapping with ``arm``, ``seed``,
``stages`` (stage -> ``[successes, n]``, in the task's stage order), ``eval_store`` and,
optionally, ``matched`` (the base arm it is compared with; ``None`` for a base arm) and
``run_id`` (its MLflow child run).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import pandas as pd
from scipy.stats import binomtest

__all__ = ["COST_PARTS", "PER_SEED_COLUMNS", "per_seed_table", "study_cost", "summary_table"]

PER_SEED_COLUMNS = [
    "arm",
    "seed",
    "stage",
    "successes",
    "n",
    "rate",
    "matched_base",
    "run_id",
    "eval_store",
]


def per_seed_table(outcomes: Iterable[Mapping[str, Any]]) -> pd.DataFrame:
    """One row per arm × seed × stage (:data:`PER_SEED_COLUMNS`), in the order given."""
    rows = []
    for o in outcomes:
        for stage, (k, n) in o["stages"].items():
            rows.append(
                {
                    "arm": o["arm"],
                    "seed": o["seed"],
                    "stage": stage,
                    "successes": k,
                    "n": n,
                    "rate": k / n if n else float("nan"),
                    "matched_base": o.get("matched"),
                    "run_id": o.get("run_id"),
                    "eval_store": o["eval_store"],
                }
            )
    return pd.DataFrame(rows, columns=PER_SEED_COLUMNS)


def summary_table(per_seed: pd.DataFrame) -> pd.DataFrame:
    """One row per arm, pooled over its seeds (empty for an empty ``per_seed``).

    Columns: ``arm``, ``seeds``, ``successes``, ``n``, ``rate`` (final stage), ``ci_low``,
    ``ci_high`` (Wilson 95%), ``seed_mean``, ``seed_std``, ``matched_base``, ``rate:<stage>``
    for every stage, ``base_rate`` (the matched base arm's rate) and ``vs_base`` (the
    difference; NaN for a base arm).
    """
    if per_seed.empty:
        return pd.DataFrame()
    stages = list(dict.fromkeys(per_seed["stage"]))
    final = per_seed[per_seed["stage"] == stages[-1]]
    rows = []
    for arm, g in final.groupby("arm", sort=False):
        k, n = int(g["successes"].sum()), int(g["n"].sum())
        ci = binomtest(k, n).proportion_ci(method="wilson")
        row = {
            "arm": arm,
            "seeds": len(g),
            "successes": k,
            "n": n,
            "rate": k / n,
            "ci_low": ci.low,
            "ci_high": ci.high,
            "seed_mean": g["rate"].mean(),
            "seed_std": g["rate"].std(ddof=1) if len(g) > 1 else 0.0,
            "matched_base": g["matched_base"].iloc[0],
        }
        for st in stages:
            gs = per_seed[(per_seed["arm"] == arm) & (per_seed["stage"] == st)]
            row[f"rate:{st}"] = gs["successes"].sum() / gs["n"].sum()
        rows.append(row)
    summary = pd.DataFrame(rows)
    rate = dict(zip(summary["arm"], summary["rate"], strict=True))
    summary["base_rate"] = [
        rate.get(b) if isinstance(b, str) else None for b in summary["matched_base"]
    ]
    summary["vs_base"] = summary["rate"] - summary["base_rate"].astype(float)
    return summary


COST_PARTS = (
    "training",
    "evaluation: simulation",
    "evaluation: policy inference",
    "collection: simulation and human",
    "collection: policy inference",
    "labels (decomposition)",
    "tracking and set-up",
    "unsplit (jobs run before the split was recorded)",
)
"""Where a study's time goes, in the order :func:`study_cost` reports it."""


def study_cost(outputs: Mapping[str, Mapping[str, Any]]) -> pd.DataFrame:
    """Where the time of a study's jobs went: one row per part of :data:`COST_PARTS` with
    ``seconds`` and ``share`` of the jobs' summed wall time (``total`` last).

    ``outputs``: the jobs' recorded outputs (``state.json``), each with its ``wall_s`` and the
    parts it measured: ``train_s`` (training calls), ``eval_s`` / ``collect_s`` (evaluation and
    collection rollouts, store writes included) with ``eval_policy_s`` / ``collect_policy_s``
    of them spent asking the policies (timed around every policy call of the lockstep loop),
    ``labels_s`` (a decomposition). What a job's wall time holds beyond its parts is tracking
    (MLflow runs, artefacts) and loading. Jobs are summed, so with several workers the total
    exceeds the study's wall time."""
    secs = dict.fromkeys(COST_PARTS, 0.0)
    total = 0.0
    parts = ("train_s", "eval_s", "collect_s", "labels_s")
    for out in outputs.values():
        wall = float(out.get("wall_s", 0.0))
        total += wall
        got = {k: float(out.get(k, 0.0)) for k in (*parts, "eval_policy_s", "collect_policy_s")}
        if not any(k in out for k in parts):
            secs[COST_PARTS[-1]] += wall
            continue
        secs["training"] += got["train_s"]
        secs["evaluation: simulation"] += got["eval_s"] - got["eval_policy_s"]
        secs["evaluation: policy inference"] += got["eval_policy_s"]
        secs["collection: simulation and human"] += got["collect_s"] - got["collect_policy_s"]
        secs["collection: policy inference"] += got["collect_policy_s"]
        secs["labels (decomposition)"] += got["labels_s"]
        secs["tracking and set-up"] += wall - sum(got[k] for k in parts)
    rows = [{"part": k, "seconds": v} for k, v in secs.items() if v > 0 or k != COST_PARTS[-1]]
    rows.append({"part": "total", "seconds": total})
    df = pd.DataFrame(rows)
    df["share"] = df["seconds"] / total if total > 0 else 0.0
    return df
