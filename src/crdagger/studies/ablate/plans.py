"""Planning: one planner per study kind turns an :class:`AblationConfig` into its jobs.

A planner is pure (nothing runs, nothing is read): ``planner(cfg, ctx, seeds) -> list[Job]``,
topologically ordered (a job comes after every job it reads from). :func:`plan_jobs` picks the
study's planner from :data:`PLANNERS` and drops the variants the config did not select. A new
study kind is a planner registered here, its variant names in :func:`~crdagger.studies.specs.
study_variants`, and the job kinds it needs in :mod:`crdagger.studies.ablate.jobs`.

:func:`resolve_context` resolves the inputs every job sees (the workspace's latest base, demos,
corrections unless the config names them).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from crdagger import workspace
from crdagger.studies.specs import (
    CORRECTION_METHODS,
    FORCE_BASE,
    TRACKING_VARIANTS,
    UPDATE_METHODS,
    UPDATE_VARIANTS,
    AblationConfig,
    SpecError,
    base_quality_variant,
    budget_variant,
    study_variants,
)

__all__ = [
    "ARM_KINDS",
    "PLANNERS",
    "RESIDUAL_METHODS",
    "SHARED_STORE_STUDIES",
    "Job",
    "StudyContext",
    "plan_jobs",
    "resolve_context",
    "residual_options",
]

SHARED_STORE_STUDIES = ("sampling", "decomposition", "update-method", "policy-head")
RESIDUAL_METHODS = ("compliant-residual", "residual")
ALL_MODES = ["delta", "whole-episode", "takeover", "offline"]
DEFAULT_EPISODES = 50
ARM_KINDS = ("train-eval", "eval", "dagger-eval")


@dataclass(frozen=True)
class Job:
    """One child run. ``params`` values starting with ``@job.key[.index]`` are replaced by that
    job's outputs when this one starts (``deps`` lists those jobs)."""

    name: str
    kind: str
    """collect | labels | dagger | train-base | train-eval | eval | dagger-eval"""
    variant: str
    """The study variant, the base arm's label (``base``, ``base-eq1``), or ``""`` (preparation)."""
    seed: int
    params: dict[str, Any]
    deps: tuple[str, ...] = ()

    @property
    def is_arm(self) -> bool:
        return self.kind in ARM_KINDS


@dataclass
class StudyContext:
    """The resolved inputs every job sees (absolute paths)."""

    task: str
    directory: str
    base: str | None
    """None only for a base-quality study in a workspace without a base (it trains its own)."""
    demos: str | None = None
    corrections: str | None = None
    """The shared corrections store (None: collected by a ``collect-shared`` job)."""
    base_model: dict[str, Any] = field(default_factory=dict)
    """The base's architecture, for retrain (the same network, trained from scratch)."""


Planner = Callable[[AblationConfig, StudyContext, list[int]], list[Job]]
"""``planner(cfg, ctx, seeds)``: every job of one study kind, for the repeats ``seeds``."""


# ------------------------------------------------------------------------- residual options


def residual_options(strategy: str, labels: str | None = None, **varied: str) -> dict[str, Any]:
    """The residual's training options of a study arm — the one place a study writes them, as
    the flat keys of :class:`~crdagger.training.request.ResidualOptions` (which validates
    them and holds every default: a study writes only what it sets).

    ``strategy``: the labels' decomposition strategy; ``labels``: the labels job whose
    look-ahead the residual is executed at (None: a DAgger arm, which labels its own rounds);
    ``varied``: what the study varies (``sampler=``, ``head=``).
    """
    options: dict[str, Any] = {"strategy": strategy, **varied}
    if labels is not None:
        options["lookahead_ms"] = f"@{labels}.lookahead_ms"
    return options


# ------------------------------------------------------------------------- shared pieces


def _strategy(cfg: AblationConfig, task: str) -> str:
    from crdagger.training.residual import DEFAULT_STRATEGY

    return cfg.strategy or DEFAULT_STRATEGY.get(task, "whole-episode")


