"""Input checks shared by every module: clear errors naming expected vs found."""

from __future__ import annotations

import torch


def check_last_dim(x: torch.Tensor, size: int, name: str, layout: str) -> None:
    """Raise ``ValueError`` unless ``x`` is a tensor of shape ``(..., size)``."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor {layout}, found {type(x).__name__}")
    if x.ndim == 0 or x.shape[-1] != size:
        raise ValueError(
            f"{name}: expected shape {layout} with last dimension {size}, "
            f"found shape {tuple(x.shape)}"
        )


def check_min_ndim(x: torch.Tensor, ndim: int, name: str, layout: str) -> None:
    """Raise ``ValueError`` unless ``x`` has at least ``ndim`` dimensions."""
    if x.ndim < ndim:
        raise ValueError(
            f"{name}: expected at least {ndim} dimensions {layout}, found shape {tuple(x.shape)}"
        )


def check_finite(x: torch.Tensor, name: str) -> None:
    """Raise ``ValueError`` if ``x`` holds NaN or inf, saying how many and where first."""
    if x.is_floating_point():
        bad = ~torch.isfinite(x)
        if bad.any():
            first = tuple(int(i) for i in torch.nonzero(bad)[0])
            raise ValueError(
                f"{name}: expected finite values, found {int(bad.sum())} NaN/inf "
                f"(first at index {first}, value {x[first].item()})"
            )


def check_unit_circle(sin: torch.Tensor, cos: torch.Tensor, name: str, tol: float | None) -> None:
    """Raise ``ValueError`` if some (sin, cos) pair has a norm outside ``1 +- tol``."""
    if tol is None:
        return
    norm = torch.sqrt(sin * sin + cos * cos)
    off = (norm - 1).abs() > tol
    if off.any():
        first = tuple(int(i) for i in torch.nonzero(off)[0])
        raise ValueError(
            f"{name}: expected (sin dpsi, cos dpsi) pairs on the unit circle (norm 1 +- {tol}), "
            f"found norm {norm[first].item():.4f} at index {first}; "
            "unnormalise actions before converting them, or pass circle_tol=None"
        )
