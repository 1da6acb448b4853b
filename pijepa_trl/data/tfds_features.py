"""TFDS ``features.json``: the feature tree of a dataset, and decoding of its examples.

TFDS writes one ``tf.train.Example`` per dataset element, with the nested
feature names flattened by ``/`` (``steps/observation/image``). Features
inside a ``Sequence``/``Dataset`` (RLDS ``steps``) are stored as one flat list
over all steps; encoded images are one bytes entry per step. Nested sequences
use TFDS's ragged layout (``<name>/ragged_flat_values`` and
``<name>/ragged_row_lengths_0``).

Supported feature classes (the last part of ``pythonClassName``):
``FeaturesDict``, ``Sequence``, ``Dataset``, ``Tensor`` (encoding ``none``,
``bytes`` or ``zlib``), ``Scalar``, ``Text``, ``Image`` (PNG/JPEG decoded with
OpenCV to RGB/RGBA, grey images keep a channel axis of 1) and ``ClassLabel``.
Anything else raises ``ValueError`` naming the feature and its class.

Decoded values, as placed in TensorDicts by :func:`to_tensordict`:

* numbers and images: ``torch.Tensor`` of the declared dtype (``float64``
  features are stored by TFDS as float32 and widened back, as TFDS does);
* strings (``Text`` and string ``Tensor``): Python ``str`` (UTF-8; invalid
  bytes kept as ``bytes``), nested lists of ``str`` for shaped string tensors,
  inside ``NonTensorData`` when per episode and a ``NonTensorStack`` of batch
  size ``[T]`` when per step (one ``NonTensorData`` per step):
  ``td["steps", "language_instruction"]`` gives a list of T lists of 10 str and
  ``td["steps"][t]["language_instruction"]`` the 10 slots of step t;
* ragged nested sequences: a ``NonTensorStack`` of per-step numpy arrays.
"""

from __future__ import annotations

import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict

from pijepa_trl.data.episodes import read_json_file
from pijepa_trl.data.example_proto import Feature

#: Feature classes we decode, by the last component of ``pythonClassName``.
SUPPORTED = (
    "FeaturesDict",
    "Sequence",
    "Dataset",
    "Tensor",
    "Scalar",
    "Text",
    "Image",
    "ClassLabel",
)

#: The content key each supported class writes in features.json.
_CONTENT_KEYS = {
    "featuresDict": "FeaturesDict",
    "sequence": "Sequence",
    "tensor": "Tensor",
    "text": "Text",
    "image": "Image",
    "classLabel": "ClassLabel",
}

_NUMPY_DTYPES = {
    "bool": np.bool_,
    "int8": np.int8,
    "int16": np.int16,
    "int32": np.int32,
    "int64": np.int64,
    "uint8": np.uint8,
    "uint16": np.uint16,
    "uint32": np.uint32,
    "uint64": np.uint64,
    "float16": np.float16,
    "float32": np.float32,
    "float64": np.float64,
    "bfloat16": np.float32,  # no numpy bfloat16: widened
}


@dataclass
class FeatureSpec:
    """One node of a TFDS feature tree.

    Attributes:
        kind: ``"dict"``, ``"sequence"``, ``"tensor"``, ``"image"``, ``"text"`` or ``"class_label"``.
        name: the flattened name (``steps/observation/image``), ``""`` for the root.
        python_class: TFDS class path, for messages.
        dtype: numpy dtype name or ``"string"`` (leaves).
        shape: per-element shape, ``None`` for unknown dimensions (leaves).
        encoding: ``"none"``, ``"bytes"``, ``"zlib"`` (tensors) or ``"png"``/``"jpeg"`` (images).
        children: sub-features of a dict.
        feature: the element feature of a sequence.
        length: fixed sequence length, ``None`` when variable.
    """

    kind: str
    name: str = ""
    python_class: str = ""
    dtype: str = ""
    shape: tuple = ()
    encoding: str = "none"
    children: dict[str, FeatureSpec] = field(default_factory=dict)
    feature: FeatureSpec | None = None
    length: int | None = None

    def leaves(self):
        """Yield every leaf spec under this node, depth first."""
        if self.kind == "dict":
            for child in self.children.values():
                yield from child.leaves()
        elif self.kind == "sequence":
            yield from self.feature.leaves()
        else:
            yield self


def _shape(tensor: dict) -> tuple:
    dims = tensor.get("shape", {}).get("dimensions", [])
    return tuple(None if int(d) < 0 else int(d) for d in dims)


