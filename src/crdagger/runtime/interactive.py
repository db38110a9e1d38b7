"""Interactive collection: a person corrects (or demonstrates) through an input device.

The loop of :func:`crdagger.runtime.collect.collect` with a person instead of the simulated
human: the same cases (:func:`~crdagger.runtime.collect.plan_cases`), the same policies, the
same :func:`~crdagger.runtime.episode.run_episode`, paced at real time by the
:class:`~crdagger.human.interactive.InteractiveHuman`. Modes:

- ``delta`` / ``takeover``: the policy runs and the person corrects it (Space toggles the
  button; in take-over the runtime clears the plan and zeroes the stiffness while it is held);
- ``offline``: the policy is rolled out alone (without the window, as fast as it runs) to find
  the cases where it fails, then the person demonstrates from each failed case on a
  :class:`~crdagger.human.interactive.FollowPolicy` (Enter ends a demonstration).

Each kept episode is stored as it ends with ``extra["correction_source"] = "person"`` and
``extra["input_device"]``; a discarded one (Delete) is not stored at all; closing the window
discards the episode in progress and ends the collection.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

from crdagger.runtime.collect import CollectConfig, CollectSummary, offline_plan, plan_cases
from crdagger.runtime.episode import EpisodeRecording, run_episode
from crdagger.runtime.policies import PolicyFactory
from crdagger.sim.tasks.base import Task

INTERACTIVE_MODES = ("delta", "takeover", "offline")


@dataclass
class InteractiveSummary:
    """What an interactive collection did: the stored episodes' summary, their ids, how many
    episodes the person discarded, and the real-time factor samples (~0.5 s windows)."""

    summary: CollectSummary
    ids: list[int] = field(default_factory=list)
    discarded: int = 0
    closed: bool = False
    rtf: list[float] = field(default_factory=list)


def collect_interactive(
    task: Task,
    cfg: CollectConfig,
    path,
    make_device: Callable,
    viewer: bool = True,
    on_episode: Callable[[int, EpisodeRecording], None] | None = None,
) -> InteractiveSummary:
    """Collect ``cfg.episodes`` episodes of ``cfg.mode`` with a person into the store at
    ``path`` (created, or appended to).

    ``make_device(keys, session)`` builds the input device from the viewer's
    :class:`~crdagger.human.devices.Keys` and :class:`~crdagger.human.interactive.ViewerSession`
    (``None`` with ``viewer=False``: the same loop without a window, for scripted devices).
    """
    import time

    from crdagger import workspace
    from crdagger.human.cues import cue_for
    from crdagger.human.devices import Keys
    from crdagger.human.interactive import (
        FollowPolicy,
        InteractiveHuman,
        PersonPolicy,
        ViewerSession,
    )

    if cfg.mode not in INTERACTIVE_MODES:
        raise ValueError(
            f"interactive collection runs {', '.join(INTERACTIVE_MODES)}, not {cfg.mode!r}"
        )
    if cfg.whole_episode:
        raise ValueError("--whole-episode is the simulated human's; a person presses the button")
    caps = cue_for(task).human  # the simulated human's safety cap and hand damping
    keys = Keys()
    session = ViewerSession(keys) if viewer else None
    device = make_device(keys, session)
    summary = CollectSummary(stages=task.stages)
    out = InteractiveSummary(summary=summary)
    t0 = time.perf_counter()
    try:
        with workspace.store_session(path, task.name) as writer:
            cfg = replace(cfg, first_episode=len(writer.store))
            factory = PolicyFactory(task, cfg.spec)
            if cfg.mode == "offline":
                plan = offline_plan(task, cfg, factory, summary, None)
            else:
                plan = plan_cases(task, cfg)
            for i, (case, seed) in enumerate(plan):
                policy = FollowPolicy() if cfg.mode == "offline" else factory(case, seed)
                physics = task.make_physics(case, servo=cfg.runtime.servo)
                human = InteractiveHuman(
                    device,
                    keys,
                    session,
                    caps,
                    mode="takeover" if cfg.mode == "takeover" else "delta",
                    task=task,
                    policy=policy,
                    label=f"{i + 1}/{len(plan)} {cfg.mode}",
                )
                rec = run_episode(
                    task,
                    case,
                    PersonPolicy(policy, keys, session),
                    seed=seed,
                    human=human,
                    config=cfg.runtime,
                    mode=cfg.mode,
                    physics=physics,
                )
                out.rtf.extend(human.rtf_samples)
                closed = session is not None and not session.running
                if keys.discard or closed:
                    out.discarded += 1
                    out.closed = closed
                    if closed:
                        break
                    continue
                rec.meta["policy"] = "person" if cfg.mode == "offline" else cfg.spec.label
                ep = rec.to_episode()
                ep.meta.extra["correction_source"] = "person"
                ep.meta.extra["input_device"] = device.name
                out.ids.append(writer.append(ep))
                summary.results.append(rec.stage_results)
                summary.corrections.append(len(rec.meta.get("corrections", [])))
                if on_episode is not None:
                    on_episode(i, rec)
            if not out.ids:
                raise RuntimeError(
                    f"no episode kept ({out.discarded} discarded"
                    + (", window closed" if out.closed else "")
                    + "): nothing stored"
                )
    finally:
        if session is not None:
            session.shutdown()
        device.close()
    summary.wall_s = time.perf_counter() - t0
    return out