def _whole(cfg: AblationConfig, task: str, n: int) -> int:
    """Whole-episode corrections in a collected delta batch of ``n`` (the paper's 30% where the
    task decomposes with the whole-episode strategy)."""
    if cfg.whole_episode is not None:
        return min(cfg.whole_episode, n)
    from crdagger.runtime.collect import WHOLE_EPISODE_SHARE

    return 0 if _strategy(cfg, task) == "zero-label" else round(WHOLE_EPISODE_SHARE * n)


def _lookahead(cfg: AblationConfig) -> float | str:
    """The labels' look-ahead of the studies that do not vary it: the spec's, else estimated."""
    return "auto" if cfg.lookahead_ms is None else float(cfg.lookahead_ms)


def _episodes(cfg: AblationConfig) -> int:
    return cfg.episodes or DEFAULT_EPISODES


def _slug(variant: str) -> str:
    return variant.replace("/", "-")


def _selected(cfg: AblationConfig) -> tuple[str, ...]:
    return tuple(cfg.variants or study_variants(cfg.study, cfg.rounds, cfg.levels()))


def _base_arm(seed: int, ctx: StudyContext, law: str | None = None) -> Job:
    arm = "base" if law is None else f"base-{law}"
    return Job(
        f"{arm}-s{seed}",
        "eval",
        arm,
        seed,
        {"arm": arm, "base": ctx.base, "residual": None, "law": law},
    )


def _collect_job(
    name: str,
    seed: int,
    mode: str,
    episodes: int,
    whole: int,
    collect_seed: int,
    law=None,
    policy: str | None = None,
    deps=(),
) -> Job:
    """``policy``: the policy deployed (None: the study's base)."""
    params = {
        "mode": mode,
        "episodes": episodes,
        "whole_episode": whole,
        "collect_seed": collect_seed,
        "law": law,
    }
    if policy is not None:
        params["policy"] = policy
    return Job(name, "collect", "", seed, params, tuple(deps))


def _labels_job(
    name: str,
    source: str,
    strategy: str,
    lookahead: float | str,
    seed: int,
    deps=(),
    modes=None,
    require_whole: bool = False,
    law: str | None = None,
    prefixes: list[int] | None = None,
) -> Job:
    """``prefixes``: the first-k subsets arms will train on (checked to hold the store's
    whole-episode share: :func:`crdagger.studies.ablate.jobs.check_prefix_shares`)."""
    params = {
        "source": source,
        "strategy": strategy,
        "lookahead_ms": lookahead,
        "modes": modes or ["delta", "whole-episode"],
        "require_whole_episode": require_whole,
        "law": law,
    }
    if prefixes:
        params["prefixes"] = sorted(prefixes)
    return Job(name, "labels", "", seed, params, tuple(deps))


def _train_arm(
    variant: str,
    seed: int,
    method: str,
    labels: str,
    ctx: StudyContext,
    options: dict | None = None,
    law: str | None = None,
    matched: str = "base",
    max_episodes: int | None = None,
    base: str | None = None,
    deps=(),
) -> Job:
    """``max_episodes``: train on the labels' first k episodes; ``base``: the base under the
    residual (None: the study's); ``deps``: jobs read besides ``labels``."""
    data = [f"@{labels}.store"]
    params: dict[str, Any] = {"arm": variant, "matched": matched, "method": method, "law": law}
    if max_episodes is not None:
        params["max_episodes"] = max_episodes
    if base is not None:
        params["base"] = base
    if method == "retrain":
        data = [ctx.demos, *data]
        params["model"] = ctx.base_model
    params["data"] = data
    if method in RESIDUAL_METHODS:
        params["options"] = options or {}
    return Job(f"{_slug(variant)}-s{seed}", "train-eval", variant, seed, params, (*deps, labels))


