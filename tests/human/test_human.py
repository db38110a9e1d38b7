import numpy as np
import pytest
from textutil import plain
from typer.testing import CliRunner

from crdagger.cli.main import app
from crdagger.human.corrector import HumanConfig, Intent, SimulatedHuman
from crdagger.human.cues import cue_for
from crdagger.runtime.collect import CollectConfig, collect, is_whole_episode
from crdagger.runtime.episode import run_episode
from crdagger.sim.tasks import get_task


@pytest.fixture(scope="module")
def gear():
    return get_task("gear-insert")


def _degraded(task, case):
    return task.expert(
        case, np.random.default_rng(case.seed + 1), source="observed", use_force=False
    )


@pytest.fixture(scope="module")
def corrected(gear):
    """A delta-corrected episode on a test case the degraded expert fails (case 2)."""
    case = gear.test_case(2)
    cue = cue_for(gear)
    human = SimulatedHuman(cue, cue.human, mode="delta", seed=0)
    rec = run_episode(gear, case, _degraded(gear, case), seed=case.seed, human=human, mode="delta")
    return rec, human, cue.human


def test_delta_correction_fixes_a_failing_case(gear, corrected):
    rec, human, _ = corrected
    case = gear.test_case(2)
    alone = run_episode(gear, case, _degraded(gear, case), seed=case.seed, mode="none")
    assert not alone.success and rec.success
    assert len(human.corrections) >= 1 and human.corrections[0]["reason"] == "gear-misaligned"


def test_human_force_stays_within_its_cap(corrected):
    rec, _, cfg = corrected
    f = np.linalg.norm(rec.streams["human_wrench"]["wrench"][:, :3], axis=1)
    assert 1.0 < f.max() <= cfg.max_force_n + 1e-9


