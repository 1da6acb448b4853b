"""The ``pijepa`` console script.

Each subpackage that offers long jobs exposes ``register(subparsers)`` in its
own ``cli`` module; this file only gathers them, so subcommands live beside
the code they drive.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import io
import os
import sys
import time
import traceback
from contextlib import ExitStack, contextmanager, redirect_stderr
from pathlib import Path

import pijepa_trl
from pijepa_trl.folder_lock import file_lock, folder_lock, input_lock

#: Modules providing ``register(subparsers)``, in the order ``--help`` lists them.
COMMAND_MODULES = (
    "pijepa_trl.navworld.cli",
    "pijepa_trl.data.cli",
    "pijepa_trl.encoders.cli",
    "pijepa_trl.encoders.train_cli",
    "pijepa_trl.world_model.cli",
    "pijepa_trl.policy.cli",
    "pijepa_trl.evaluation.cli",
)


def _available(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


def build_parser(prog: str = "pijepa") -> argparse.ArgumentParser:
    """The full argument parser, with every available subcommand."""
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Policy-guided world-model planning for language-conditioned navigation.",
    )
    parser.add_argument(
        "--version", action="version", version=f"pijepa_trl {pijepa_trl.__version__}"
    )
    parser.add_argument("--debug", action="store_true", help="print the full traceback of an error")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        if _available(name):
            importlib.import_module(name).register(sub)
    return parser


def _log_file(args: argparse.Namespace, config) -> Path | None:
    out = getattr(config, "out", None) or getattr(args, "out", None)
    return Path(out) / "run.log" if out else None


#: Arguments naming folders a command reads (the store, the feature cache, the trainings
#: ``evaluate`` scores, the runs ``pool`` pools): shared-locked for its run.
INPUT_FOLDERS = ("data", "features", "world_model", "policy", "runs")


def _lock_folders(args: argparse.Namespace, held: ExitStack) -> None:
    """Lock the output folder the command writes, and share the locks of the folders it
    reads (:data:`INPUT_FOLDERS`), for its whole run (``pijepa_trl.folder_lock``).

    A ``--out`` that is a file (``train-encoder``) holds its ``OUT.lock`` instead
    (:func:`~pijepa_trl.folder_lock.file_lock`). Not on the ranks but the first under
    torchrun (one job, one lock).
    """
    if os.environ.get("RANK", "0") != "0":
        return
    out = getattr(args, "out", None)
    if out is not None:
        lock = file_lock if getattr(args, "out_is_file", False) else folder_lock
        held.enter_context(lock(out))
    for name in INPUT_FOLDERS:
        given = getattr(args, name, None)
        for folder in [given] if isinstance(given, str) else given or ():
            if not isinstance(folder, str):  # a nested config's namespace, not a path
                continue
            if out is None or Path(folder).resolve() != Path(out).resolve():
                held.enter_context(input_lock(folder, name))


#: Seconds a torchrun rank other than 0 waits before it reports a refused argument.
RANK_0_FIRST_S = 10.0


def _repeats_rank_0() -> bool:
    """True on a torchrun rank other than 0: its argument errors and its Ctrl-C report
    would repeat rank 0's, once per rank."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1 and os.environ.get("RANK", "0") != "0"


@contextmanager
def _refusals_after_rank_0():
    """On a rank other than 0, hold back what refusing the arguments writes to stderr.

    Every rank checks the same arguments; when rank 0 refuses them too, it says so and
    exits, and torchrun then stops the other ranks, silently. A rank that exited first
    would be the one torchrun reports, and rank 0 could be stopped before it says why: so
    a rank other than 0 waits ``RANK_0_FIRST_S``, and says its own refusal only when it is
    still running then (one that rank 0 did not share: a device of its own, say).
    """
    if not _repeats_rank_0():
        yield
        return
    held = io.StringIO()
    try:
        with redirect_stderr(held):
            yield
    except BaseException as e:
        if (isinstance(e, SystemExit) and e.code not in (0, None)) or isinstance(e, _Refused):
            time.sleep(RANK_0_FIRST_S)
            sys.stderr.write(held.getvalue())
        raise


class _Refused(Exception):
    """Arguments refused before any work (exit status 2); the message is already written."""


def _report(error: BaseException, *, log: Path | None, debug: bool, prog: str) -> None:
    """One ``error:`` line on stderr; the traceback to ``log`` (or the terminal with --debug)."""
    text = "".join(traceback.format_exception(error))
    message = str(error) or type(error).__name__
    if debug:
        sys.stderr.write(text)
    elif log is not None and log.parent.is_dir():  # never create a folder just for the log
        try:
            with log.open("a") as f:
                f.write(text)
            message += f" (traceback in {log}; --debug prints it)"
        except OSError:
            message += " (--debug prints the traceback)"
    else:
        message += " (--debug prints the traceback)"
    if _repeats_rank_0():  # a rank's own failure: each may differ, so each says which it is
        prog += f" (rank {os.environ['RANK']})"
    print(f"{prog}: error: {message}", file=sys.stderr)


def main(argv: list[str] | None = None, *, prog: str = "pijepa") -> int:
    """Entry point of ``pijepa``; returns the process exit code.

    Exit status 2: invalid arguments (checked before any work, ``error:
    <expected>, <found>``); 1: the job failed (one ``error:`` line, the
    traceback in the run's ``run.log`` or on the terminal with ``--debug``);
    0 otherwise, also when the reader of stdout goes away (``| head``).
    """
    parser = build_parser(prog)
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv  # accepted anywhere (also after the subcommand)
    with _refusals_after_rank_0():
        args = parser.parse_args([a for a in argv if a != "--debug"])
    handler = getattr(args, "handler", None)
    build = getattr(args, "build", None)
    if handler is None and build is None:
        parser.print_help()
        return 0 if args.command is None else 2
    with ExitStack() as held:  # the folders' locks, released at the very end
        return _run_command(args, getattr(args, "parser", parser), held, debug=debug)


def _run_command(args, sub: argparse.ArgumentParser, held: ExitStack, *, debug: bool) -> int:
    """Lock the folders, check the arguments, run; the exit code as :func:`main`'s."""
    build, handler = getattr(args, "build", None), getattr(args, "handler", None)
    config = None
    try:
        try:
            with _refusals_after_rank_0():
                try:
                    _lock_folders(args, held)  # before the checks: see pijepa_trl.folder_lock
                    if build is not None:
                        config = build(args)
                except (ValueError, TypeError, FileNotFoundError, FileExistsError) as e:
                    if debug:
                        traceback.print_exc()
                    print(f"{sub.prog}: error: {e}", file=sys.stderr)  # argparse's form
                    raise _Refused from e
        except _Refused:
            return 2
        try:
            code = int((args.run(config) if build is not None else handler(args)) or 0)
            sys.stdout.flush()  # a closed pipe shows here, inside the handler below
            return code
        except KeyboardInterrupt as e:  # a training says where its checkpoint stands
            if not _repeats_rank_0():
                print(f"{sub.prog}: interrupted" + (f": {e}" if str(e) else ""), file=sys.stderr)
            return 130
        except BrokenPipeError:
            raise
        except Exception as e:  # noqa: BLE001 - the CLI boundary: one line, the traceback logged
            _report(e, log=_log_file(args, config), debug=debug, prog=sub.prog)
            return 1
    except BrokenPipeError:
        # The reader left (``pijepa data info ... | head``): stop quietly.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