def _dagger_params(cfg: AblationConfig, task: str, seed: int, **rounds: Any) -> dict[str, Any]:
    """A DAgger job's parameters: ``rounds`` (rounds, batch_size, warmup) and the rest."""
    return {
        **rounds,
        "whole_episode": _whole(cfg, task, rounds["batch_size"]),
        "collect_seed": seed + 1,
        "cumulative": cfg.cumulative,
        "options": residual_options(_strategy(cfg, task)),
    }


# ------------------------------------------------------------------------- one store for all arms


def _shared_store_plan(
    cfg: AblationConfig,
    ctx: StudyContext,
    seeds: list[int],
    strategies: list[str],
    arm: Callable[[str, int], Job],
    whole: int | None = None,
) -> list[Job]:
    """One corrections store (the context's, else collected once), labelled once per strategy
    in ``strategies`` (labels job ``labels-<strategy>``); per seed the base arm and
    ``arm(variant, seed)`` for every variant. ``whole``: whole-episode corrections of a
    collected batch (default: the task's rule)."""
    jobs: list[Job] = []
    deps: tuple[str, ...] = ()
    source = ctx.corrections
    if source is None:
        n = _episodes(cfg)
        whole = _whole(cfg, ctx.task, n) if whole is None else whole
        jobs.append(
            _collect_job("collect-shared", cfg.seed, "delta", n, min(whole, n), cfg.seed + 1)
        )
        source, deps = "@collect-shared.store", ("collect-shared",)
    for st in strategies:
        jobs.append(
            _labels_job(
                f"labels-{st}",
                source,
                st,
                _lookahead(cfg),
                cfg.seed,
                deps,
                require_whole=(cfg.study == "decomposition" and st == "whole-episode"),
            )
        )
    for s in seeds:
        jobs.append(_base_arm(s, ctx))
        for v in study_variants(cfg.study):
            jobs.append(arm(v, s))
    return jobs


def _one_option_varied(
    cfg: AblationConfig, ctx: StudyContext, seeds: list[int], option: str
) -> list[Job]:
    """A shared-store study whose variants are the values of one residual option."""
    st = _strategy(cfg, ctx.task)
    lab = f"labels-{st}"
    return _shared_store_plan(
        cfg,
        ctx,
        seeds,
        [st],
        lambda v, s: _train_arm(
            v, s, "compliant-residual", lab, ctx, residual_options(st, lab, **{option: v})
        ),
    )


def plan_sampling(cfg: AblationConfig, ctx: StudyContext, seeds: list[int]) -> list[Job]:
    """uniform / around-onset / post-onset: only the residual's sample weights differ."""
    return _one_option_varied(cfg, ctx, seeds, "sampler")


def plan_decomposition(cfg: AblationConfig, ctx: StudyContext, seeds: list[int]) -> list[Job]:
    """zero-label / whole-episode: the same store labelled both ways; a collected batch gets
    30% whole-episode corrections whatever the task's own strategy (the arm needs them)."""
    from crdagger.runtime.collect import WHOLE_EPISODE_SHARE

    n = _episodes(cfg)
    whole = cfg.whole_episode if cfg.whole_episode is not None else round(WHOLE_EPISODE_SHARE * n)
    return _shared_store_plan(
        cfg,
        ctx,
        seeds,
        ["zero-label", "whole-episode"],
        lambda v, s: _train_arm(
            v, s, "compliant-residual", f"labels-{v}", ctx, residual_options(v, f"labels-{v}")
        ),
        whole=whole,
    )


def plan_update_method(cfg: AblationConfig, ctx: StudyContext, seeds: list[int]) -> list[Job]:
    """compliant-residual / residual / retrain / finetune / finetune-kl, and the contact-blind
    residual-no-base-action (``residual`` with ``base_action = False``), on one store."""
    st = _strategy(cfg, ctx.task)
    lab = f"labels-{st}"

    def arm(v: str, s: int) -> Job:
        if v == FORCE_BASE:
            return _force_base_arm(s, ctx)
        method, varied = UPDATE_VARIANTS.get(v, (v, {}))
        return _train_arm(v, s, method, lab, ctx, {**residual_options(st, lab), **varied})

    return _shared_store_plan(cfg, ctx, seeds, [st], arm)


