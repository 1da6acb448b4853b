"""Bounds normalisation of actions to [-1, 1] from 1st / 99th percentiles.

One normaliser per action space (policy start frame, world-model local frame),
fitted on the train split only and saved as JSON beside the checkpoint that
uses it.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import torch

from pijepa_trl.checks import check_finite, check_min_ndim
from pijepa_trl.io import atomic_write_json

_FORMAT = "pijepa_trl.bounds_normalizer/1"
#: Ranges narrower than this are treated as constant: they normalise to 0.
_MIN_RANGE = 1e-8


@dataclass(frozen=True)
class NormalizeResult:
    """Normalised values and the fraction of entries that had to be clipped."""

    values: torch.Tensor
    clipped_fraction: float


@dataclass
class BoundsNormalizer:
    """Maps each action dimension from ``[low, high]`` to ``[-1, 1]``.

    ``low`` and ``high`` have shape ``(A,)``, or ``(H, A)`` when fitted per
    chunk step (as Octo does). Fit it with :meth:`fit` on train-split actions.

    Example:
        >>> x = torch.linspace(0, 1, 101)[:, None].repeat(1, 2)  # (N, A)
        >>> norm = BoundsNormalizer.fit(x, action_space="local")
        >>> [round(v, 3) for v in norm.low.tolist() + norm.high.tolist()]
        [0.01, 0.01, 0.99, 0.99]
        >>> res = norm.normalize(x)
        >>> round(res.clipped_fraction, 4)
        0.0198
    """

    low: torch.Tensor
    high: torch.Tensor
    per_step: bool = False
    action_space: str = ""
    percentiles: tuple[float, float] = (1.0, 99.0)
    split: str = "train"
    n_samples: int = 0
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.low = torch.as_tensor(self.low, dtype=torch.float32)
        self.high = torch.as_tensor(self.high, dtype=torch.float32)
        if self.low.shape != self.high.shape:
            raise ValueError(
                f"low and high must have one shape, found {tuple(self.low.shape)} "
                f"and {tuple(self.high.shape)}"
            )
        expected_ndim = 2 if self.per_step else 1
        if self.low.ndim != expected_ndim:
            raise ValueError(
                f"expected bounds of {expected_ndim} dims ({'(H, A)' if self.per_step else '(A,)'}), "
                f"found shape {tuple(self.low.shape)}"
            )
        if (self.high < self.low).any():
            raise ValueError(
                f"high < low somewhere: low={self.low.tolist()}, high={self.high.tolist()}"
            )

    @classmethod
    def fit(
        cls,
        actions: torch.Tensor,
        *,
        per_step: bool = False,
        action_space: str = "",
        percentiles: tuple[float, float] = (1.0, 99.0),
        split: str = "train",
    ) -> BoundsNormalizer:
        """Fit bounds on ``actions``: (N, A), or (N, H, A) chunks.

        With ``per_step=True`` the bounds are per chunk step, from (N, H, A);
        otherwise every leading dimension is pooled.
        """
        if split != "train":
            raise ValueError(
                f"normalisation statistics must come from the train split only, found split={split!r}"
            )
        check_finite(actions, "actions")
        lo_q, hi_q = percentiles
        if not 0 <= lo_q < hi_q <= 100:
            raise ValueError(f"percentiles: expected 0 <= low < high <= 100, found {percentiles}")
        if per_step:
            check_min_ndim(actions, 3, "actions", "(N, H, A) for per-step bounds")
            flat = actions.reshape(-1, *actions.shape[-2:]).double()  # (N, H, A)
        else:
            check_min_ndim(actions, 2, "actions", "(N, A)")
            flat = actions.reshape(-1, actions.shape[-1]).double()  # (N, A)
        if flat.shape[0] == 0:
            raise ValueError("actions: expected at least one sample to fit bounds, found none")
        q = torch.tensor([lo_q / 100, hi_q / 100], dtype=flat.dtype)
        low, high = torch.quantile(flat, q, dim=0)
        return cls(
            low=low.float(),
            high=high.float(),
            per_step=per_step,
            action_space=action_space,
            percentiles=(float(lo_q), float(hi_q)),
            split=split,
            n_samples=int(flat.shape[0]),
        )

    @property
    def dim(self) -> int:
        """Action dimension A."""
        return int(self.low.shape[-1])

    def _bounds_for(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if x.shape[-self.low.ndim :] != self.low.shape:
            layout = "(..., H, A)" if self.per_step else "(..., A)"
            raise ValueError(
                f"expected actions shaped {layout} with trailing {tuple(self.low.shape)}, "
                f"found shape {tuple(x.shape)}"
            )
        return self.low.to(x), self.high.to(x)

    def normalize(self, x: torch.Tensor) -> NormalizeResult:
        """Map ``x`` to ``[-1, 1]``, clipping what falls outside the bounds."""
        check_finite(x, "actions")
        low, high = self._bounds_for(x)
        span = high - low
        constant = span < _MIN_RANGE
        scaled = 2 * (x - low) / torch.where(constant, torch.ones_like(span), span) - 1
        scaled = torch.where(constant, torch.zeros_like(scaled), scaled)
        clipped = scaled.abs() > 1
        frac = float(clipped.float().mean()) if clipped.numel() else 0.0
        return NormalizeResult(scaled.clamp(-1, 1), frac)

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        """Map normalised values back to the original units."""
        check_finite(x, "normalised actions")
        low, high = self._bounds_for(x)
        return (x + 1) / 2 * (high - low) + low

    def state_dict(self) -> dict:
        """A JSON-serialisable description of the normaliser."""
        return {
            "format": _FORMAT,
            "low": self.low.tolist(),
            "high": self.high.tolist(),
            "per_step": self.per_step,
            "action_space": self.action_space,
            "percentiles": list(self.percentiles),
            "split": self.split,
            "n_samples": self.n_samples,
            "extra": self.extra,
        }

    @classmethod
    def from_state_dict(cls, state: dict) -> BoundsNormalizer:
        """Inverse of :meth:`state_dict`."""
        if state.get("format") != _FORMAT:
            raise ValueError(
                f"expected a normaliser of format {_FORMAT!r}, found {state.get('format')!r}"
            )
        return cls(
            low=torch.tensor(state["low"]),
            high=torch.tensor(state["high"]),
            per_step=bool(state["per_step"]),
            action_space=state.get("action_space", ""),
            percentiles=tuple(state.get("percentiles", (1.0, 99.0))),
            split=state.get("split", "train"),
            n_samples=int(state.get("n_samples", 0)),
            extra=dict(state.get("extra", {})),
        )

    def save(self, path: str | os.PathLike) -> None:
        """Write the normaliser as JSON to ``path``, atomically."""
        atomic_write_json(path, self.state_dict())

    @classmethod
    def load(cls, path: str | os.PathLike) -> BoundsNormalizer:
        """Read a normaliser written by :meth:`save`."""
        path = Path(path)
        try:
            state = json.loads(path.read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"no normaliser at {path}") from None
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not a valid normaliser JSON ({e})") from None
        return cls.from_state_dict(state)
