"""A store is readable with plain zarr + numpy, following docs/episode-store.md only."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
import zarr

from crdagger.data.decompose import DecomposeConfig, decompose_store
from crdagger.data.synthetic import synthetic_episode

DOC = Path(__file__).resolve().parents[2] / "docs" / "episode-store.md"


def test_doc_snippet_reads_the_store(make_store):
    store = make_store(2, offset_m=(0.001, 0, 0))
    decompose_store(store.path, DecomposeConfig(lookahead_ms=0.0))
    # Run the doc's own snippet (first python block), pointed at this store.
    snippet = re.search(
        r"## Reading a store with plain zarr\n\n```python\n(.*?)```", DOC.read_text(), re.S
    )
    assert snippet, "the doc lost its plain-zarr snippet"
    code = snippet.group(1).replace('"data/gear.zarr"', repr(str(store.path)))
    ns: dict = {}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the documented path raises no zarr warnings
        exec(compile(code, str(DOC), "exec"), ns)
    expected = synthetic_episode(seed=0, offset_m=(0.001, 0, 0))
    np.testing.assert_array_equal(ns["t"], expected.streams["robot"]["t"])
    np.testing.assert_array_equal(ns["pose"], expected.streams["robot"]["pose_meas"][1000:1500])
    assert ns["meta"]["seed"] == 0 and ns["rows"]["robot"] == 1001
    assert ns["delta"].shape == (1001, 9)


def test_every_documented_field_exists_with_its_dtype(tmp_path):
    from crdagger.data.episode import Episode
    from crdagger.data.store import EpisodeStore

    # every optional stream present, the wrist camera's frames included
    ep = synthetic_episode(seed=0, obs_width=3, with_residual=True)
    t = ep.streams["obs"]["t"]
    rgb = np.random.default_rng(0).integers(0, 256, (len(t), 8, 8, 3), dtype=np.uint8)
    ep = Episode(meta=ep.meta, streams={**ep.streams, "image": {"t": t, "rgb": rgb}})
    store = EpisodeStore.create(tmp_path / "s.zarr", task="synthetic")
    with store.writer() as w:
        w.append(ep)
    doc = DOC.read_text()
    section = doc.split("### Streams", 1)[1].split("### Episode metadata", 1)[0]
    root = zarr.open_group(str(store.path), mode="r")
    ep = root["episodes"]["000000"]
    stream = None
    checked = 0
    for line in section.splitlines():
        cells = [c.strip().strip("`") for c in line.strip().strip("|").split("|")]
        if len(cells) != 7 or cells[3] in ("field", "---"):
            continue
        stream = cells[0] or stream
        arr = ep[f"{stream}/{cells[3]}"]
        assert str(arr.dtype) == cells[4], (stream, cells[3])
        shape = (
            (3,)
            if "obs_width" in cells[5]
            else (8, 8, 3)
            if "image_shape" in cells[5]
            else tuple(int(x) for x in re.findall(r"\d+", cells[5]))
        )
        assert arr.shape[1:] == shape, (stream, cells[3], arr.shape)
        assert ep[f"{stream}/t"].dtype == np.float64
        checked += 1
    assert checked == 13
    assert root.attrs["streams"]["robot"]["fields"]["pose_meas"]["row_shape"] == [7]