def _force_base_arm(seed: int, ctx: StudyContext) -> Job:
    """The base with force input: the study base's network plus the wrench window, from
    scratch on the base's demos (no corrections, so it depends on no collection)."""
    from crdagger.policies.diffusion import FORCE_OBS

    params = {
        "arm": FORCE_BASE,
        "matched": "base",
        "method": "base",
        "law": None,
        "data": [ctx.demos],
        "model": {**ctx.base_model, **FORCE_OBS},
    }
    return Job(f"{FORCE_BASE}-s{seed}", "train-eval", FORCE_BASE, seed, params)


def plan_policy_head(cfg: AblationConfig, ctx: StudyContext, seeds: list[int]) -> list[Job]:
    """mlp / gaussian / flow heads of the compliant residual on one store."""
    return _one_option_varied(cfg, ctx, seeds, "head")


# ------------------------------------------------------------------------- a batch per method


def _per_correction_method(
    cfg: AblationConfig,
    ctx: StudyContext,
    seeds: list[int],
    methods: tuple[str, ...],
    variant: Callable[[str, str], str],
) -> list[Job]:
    """Per seed: the base arm, and per correction method its own collected batch, its labels
    and one arm ``variant(correction, update)`` per update method in ``methods``."""
    n = _episodes(cfg)
    strategy = _strategy(cfg, ctx.task)
    jobs: list[Job] = []
    for s in seeds:
        jobs.append(_base_arm(s, ctx))
        for c in CORRECTION_METHODS:
            # offline demos carry no base command and no button: zero-label (module docstring)
            st = "zero-label" if c == "offline" else strategy
            whole = _whole(cfg, ctx.task, n) if c == "delta" else 0
            jobs.append(_collect_job(f"collect-{c}-s{s}", s, c, n, whole, s + 1))
            lab = f"labels-{c}-s{s}"
            jobs.append(
                _labels_job(
                    lab,
                    f"@collect-{c}-s{s}.store",
                    st,
                    _lookahead(cfg),
                    s,
                    (f"collect-{c}-s{s}",),
                    modes=ALL_MODES,
                )
            )
            for m in methods:
                jobs.append(_train_arm(variant(c, m), s, m, lab, ctx, residual_options(st, lab)))
    return jobs


def plan_correction_method(cfg: AblationConfig, ctx: StudyContext, seeds: list[int]) -> list[Job]:
    """delta / takeover / offline: each collects its own batch, then the compliant residual."""
    return _per_correction_method(cfg, ctx, seeds, ("compliant-residual",), lambda c, m: c)


def plan_main_comparison(cfg: AblationConfig, ctx: StudyContext, seeds: list[int]) -> list[Job]:
    """{delta, takeover, offline} × every update method."""
    return _per_correction_method(cfg, ctx, seeds, UPDATE_METHODS, lambda c, m: f"{c}/{m}")


# ------------------------------------------------------------------------- control laws


def plan_tracking(cfg: AblationConfig, ctx: StudyContext, seeds: list[int]) -> list[Job]:
    """eq. 1 / eq. 2 × look-ahead off / estimated: a batch and a base arm per law; each arm
    evaluated under the law its corrections were collected with."""
    n = _episodes(cfg)
    strategy = _strategy(cfg, ctx.task)
    jobs: list[Job] = []
    for s in seeds:
        for law in ("eq1", "eq2"):
            jobs.append(_base_arm(s, ctx, law))
            jobs.append(
                _collect_job(
                    f"collect-{law}-s{s}", s, "delta", n, _whole(cfg, ctx.task, n), s + 1, law
                )
            )
        for v, (law, la) in TRACKING_VARIANTS.items():
            lab = f"labels-{law}-{'la-est' if la == 'auto' else 'la0'}-s{s}"
            if not any(j.name == lab for j in jobs):
                jobs.append(
                    _labels_job(
                        lab,
                        f"@collect-{law}-s{s}.store",
                        strategy,
                        la,
                        s,
                        (f"collect-{law}-s{s}",),
                        law=law,
                    )
                )
            jobs.append(
                _train_arm(
                    v,
                    s,
                    "compliant-residual",
                    lab,
                    ctx,
                    residual_options(strategy, lab),
                    law=law,
                    matched=f"base-{law}",
                )
            )
    return jobs