def parse_features(obj: dict, name: str = "") -> FeatureSpec:
    """Build the :class:`FeatureSpec` tree of a ``features.json`` object."""
    cls = obj.get("pythonClassName", "")
    short = cls.rsplit(".", 1)[-1]
    where = f"feature {name!r}" if name else "the root feature"
    if short not in SUPPORTED:
        # Subclasses (BBoxFeature, custom features) serialise with a base class's content key.
        by_content = {key: base for key, base in _CONTENT_KEYS.items() if key in obj}
        if len(by_content) != 1:
            raise ValueError(
                f"{where}: unsupported TFDS feature class {cls!r}; supported: "
                f"{', '.join(SUPPORTED)} (or a subclass stored as one of them)"
            )
        short = next(iter(by_content.values()))
    if short == "FeaturesDict":
        feats = obj["featuresDict"]["features"]
        children = {k: parse_features(v, f"{name}/{k}" if name else k) for k, v in feats.items()}
        return FeatureSpec("dict", name, cls, children=children)
    if short in ("Sequence", "Dataset"):
        seq = obj["sequence"]
        length = int(seq.get("length", -1))
        inner = parse_features(seq["feature"], name)
        return FeatureSpec(
            "sequence", name, cls, feature=inner, length=None if length < 0 else length
        )
    if short in ("Tensor", "Scalar"):
        t = obj["tensor"]
        dtype = t["dtype"]
        if dtype != "string" and dtype not in _NUMPY_DTYPES:
            raise ValueError(f"{where}: unsupported tensor dtype {dtype!r}")
        return FeatureSpec(
            "tensor",
            name,
            cls,
            dtype=dtype,
            shape=_shape(t),
            encoding=t.get("encoding", "none").lower(),
        )
    if short == "Text":
        return FeatureSpec("text", name, cls, dtype="string")
    if short == "ClassLabel":
        return FeatureSpec("class_label", name, cls, dtype="int64")
    img = obj["image"]
    dtype = img.get("dtype", "uint8")
    if dtype not in ("uint8", "uint16"):
        raise ValueError(
            f"{where}: only uint8/uint16 encoded images are supported, found dtype {dtype!r}"
        )
    return FeatureSpec(
        "image",
        name,
        cls,
        dtype=dtype,
        shape=_shape(img),
        encoding=img.get("encodingFormat", "png") or "png",
    )


def load_features(path: str | os.PathLike) -> FeatureSpec:
    """Read ``features.json`` at ``path`` (a file or a dataset folder)."""
    path = Path(path)
    if path.is_dir():
        path = path / "features.json"
    if not path.is_file():
        raise FileNotFoundError(f"no TFDS features.json at {path}")
    obj = read_json_file(path)
    return parse_features(obj)


# --- decoding ------------------------------------------------------------------------------


def _text(b: bytes) -> str | bytes:
    try:
        return b.decode("utf-8")
    except UnicodeDecodeError:
        return b


def _nested(items: list, shape: tuple) -> list | str:
    """Reshape a flat list to nested lists of ``shape`` (known dims)."""
    if not shape:
        return items[0]
    if len(shape) == 1:
        return list(items)
    step = int(np.prod(shape[1:]))
    return [_nested(items[i * step : (i + 1) * step], shape[1:]) for i in range(shape[0])]


def decode_image(data: bytes, spec: FeatureSpec) -> np.ndarray:
    """(H, W, C) array of one encoded image, RGB(A) channel order."""
    flag = cv2.IMREAD_UNCHANGED
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flag)
    if img is None:
        raise ValueError(
            f"feature {spec.name!r}: {len(data)} bytes are not a decodable {spec.encoding} image"
        )
    if img.ndim == 2:
        img = img[:, :, None]
    channels = spec.shape[-1] if spec.shape else None
    if img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    if channels == 1 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)[:, :, None]
    elif channels == 3 and img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    elif channels == 3 and img.shape[2] == 4:
        img = img[:, :, :3]
    if img.dtype != _NUMPY_DTYPES[spec.dtype]:
        img = img.astype(_NUMPY_DTYPES[spec.dtype])
    for want, got in zip(spec.shape, img.shape):
        if want is not None and want != got:
            raise ValueError(
                f"feature {spec.name!r}: expected an image of shape {spec.shape}, found {img.shape}"
            )
    return img


def _items_per_element(spec: FeatureSpec) -> int | None:
    if spec.kind in ("image", "text", "class_label"):
        return 1
    if spec.encoding in ("bytes", "zlib"):
        return 1
    if any(d is None for d in spec.shape):
        return None
    return int(np.prod(spec.shape)) if spec.shape else 1


