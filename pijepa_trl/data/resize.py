"""One resize policy for frames of any size and aspect ratio (640x480, 1280x720, ...).

Real recordings come in many resolutions; the models need one fixed size. Two
policies, applied the same way wherever frames are resized (importers, via
:func:`resize_frames`, and frozen encoders, via :func:`resize_tensor`):

* ``"crop"`` (default): centre-crop to the target aspect ratio, then resize.
  Geometry is kept (a circle stays a circle); the borders of the longer side are lost.
* ``"squash"``: resize straight to the target size. The whole field of view is
  kept; shapes are stretched when the aspect ratios differ.

Frames that already have the target aspect ratio are treated identically by
both. Resizing uses area interpolation in the importers (OpenCV ``INTER_AREA``,
best for downscaling) and the encoder's own interpolation mode on tensors.

Example:
    >>> frames = np.zeros((2, 480, 640, 3), np.uint8)
    >>> crop_box(480, 640, (64, 64))
    (0, 80, 480, 480)
    >>> resize_frames(frames, (64, 64)).shape, resize_frames(frames, (48, 96), "squash").shape
    ((2, 64, 64, 3), (2, 48, 96, 3))
"""

from __future__ import annotations

import cv2
import numpy as np
import torch.nn.functional as F

#: The resize policies (see the module docstring).
RESIZE_POLICIES = ("crop", "squash")
DEFAULT_RESIZE = "crop"


def check_resize_policy(policy: str) -> str:
    """``policy`` if it is one of :data:`RESIZE_POLICIES`, else ``ValueError``."""
    if policy not in RESIZE_POLICIES:
        raise ValueError(f"resize: expected one of {RESIZE_POLICIES}, found {policy!r}")
    return policy


#: The largest side an ``image_size`` may ask for: a 4096 x 4096 frame is 48 MiB, larger
#: than any encoder here reads; a typo of a few more digits would only fail for memory
#: once an import or an encoding is under way.
MAX_IMAGE_SIDE = 4096


def check_image_size(value) -> tuple[int, int] | None:
    """An ``image_size`` option (importers, encoders) as ``(H, W)`` ints (None keeps the stored size).

    One int means a square size. Zero, negative or non-integer sizes are refused, and
    sides above :data:`MAX_IMAGE_SIDE`.

    Example:
        >>> check_image_size(64), check_image_size((48, 64)), check_image_size(None)
        ((64, 64), (48, 64), None)
    """
    if value is None:
        return None
    values = [value] * 2 if isinstance(value, int | np.integer) else list(value)
    try:
        size = tuple(int(v) for v in values)
        ok = len(size) == 2 and min(size) >= 1 and all(int(v) == v for v in values)
    except (TypeError, ValueError):
        ok = False
    if not ok or isinstance(value, bool):
        raise ValueError(
            f"image_size: expected a positive int or (H, W) positive ints, found {value!r}"
        )
    if max(size) > MAX_IMAGE_SIDE:
        raise ValueError(
            f"image_size: expected sides of at most {MAX_IMAGE_SIDE} pixels (frames are held "
            f"uncompressed, H x W x 3 bytes each), found {size}"
        )
    return size


def crop_box(height: int, width: int, size: tuple[int, int]) -> tuple[int, int, int, int]:
    """``(top, left, h, w)`` of the centred crop of an ``height x width`` frame with ``size``'s aspect."""
    th, tw = int(size[0]), int(size[1])
    if height * tw > width * th:  # too tall: crop rows
        h = max(1, round(width * th / tw))
        return (height - h) // 2, 0, h, width
    w = max(1, round(height * tw / th))
    return 0, (width - w) // 2, height, w


def resize_frames(
    frames: np.ndarray, size: tuple[int, int] | None, policy: str = DEFAULT_RESIZE
) -> np.ndarray:
    """uint8 ``(..., H, W, 3)`` frames resized to ``size = (h, w)`` with ``policy`` (None: unchanged)."""
    check_resize_policy(policy)
    frames = np.asarray(frames)
    if size is None or tuple(frames.shape[-3:-1]) == tuple(size):
        return frames
    h, w = int(size[0]), int(size[1])
    lead = frames.shape[:-3]
    flat = frames.reshape(-1, *frames.shape[-3:])  # (N, H, W, 3)
    top, left, ch, cw = (
        crop_box(flat.shape[1], flat.shape[2], (h, w))
        if policy == "crop"
        else (0, 0, flat.shape[1], flat.shape[2])
    )
    out = np.empty((len(flat), h, w, flat.shape[-1]), dtype=flat.dtype)
    for k, frame in enumerate(flat):
        region = np.ascontiguousarray(frame[top : top + ch, left : left + cw])
        out[k] = cv2.resize(region, (w, h), interpolation=cv2.INTER_AREA).reshape(h, w, -1)
    return out.reshape(*lead, h, w, flat.shape[-1])


def resize_tensor(
    x, size: tuple[int, int], policy: str = DEFAULT_RESIZE, *, mode: str = "bilinear"
):
    """Float ``(B, C, H, W)`` images resized to ``size`` with ``policy`` (torch, any device)."""
    check_resize_policy(policy)
    size = (int(size[0]), int(size[1]))
    if tuple(x.shape[-2:]) == size:
        return x
    if policy == "crop":
        top, left, ch, cw = crop_box(x.shape[-2], x.shape[-1], size)
        x = x[..., top : top + ch, left : left + cw]
        if tuple(x.shape[-2:]) == size:
            return x
    kwargs = {"antialias": True, "align_corners": False} if mode in ("bilinear", "bicubic") else {}
    return F.interpolate(x, size=size, mode=mode, **kwargs)


__all__ = [
    "DEFAULT_RESIZE",
    "MAX_IMAGE_SIDE",
    "RESIZE_POLICIES",
    "check_image_size",
    "check_resize_policy",
    "crop_box",
    "resize_frames",
    "resize_tensor",
]