# ------------------------------------------------------------------------- DAgger rounds


def plan_batch_size(cfg: AblationConfig, ctx: StudyContext, seeds: list[int]) -> list[Job]:
    """One batch of ``episodes`` vs a 40% warm-up then ``rounds`` updates of 20% each, twice:
    ``small-batches`` trains each update as ``cumulative`` says (default: on every batch so
    far), ``small-batches-newest`` finetunes the last round's residual on the newest batch
    only, whatever ``cumulative`` says — the paper's small-batch arm, where catastrophic
    forgetting can happen (``DaggerConfig.finetune``). Both collect with the same seeds, so
    their first (warm-up) round is the same collection."""
    n = _episodes(cfg)
    small, first = max(1, round(0.2 * n)), max(1, round(0.4 * n))
    rounds = {"rounds": 1 + cfg.rounds, "batch_size": small, "warmup": first}
    finetune = {"cumulative": False, "finetune": True}
    arms = {
        "one-batch": ({"rounds": 1, "batch_size": n, "warmup": None}, {}),
        "small-batches": (rounds, {}),
        "small-batches-newest": (rounds, finetune),
    }
    jobs: list[Job] = []
    for s in seeds:
        jobs.append(_base_arm(s, ctx))
        for v, (a, how) in arms.items():
            params = {"arm": v, "matched": "base", "base": ctx.base}
            dagger = _dagger_params(cfg, ctx.task, s, **a) | how
            jobs.append(Job(f"{v}-s{s}", "dagger-eval", v, s, params | dagger))
    return jobs


def plan_multi_batch(cfg: AblationConfig, ctx: StudyContext, seeds: list[int]) -> list[Job]:
    """One DAgger run of ``rounds`` batches per seed; every round's residual evaluated."""
    n = _episodes(cfg)
    jobs: list[Job] = []
    for s in seeds:
        jobs.append(_base_arm(s, ctx))
        dj = f"dagger-s{s}"
        params = _dagger_params(cfg, ctx.task, s, rounds=cfg.rounds, batch_size=n, warmup=None)
        jobs.append(Job(dj, "dagger", "", s, params))
        for r, v in enumerate(study_variants(cfg.study, cfg.rounds)):
            jobs.append(
                Job(
                    f"{v}-s{s}",
                    "eval",
                    v,
                    s,
                    {
                        "arm": v,
                        "matched": "base",
                        "base": ctx.base,
                        "residual": f"@{dj}.models.{r}",
                        "law": None,
                    },
                    (dj,),
                )
            )
    return jobs


# ------------------------------------------------------------------------- curves over a level


def plan_correction_budget(cfg: AblationConfig, ctx: StudyContext, seeds: list[int]) -> list[Job]:
    """Success against the number of correction episodes: one delta store of the largest
    budget (the spec's store, else collected once from the base), labelled once; per seed the
    base arm and per budget k a compliant residual trained on the store's *first k* episodes
    (``max_episodes``), so the points are nested subsets and paired.

    A collected store has the task's whole-episode share (:func:`_whole`: 30% where the task
    decomposes whole-episode), spread evenly over it, so every prefix has its share too
    (:func:`crdagger.runtime.collect.is_whole_episode`). Until session 14 collection put them
    first and this study collected none: its residuals on whole-episode tasks trained only on
    button-held segments, with nothing to teach them when not to act (the paper's warning)."""
    budgets = cfg.levels()
    st = _strategy(cfg, ctx.task)
    jobs: list[Job] = []
    source, deps = ctx.corrections, ()
    if source is None:
        n = max(budgets)
        jobs.append(
            _collect_job(
                "collect-shared", cfg.seed, "delta", n, _whole(cfg, ctx.task, n), cfg.seed + 1
            )
        )
        source, deps = "@collect-shared.store", ("collect-shared",)
    lab = f"labels-{st}"
    jobs.append(_labels_job(lab, source, st, _lookahead(cfg), cfg.seed, deps, prefixes=budgets))
    for s in seeds:
        jobs.append(_base_arm(s, ctx))
        for k in budgets:
            opts = residual_options(st, lab)
            jobs.append(
                _train_arm(
                    budget_variant(k), s, "compliant-residual", lab, ctx, opts, max_episodes=k
                )
            )
    return jobs


