"""Every command the README shows parses: its flags are ones the parsers know.

Only the parsing is checked (paths in the README are the user's, not this machine's);
a flag renamed in the code and not in the README fails here.
"""

import argparse
import shlex
from pathlib import Path

import pytest

from pijepa_trl.cli import build_parser
from pijepa_trl.evaluation.cli import add_plan_arguments

README = Path(__file__).resolve().parents[2] / "README.md"


def readme_commands() -> list[list[str]]:
    """The ``python examples/plan_cast.py ...`` and ``pijepa ...`` lines of the README's
    bash blocks, continuation lines joined, comments dropped."""
    commands, block, pending = [], False, ""
    for line in README.read_text().splitlines():
        if line.startswith("```"):
            block = line.strip() == "```bash"
            continue
        if not block:
            continue
        text = pending + line.split(" #", 1)[0].strip()
        if text.endswith("\\"):
            pending = text[:-1] + " "
            continue
        pending = ""
        words = shlex.split(text)
        if words[:2] == ["python", "examples/plan_cast.py"] or words[:1] == ["pijepa"]:
            commands.append(words)
    return commands


def test_the_readme_shows_the_main_job_and_the_commands():
    commands = readme_commands()
    assert ["python", "examples/plan_cast.py"] in commands
    assert sum(c[0] == "pijepa" for c in commands) >= 8


@pytest.mark.parametrize("words", readme_commands(), ids=" ".join)
def test_every_readme_command_parses(words):
    if words[0] == "pijepa":
        parser, args = build_parser(), words[1:]
    else:
        parser, args = argparse.ArgumentParser(prog="plan_cast.py"), words[2:]
        add_plan_arguments(parser)
    parser.exit_on_error = False
    try:
        parser.parse_args(args)
    except SystemExit as e:  # subparsers exit on their own errors
        pytest.fail(f"{' '.join(words)}: the parser refused it (exit {e.code})")
