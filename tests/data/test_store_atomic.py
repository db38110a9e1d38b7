"""Crash safety and the single-writer lock, with real processes and SIGKILL."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

from crdagger.data.errors import StoreError, StoreLockedError
from crdagger.data.store import STAGING_DIR, EpisodeStore
from crdagger.data.synthetic import synthetic_episode
from crdagger.data.validate import validate_store

# A collector that appends episodes in a loop. Episode 3 is "slow": it streams rows, flushes
# some of them to disk, announces it, and then stalls mid-episode until it is killed.
COLLECTOR = textwrap.dedent(
    """
    import sys, time
    from crdagger.data.store import EpisodeStore
    from crdagger.data.synthetic import synthetic_episode

    store = EpisodeStore.open(sys.argv[1])
    with store.writer() as w:
        for k in range(100):
            print(f"writing {k}", flush=True)
            ep = synthetic_episode(seed=k, duration_s=0.5)
            with w.begin(flush_rows=50) as rec:
                robot = ep.streams["robot"]
                for a in range(0, len(robot["t"]), 50):
                    rec.append_block("robot", {f: v[a:a + 50] for f, v in robot.items()})
                    if k == 3 and a == 150:
                        print("flushed 3", flush=True)
                        time.sleep(120)
                rec.append_block("buttons", ep.streams["buttons"])
                rec.commit(ep.meta)
            print(f"committed {k}", flush=True)
    """
)

HOLDER = textwrap.dedent(
    """
    import sys, time
    from crdagger.data.store import EpisodeStore
    w = EpisodeStore.open(sys.argv[1]).writer()
    print("locked", flush=True)
    time.sleep(120)
    """
)


def _spawn(code: str, store: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", code, str(store)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for(proc: subprocess.Popen, line: str, timeout_s: float = 60.0) -> list[str]:
    seen = []
    # readline() blocks; a watchdog kills a stuck child so the test fails instead of hanging.
    watchdog = threading.Timer(timeout_s, proc.kill)
    watchdog.start()
    try:
        while True:
            out = proc.stdout.readline()
            if not out:
                raise AssertionError(f"child exited before {line!r}: {seen} {proc.stderr.read()}")
            seen.append(out.strip())
            if out.strip() == line:
                return seen
    finally:
        watchdog.cancel()


def test_sigkill_mid_episode_keeps_every_completed_episode(tmp_path):
    path = tmp_path / "s.zarr"
    EpisodeStore.create(path, task="synthetic")
    proc = _spawn(COLLECTOR, path)
    try:
        seen = _wait_for(proc, "flushed 3")
        # The partial episode really is on disk (in staging) when the kill lands.
        staged = [p for p in (path / STAGING_DIR).iterdir() if p.is_dir()]
        assert len(staged) == 1 and (staged[0] / "robot" / "pose_meas" / "zarr.json").is_file()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
        proc.stderr.close()
    assert "committed 2" in seen and "writing 3" in seen
    assert proc.returncode == -signal.SIGKILL

    report = validate_store(path)
    assert report.ok, [str(p) for p in report.problems]
    assert report.episodes == 3
    assert any("unfinished" in n for n in report.notes)
    store = EpisodeStore.open(path)
    assert list(store) == [0, 1, 2]
    for k in range(3):
        expected = synthetic_episode(seed=k, duration_s=0.5)
        got = store.read(k, "robot")
        for f, v in expected.streams["robot"].items():
            np.testing.assert_array_equal(got[f], v)
        assert store.meta(k) == expected.meta

    # The lock died with the process: a new writer gets in, clears the leftovers, appends.
    with store.writer() as w:
        assert not [p for p in (path / STAGING_DIR).iterdir() if p.is_dir()]
        assert w.append(synthetic_episode(seed=3, duration_s=0.5)) == 3
    assert validate_store(path).ok


def test_second_writer_is_refused_with_the_holders_pid(tmp_path):
    path = tmp_path / "s.zarr"
    store = EpisodeStore.create(path, task="synthetic")
    proc = _spawn(HOLDER, path)
    try:
        _wait_for(proc, "locked")
        with pytest.raises(StoreLockedError, match=f"store {path} is locked by pid {proc.pid}"):
            store.writer()
        # Readers are never blocked by the writer.
        assert len(EpisodeStore.open(path)) == 0
    finally:
        proc.kill()
        proc.wait(timeout=30)
        proc.stdout.close()
        proc.stderr.close()
    with store.writer() as w:  # released by the kernel when the holder died
        w.append(synthetic_episode(duration_s=0.1))
    assert len(EpisodeStore.open(path)) == 1


def test_lock_within_one_process_and_release(tmp_path):
    store = EpisodeStore.create(tmp_path / "s.zarr", task="synthetic")
    w = store.writer()
    with pytest.raises(StoreLockedError, match=f"locked by pid {os.getpid()}"):
        store.writer()
    w.close()
    with pytest.raises(StoreError, match="writer of .* is closed"):
        w.append(synthetic_episode(duration_s=0.1))
    store.writer().close()


def test_reader_sees_only_committed_episodes(tmp_path):
    store = EpisodeStore.create(tmp_path / "s.zarr", task="synthetic")
    reader = EpisodeStore.open(store.path)
    ep = synthetic_episode(duration_s=0.2)
    with store.writer() as w:
        w.append(ep)
        with w.begin(flush_rows=10) as rec:
            rec.append_block("robot", ep.streams["robot"])  # flushed to staging
            reader.refresh()
            assert len(reader) == 1
            assert validate_store(store.path).ok
            rec.commit(ep.meta)
    reader.refresh()
    assert list(reader) == [0, 1]


def test_exception_inside_recorder_aborts(tmp_path):
    store = EpisodeStore.create(tmp_path / "s.zarr", task="synthetic")
    ep = synthetic_episode(duration_s=0.2)
    with store.writer() as w:
        with pytest.raises(RuntimeError, match="collector crashed"):
            with w.begin(flush_rows=10) as rec:
                rec.append_block("robot", ep.streams["robot"])
                raise RuntimeError("collector crashed")
        assert not [p for p in (store.path / STAGING_DIR).iterdir() if p.is_dir()]
        assert w.append(ep) == 0
