"""Every benchmark script runs (tiny budgets) and writes its JSON; no timing is asserted."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def run(script, *args, tmp_path):
    out = tmp_path / f"{script}.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / script), *args, "--json", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(out.read_text())


def test_bench_renderer_runs(tmp_path):
    result = run("bench_renderer.py", "--batch", "4", "--seconds", "0.2", tmp_path=tmp_path)
    assert result


def test_bench_encoder_runs(tmp_path):
    result = run(
        "bench_encoder.py", "--batch", "8", "--repeats", "1", "--no-spearman", tmp_path=tmp_path
    )
    assert result
