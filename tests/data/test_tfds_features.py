"""The generic reader on feature types CAST does not use (any TFDS/RLDS dataset)."""

from __future__ import annotations

import zlib

import cv2
import numpy as np
import pytest
import torch

from pijepa_trl.data.rlds import RLDSDataset, read_episodes
from pijepa_trl.data.tfds_features import parse_features
from tests.data.datahelpers import (
    TEXT,
    dataset_feature,
    dict_feature,
    image_feature,
    tensor_feature,
    write_tfds_dataset,
)


def _png(img):
    if img.shape[-1] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    return cv2.imencode(".png", img)[1].tobytes()


def _jpg(img):
    return cv2.imencode(
        ".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95]
    )[1].tobytes()


def _features():
    blob = tensor_feature("float32", (2, 3))
    blob["tensor"]["encoding"] = "zlib"
    raw = tensor_feature("int16", (4,))
    raw["tensor"]["encoding"] = "bytes"
    label = {
        "pythonClassName": "tensorflow_datasets.core.features.class_label_feature.ClassLabel",
        "classLabel": {"numClasses": "3"},
    }
    inner = {
        "pythonClassName": "tensorflow_datasets.core.features.sequence_feature.Sequence",
        "sequence": {"feature": tensor_feature("int64"), "length": "-1"},
    }
    track = {
        "pythonClassName": "tensorflow_datasets.core.features.sequence_feature.Sequence",
        "sequence": {"feature": tensor_feature("float32", (3,)), "length": "-1"},
    }
    return dict_feature(
        label=label,
        title=TEXT,
        blob=blob,
        raw=raw,
        track=track,
        steps=dataset_feature(
            dict_feature(
                rgb=image_feature((8, 8, 3), "jpeg"),
                grey=image_feature((8, 8, 1)),
                count=tensor_feature("int32"),
                vec=tensor_feature("float32", (2,)),
                words=tensor_feature("string", (2,)),
                inner=inner,
            )
        ),
    )


def _example(rng, T, k):
    yy, xx = np.mgrid[:8, :8]
    rgb = np.stack(
        [np.stack([xx * 30, yy * 30, np.full_like(xx, 10 * t)], -1) for t in range(T)]
    ).astype(np.uint8)
    grey = rng.integers(0, 256, (T, 8, 8, 1), dtype=np.uint8)
    rows = [list(range(t % 3)) for t in range(T)]
    blob = rng.normal(size=(2, 3)).astype(np.float32)
    raw = np.array([-3, 7, 300, -32768], np.int16)
    ex = {
        "label": np.array([k % 3]),
        "title": [f"episode {k} é"],
        "blob": [zlib.compress(blob.tobytes())],
        "raw": [raw.tobytes()],
        "track": rng.normal(size=(5, 3)).astype(np.float32).reshape(-1),
        "steps/rgb": [_jpg(f) for f in rgb],
        "steps/grey": [_png(f) for f in grey],
        "steps/count": np.arange(T) - 2,
        "steps/vec": np.arange(2 * T, dtype=np.float32),
        "steps/words": [w for t in range(T) for w in (f"w{t}", "")],
        "steps/inner/ragged_flat_values": np.array([v for r in rows for v in r], dtype=np.int64),
        "steps/inner/ragged_row_lengths_0": np.array([len(r) for r in rows], dtype=np.int64),
    }
    return ex, {
        "rgb": rgb,
        "grey": grey,
        "rows": rows,
        "blob": blob,
        "raw": raw,
        "track": ex["track"].reshape(5, 3),
    }


def test_generic_features_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    made = [_example(rng, T, k) for k, T in enumerate([4, 1, 6])]
    root = write_tfds_dataset(
        tmp_path, "toy", _features(), {"train": [m[0] for m in made], "test": []}, shards=2
    )
    ds = RLDSDataset(tmp_path / "toy")  # the version folder is found
    assert ds.root == root and ds.num_episodes("train") == 3 and len(ds.shard_paths("train")) == 2
    got = list(read_episodes(root, "train"))
    assert len(got) == 3 and list(read_episodes(root, "test")) == []
    # Shards are interleaved (k::n): match by title.
    by_title = {td["title"]: td for td in got}
    for k, (_, truth) in enumerate(made):
        td = by_title[f"episode {k} é"]
        T = len(truth["rows"])
        steps = td["steps"]
        assert steps.batch_size == torch.Size([T])
        assert int(td["label"]) == k % 3 and td["label"].dtype == torch.int64
        assert torch.equal(td["blob"], torch.from_numpy(truth["blob"]))
        assert td["raw"].tolist() == truth["raw"].tolist() and td["raw"].dtype == torch.int16
        assert torch.allclose(td["track"], torch.from_numpy(truth["track"]))
        assert torch.equal(steps["grey"], torch.from_numpy(truth["grey"]))
        assert (
            steps["rgb"].int() - torch.from_numpy(truth["rgb"]).int()
        ).abs().float().mean() < 8  # JPEG; swapped channels would give ~60
        assert (
            steps["count"].tolist() == list(range(-2, T - 2))
            and steps["count"].dtype == torch.int32
        )
        assert steps["vec"].shape == (T, 2)
        assert steps["words"] == [[f"w{t}", ""] for t in range(T)]
        assert [np.asarray(r).tolist() for r in steps["inner"]] == truth["rows"]


def test_subclass_stored_as_a_base_class_is_read():
    bbox = tensor_feature("float32", (4,))
    bbox["pythonClassName"] = "tensorflow_datasets.core.features.bounding_boxes.BBoxFeature"
    spec = parse_features(dict_feature(box=bbox))
    assert spec.children["box"].kind == "tensor" and spec.children["box"].shape == (4,)


def test_unsupported_feature_names_class():
    bad = dict_feature(
        video={
            "pythonClassName": "tensorflow_datasets.core.features.video_feature.Video",
            "video": {},
        }
    )
    with pytest.raises(ValueError, match="'video': unsupported TFDS feature class .*Video"):
        parse_features(bad)


def test_missing_split_and_shard(tmp_path):
    root = write_tfds_dataset(
        tmp_path, "toy", dict_feature(x=tensor_feature("int64")), {"train": [{"x": np.array([1])}]}
    )
    with pytest.raises(ValueError, match="no split 'val'"):
        list(read_episodes(root, "val"))
    next(root.glob("*.tfrecord*")).unlink()
    with pytest.raises(FileNotFoundError, match="shard 0 of 1"):
        list(read_episodes(root, "train"))