def _decode_leaf(spec: FeatureSpec, feat: Feature, count: int | None):
    """Decode one leaf. ``count`` is None at episode level; otherwise elements are stacked.

    Returns ``(value, n)`` where n is the number of elements (steps) found.
    """
    per = _items_per_element(spec)
    values = feat.value
    in_seq = count is not None
    if per is None:
        # Unknown inner dims outside a ragged layout: only allowed for a single element.
        if in_seq:
            raise ValueError(
                f"feature {spec.name!r}: shape {spec.shape} has unknown dimensions inside a "
                "sequence but no ragged fields were found"
            )
        n_elems = 1
    else:
        if len(values) % per:
            raise ValueError(
                f"feature {spec.name!r}: {len(values)} values is not a multiple of the "
                f"{per} values of one element of shape {spec.shape}"
            )
        n_elems = len(values) // per
        if not in_seq and n_elems != 1:
            raise ValueError(
                f"feature {spec.name!r}: expected one element of shape {spec.shape}, found {n_elems}"
            )

    if spec.kind == "image":
        arr = None
        for t, data in enumerate(values):
            img = decode_image(data, spec)
            if arr is None:
                arr = np.empty((len(values), *img.shape), dtype=img.dtype)  # (T, H, W, C)
            elif img.shape != arr.shape[1:]:
                raise ValueError(
                    f"feature {spec.name!r}: step {t} has an image of shape {img.shape}, "
                    f"step 0 one of shape {arr.shape[1:]}"
                )
            arr[t] = img
        if arr is None:
            arr = np.zeros((0, *(d or 0 for d in spec.shape)), dtype=_NUMPY_DTYPES[spec.dtype])
        return (arr if in_seq else arr[0]), n_elems
    if spec.kind == "text" or spec.dtype == "string":
        if feat.kind != "bytes":
            raise ValueError(
                f"feature {spec.name!r}: expected a bytes list for strings, found {feat.kind}"
            )
        strs = [_text(bytes(b)) for b in values]
        shape = spec.shape if spec.kind == "tensor" else ()
        if not in_seq:
            if per is None:
                return list(strs), 1
            return _nested(strs, shape), 1
        return [_nested(strs[i * per : (i + 1) * per], shape) for i in range(n_elems)], n_elems
    dtype = _NUMPY_DTYPES[spec.dtype]
    if spec.encoding in ("bytes", "zlib"):
        if feat.kind != "bytes":
            raise ValueError(
                f"feature {spec.name!r}: encoding {spec.encoding!r} needs a bytes list, found {feat.kind}"
            )
        raw = [zlib.decompress(b) if spec.encoding == "zlib" else b for b in values]
        shape = tuple(-1 if d is None else d for d in spec.shape)
        arrs = [
            np.frombuffer(b, dtype=np.dtype(dtype).newbyteorder("<")).reshape(shape).astype(dtype)
            for b in raw
        ]
        if in_seq:
            arr = np.stack(arrs) if arrs else np.zeros((0, *(d or 0 for d in spec.shape)), dtype)
            return arr, n_elems
        return arrs[0], 1
    if feat.kind == "bytes":
        raise ValueError(
            f"feature {spec.name!r}: expected numbers of dtype {spec.dtype}, found a bytes list"
        )
    arr = np.asarray(values).astype(dtype)
    if in_seq:
        return arr.reshape(n_elems, *spec.shape), n_elems
    if per is None:
        shape = tuple(-1 if d is None else d for d in spec.shape)
        return arr.reshape(shape), 1
    return arr.reshape(spec.shape), 1


def _ragged(spec: FeatureSpec, flat: dict[str, Feature], depth: int):
    """Decode a leaf under two nested sequences from TFDS's ragged fields.

    TFDS writes ``<name>/ragged_flat_values`` (every element) and
    ``<name>/ragged_row_lengths_0`` (elements per outer step); deeper nesting
    adds ``ragged_row_lengths_1``..., which is not supported.
    """
    vals = flat.get(f"{spec.name}/ragged_flat_values")
    lengths = flat.get(f"{spec.name}/ragged_row_lengths_0")
    if vals is None or lengths is None:
        return None
    if f"{spec.name}/ragged_row_lengths_1" in flat:
        raise ValueError(
            f"feature {spec.name!r}: sequences nested more than two deep are not supported"
        )
    elements, _ = _decode_leaf(spec, vals, 0)  # (N, *shape): every element of every row
    per_row = np.asarray(lengths.value, dtype=np.int64)  # (T,) elements in each outer step
    if int(per_row.sum()) != len(elements):
        raise ValueError(
            f"feature {spec.name!r}: ragged row lengths sum to {int(per_row.sum())} "
            f"but {len(elements)} elements were found"
        )
    out, pos = [], 0
    for n in per_row:
        out.append(elements[pos : pos + int(n)])
        pos += int(n)
    return out, len(out)