def plan_base_quality(cfg: AblationConfig, ctx: StudyContext, seeds: list[int]) -> list[Job]:
    """Gain against base quality: a base per demo count d (``train-base-<d>``, the first d
    episodes of one demos store, the study base's architecture, the base's epochs:
    ``retrain_epochs``); per seed and base its own base arm (``base-demos-<d>``), a delta batch
    of ``episodes`` collected on it, and a compliant residual on that base trained on it
    (``demos-<d>``, matched with ``base-demos-<d>``). The demos: the spec's store, else the
    largest count of expert demos collected once. By default one base per level, trained with
    the study's seed: the repeats vary collection, residual training and evaluation. With
    ``base_per_seed`` each seed trains its own (``train-base-<d>-s<seed>``, with that seed), so
    the repeats also vary the base's training and a level rests on as many networks as seeds."""
    levels = cfg.levels()
    n = _episodes(cfg)
    st = _strategy(cfg, ctx.task)
    jobs: list[Job] = []
    demos, deps = ctx.demos, ()
    if demos is None:
        jobs.append(_collect_job("collect-demos", cfg.seed, "expert", max(levels), 0, cfg.seed + 1))
        demos, deps = "@collect-demos.store", ("collect-demos",)

    def base_job(d: int, s: int) -> str:
        return f"train-base-{d}-s{s}" if cfg.base_per_seed else f"train-base-{d}"

    for s in seeds if cfg.base_per_seed else [cfg.seed]:
        for d in levels:
            params = {"data": [demos], "max_episodes": d, "model": ctx.base_model}
            jobs.append(Job(base_job(d, s), "train-base", "", s, params, deps))
    for s in seeds:
        for d in levels:
            v, tb = base_quality_variant(d), base_job(d, s)
            base = f"@{tb}.model"
            arm = f"base-{v}"
            jobs.append(
                Job(
                    f"{arm}-s{s}",
                    "eval",
                    arm,
                    s,
                    {"arm": arm, "base": base, "residual": None, "law": None},
                    (tb,),
                )
            )
            col, lab = f"collect-{v}-s{s}", f"labels-{v}-s{s}"
            whole = _whole(cfg, ctx.task, n)
            jobs.append(_collect_job(col, s, "delta", n, whole, s + 1, policy=base, deps=(tb,)))
            jobs.append(_labels_job(lab, f"@{col}.store", st, _lookahead(cfg), s, (col,)))
            opts = residual_options(st, lab)
            jobs.append(
                _train_arm(
                    v, s, "compliant-residual", lab, ctx, opts, matched=arm, base=base, deps=(tb,)
                )
            )
    return jobs


PLANNERS: dict[str, Planner] = {
    "sampling": plan_sampling,
    "decomposition": plan_decomposition,
    "update-method": plan_update_method,
    "policy-head": plan_policy_head,
    "correction-method": plan_correction_method,
    "batch-size": plan_batch_size,
    "multi-batch": plan_multi_batch,
    "tracking": plan_tracking,
    "main-comparison": plan_main_comparison,
    "correction-budget": plan_correction_budget,
    "base-quality": plan_base_quality,
}


def plan_jobs(cfg: AblationConfig, ctx: StudyContext) -> list[Job]:
    """Every job of the study (pure: nothing runs, nothing is read)."""
    seeds = [cfg.seed + k for k in range(cfg.seeds)]
    jobs = _prune(PLANNERS[cfg.study](cfg, ctx, seeds), set(_selected(cfg)))
    return _with_images(jobs) if cfg.obs == "image" else jobs


