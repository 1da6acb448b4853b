import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.examples import load_example

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "swap_planners.py"


def test_swap_planners_example_runs_with_a_tiny_budget():
    out = subprocess.run(
        [
            sys.executable,
            str(EXAMPLE),
            "--episodes",
            "2",
            "--horizon",
            "2",
            "--candidates",
            "4",
            "--iterations",
            "1",
            "--top-k",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    for name in ("torchrl CEMPlanner", "torchrl MPPIPlanner", "pijepa PolicyPriorMPPIPlanner"):
        line = next(line for line in lines if line.startswith(name))
        assert math.isfinite(float(line.rsplit(" ", 1)[1]))


@pytest.mark.parametrize(
    "argv, says",
    [
        (["--horizon", "0"], "--horizon: expected >= 1, found 0"),
        (["--top-k", "100"], "num_elites: expected 1 <= num_elites <= num_samples (32)"),
        (["--wm", "nowhere", "--data", "x", "--cache", "y"], "--wm: no checkpoint at nowhere"),
    ],
)
def test_swap_planners_refuses_bad_arguments_in_one_line(argv, says, capsys):
    # these were tracebacks, some after the planners were built
    with pytest.raises(SystemExit) as e:
        load_example("swap_planners").main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and says in err[-1], err
