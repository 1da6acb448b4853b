"""Smoke test of the main job (CleanRL style): every stage runs on a tiny budget."""

import csv
import subprocess
import sys
from pathlib import Path

from pijepa_trl.metrics import ERROR_KEYS

ROOT = Path(__file__).resolve().parents[2]


def test_plan_cast_smoke_then_cached(tmp_path):
    out = tmp_path / "run"
    cmd = [
        sys.executable,
        str(ROOT / "examples" / "plan_cast.py"),
        "--smoke",
        "--quiet",
        "--out",
        str(out),
    ]
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert first.returncode == 0, first.stderr[-3000:]
    for name in (
        "results.md",
        "results.csv",
        "trajectories.png",
        "instruction_following.csv",
        "closed_loop.csv",
        "summary.json",
    ):
        assert (out / name).is_file(), name
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert [r["method"] for r in rows] == ["Octo", "MPPI", "Octo-WM", "PiJEPA"]
    assert set(ERROR_KEYS) <= set(rows[0]) and "latency_total_ms" in rows[0]
    with (out / "instruction_following.csv").open() as f:
        assert next(csv.reader(f)) == ["behaviour", "n", "accuracy"]
    assert "ATE XY" in first.stdout
    # Second run: data, features and checkpoints come from the cache.
    stamp = (out / "world_model" / "checkpoint.pt").stat().st_mtime_ns
    second = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert second.returncode == 0, second.stderr[-3000:]
    assert (out / "world_model" / "checkpoint.pt").stat().st_mtime_ns == stamp