IMAGE_COLLECTING_KINDS = ("collect", "dagger", "dagger-eval")
"""The job kinds that collect episodes: an image study's record the wrist camera."""


def _with_images(jobs: list[Job]) -> list[Job]:
    """An image study's jobs: every collection records the camera (``obs = "image"``, also
    the expert's demos and re-demonstrations, which no image base runs in), and every
    network trained from scratch is the base's image network (its ``model`` holds the base's
    ``image_shape``: :func:`resolve_context` reads it from the image base). Residuals and
    finetunes see the frames through the base they start from."""
    out = []
    for j in jobs:
        if "model" in j.params and not j.params["model"].get("image_shape"):
            raise SpecError(
                f"job {j.name} of an image study trains a network from scratch, but the base "
                "architecture it copies has no image_shape: the study base must be an image "
                "policy (`crdagger train --method base --obs image`)"
            )
        if j.kind in IMAGE_COLLECTING_KINDS:
            j = replace(j, params={**j.params, "obs": "image"})
        out.append(j)
    return out


def _prune(jobs: list[Job], keep: set[str]) -> list[Job]:
    """Drop unselected variants and the preparation only they needed. Base arms stay; one that
    evaluates a base made in the study (base-quality's, it has deps) only where a kept arm is
    matched with it."""
    matched = {j.params.get("matched") for j in jobs if j.is_arm and j.variant in keep}
    arms = [
        j
        for j in jobs
        if j.is_arm
        and (
            j.variant in keep
            or (j.variant.startswith("base") and (not j.deps or j.variant in matched))
        )
    ]
    need = {j.name for j in arms}
    by_name = {j.name: j for j in jobs}
    stack = [d for j in arms for d in j.deps]
    while stack:
        d = stack.pop()
        if d not in need:
            need.add(d)
            stack.extend(by_name[d].deps)
    return [j for j in jobs if j.name in need]


# ------------------------------------------------------------------------- inputs


def _needs(cfg: AblationConfig) -> tuple[bool, bool]:
    """(needs demos, needs a shared corrections store from the workspace)."""
    selected = _selected(cfg)
    demos = cfg.study in ("update-method", "main-comparison") and any(
        v.endswith("retrain") or v == FORCE_BASE for v in selected
    )
    collect = cfg.corrections == "collect" or (cfg.corrections is None and cfg.episodes is not None)
    if cfg.study == "base-quality":  # the spec's demos, else collected (enough for every level)
        return cfg.demos is not None, False
    if cfg.study == "correction-budget":  # the spec's store, else collected (the largest budget)
        return False, cfg.corrections not in (None, "collect")
    return demos, cfg.study in SHARED_STORE_STUDIES and not collect


def _latest_base(task: str, obs: str) -> Path:
    """The workspace's newest base that sees what the study's policies see (``obs``): an
    image study takes the newest image base, a low-dim one the newest low-dim base, so
    training one kind does not hide the other. None of that kind: the newest base of any
    kind (``_check_obs`` then says what is wrong with it and how to make the right one)."""
    from crdagger.policies.checkpoint import read_checkpoint

    for p in workspace.complete_models(task, "base"):
        try:
            image = read_checkpoint(p).model_config.get("image_shape") is not None
        except (OSError, ValueError):
            continue  # unreadable: not a candidate (an explicit [inputs] base gets the error)
        if image == (obs == "image"):
            return p
    return workspace.latest_model(task, "base")


