"""Every evaluated case of a run, one CSV row each: what pooling over runs reads.

``results.md`` and ``summary.json`` hold means and intervals; these files keep
what they were computed from, so that runs of several NavWorld generator seeds
(or any other runs over the same methods) can be compared and pooled
afterwards (:mod:`pijepa_trl.evaluation.pooled`) without re-running anything:

* ``open_loop_windows.csv``: one row per method x window x seed of the open
  loop, with the window's behaviour and every trajectory error of
  :data:`pijepa_trl.metrics.ERROR_KEYS`;
* ``closed_loop_tasks.csv``: one row per method x task of the closed loop,
  with the task's behaviour, success (0/1), final distance (m), steps, and its
  closest approach to the goal (m) with the heading error there (deg), and for a
  method that explores the share of its steps that did (blank otherwise).

Floats are written with 9 significant digits, enough to read float32 back exactly;
the readers return float32, so statistics on what they read equal the run's own.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch

from pijepa_trl.evaluation.closed_loop import ClosedLoopResult
from pijepa_trl.evaluation.tables import write_csv
from pijepa_trl.metrics import ERROR_KEYS

OPEN_LOOP_CASES = "open_loop_windows.csv"
CLOSED_LOOP_CASES = "closed_loop_tasks.csv"
OPEN_LOOP_COLUMNS = ("method", "window", "seed", "behaviour", *ERROR_KEYS)
CLOSED_LOOP_COLUMNS = ("method", "task", "behaviour", "success", "final_distance", "steps")
#: Written by this version, read when present (files of earlier runs lack them).
CLOSED_LOOP_OPTIONAL = ("closest_distance", "closest_heading_deg", "explored_share")


def _exact(x: float) -> str:
    return f"{float(x):.9g}"


def write_open_loop_cases(
    path: str | Path,
    errors: Mapping[str, Mapping[str, torch.Tensor]],
    behaviours: Sequence[str] | None = None,
) -> None:
    """``errors`` ``{method: {key: (N, S)}}`` (windows, seeds) -> ``path``, atomically."""
    rows = []
    for method, errs in errors.items():
        n, s = errs[ERROR_KEYS[0]].shape
        if behaviours is not None and len(behaviours) != n:
            raise ValueError(f"behaviours: expected one per window ({n}), found {len(behaviours)}")
        values = {k: errs[k].tolist() for k in ERROR_KEYS}  # key -> N lists of S
        for window in range(n):
            for seed in range(s):
                rows.append(
                    {
                        "method": method,
                        "window": window,
                        "seed": seed,
                        "behaviour": "unknown" if behaviours is None else behaviours[window],
                        **{k: _exact(values[k][window][seed]) for k in ERROR_KEYS},
                    }
                )
    write_csv(path, rows)


def write_closed_loop_cases(path: str | Path, results: Mapping[str, ClosedLoopResult]) -> None:
    """Each method's closed-loop tasks -> ``path``, atomically."""
    rows = []
    for method, r in results.items():
        behaviour = r.behaviour or ["unknown"] * r.success.numel()
        for task, (ok, dist, steps) in enumerate(
            zip(r.success.tolist(), r.final_distance.tolist(), r.steps.tolist(), strict=True)
        ):
            row = {
                "method": method,
                "task": task,
                "behaviour": behaviour[task],
                "success": int(bool(ok)),
                "final_distance": _exact(dist),
                "steps": int(steps),
            }
            for column in CLOSED_LOOP_OPTIONAL:
                values = getattr(r, column)
                row[column] = "" if values is None else _exact(float(values[task]))
            rows.append(row)
    write_csv(path, rows)


def _rows(path: Path, columns: Sequence[str]) -> list[dict[str, str]]:
    """The rows of a cases CSV, its header checked."""
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: expected the per-case file the main job writes (`pijepa plan` or "
            "`examples/plan_cast.py`; a cached rerun of an older run writes it), found no file"
        )
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in columns if c not in (reader.fieldnames or ())]
        if missing:
            raise ValueError(
                f"{path}: expected the columns {list(columns)}, found {reader.fieldnames}"
            )
        rows = list(reader)
    if not rows:
        raise ValueError(f"{path}: expected at least one case, found none")
    return rows


