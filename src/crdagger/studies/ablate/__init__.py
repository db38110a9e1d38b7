"""``crdagger ablate``: the paper's ablations (§5.3–§5.5, Appendix) as variant × seed sweeps.

A study is planned as a small graph of *jobs*, each one MLflow child run of the study's parent
run (created in the driver before any worker starts):

* preparation jobs — ``collect`` (correction episodes from the base), ``labels`` (a labelled
  copy of a store: decomposition strategy + look-ahead; a copy, so variants that need different
  labels never write into the same store), ``dagger`` (rounds of collection + training),
  ``train-base`` (a base from scratch on the first k demos: base-quality);
* arm jobs — one per variant × seed (``train-eval``: train the variant, evaluate it;
  ``eval``: evaluate a model made earlier; ``dagger-eval``: run DAgger rounds, evaluate the
  last model) and the *matched base arm* per seed (``base-s<k>``).

Every arm of repeat ``k`` is evaluated with ``EvalConfig(seed=seed + k)`` on the task's fixed
test cases, so all arms of a repeat meet the same cases, perception biases and noise. A job
starts as soon as its inputs exist; finished jobs are recorded in
``data/ablations/<study>-<task>-<stamp>/state.json`` (outputs: stores, checkpoints, results) and
``--resume`` reruns only the jobs that did not finish (FINISHED child run *and* recorded
outputs), on the base, demos and corrections the study started from (``state.json``'s
``inputs``), not on newer ones collected since. At the end a summary table, the per-seed
table and a stage-wise success plot with Wilson intervals go to ``reports/ablate-<study>/<task>/`` and into the parent run's artifacts;
``crdagger report ablation <study>`` adds the paired comparison (each arm vs its matched base on
the same rollouts, :mod:`crdagger.reports.ablation`). An image study (``--obs image``: the wrist
camera, over an image base) is kept apart: ``<study>-<task>-image-<stamp>``, its own resume and
``reports/ablate-<study>/<task>-image/``.

The studies (variants; what is shared; what differs):

``sampling``  uniform / around-onset / post-onset — one corrections store, one base; only the
    residual's sample weights differ (4x over the sampler window, :mod:`crdagger.data.samplers`).
``decomposition``  zero-label / whole-episode — the same store labelled both ways; it must hold
    whole-episode episodes (a collected batch gets 30%, the paper's 15 of 50).
``update-method``  compliant-residual, residual, retrain (demos + corrections, from scratch, the
    base's architecture), finetune, finetune-kl, residual-no-base-action (the residual without
    force and without the base command in its pose input), force-base (the base with force
    input: the base's network plus the wrench window, from scratch on the demos alone) — one
    store.
``policy-head``  mlp / gaussian / flow heads of the compliant residual — one store.
``correction-method``  delta / takeover / offline (observe-then-collect) — each arm collects its
    own batch from the same base, then trains the compliant residual. Offline demos are fresh
    *expert* episodes: there is no base command under them and no button, so decomposing them
    against their own reference gives only the expert's tracking error, and the code labels them
    with the zero-label strategy (all frames, zero residual). The residual then has nothing to
    learn and behaves like the base — a known limitation of pairing observe-then-collect with a
    residual; the paper pairs it with retrain/finetune, which ``main-comparison`` covers (retrain
    and finetune learn offline demos' own ``pose_ref`` as the action label).
``batch-size``  one batch of ``episodes`` (50) vs a warm-up of 40% (20) then ``rounds`` (3)
    updates of 20% (10) each, via :func:`crdagger.studies.dagger.run_dagger`, in two arms.
    ``small-batches`` retrains each update on every batch so far by default (``cumulative =
    true``: the same data and epochs as the one-batch arm, only its collection differs: the
    later batches are collected with the intermediate residual running).
    ``small-batches-newest`` finetunes the previous round's residual on the newest batch only,
    whatever ``cumulative`` says — the paper's small-batch arm, where catastrophic forgetting
    can happen (``DaggerConfig.finetune``).
``multi-batch``  1, 2, 3 batches of ``episodes``: one DAgger run of ``rounds`` rounds per seed,
    every round's residual evaluated.
``tracking``  eq. 1 vs eq. 2 × look-ahead off (0 ms) / on (the latency estimated from the
    store) — the intention-misinterpretation study, default task gear-insert: corrections are
    collected under each control law (``RuntimeConfig(admittance=AdmittanceConfig(law=...))``
    carried by ``CollectConfig.runtime``), decomposed with both look-aheads, trained, and
    evaluated under the law they were collected with, beside a base arm under that law.
``main-comparison``  the paper's Fig. "Results": {delta, takeover, offline} ×
    {compliant-residual, residual, retrain, finetune, finetune-kl}.
``correction-budget``  10 / 20 / 30 / 50 / 100 correction episodes (``budgets``): one delta
    store of the largest budget, a compliant residual per budget on its *first k* episodes
    (``TrainRequest.max_episodes``: nested subsets, so the points are paired); the report adds
    ``curve.png`` (Wilson bands) and the budget at which the gain reaches 80% of its largest.
``base-quality``  bases trained on the first 20 / 50 / 150 of one demos store (``base_demos``;
    the study base's architecture, ``retrain_epochs``), each with its own base arm, a delta
    batch of ``episodes`` collected on it and a compliant residual over it; the report adds
    the gain against base success and the base success below which the residual stops helping
    (:mod:`crdagger.reports.ablation_curves`).

The package, one module per part (a new study kind is a planner, perhaps a job kind, and its
variant names in :func:`crdagger.studies.specs.study_variants`):

* :mod:`~crdagger.studies.ablate.plans` — one planner per study kind (config -> jobs; pure) and
  the inputs every job sees;
* :mod:`~crdagger.studies.ablate.jobs` — the job kinds (what one child run does);
* :mod:`~crdagger.studies.ablate.driver` — :func:`run_ablation`: scheduling on an executor,
  ``state.json`` and resume, the report (tables from :mod:`crdagger.reports.ablation_summary`).
"""

from crdagger.studies.ablate.driver import (
    AblationResult,
    AblationState,
    arm_evals,
    latest_state,
    level_arms,
    report_dir,
    run_ablation,
)
from crdagger.studies.ablate.jobs import JOB_KINDS, run_job
from crdagger.studies.ablate.plans import PLANNERS, Job, StudyContext, plan_jobs, resolve_context
from crdagger.studies.specs import study_variants

__all__ = [
    "JOB_KINDS",
    "PLANNERS",
    "AblationResult",
    "AblationState",
    "Job",
    "StudyContext",
    "arm_evals",
    "latest_state",
    "level_arms",
    "plan_jobs",
    "report_dir",
    "resolve_context",
    "run_ablation",
    "run_job",
    "study_variants",
]