def decode_example(spec: FeatureSpec, flat: dict[str, Feature]):
    """Decode a flat example into nested dicts; per-step values are stacked over steps.

    Returns the decoded value and, for sequences, stores their lengths: dict
    nodes become ``{"__len__": T, ...}`` when they are (inside) a sequence.
    """
    return _decode(spec, flat, depth=0)[0]


def _decode(spec: FeatureSpec, flat: dict[str, Feature], depth: int):
    if spec.kind == "dict":
        out, n = {}, None
        for key, child in spec.children.items():
            value, m = _decode(child, flat, depth)
            out[key] = value
            if depth and m is not None:
                if n is not None and m != n:
                    raise ValueError(
                        f"feature {child.name!r}: {m} steps, but its sibling features have {n}"
                    )
                n = m
        return _Node(out, n if depth else None), n
    if spec.kind == "sequence":
        if depth >= 1:
            # A sequence inside a sequence: leaves come in TFDS's ragged layout.
            return _decode_nested_sequence(spec, flat, depth)
        value, n = _decode(spec.feature, flat, depth + 1)
        n = 0 if n is None else n
        if spec.length is not None and n != spec.length:
            raise ValueError(f"feature {spec.name!r}: expected {spec.length} steps, found {n}")
        if isinstance(value, _Node):
            value.length = n
            value.sequence = True
            return value, None
        return _Node({"": value}, n, sequence=True, leaf=True), None
    feat = flat.get(spec.name)
    if depth == 0:
        if feat is None:
            raise ValueError(f"feature {spec.name!r} is missing from the example")
        return _decode_leaf(spec, feat, None)[0], None
    if feat is None:
        ragged = _ragged(spec, flat, depth)
        if ragged is not None:
            return ragged
        feat = Feature(
            "bytes" if spec.dtype == "string" or spec.kind in ("image", "text") else "int64", []
        )
    return _decode_leaf(spec, feat, 0)


def _decode_nested_sequence(spec: FeatureSpec, flat: dict[str, Feature], depth: int):
    out, n = {}, None
    for leaf in spec.leaves():
        ragged = _ragged(leaf, flat, depth + 1)
        if ragged is None:
            raise ValueError(f"feature {leaf.name!r}: nested sequence without ragged fields")
        value, m = ragged
        out[leaf.name[len(spec.name) + 1 :] if leaf.name != spec.name else ""] = value
        n = m if n is None else n
    if list(out) == [""]:
        return out[""], n
    return out, n


class _Node:
    """A decoded dict (or sequence) node, with the number of steps when inside a sequence."""

    def __init__(
        self, values: dict, length: int | None, *, sequence: bool = False, leaf: bool = False
    ):
        self.values = values
        self.length = length
        self.sequence = sequence
        self.leaf = leaf


def _to_value(value, batch: list[int]):
    if isinstance(value, _Node):
        return _node_to_td(value, batch)
    if isinstance(value, np.ndarray):
        if value.dtype == np.uint64 or value.dtype == np.uint32:
            value = value.astype(np.int64)
        # np.ascontiguousarray would turn a 0-d array into shape (1,).
        return torch.from_numpy(value if value.flags.c_contiguous else value.copy(order="C"))
    if isinstance(value, dict):  # nested-sequence leaves
        return NonTensorData(value, batch_size=batch)
    if batch:
        if len(value) == 0:
            return NonTensorData([], batch_size=batch)
        # One NonTensorData per step (each holding that step's str / nested list of str):
        # ~10x cheaper than a NonTensorStack over every string.
        return NonTensorStack(*(NonTensorData(v) for v in value))
    return NonTensorData(value)


def _node_to_td(node: _Node, batch: list[int]):
    if node.sequence:
        batch = [*batch, node.length]
    if node.leaf:
        return _to_value(node.values[""], batch)
    td = TensorDict({}, batch_size=batch)
    for key, value in node.values.items():
        td.set(key, _to_value(value, batch))
    return td


def to_tensordict(decoded):
    """The TensorDict of a decoded example: one sub-TensorDict per dict/sequence node.

    A ``Dataset``/``Sequence`` node of dicts becomes a TensorDict whose batch
    size is its number of steps ``[T]``; a sequence of a single leaf becomes one
    tensor with a leading ``T``.
    """
    if not isinstance(decoded, _Node):
        raise ValueError(f"expected a decoded FeaturesDict, found {type(decoded).__name__}")
    return _node_to_td(decoded, [])
