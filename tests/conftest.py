"""Suite-wide markers: ``python -m pytest -m "not slow"`` is the fast subset.

Every test under ``tests/examples/`` and ``tests/benchmarks/`` (subprocess runs
of the scripts) and the modules in :data:`SLOW_MODULES` are marked ``slow``;
CI runs the full suite.
"""

import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
SLOW_FOLDERS = ("examples", "benchmarks")
#: Modules (or ``module::test``) that launch processes (torchrun, scripts) or run for seconds.
SLOW_MODULES = (
    "world_model/test_torchrun_cli.py",
    "training/test_resume_ranks.py",
    "foundation/test_cli_and_io.py::test_console_script_help_runs",
    "encoders/test_cache.py::test_torchrun_two_cpu_ranks",
    "training/test_trainer.py::test_ddp_two_processes_match_one",
    "navworld/test_cli_and_gallery.py::test_gallery_smoke",
    "evaluation/test_cli.py::test_plan_cast_script_validates_too",
    "evaluation/test_cli.py::test_broken_pipe_ends_quietly",
)


def pytest_collection_modifyitems(config, items):
    for item in items:
        try:
            rel = Path(str(item.fspath)).resolve().relative_to(HERE).as_posix()
        except ValueError:
            continue
        test = f"{rel}::{item.originalname}"
        if rel.split("/", 1)[0] in SLOW_FOLDERS or rel in SLOW_MODULES or test in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)


_HOLD = (
    "import sys, time\n"
    "from pijepa_trl.folder_lock import file_lock, folder_lock, input_lock\n"
    "how = {'read': lambda p: input_lock(p, 'data'), 'file': file_lock, 'write': folder_lock}\n"
    "lock = how[sys.argv[2]](sys.argv[1])\n"
    "with lock:\n"
    "    print('held', flush=True)\n"
    "    time.sleep(120)\n"
)


@pytest.fixture
def holder():
    """Start a process that holds a folder's lock (as a running command does), or with
    ``how="file"`` an output file's; yields it."""
    procs = []

    def hold(folder, how: str = "write") -> subprocess.Popen:
        proc = subprocess.Popen(
            [sys.executable, "-c", _HOLD, str(folder), how], stdout=subprocess.PIPE, text=True
        )
        procs.append(proc)
        assert proc.stdout.readline().strip() == "held"
        return proc

    yield hold
    for proc in procs:
        proc.kill()
        proc.wait()


@pytest.fixture
def ctrl_c_raises():
    """SIGINT raises ``KeyboardInterrupt`` here, as in a terminal, and again after the test.

    A suite started in the background of a shell script (``pytest ... &``) inherits SIGINT
    ignored, and an ignored signal stays ignored by the trainer (as it should): the tests
    that send themselves SIGINT set Python's own handler first.
    """
    import signal

    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)
