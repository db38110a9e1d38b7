"""Episode metadata and in-memory episodes are validated on construction."""

from __future__ import annotations

import numpy as np
import pytest

from crdagger.data.episode import Episode
from crdagger.data.schema import LABEL_SPEC, STREAMS, EpisodeMeta, chunk_rows_for
from crdagger.data.synthetic import synthetic_episode


def test_meta_roundtrip_and_mode_implies_flag():
    m = EpisodeMeta(task="gear", correction_mode="whole-episode", success=False, seed=3)
    assert m.whole_episode_correction is True
    assert EpisodeMeta.from_json(m.to_json()) == m
    m2 = EpisodeMeta(
        task="gear", correction_mode="delta", success=True, whole_episode_correction=True
    )
    assert m2.whole_episode_correction is True


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"correction_mode": "push"}, "correction_mode"),
        ({"success": 1}, "success must be a bool"),
        ({"seed": 1.5}, "seed must be an int"),
        ({"stage_results": {"a": 1}}, "stage_results"),
        ({"wall_time_s": float("nan")}, "wall_time_s"),
        ({"extra": {"x": object()}}, "JSON"),
        ({"correction_mode": "whole-episode", "whole_episode_correction": False}, "implies"),
        ({"task": ""}, "task"),
    ],
)
def test_meta_rejects(kw, match):
    base = {"task": "gear", "correction_mode": "delta", "success": True}
    with pytest.raises(ValueError, match=match):
        EpisodeMeta(**{**base, **kw})


def _streams():
    ep = synthetic_episode(duration_s=0.1)
    return {k: dict(v) for k, v in ep.streams.items()}, ep.meta


def test_episode_rejects_bad_arrays():
    streams, meta = _streams()
    bad = {k: dict(v) for k, v in streams.items()}
    bad["robot"]["pose_meas"] = bad["robot"]["pose_meas"][:, :6]
    with pytest.raises(ValueError, match="pose_meas.*expected shape"):
        Episode(meta, bad)
    bad = {k: dict(v) for k, v in streams.items()}
    bad["robot"]["t"] = bad["robot"]["t"][::-1].copy()
    with pytest.raises(ValueError, match="strictly increase"):
        Episode(meta, bad)
    bad = {k: dict(v) for k, v in streams.items()}
    bad["robot"]["wrench_contact"] = bad["robot"]["wrench_contact"].copy()
    bad["robot"]["wrench_contact"][7, 2] = np.nan
    with pytest.raises(ValueError, match="non-finite value at row 7"):
        Episode(meta, bad)
    bad = {k: dict(v) for k, v in streams.items()}
    bad["robot"]["pose_typo"] = bad["robot"].pop("pose_ref")
    with pytest.raises(ValueError, match="missing fields \\['pose_ref'\\]"):
        Episode(meta, bad)
    bad = {k: v for k, v in streams.items() if k != "robot"}
    with pytest.raises(ValueError, match="required streams \\['robot'\\]"):
        Episode(meta, bad)
    with pytest.raises(KeyError, match="unknown stream"):
        Episode(meta, {**streams, "camera": {"t": np.zeros(1)}})


def test_buttons_default_to_no_events():
    streams, meta = _streams()
    del streams["buttons"]
    ep = Episode(meta, streams)
    assert ep.rows("buttons") == 0


def test_chunk_rows_are_powers_of_two_near_target():
    for spec in (*STREAMS.values(), LABEL_SPEC):
        for f in spec.all_fields:
            if spec.field_spec(f).shape_attr is not None:
                continue  # image frames: one or a few per chunk (test_store_images)
            rows = chunk_rows_for(spec.field_spec(f), width=40)
            assert rows & (rows - 1) == 0 and 16 <= rows <= 8192
    assert chunk_rows_for(STREAMS["robot"].field_spec("pose_meas")) == 4096  # 4096 * 56 B ~ 229 KiB