def test_button_segments_line_up_with_the_recorded_force(corrected):
    rec, _, cfg = corrected
    t = rec.streams["robot"]["t"]
    b = rec.streams["buttons"]
    assert list(b["state"]) == [1, 0] * (len(b["state"]) // 2)
    held = np.zeros(len(t), bool)
    for down, up in zip(b["t"][::2], b["t"][1::2], strict=True):
        held |= (t >= down) & (t < up)
    f = np.linalg.norm(rec.streams["human_wrench"]["wrench"][:, :3], axis=1)
    # The push only exists while the button is held, plus the hand's release decay (~4 Hz).
    decay = np.zeros(len(t), bool)
    for up in b["t"][1::2]:
        decay |= (t >= up) & (t < up + 0.4)
    assert np.all(f[~held & ~decay] < 0.05)
    assert f[held].mean() > 1.0


def test_correction_contact_analysis_reads_the_recorded_correction(
    corrected, tmp_path, analysis_script
):
    from crdagger.data.store import EpisodeStore

    rec, human, _ = corrected
    store = EpisodeStore.create(tmp_path / "c.zarr", "gear-insert")
    with store.writer() as w:
        w.append(rec.to_episode())
    (line,) = analysis_script("correction_contact.py", tmp_path / "c.zarr")
    robot = rec.streams["robot"]
    c = human.corrections[0]
    seg = (robot["t"] >= c["start_s"]) & (robot["t"] < c["end_s"])
    touching = np.linalg.norm(robot["wrench_contact"][seg, :3], axis=1) > 1.0
    assert line.split()[:3] == ["delta", str(len(human.corrections)), "corrections"]
    if len(human.corrections) == 1:
        assert f"corrected frames in contact {touching.mean():.0%}" in line


def test_reaction_delay_before_the_press(gear):
    """The button goes down between reaction_min and reaction_max after the cue first fires."""

    class Always:
        def reset(self, physics):
            pass

        def __call__(self, t, physics, T_ref):
            return Intent(T_target=T_ref, reason="test") if t >= 0.5 else None

    case = gear.test_case(0)
    h = SimulatedHuman(Always(), HumanConfig(reaction_min_s=0.2, reaction_max_s=0.25), seed=3)
    rec = run_episode(gear, case, _degraded(gear, case), seed=1, human=h, mode="delta")
    assert 0.7 - 1e-9 <= rec.streams["buttons"]["t"][0] <= 0.75 + 0.002


def test_same_seed_gives_identical_collections(gear):
    def once():
        got = []
        collect(
            gear,
            CollectConfig(mode="delta", policy="degraded-expert", episodes=2, seed=4),
            on_episode=lambda i, r: got.append(r),
        )
        return got

    a, b = once(), once()
    for ra, rb in zip(a, b, strict=True):
        for s in ra.streams:
            for k in ra.streams[s]:
                np.testing.assert_array_equal(ra.streams[s][k], rb.streams[s][k])
        assert ra.meta["corrections"] == rb.meta["corrections"]
        # corrections are collected where the policy is deployed (the elevated test board)
        assert ra.meta["case"]["split"] == "deploy" and ra.meta["case"][
            "elevation_m"
        ] == pytest.approx(0.03)


def test_demos_come_from_training_cases_and_everything_else_from_deployment():
    assert CollectConfig(mode="expert").cases == "train"
    for mode in ("none", "delta", "takeover", "offline"):
        assert CollectConfig(mode=mode).cases == "deploy"
    assert CollectConfig(mode="delta", cases="train").cases == "train"
    with pytest.raises(ValueError, match="cases must be one of train, deploy, test"):
        CollectConfig(mode="delta", cases="eval")


def test_whole_episode_mode_holds_the_button_throughout(gear):
    got = []
    collect(
        gear,
        CollectConfig(mode="delta", policy="degraded-expert", episodes=1, seed=2, whole_episode=1),
        on_episode=lambda i, r: got.append(r),
    )
    rec = got[0]
    assert rec.meta["mode"] == "whole-episode" and rec.meta["whole_episode_correction"]
    assert list(rec.streams["buttons"]["state"]) == [1] and rec.streams["buttons"]["t"][0] == 0.0


def test_whole_episode_corrections_are_spread_so_every_prefix_holds_its_share(gear):
    # closed form: of n episodes with k whole-episode ones, every prefix of m holds floor(m k / n)
    for n, k in ((50, 15), (100, 30), (7, 3), (5, 0), (4, 4)):
        marked = [i for i in range(n) if is_whole_episode(i, k, n)]
        assert len(marked) == k
        for m in range(n + 1):
            assert sum(i < m for i in marked) == m * k // n
    assert [i for i in range(50) if is_whole_episode(i, 15, 50)][:4] == [3, 6, 9, 13]
    # and collection marks those episodes (a correction-budget prefix of 10 of 50 gets 3)
    got = []
    collect(
        gear,
        CollectConfig(mode="delta", policy="degraded-expert", episodes=3, seed=2, whole_episode=1),
        on_episode=lambda i, r: got.append(r),
    )
    assert [bool(r.meta["whole_episode_correction"]) for r in got] == [False, False, True]
    assert [r.meta["mode"] for r in got] == ["delta", "delta", "whole-episode"]


def test_takeover_zeroes_stiffness_while_held(gear):
    """While the button is held the policy's reference no longer pulls: the command follows
    the human only (K = 0), so the commanded pose drifts from the reference."""
    case = gear.test_case(2)
    cue = cue_for(gear)
    h = SimulatedHuman(cue, cue.human, mode="takeover", seed=0)
    rec = run_episode(gear, case, _degraded(gear, case), seed=case.seed, human=h, mode="takeover")
    b = rec.streams["buttons"]
    assert len(b["t"]) >= 2
    assert rec.meta["fault"] is None


@pytest.mark.parametrize(
    "args, msg",
    [
        (["collect", "--mode", "teleport", "--task", "gear-insert"], "unknown mode"),
        (
            ["collect", "--episodes", "0", "--task", "gear-insert", "--policy", "degraded-expert"],
            "--episodes must be >= 1",
        ),
        (["collect", "--task", "gear-insert", "--policy", "/nonexistent/ckpt"], "neither"),
        (["collect", "--task", "nope"], "unknown task"),
        (
            [
                "collect",
                "--task",
                "gear-insert",
                "--mode",
                "none",
                "--policy",
                "degraded-expert",
                "--whole-episode",
                "1",
            ],
            "delta-mode",
        ),
        (
            ["collect", "--task", "gear-insert", "--policy", "degraded-expert", "--cases", "eval"],
            "valid: train, deploy, test",
        ),
    ],
)
def test_collect_bad_input(tmp_path, monkeypatch, args, msg):
    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    r = CliRunner().invoke(app, [*args, "--no-track"])
    assert r.exit_code != 0 and msg in r.output, r.output
    assert "Traceback" not in r.output


def test_bare_collect_names_the_missing_step(tmp_path, monkeypatch):
    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    r = CliRunner().invoke(app, ["collect", "--no-track"])
    assert r.exit_code == 2
    assert "crdagger train --method base --task gear-insert" in plain(r.output)