def _check_obs(
    cfg: AblationConfig,
    task: str,
    base: str,
    image_shape: list[int] | None,
    stores: list[str | None],
) -> None:
    """The study's ``obs`` against what its inputs hold (SpecError naming the fix): an image
    study needs an image base and stores with the camera's frames at the base's size; a
    low-dim study refuses an image base (it would render the camera unasked, and the study
    would be recorded as low-dim)."""
    from crdagger.data.errors import StoreError
    from crdagger.data.store import EpisodeStore

    if cfg.obs == "lowdim":
        if image_shape is not None:
            raise SpecError(
                f"the study base {base} is an image policy (it sees the wrist camera): run the "
                f'study with --obs image (a spec: obs = "image"), or give a low-dim base (a '
                f"spec's [inputs] base; by default the study takes the workspace's newest "
                f"low-dim base, and {task} has none: `crdagger train --method base --task {task}`)"
            )
        return
    if image_shape is None:
        raise SpecError(
            f"--obs image needs an image base, and {base} is a low-dim policy (its checkpoint "
            "has no image_shape): collect demos with the camera and train one, `crdagger "
            f"collect --mode expert --task {task} --episodes 150 --obs image` then `crdagger "
            f"train --method base --task {task} --obs image` (the study takes the workspace's "
            "newest image base), or give one with [inputs] base"
        )
    for path in stores:
        if path is None:
            continue
        try:
            shape = EpisodeStore.open(path).image_shape
        except StoreError as e:
            raise SpecError(f"--obs image: {e}") from None
        if shape is None:
            raise SpecError(
                f"--obs image: store {path} has no image stream (it was collected without the "
                f"camera): collect it again with `crdagger collect ... --obs image`, or let the "
                "study collect a fresh batch (--episodes N)"
            )
        if list(shape) != list(image_shape):
            raise SpecError(
                f"--obs image: store {path} holds {tuple(shape)} frames, the base sees "
                f"{tuple(image_shape)}: collect the store with the base's camera"
            )


def resolve_context(cfg: AblationConfig, directory: Path) -> StudyContext:
    """Resolve the inputs (default: the workspace's latest) and check them against the
    study's ``obs``; :class:`MissingStepError` names the step to run when one is missing,
    :class:`SpecError` an input the study cannot use."""
    from crdagger.policies.checkpoint import CheckpointError, read_checkpoint

    task = cfg.task or workspace.default_task()
    hint = f" (or `crdagger pipeline --task {task}`, which makes demos, a base and corrections)"

    def existing(p: str | None, what: str, latest: Callable[[], Path]) -> str:
        if p is None:
            try:
                return str(latest().resolve())
            except workspace.MissingStepError as e:
                raise workspace.MissingStepError(f"{e}{hint}") from None
        path = Path(p).resolve()
        if not path.exists():
            raise workspace.MissingStepError(f"{what} {path} does not exist{hint}")
        return str(path)

    own_bases = cfg.study == "base-quality" and cfg.base is None and cfg.obs == "lowdim"
    if own_bases and not workspace.complete_models(task, "base"):
        # base-quality trains every base it measures; with none in the workspace to copy the
        # architecture of, they have the default one (what `crdagger train --method base` builds)
        base: str | None = None
    else:
        base = existing(cfg.base, "base checkpoint", lambda: _latest_base(task, cfg.obs))
    needs_demos, needs_corr = _needs(cfg)
    demos = (
        existing(cfg.demos, "demos store", lambda: workspace.latest_store(task, "demos"))
        if needs_demos
        else None
    )
    corr = (
        existing(
            cfg.corrections,
            "corrections store",
            lambda: workspace.latest_store(task, "corrections"),
        )
        if needs_corr
        else None
    )
    try:
        base_config = {} if base is None else read_checkpoint(base).model_config
    except CheckpointError as e:
        raise SpecError(f"the study base: {e}") from None
    if base is not None:
        _check_obs(cfg, task, base, base_config.get("image_shape"), [demos, corr])
    model: dict[str, Any] = {}
    if needs_demos or cfg.study == "base-quality":  # a new network: the base's architecture
        model = {k: v for k, v in base_config.items() if k != "obs_dim"}
    return StudyContext(
        task=task,
        directory=str(directory.resolve()),
        base=base,
        demos=demos,
        corrections=corr,
        base_model=model,
    )
