"""Each evaluation unit's result on disk, with the fingerprint it was computed from.

The results hold tensors and builtin containers only, so they load with
``weights_only=True`` (:func:`~pijepa_trl.training.checkpoint.safe_torch_load`),
and are written atomically: an interrupted run leaves each entry whole or absent.

A long unit also keeps its finished pieces (an open loop's seeds, a closed loop's
rounds) under ``partial/<unit>/`` as they finish, with the unit's fingerprint: a
unit stopped by a signal or a crash loses only the piece it was in, and the next
run computes the rest. They are removed once the whole unit is stored.
"""

from __future__ import annotations

import contextlib
import dataclasses
import shutil
from pathlib import Path

import torch

from pijepa_trl.evaluation.closed_loop import ClosedLoopResult
from pijepa_trl.evaluation.open_loop import MethodPlans
from pijepa_trl.io import atomic_torch_save
from pijepa_trl.policy.report import InstructionFollowingRow
from pijepa_trl.training.checkpoint import safe_torch_load

#: ``(kind, method)``, or ``(kind, method, part, parts)`` for a part of a closed loop.
Unit = tuple


def to_plain(result):
    """A unit's result as tensors and builtin containers (cached with ``weights_only=True``)."""
    if isinstance(result, torch.Tensor):
        return {"type": "tensor", "data": result}
    if isinstance(result, ClosedLoopResult):
        return {"type": "closed_loop", "data": dataclasses.asdict(result)}
    if isinstance(result, MethodPlans):
        return {"type": "open_loop", "data": {"poses": result.poses, **result.diagnostics}}
    if isinstance(result, dict):
        return {"type": "mapping", "data": dict(result)}
    rows = [dataclasses.asdict(r) if dataclasses.is_dataclass(r) else dict(r) for r in result]
    return {"type": "rows", "data": rows}


def from_plain(stored: dict):
    kind, data = stored["type"], stored["data"]
    if kind == "tensor":
        return data
    if kind == "closed_loop":
        return ClosedLoopResult(**data)
    if kind == "open_loop":
        data = dict(data)
        return MethodPlans(data.pop("poses"), data)
    if kind == "mapping":
        return dict(data)
    return [InstructionFollowingRow(**row) for row in data]


class ResultCache:
    """Per-unit results under ``folder``, each stored with its fingerprint (atomic writes).

    Entries hold tensors and builtin containers only and load with
    ``weights_only=True``: a planted file cannot run code.
    """

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)

    def path(self, unit: Unit) -> Path:
        kind, name = unit[:2]
        part = f"-part{unit[2] + 1}of{unit[3]}" if len(unit) > 2 else ""
        return self.folder / f"{kind}-{name}{part}.pt"

    def load(self, unit: Unit, fingerprint: str):
        """The cached result, or None when absent, unreadable or computed from other inputs."""
        return self._load(self.path(unit), fingerprint)

    @staticmethod
    def _load(path: Path, fingerprint: str):
        if not path.is_file():
            return None
        try:
            stored = safe_torch_load(path, map_location="cpu")
            if not isinstance(stored, dict) or stored.get("fingerprint") != fingerprint:
                return None
            return from_plain(stored["result"])
        except Exception:  # a damaged or foreign cache entry is recomputed, never trusted
            return None

    def save(self, unit: Unit, fingerprint: str, result) -> None:
        self._save(self.path(unit), fingerprint, result)

    @staticmethod
    def _save(path: Path, fingerprint: str, result) -> None:
        atomic_torch_save(path, {"fingerprint": fingerprint, "result": to_plain(result)})

    def pieces_folder(self, unit: Unit) -> Path:
        """``partial/<unit>/``: the finished pieces of ``unit`` (a folder per unit, so that
        one method's name that begins another's, ``Octo`` and ``Octo-WM``, keeps them apart)."""
        return self.folder / "partial" / self.path(unit).stem

    def load_piece(self, unit: Unit, piece: str, fingerprint: str):
        """A finished piece of ``unit`` computed from these inputs, or None."""
        return self._load(self.pieces_folder(unit) / f"{piece}.pt", fingerprint)

    def save_piece(self, unit: Unit, piece: str, fingerprint: str, result) -> None:
        self._save(self.pieces_folder(unit) / f"{piece}.pt", fingerprint, result)

    def drop_pieces(self, unit: Unit) -> None:
        """Remove ``unit``'s pieces (once the whole unit is stored), and ``partial/`` once empty."""
        folder = self.pieces_folder(unit)
        shutil.rmtree(folder, ignore_errors=True)
        with contextlib.suppress(OSError):  # another unit's pieces are still there
            folder.parent.rmdir()


__all__ = ["ResultCache", "Unit", "from_plain", "to_plain"]
