"""Ablation configurations and the TOML specs under ``experiments/`` that describe them.

One :class:`AblationConfig` says everything ``crdagger ablate`` runs: which study, on which task,
how many seeds, the sizes (correction batch, evaluation rollouts, epochs) and the inputs (base
checkpoint, demos, corrections; default: the workspace's latest). A spec file is the same thing in
TOML (``tomllib``), with the fields grouped into sections::

    study = "sampling"              # required: one of STUDIES
    description = "free text"       # ignored by the runner
    task = "book-flip"              # default: the workspace's task
    seeds = 3                       # training/evaluation seeds seed, seed+1, ...
    seed = 0
    workers = 1
    executor = "local"              # local | ray
    ray_address = "head-node:6379"  # executor = "ray" only: join a running cluster
    variants = ["uniform", "post-onset"]   # a subset of the study's variants (default: all)
    cumulative = true               # batch-size / multi-batch: train each round on all rounds
    obs = "image"                   # lowdim (default) | image: the wrist camera (issue 15)

    [inputs]                        # default: the workspace's latest of each
    base = "data/models/book-flip/base-..."
    demos = "data/stores/book-flip/demos-....zarr"
    corrections = "collect"         # a store path, or "collect" a fresh shared batch

    [sizes]
    episodes = 50                   # correction batch (per round for the DAgger studies)
    whole_episode = 15              # whole-episode corrections in a collected delta batch
    eval_episodes = 20              # rollouts per arm (default: the task's test cases)
    episode_s = 12.0                # cap on every episode's duration (smoke runs only)
    rounds = 3                      # multi-batch: batches; batch-size: updates after warm-up
    budgets = [10, 20, 30, 50, 100] # correction-budget: correction episodes per point
    base_demos = [20, 50, 150]      # base-quality: demos each base is trained on

    [train]
    residual_epochs = 60
    retrain_epochs = 100
    finetune_epochs = 30
    batch_size = 128
    max_steps = 2000
    kl_weight = 1.0
    strategy = "zero-label"        # default: the task's (zero-label for book-flip)
    lookahead_ms = 100             # labels' look-ahead Δt (eq. 3; default: estimated, "auto")
    base_per_seed = true           # base-quality: each seed trains its own base per level

Unknown keys, sections and wrongly typed values are refused with the key's name and the valid
ones, before anything runs.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from crdagger.runtime.episode import OBS_KINDS  # what a study's policies may see

STUDIES: tuple[str, ...] = (
    "sampling",
    "decomposition",
    "update-method",
    "policy-head",
    "correction-method",
    "batch-size",
    "multi-batch",
    "tracking",
    "main-comparison",
    "correction-budget",
    "base-quality",
)
EXECUTORS = ("local", "ray")

# The variants of each study, by name (what a spec's ``variants`` may list; the planners in
# :mod:`crdagger.studies.ablate.plans` say what each one runs).
CORRECTION_METHODS = ("delta", "takeover", "offline")
UPDATE_METHODS = ("compliant-residual", "residual", "retrain", "finetune", "finetune-kl")
# Update-method arms that are a method with one residual option set: variant -> (method,
# options). The contact-blind residual (issue 13): no force and no base command in its input.
UPDATE_VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "residual-no-base-action": ("residual", {"base_action": False}),
}
FORCE_BASE = "force-base"
"""The update-method arm of the paper's extra belt baseline (issue 13): a new base of the study
base's architecture with the contact-wrench window in its observation (``crdagger train
--method base --obs-force``), trained on the base's demos alone (no corrections). Named so that
it does not start with ``base``: that prefix marks the arms every variant is paired against."""
TRACKING_VARIANTS = {
    "eq1": ("eq1", 0.0),
    "eq1-lookahead": ("eq1", "auto"),
    "eq2": ("eq2", 0.0),
    "eq2-lookahead": ("eq2", "auto"),
}
"""tracking: variant -> (control law, labels' look-ahead: 0 ms or estimated from the store)."""
DEFAULT_BUDGETS = (10, 20, 30, 50, 100)
"""correction-budget: correction episodes per point (the paper used 50 to 100)."""
DEFAULT_BASE_DEMOS = (20, 50, 150)
"""base-quality: the demos each base is trained on (so its success spans a range)."""


def budget_variant(k: int) -> str:
    return f"{k}-episodes"


def base_quality_variant(demos: int) -> str:
    """The residual arm on the base trained on ``demos`` demos (its base arm: ``base-`` + it)."""
    return f"demos-{demos}"


def study_variants(
    study: str, rounds: int = 3, levels: tuple[int, ...] | list[int] | None = None
) -> tuple[str, ...]:
    """The variants of ``study`` (``rounds``: multi-batch's number of batches; ``levels``:
    correction-budget's budgets or base-quality's demo counts, None: the defaults)."""
    from crdagger.data.samplers import SAMPLER_KINDS
    from crdagger.policies.residual import HEADS

    return {
        "sampling": tuple(SAMPLER_KINDS),
        "decomposition": ("zero-label", "whole-episode"),
        "update-method": (*UPDATE_METHODS, *UPDATE_VARIANTS, FORCE_BASE),
        "policy-head": tuple(HEADS),
        "correction-method": CORRECTION_METHODS,
        "batch-size": ("one-batch", "small-batches", "small-batches-newest"),
        "multi-batch": tuple(
            f"{r}-batch" if r == 1 else f"{r}-batches" for r in range(1, rounds + 1)
        ),
        "tracking": tuple(TRACKING_VARIANTS),
        "main-comparison": tuple(f"{c}/{m}" for c in CORRECTION_METHODS for m in UPDATE_METHODS),
        "correction-budget": tuple(map(budget_variant, levels or DEFAULT_BUDGETS)),
        "base-quality": tuple(map(base_quality_variant, levels or DEFAULT_BASE_DEMOS)),
    }[study]


class SpecError(ValueError):
    """A spec file or an ablation option is invalid; the message names the key and the fix."""


@dataclass
class AblationConfig:
    """Attributes:
    study: which ablation (:data:`STUDIES`).
    task: the task (None: the workspace's default task).
    seeds: repeats; seed ``seed + k`` seeds the k-th repeat's training, collection and the
        evaluation of *every* arm of that repeat (so all arms of a repeat meet the same cases,
        noise and perception biases).
    seed: the first seed.
    variants: a subset of the study's variants (None: all).
    workers: concurrent child runs.
    executor: ``local`` (a process pool; inline when ``workers == 1``) or ``ray``.
    ray_address: with ``executor = "ray"``, the running cluster to join (``host:port`` of its
        head, as ``ray.init(address=...)`` takes it; None: ``RAY_ADDRESS``, else a local Ray
        of ``workers`` CPUs started here).
    cumulative: DAgger studies: train each round's residual on every round's corrections (True)
        or on the newest batch only (False).
    base, demos, corrections: inputs (None: the workspace's latest; ``corrections =
        "collect"``: collect a fresh shared batch from the base).
    episodes: correction episodes (a shared batch, a per-method batch, or per DAgger round;
        None: the paper's 50). For the studies that share one corrections store, setting it
        collects a fresh batch of that size instead of using the latest store.
    whole_episode: whole-episode corrections in a collected delta batch (None: the paper's
        rule: 30% for tasks decomposed with the whole-episode strategy, else 0).
    eval_episodes: rollouts per arm (None: one per test case of the task).
    episode_s: cap on each episode's duration [s] (None: the task's); for smoke runs only — a
        capped episode usually cannot finish the task.
    rounds: multi-batch: number of batches; batch-size: updates after the warm-up batch.
    budgets: correction-budget: the correction episodes of each point, trained on the first
        k episodes of one store (None: :data:`DEFAULT_BUDGETS`).
    base_demos: base-quality: the demos each base is trained on, the first k of one demos
        store (None: :data:`DEFAULT_BASE_DEMOS`).
    base_per_seed: base-quality: train each level's base once per seed (with that seed), so
        the repeats also vary the base's own training; False: one base per level, trained
        with ``seed``, shared by every repeat (cheaper; a level's result then rests on one
        network).
    residual_epochs, retrain_epochs, finetune_epochs: epochs per update method family (None:
        the task's measured sizes, :class:`~crdagger.sim.tasks.base.TrainingDefaults` —
        the residual's, the base's for retraining from scratch — and 30 for finetuning).
    batch_size, max_steps: fit overrides (None: :class:`~crdagger.training.fit.FitConfig`'s).
    kl_weight: finetune-kl's regulariser weight.
    strategy: decomposition strategy of the studies that do not vary it (None: the task's, as
        the paper's Appendix: zero-label for book-flip, whole-episode elsewhere).
    lookahead_ms: the labels' look-ahead Δt of eq. 3 [ms] for the studies that do not vary it
        (None: estimated from the store's correction-free frames). The residual is executed
        that far ahead (see :mod:`crdagger.runtime.stack`).
    obs: ``lowdim`` (the task's pose estimates) or ``image`` (also the wrist camera): an image
        study needs an image base (``crdagger train --method base --obs image``) and stores
        with the camera's frames; every collection of the study records the camera, and the
        networks it trains from scratch (retrain, base-quality's bases) take the base's image
        architecture. Its directory, report and findings rows are kept apart from the low-dim
        study's (``<study>-<task>-image-<stamp>``, ``reports/ablate-<study>/<task>-image/``).
    description: free text (from the spec file).
    """

    study: str
    task: str | None = None
    seeds: int = 1
    seed: int = 0
    variants: list[str] | None = None
    workers: int = 1
    executor: str = "local"
    ray_address: str | None = None
    cumulative: bool = True
    base: str | None = None
    demos: str | None = None
    corrections: str | None = None
    episodes: int | None = None
    whole_episode: int | None = None
    eval_episodes: int | None = None
    episode_s: float | None = None
    rounds: int = 3
    budgets: list[int] | None = None
    base_demos: list[int] | None = None
    base_per_seed: bool = False
    residual_epochs: int | None = None
    retrain_epochs: int | None = None
    finetune_epochs: int = 30
    batch_size: int | None = None
    max_steps: int | None = None
    kl_weight: float = 1.0
    strategy: str | None = None
    lookahead_ms: float | None = None
    obs: str = "lowdim"
    description: str = ""
    spec_file: str | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if self.study not in STUDIES:
            raise SpecError(f"unknown ablation {self.study!r}; valid: {', '.join(STUDIES)}")
        if self.executor not in EXECUTORS:
            raise SpecError(
                f"executor must be one of {', '.join(EXECUTORS)}, got {self.executor!r}"
            )
        if self.ray_address is not None and self.executor != "ray":
            raise SpecError(f'ray_address needs executor = "ray", got executor {self.executor!r}')
        for k in ("seeds", "workers", "rounds", "finetune_epochs"):
            if getattr(self, k) < 1:
                raise SpecError(f"{k} must be >= 1, got {getattr(self, k)}")
        for k in (
            "episodes",
            "eval_episodes",
            "batch_size",
            "max_steps",
            "residual_epochs",
            "retrain_epochs",
        ):
            v = getattr(self, k)
            if v is not None and v < 1:
                raise SpecError(f"{k} must be >= 1, got {v}")
        if self.whole_episode is not None and self.whole_episode < 0:
            raise SpecError(f"whole_episode must be >= 0, got {self.whole_episode}")
        if self.episode_s is not None and not (
            math.isfinite(self.episode_s) and self.episode_s > 0
        ):
            raise SpecError(f"episode_s must be > 0, got {self.episode_s}")
        if self.obs not in OBS_KINDS:
            raise SpecError(f"obs must be one of {', '.join(OBS_KINDS)}, got {self.obs!r}")
        if self.strategy not in (None, "zero-label", "whole-episode"):
            raise SpecError(f"strategy must be zero-label or whole-episode, got {self.strategy!r}")
        if self.lookahead_ms is not None and not (
            math.isfinite(self.lookahead_ms) and 0 <= self.lookahead_ms <= 1000
        ):
            raise SpecError(f"lookahead_ms must be in [0, 1000] ms, got {self.lookahead_ms}")
        if not (math.isfinite(self.kl_weight) and self.kl_weight >= 0):
            raise SpecError(f"kl_weight must be >= 0, got {self.kl_weight}")
        for k in ("budgets", "base_demos"):
            v = getattr(self, k)
            if v is not None:
                if not v or any(x < 1 for x in v) or sorted(set(v)) != list(v):
                    raise SpecError(f"{k} must be increasing numbers >= 1, got {v}")
                setattr(self, k, [int(x) for x in v])
        if self.base_per_seed and self.study != "base-quality":
            raise SpecError(
                f"base_per_seed applies to the base-quality study only, not {self.study!r}"
            )
        if self.variants is not None:
            valid = study_variants(self.study, self.rounds, self.levels())
            bad = [v for v in self.variants if v not in valid]
            if bad or not self.variants:
                raise SpecError(
                    f"unknown variant(s) {', '.join(map(repr, bad)) or '(none given)'} for the "
                    f"{self.study} ablation; valid: {', '.join(valid)}"
                )

    def levels(self) -> list[int] | None:
        """correction-budget's budgets or base-quality's demo counts (their defaults where
        unset); None for the other studies."""
        if self.study == "correction-budget":
            return list(self.budgets or DEFAULT_BUDGETS)
        if self.study == "base-quality":
            return list(self.base_demos or DEFAULT_BASE_DEMOS)
        return None

    def identity(self) -> dict[str, Any]:
        """What must match for ``--resume`` to continue a study (not how it is executed)."""
        d = asdict(self)
        for k in ("workers", "executor", "ray_address", "description", "spec_file"):
            d.pop(k)
        return d


# section -> key -> (accepted python types, description for errors)
_TOP = {
    "study": (str,),
    "description": (str,),
    "task": (str,),
    "seeds": (int,),
    "seed": (int,),
    "workers": (int,),
    "executor": (str,),
    "ray_address": (str,),
    "variants": (list,),
    "cumulative": (bool,),
    "obs": (str,),
}
SECTIONS: dict[str, dict[str, tuple[type, ...]]] = {
    "inputs": {"base": (str,), "demos": (str,), "corrections": (str,)},
    "sizes": {
        "episodes": (int,),
        "whole_episode": (int,),
        "eval_episodes": (int,),
        "episode_s": (int, float),
        "rounds": (int,),
        "budgets": (list,),
        "base_demos": (list,),
    },
    "train": {
        "residual_epochs": (int,),
        "retrain_epochs": (int,),
        "finetune_epochs": (int,),
        "batch_size": (int,),
        "max_steps": (int,),
        "kl_weight": (int, float),
        "strategy": (str,),
        "lookahead_ms": (int, float),
        "base_per_seed": (bool,),
    },
}


def _check_type(where: str, value: Any, types: tuple[type, ...]) -> Any:
    # bool is an int in Python: refuse it where a number is meant, and the reverse.
    ok = isinstance(value, types) and not (isinstance(value, bool) and bool not in types)
    if not ok:
        names = " or ".join(t.__name__ for t in types)
        raise SpecError(f"{where} must be a {names}, got {value!r} ({type(value).__name__})")
    if isinstance(value, list):
        # variants name arms; budgets and base_demos count episodes
        kind, what = (str, "strings") if where.endswith("variants") else (int, "integers")
        if not all(isinstance(v, kind) and not isinstance(v, bool) for v in value):
            raise SpecError(f"{where} must be a list of {what}, got {value!r}")
    return float(value) if float in types and not isinstance(value, bool) else value


def parse_spec(doc: dict[str, Any], source: str = "<spec>") -> dict[str, Any]:
    """A parsed TOML document -> :class:`AblationConfig` keyword arguments (validated keys)."""
    valid_top = [*_TOP, *(f"[{s}]" for s in SECTIONS)]
    out: dict[str, Any] = {}
    for key, value in doc.items():
        if key in SECTIONS:
            if not isinstance(value, dict):
                raise SpecError(f"{source}: [{key}] must be a table (a [{key}] section)")
            valid = SECTIONS[key]
            for k, v in value.items():
                if k not in valid:
                    raise SpecError(
                        f"{source}: unknown key {key}.{k!s}; valid keys in [{key}]: {', '.join(valid)}"
                    )
                out[k] = _check_type(f"{source}: {key}.{k}", v, valid[k])
        elif key in _TOP:
            out[key] = _check_type(f"{source}: {key}", value, _TOP[key])
        else:
            where = next((s for s, keys in SECTIONS.items() if key in keys), None)
            hint = f" (it belongs in the [{where}] section)" if where else ""
            raise SpecError(f"{source}: unknown key {key!r}{hint}; valid: {', '.join(valid_top)}")
    if "study" not in out:
        raise SpecError(f"{source}: missing key 'study' (one of {', '.join(STUDIES)})")
    return out


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file as a dict; unreadable, non-UTF-8 (TOML is UTF-8 by definition) or invalid
    TOML raises :class:`SpecError` naming the file."""
    p = Path(path)
    try:
        text = p.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise SpecError(f"spec file {p} does not exist") from None
    except OSError as e:
        raise SpecError(f"cannot read spec file {p}: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise SpecError(
            f"{p}: not valid TOML: byte {e.start} is not UTF-8 (0x{e.object[e.start]:02x}); "
            "save the file as UTF-8"
        ) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"{p}: not valid TOML: {e}") from None


def load_spec(path: str | Path, **overrides: Any) -> AblationConfig:
    """Read and validate a spec file; ``overrides`` (the command line's explicit options, None
    values ignored) replace its values."""
    p = Path(path)
    if not p.is_file():
        raise SpecError(f"spec file {p} does not exist")
    kw = parse_spec(read_toml(p), str(p))
    kw.update({k: v for k, v in overrides.items() if v is not None})
    return AblationConfig(**kw, spec_file=str(p))


def config_fields() -> list[str]:
    return [f.name for f in fields(AblationConfig)]
