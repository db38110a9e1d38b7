"""Stage-wise success per method with Wilson 95% intervals (the paper's Appendix figure
"Stage-wise Success rates": one row per task, one column per stage, each the success rate *up to*
that stage).

An episode reaches stage ``k`` when it reached every stage ``<= k`` (the tasks already record
``stage_results`` that way; it is enforced here again so hand-made or merged stores agree).
Arms are told apart by the episodes' ``meta.policy`` (the model directories that ran, e.g.
``base-<stamp>+compliant-residual-<stamp>``) unless the caller labels a store, and named by
method as the paper names them ("base", "base + compliant residual"); the model names stay in
the table's ``policy`` column.
"""

from __future__ import annotations

import math
import os
import re
import textwrap
from collections import Counter
from collections.abc import Iterable, Sequence
from statistics import NormalDist

import numpy as np
import pandas as pd

from crdagger.data.schema import EpisodeMeta
from crdagger.reports.common import InputError, Report, StoresArg, input_record, open_stores, pyplot

__all__ = [
    "METHOD_NAMES",
    "method_label",
    "method_name",
    "stagewise_success",
    "stagewise_table",
    "wilson_ci",
]


def wilson_ci(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (what ``scipy.stats.binomtest(k,
    n).proportion_ci(method="wilson")`` gives), in closed form: importing scipy.stats cost a
    second of every report's start."""
    if n <= 0:
        return float("nan"), float("nan")
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p, zz = successes / n, z * z / n
    centre = (p + zz / 2) / (1 + zz)
    half = z / (1 + zz) * math.sqrt(p * (1 - p) / n + zz / (4 * n))
    # The interval holds p by construction; clamp so that rounding cannot put p outside it
    # (at k = 0 the lower bound came out 2.8e-17, and matplotlib refused the negative error bar).
    return min(p, max(0.0, centre - half)), max(p, min(1.0, centre + half))


def method_label(meta: EpisodeMeta, store_path: str | os.PathLike[str]) -> str:
    """The method an episode belongs to: its ``policy`` string, else the store's name."""
    return meta.policy or os.path.basename(os.fspath(store_path)).removesuffix(".zarr")


METHOD_NAMES = {
    "base": "base",
    "retrain": "retrain",
    "finetune": "finetune",
    "finetune-kl": "finetune + KL",
    "compliant-residual": "compliant residual",
    "residual": "residual (no force)",
    "expert": "expert",
    "degraded-expert": "degraded expert",
}
"""The paper's name of each model kind (``crdagger train --method``) and scripted policy."""

# a model directory as the workspace names it (workspace.new_model_dir): <kind>-<stamp>
_MODEL_DIR = re.compile(r"^(?P<kind>[a-z0-9-]+?)-\d{8}T\d{12}Z$")
_SCRIPTED = ("expert", "degraded-expert")


def method_name(policy: str) -> str | None:
    """The method a policy label stands for: ``base-<stamp>+compliant-residual-<stamp>`` ->
    ``"base + compliant residual"``; None when a part is not a workspace model or a scripted
    policy (a directory the user named: the label is kept as it is)."""
    names = []
    for part in policy.split("+"):
        m = _MODEL_DIR.match(part)
        kind = part if part in _SCRIPTED else m["kind"] if m else None
        if kind not in METHOD_NAMES:
            return None
        names.append(METHOD_NAMES[kind])
    return " + ".join(names)


def _arm_names(keys: Iterable[str], verbatim: set[str]) -> dict[str, str]:
    """Each arm's display name: its method (``verbatim`` keys, the caller's labels, as given).
    Two arms that would share a name (two bases pooled from two stores) keep their own keys."""
    named = {k: k if k in verbatim else (method_name(k) or k) for k in keys}
    count = Counter(named.values())
    return {k: n if count[n] == 1 else k for k, n in named.items()}


def _stage_order(metas: Iterable[EpisodeMeta]) -> list[str]:
    order: list[str] = []
    for m in metas:
        for s in m.stage_results:
            if s not in order:
                order.append(s)
    return order


def stagewise_table(
    episodes: Iterable[tuple[str, EpisodeMeta]], confidence: float = 0.95
) -> pd.DataFrame:
    """``(method, meta)`` pairs -> one row per task × method × stage.

    Columns: ``task``, ``method``, ``policy`` (the episodes' ``meta.policy``: the models that
    ran, ``; ``-joined if several), ``stage_index`` (1-based), ``stage``, ``successes``, ``n``,
    ``rate``, ``ci_low``, ``ci_high`` (Wilson, ``confidence``). Stages keep the order the
    episodes record them in; a stage an episode does not list counts as not reached.
    """
    episodes = list(episodes)
    rows = []
    tasks = list(dict.fromkeys(m.task for _, m in episodes))
    for task in tasks:
        of_task = [(lab, m) for lab, m in episodes if m.task == task]
        stages = _stage_order(m for _, m in of_task)
        for method in dict.fromkeys(lab for lab, _ in of_task):
            metas = [m for lab, m in of_task if lab == method]
            policy = "; ".join(dict.fromkeys(m.policy for m in metas if m.policy))
            reached = np.array([[m.stage_results.get(s, False) for s in stages] for m in metas])
            upto = np.cumprod(reached, axis=1).astype(bool) if stages else reached
            for k, stage in enumerate(stages):
                ok = int(upto[:, k].sum())
                lo, hi = wilson_ci(ok, len(metas), confidence)
                rows.append(
                    {
                        "task": task,
                        "method": method,
                        "policy": policy,
                        "stage_index": k + 1,
                        "stage": stage,
                        "successes": ok,
                        "n": len(metas),
                        "rate": ok / len(metas),
                        "ci_low": lo,
                        "ci_high": hi,
                    }
                )
    cols = ["task", "method", "policy", "stage_index", "stage", "successes", "n", "rate"]
    cols += ["ci_low", "ci_high"]
    return pd.DataFrame(rows, columns=cols)


def stagewise_success(
    stores: StoresArg,
    labels: Sequence[str | None] | None = None,
    *,
    latest_per_method: bool = False,
    confidence: float = 0.95,
) -> Report:
    """Stage-wise success bars with Wilson intervals from evaluation stores.

    Args:
        stores: evaluation store(s), oldest first.
        labels: per store, a method name for all its episodes (``None`` entries, or fewer
            labels than stores: name by :func:`method_label`).
        latest_per_method: take each method from the last store (in ``stores`` order) that has
            it, so re-evaluating a method supersedes its older evaluation instead of pooling
            with it (what ``crdagger report stagewise`` does with its default inputs).
        confidence: of the intervals.

    Returns:
        A :class:`Report` with table ``stagewise`` (:func:`stagewise_table`) and figure
        ``stagewise``.
    """
    opened = open_stores(stores)
    labels = list(labels or [])
    if len(labels) > len(opened):
        raise ValueError(f"{len(labels)} labels for {len(opened)} stores")
    labels += [None] * (len(opened) - len(labels))
    per_store = []
    for store, label in zip(opened, labels, strict=True):
        eps = [(label or method_label(store.meta(i), store.path), i) for i in store.episode_ids]
        per_store.append((store, eps))
    if latest_per_method:
        owner: dict[str, int] = {}
        for k, (_, eps) in enumerate(per_store):
            for lab, _ in eps:
                owner[lab] = k
        per_store = [
            (s, [(lab, i) for lab, i in eps if owner[lab] == k])
            for k, (s, eps) in enumerate(per_store)
        ]
    names = _arm_names(
        (lab for _, eps in per_store for lab, _ in eps), {lab for lab in labels if lab}
    )
    pairs = [(names[lab], store.meta(i)) for store, eps in per_store for lab, i in eps]
    if not pairs:
        raise InputError("no evaluation episodes in " + ", ".join(str(s.path) for s in opened))
    if not any(m.stage_results for _, m in pairs):
        raise InputError("the evaluation episodes record no stage results (meta.stage_results)")
    table = stagewise_table(pairs, confidence)
    inputs = [input_record("evaluation", s, [i for _, i in eps]) for s, eps in per_store if eps]
    summary = {"confidence": confidence, "interval": "Wilson", "tasks": {}}
    for task, dt in table.groupby("task", sort=False):
        summary["tasks"][task] = {
            method: {
                "policy": dm["policy"].iloc[0],
                "n": int(dm["n"].iloc[0]),
                "stages": {
                    r["stage"]: {
                        "successes": r["successes"],
                        "rate": r["rate"],
                        "ci": [r["ci_low"], r["ci_high"]],
                    }
                    for r in dm.to_dict("records")
                },
            }
            for method, dm in dt.groupby("method", sort=False)
        }
    fig = _plot(table, confidence)
    return Report(
        "stagewise",
        summary,
        tables={"stagewise": table, "headline": _headline(table, confidence)},
        figures={"stagewise": fig},
        inputs=inputs,
    )


def _headline(table: pd.DataFrame, confidence: float) -> pd.DataFrame:
    """The stage-wise table formatted for reading at 80 columns: a method's name on its first
    row only, stages in order, counts and the interval in percent (the task only when there
    are several)."""
    rows = []
    for (task, method), dm in table.groupby(["task", "method"], sort=False):
        for k, r in enumerate(dm.to_dict("records")):
            rows.append(
                {
                    "task": task if k == 0 else "",
                    "method": method if k == 0 else "",
                    "stage": r["stage"],
                    "success": f"{r['successes']}/{r['n']} = {r['rate']:.0%}",
                    f"{confidence:.0%} CI": f"[{r['ci_low']:.0%}, {r['ci_high']:.0%}]",
                }
            )
    out = pd.DataFrame(rows)
    return out if table["task"].nunique() > 1 else out.drop(columns="task")


def _plot(table: pd.DataFrame, confidence: float):
    plt = pyplot()
    from matplotlib.ticker import PercentFormatter

    tasks = list(dict.fromkeys(table["task"]))
    n_stage = max(int(table[table["task"] == t]["stage_index"].max()) for t in tasks)
    fig, axes = plt.subplots(
        len(tasks),
        1,
        figsize=(max(6.5, 2.4 * n_stage + 2.5), 3.6 * len(tasks)),
        squeeze=False,
        constrained_layout=True,
    )
    cmap = plt.get_cmap("tab10")
    for ax, task in zip(axes[:, 0], tasks, strict=True):
        dt = table[table["task"] == task]
        methods = list(dict.fromkeys(dt["method"]))
        stages = list(dict.fromkeys(dt["stage"]))
        width = 0.8 / len(methods)
        for j, method in enumerate(methods):
            dm = dt[dt["method"] == method].sort_values("stage_index")
            x = np.arange(len(dm)) + (j - (len(methods) - 1) / 2) * width
            rate = dm["rate"].to_numpy()
            err = np.stack([rate - dm["ci_low"].to_numpy(), dm["ci_high"].to_numpy() - rate])
            ax.bar(
                x,
                rate,
                width * 0.95,
                yerr=err,
                capsize=3,
                color=cmap(j % 10),
                label=f"{method} (n={int(dm['n'].iloc[0])})",
            )
            for xi, r, top in zip(x, rate, dm["ci_high"].to_numpy(), strict=True):
                ax.text(xi, top + 0.015, f"{r:.0%}", ha="center", va="bottom", fontsize=8)
        # stage names wrapped at their underscores, so neighbouring labels never run together
        ticks = [textwrap.fill(f"{k + 1}. {s.replace('_', ' ')}", 16) for k, s in enumerate(stages)]
        ax.set_xticks(np.arange(len(stages)), ticks, fontsize=9)
        ax.set_ylim(0, 1.12)
        ax.yaxis.set_major_formatter(PercentFormatter(1.0))
        ax.set_ylabel("success up to stage")
        ax.set_title(
            f"{task}: stage-wise success rate (error bars: Wilson {confidence:.0%} CI)",
            fontsize=10,
        )
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), title="method")
    return fig
