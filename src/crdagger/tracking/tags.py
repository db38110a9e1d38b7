"""Tag names crdagger writes on runs, so lineage can be queried with plain MLflow filters.

Every name lives under ``crdagger.``; MLflow's own tags (``mlflow.parentRunId``,
``mlflow.runName``) are used where MLflow already has the concept. In a search filter, quote
dotted names with backticks: ``tags.`crdagger.step` = 'train'``.

Identity (set by the command that opens the run)
    ``crdagger.step``      what the run did: collect | decompose | train | eval | report | dagger |
                           ablate | pipeline (a parent run carries its study's step; its children
                           the kind of step they are: a pipeline's "eval-base" step is an eval)
    ``crdagger.task``      the task name (``gear-insert``, ``book-flip``, ...)
    ``crdagger.role``      ``parent`` on a study/pipeline parent run (set by ``Tracker.parent``)
    ``crdagger.study``     on a parent and all its children: the study name
    ``crdagger.variant``   on a study child: the variant name (``post-onset``, ``retrain``, ...)
    ``crdagger.seed``      on a study child: the seed
    ``crdagger.round``     on a DAgger round's collect and train runs: the round (0, 1, ...)
    ``crdagger.parent_step`` on a child: the ``crdagger.step`` of its parent (copied when the
                           child opens, so ``runs list`` can group without a join)

Lineage (outputs on the producing run, inputs on the consuming run; paths are absolute)
    ``crdagger.output.dataset``         store this run wrote (collect, decompose --out)
    ``crdagger.output.dataset_digest``  its digest
    ``crdagger.output.model``           checkpoint directory this run wrote (train)
    ``crdagger.output.report``          report directory/file this run wrote (report)
    ``crdagger.input.model``            checkpoint this run used (eval; finetune's base model)
    ``crdagger.input.model_run``        run id that produced that checkpoint, when known
    datasets a run read are MLflow dataset inputs (``RunHandle.log_dataset``: name, digest,
    source = the store's absolute path, context training | evaluation); the run that produced
    one is found by ``crdagger.output.dataset`` = that path (``crdagger runs show`` does this).

Failure and recovery
    ``crdagger.error``       ``ExceptionType: message`` of a FAILED/KILLED run
    ``crdagger.pid``, ``crdagger.host``  the process that opened the run: a RUNNING run whose
                             process is gone is marked KILLED when a command next opens the store
    ``crdagger.pending_id``  on a run replayed by ``crdagger runs sync``: the pending record's id
                             (makes sync idempotent)
"""

from __future__ import annotations

STEP = "crdagger.step"
TASK = "crdagger.task"
ROLE = "crdagger.role"
STUDY = "crdagger.study"
VARIANT = "crdagger.variant"
SEED = "crdagger.seed"
ROUND = "crdagger.round"
PARENT_STEP = "crdagger.parent_step"

OUTPUT_DATASET = "crdagger.output.dataset"
OUTPUT_DATASET_DIGEST = "crdagger.output.dataset_digest"
OUTPUT_MODEL = "crdagger.output.model"
OUTPUT_REPORT = "crdagger.output.report"
INPUT_MODEL = "crdagger.input.model"
INPUT_MODEL_RUN = "crdagger.input.model_run"

ERROR = "crdagger.error"
PID = "crdagger.pid"
HOST = "crdagger.host"
PENDING_ID = "crdagger.pending_id"

# MLflow's own names (mlflow.utils.mlflow_tags), repeated here so callers never import mlflow.
MLFLOW_PARENT_RUN_ID = "mlflow.parentRunId"
MLFLOW_RUN_NAME = "mlflow.runName"

# Input tag on a logged dataset: MLflow's context key, and the full digest (MLflow caps the
# dataset digest column at 36 characters).
DATASET_CONTEXT = "mlflow.data.context"
DATASET_FULL_DIGEST = "crdagger.digest"

OUTPUT_KINDS = {
    "dataset": OUTPUT_DATASET,
    "model": OUTPUT_MODEL,
    "report": OUTPUT_REPORT,
}
