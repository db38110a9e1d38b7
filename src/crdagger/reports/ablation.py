"""Paired comparison of ablation arms: is one method better than another *on the same rollouts*?

Every arm of an ablation repeat (seed ``s``) meets the same test cases with the same episode
seeds (perception biases, noise), so two arms' outcomes pair up episode by episode. Pairing
removes the case-to-case spread that dominates 20-rollout success rates: two arms at 40% and
60% with overlapping Wilson intervals can still differ clearly when one wins on 6 pairs and
loses on 2.

Per arm against its reference (its matched base arm, or one named arm): the success-rate
difference, a paired bootstrap 95% interval over the (seed, case) pairs (seeded, so the same
stores give the same interval), and the exact McNemar test (two-sided binomial on the
discordant pairs: wins vs losses).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.stats import binomtest

from crdagger.data.faults import failure_mode
from crdagger.data.store import EpisodeStore
from crdagger.reports.common import InputError, Report, StoreLike, input_record, open_store, pyplot

__all__ = ["ArmEval", "paired_comparison", "paired_outcomes"]


@dataclass(frozen=True)
class ArmEval:
    """One evaluated arm of one repeat: its name, the repeat's seed, its evaluation store and
    the arm it is compared with by default (``None``: a base arm)."""

    arm: str
    seed: int
    store: StoreLike
    matched: str | None = None


def _read(a: ArmEval) -> tuple[EpisodeStore, pd.DataFrame]:
    """The arm's store and one row per rollout: ``case``, ``visit``, ``episode_seed``,
    ``success``, ``failure_mode`` (how it failed: held by a controller fault, or the task's
    name for it where the task names one; else None)."""
    s = open_store(a.store)
    rows = []
    for i in s.episode_ids:
        m = s.meta(i)
        if m.case_index is None:
            raise InputError(f"{s.path} episode {i} has no case_index: not an evaluation store")
        rows.append(
            {
                "case": int(m.case_index),
                "episode_seed": m.seed,
                "success": bool(m.success),
                # Derived again for stores written before held rollouts were named.
                "failure_mode": failure_mode(bool(m.success), m.fault, m.extra.get("failure_mode")),
            }
        )
    if not rows:
        raise InputError(f"{s.path} holds no episodes")
    df = pd.DataFrame(rows)
    # a case list shorter than the rollouts is cycled: the k-th visit of a case pairs with the k-th
    df["visit"] = df.groupby("case").cumcount()
    return s, df


def _pair(arm: ArmEval, ref: ArmEval, a: pd.DataFrame, r: pd.DataFrame) -> pd.DataFrame:
    if arm.seed != ref.seed:
        raise InputError(
            f"{arm.arm} (seed {arm.seed}) and {ref.arm} (seed {ref.seed}) are not the same repeat"
        )
    m = a.merge(r, on=["case", "visit"], suffixes=("_arm", "_ref"), how="inner")
    if (
        len(m) != len(a)
        or len(m) != len(r)
        or (m["episode_seed_arm"] != m["episode_seed_ref"]).any()
    ):
        raise InputError(
            f"{arm.arm} and {ref.arm} (seed {arm.seed}) were not evaluated on the same episodes "
            f"({len(a)} vs {len(r)} rollouts, {len(m)} matching cases): compare arms of one ablation"
        )
    return pd.DataFrame(
        {"case": m["case"], "visit": m["visit"], "arm": m["success_arm"], "ref": m["success_ref"]}
    )


def paired_outcomes(arm: ArmEval, ref: ArmEval) -> pd.DataFrame:
    """Episode pairs of two arms of the same repeat: ``case``, ``visit``, ``arm``, ``ref``
    (successes). Raises :class:`InputError` when they did not meet the same episodes."""
    return _pair(arm, ref, _read(arm)[1], _read(ref)[1])


def paired_comparison(
    arms: Sequence[ArmEval],
    against: str | None = None,
    n_boot: int = 10_000,
    seed: int = 0,
    title: str = "",
) -> Report:
    """Each arm vs ``against`` (default: its matched base arm), pooled over repeats.

    Tables: ``paired`` (one row per arm: pairs, rates, difference, bootstrap CI, wins, losses,
    McNemar p), ``headline`` (the same, formatted for reading), ``pairs`` (every episode
    pair) and, where any rollout was held by a controller fault or failed in a way its task
    names, ``failures`` (per arm, how its failed rollouts failed; also
    ``summary["failure_modes"]``). Figure ``paired``: the differences with their intervals.
    Summary: the ``paired`` table's rows keyed by arm.
    """
    arms = list(arms)
    if not arms:
        raise InputError("no evaluated arms to compare")
    by: dict[tuple[str, int], ArmEval] = {}
    for a in arms:
        if (a.arm, a.seed) in by:
            raise InputError(
                f"{a.arm} seed {a.seed} is given twice ({by[a.arm, a.seed].store} and "
                f"{a.store}): pool runs that hold different seeds"
            )
        by[a.arm, a.seed] = a
    read = {key: _read(a) for key, a in by.items()}  # each store once
    names = list(dict.fromkeys(a.arm for a in arms))
    if against is not None and against not in names:
        raise InputError(f"no arm {against!r} to compare against; arms: {', '.join(names)}")
    rows, pair_tables, inputs = [], [], []
    rng = np.random.default_rng(seed)
    for name in names:
        if name == against:
            continue
        pairs = []
        ref_name = None
        for a in (x for x in arms if x.arm == name):
            ref_name = against or a.matched
            if ref_name is None:
                break  # a base arm without a reference
            ref = by.get((ref_name, a.seed))
            if ref is None:
                raise InputError(f"arm {name} seed {a.seed}: no {ref_name!r} arm with that seed")
            p = _pair(a, ref, read[a.arm, a.seed][1], read[ref_name, a.seed][1])
            p.insert(0, "seed", a.seed)
            pairs.append(p)
        if not pairs:
            continue
        p = pd.concat(pairs, ignore_index=True)
        p.insert(0, "reference", ref_name)
        p.insert(0, "arm_name", name)
        pair_tables.append(p)
        d = p["arm"].astype(float).to_numpy() - p["ref"].astype(float).to_numpy()
        boot = d[rng.integers(0, len(d), size=(n_boot, len(d)))].mean(axis=1)
        wins, losses = int((d > 0).sum()), int((d < 0).sum())
        pval = binomtest(wins, wins + losses).pvalue if wins + losses else 1.0
        rows.append(
            {
                "arm": name,
                "reference": ref_name,
                "seeds": p["seed"].nunique(),
                "pairs": len(d),
                "rate": p["arm"].mean(),
                "reference_rate": p["ref"].mean(),
                "difference": d.mean(),
                "ci_low": float(np.quantile(boot, 0.025)),
                "ci_high": float(np.quantile(boot, 0.975)),
                "wins": wins,
                "losses": losses,
                "mcnemar_p": float(pval),
            }
        )
    if not rows:
        raise InputError("nothing to compare: every arm is a base arm; name one with --against")
    for (arm, seed), (store, _) in read.items():
        inputs.append(input_record(f"{arm}-s{seed}", store, store.episode_ids))
    table = pd.DataFrame(rows)
    fig = _plot(table, title)
    summary = {
        "against": against,
        "arms": {r["arm"]: {k: v for k, v in r.items() if k != "arm"} for r in rows},
    }
    failures = _failures(names, read)
    if not failures.empty:
        summary["failure_modes"] = {
            arm: dict(zip(g["failure_mode"], g["episodes"].astype(int), strict=True))
            for arm, g in failures.groupby("arm", sort=False)
        }
    pct = lambda x: f"{100 * x:.0f}%"  # noqa: E731
    headline = pd.DataFrame(
        {
            "arm": table["arm"],
            "vs": table["reference"],
            "pairs": table["pairs"],
            "rate (vs)": [
                f"{pct(r)} ({pct(q)})"
                for r, q in zip(table["rate"], table["reference_rate"], strict=True)
            ],
            "Δ pts [95% CI]": [
                f"{100 * d:+.0f} [{100 * lo:+.0f}, {100 * hi:+.0f}]"
                for d, lo, hi in zip(
                    table["difference"], table["ci_low"], table["ci_high"], strict=True
                )
            ],
            "wins/losses": [
                f"{w}/{n}" for w, n in zip(table["wins"], table["losses"], strict=True)
            ],
            "p": [f"{p:.2g}" for p in table["mcnemar_p"]],
        }
    )
    return Report(
        name="ablation",
        summary=summary,
        tables={
            "paired": table,
            "headline": headline,
            "pairs": pd.concat(pair_tables, ignore_index=True),
            **({"failures": failures} if not failures.empty else {}),
        },
        figures={"paired": fig},
        inputs=inputs,
    )


def _failures(names: list[str], read: dict) -> pd.DataFrame:
    """Per arm (every arm, base arms too), pooled over its seeds: how its failed rollouts
    failed (``arm``, ``failure_mode``, ``episodes``, most frequent first): held by a controller
    fault, or the task's own name for the failure (the belt's); empty when no rollout has one."""
    rows = []
    for name in names:
        modes = pd.concat([df["failure_mode"] for (a, _), (_, df) in read.items() if a == name])
        counts = modes.dropna().value_counts()
        for mode in sorted(counts.index, key=lambda m: (-counts[m], m)):  # ties by name
            rows.append({"arm": name, "failure_mode": mode, "episodes": int(counts[mode])})
    return pd.DataFrame(rows, columns=["arm", "failure_mode", "episodes"])


def _plot(table: pd.DataFrame, title: str):
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 0.55 * len(table) + 1.6))
    y = np.arange(len(table))[::-1]
    diff = 100 * table["difference"].to_numpy()
    lo = diff - 100 * table["ci_low"].to_numpy()
    hi = 100 * table["ci_high"].to_numpy() - diff
    ax.errorbar(diff, y, xerr=[lo, hi], fmt="o", color="tab:blue", capsize=4)
    ax.axvline(0, color="0.4", lw=1, ls="--")
    ax.set_yticks(
        y, [f"{a}  vs  {r}" for a, r in zip(table["arm"], table["reference"], strict=True)]
    )
    for yi, (_, r) in zip(y, table.iterrows(), strict=True):
        ax.annotate(
            f"+{r['wins']} / −{r['losses']}  p={r['mcnemar_p']:.2g}",
            (1.0, yi),
            xycoords=("axes fraction", "data"),
            xytext=(6, 0),
            textcoords="offset points",
            va="center",
            fontsize=8,
        )
    ax.set_xlabel("paired success-rate difference [percentage points] (bootstrap 95% CI)")
    ax.set_title(title or "paired comparison on the same rollouts", fontsize=10)
    fig.tight_layout()
    fig.subplots_adjust(right=0.78)  # room for the win/loss annotations
    return fig