def _number(text: str, *, path: Path, line: int, column: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(
            f"{path}, row {line}: expected a number in {column!r}, found {text!r}"
        ) from None
    if math.isnan(value):
        raise ValueError(f"{path}, row {line}: expected a number in {column!r}, found NaN")
    return value


def _integer(text: str, *, path: Path, line: int, column: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ValueError(
            f"{path}, row {line}: expected an integer in {column!r}, found {text!r}"
        ) from None


def read_open_loop_cases(
    path: str | Path,
) -> tuple[dict[str, dict[str, torch.Tensor]], list[str]]:
    """``open_loop_windows.csv`` -> ``({method: {key: (N, S) float32}}, behaviour per window)``.

    Every method must hold the same windows x seeds, each once.
    """
    path = Path(path)
    rows = _rows(path, OPEN_LOOP_COLUMNS)
    cells: dict[str, dict[tuple[int, int], list[float]]] = {}
    behaviour: dict[int, str] = {}
    for line, row in enumerate(rows, start=2):
        key = tuple(_integer(row[c], path=path, line=line, column=c) for c in ("window", "seed"))
        per_method = cells.setdefault(row["method"], {})
        if key in per_method:
            raise ValueError(
                f"{path}, row {line}: window {key[0]} seed {key[1]} of {row['method']!r} twice"
            )
        per_method[key] = [_number(row[k], path=path, line=line, column=k) for k in ERROR_KEYS]
        behaviour.setdefault(key[0], row["behaviour"])
    first = next(iter(cells.values()))
    windows = sorted({w for w, _ in first})
    seeds = sorted({s for _, s in first})
    expected = {(w, s) for w in windows for s in seeds}
    errors = {}
    for method, per_method in cells.items():
        if set(per_method) != expected:
            raise ValueError(
                f"{path}: expected every method on the same {len(windows)} windows x "
                f"{len(seeds)} seeds, found {len(per_method)} cases for {method!r}"
            )
        grid = torch.tensor(
            [[per_method[w, s] for s in seeds] for w in windows], dtype=torch.float32
        )  # (N, S, keys)
        errors[method] = {k: grid[..., i] for i, k in enumerate(ERROR_KEYS)}
    return errors, [behaviour[w] for w in windows]


def _optional_column(
    items: list[tuple[int, dict[str, str]]], column: str, *, path: Path
) -> torch.Tensor | None:
    """A column of CLOSED_LOOP_OPTIONAL as floats, or None where the file or a row lacks it."""
    if any(not r.get(column) for _, r in items):
        return None
    values = [_number(r[column], path=path, line=line, column=column) for line, r in items]
    return torch.tensor(values, dtype=torch.float32)


def read_closed_loop_cases(path: str | Path) -> dict[str, ClosedLoopResult]:
    """``closed_loop_tasks.csv`` -> ``{method: ClosedLoopResult}`` (tasks in file order)."""
    path = Path(path)
    rows = _rows(path, CLOSED_LOOP_COLUMNS)
    grouped: dict[str, list[tuple[int, dict[str, str]]]] = {}
    for line, row in enumerate(rows, start=2):
        grouped.setdefault(row["method"], []).append((line, row))
    out = {}
    for method, items in grouped.items():
        tasks = [_integer(r["task"], path=path, line=line, column="task") for line, r in items]
        if tasks != list(range(len(tasks))):
            raise ValueError(
                f"{path}: expected the tasks of {method!r} numbered 0..{len(tasks) - 1} in "
                f"order, found {tasks[:5]}..."
            )
        success, distance = [], []
        for line, r in items:
            if r["success"] not in ("0", "1"):
                raise ValueError(
                    f"{path}, row {line}: expected success 0 or 1, found {r['success']!r}"
                )
            success.append(r["success"] == "1")
            distance.append(
                _number(r["final_distance"], path=path, line=line, column="final_distance")
            )
        out[method] = ClosedLoopResult(
            success=torch.tensor(success),
            final_distance=torch.tensor(distance, dtype=torch.float32),
            steps=torch.tensor(
                [_integer(r["steps"], path=path, line=line, column="steps") for line, r in items]
            ),
            behaviour=[r["behaviour"] for _, r in items],
            **{c: _optional_column(items, c, path=path) for c in CLOSED_LOOP_OPTIONAL},
        )
    return out
