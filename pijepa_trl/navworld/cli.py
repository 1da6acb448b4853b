"""``pijepa navworld generate``: write a NavWorld episode store.

The flags are generated from :class:`GenerateCommand`, whose ``generator``
is the :class:`~pijepa_trl.navworld.generator.GeneratorConfig` that
:func:`~pijepa_trl.navworld.generator.generate_dataset` takes (flat:
``--episodes``, ``--seed``, ``--resolution``, ``--fov-deg``; nested dotted:
``--world.size``, ``--expert.segment-steps``), so its defaults exist once.
The resolved command is saved as ``<out>/config.json``; running again into
the same folder resumes with the same settings and is refused (naming the
fields that differ) with other ones (:func:`pijepa_trl.configuration.check_reuse`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from dataclasses import dataclass, field

from pijepa_trl.configuration import (
    RUNTIME,
    add_arguments,
    check_reuse,
    check_threads,
    check_writable,
    from_namespace,
    write_config,
)
from pijepa_trl.navworld.generator import (
    GeneratorConfig,
    check_generation_folder,
    generate_dataset,
)

#: Section name of the command in ``<out>/config.json``.
SECTION = "navworld_generate"


@dataclass(kw_only=True)
class GenerateCommand:
    """What ``pijepa navworld generate`` runs."""

    out: str = field(metadata=RUNTIME)
    """Output folder (an episode store; running again resumes)."""
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    """What is generated."""
    workers: int | None = field(default=None, metadata=RUNTIME)
    """Processes rendering worlds in parallel (None: up to 2 CPUs; 1: in this process)."""
    progress: bool = field(default=True, metadata=RUNTIME)
    """Show a progress bar."""

    def __post_init__(self) -> None:
        if not self.out:
            raise ValueError("out: expected a folder, found none")
        check_threads(self.workers, "workers")  # processes, one CPU each


def _build(args: argparse.Namespace) -> GenerateCommand:
    command = from_namespace(GenerateCommand, args)
    check_reuse(
        command.out, {SECTION: command}, what="the NavWorld generation", writes="store.json"
    )
    check_generation_folder(command.out, command.generator)  # also a store without config.json
    check_writable(command.out)
    return command


def _run(command: GenerateCommand) -> int:
    generator = command.generator
    summary = generate_dataset(
        command.out,
        workers=command.workers,
        progress=command.progress,
        **{f.name: getattr(generator, f.name) for f in dataclasses.fields(generator)},
    )
    # Saved once the generator accepted the folder (it refuses a store of other settings).
    write_config(command.out, {SECTION: command})
    print(json.dumps(summary))
    return 0


def register(subparsers) -> None:
    """Add ``navworld generate`` to the ``pijepa`` parser."""
    nav = subparsers.add_parser("navworld", help="the embedded NavWorld benchmark")
    sub = nav.add_subparsers(dest="navworld_command", metavar="SUBCOMMAND")
    gen = sub.add_parser(
        "generate",
        help="generate a NavWorld episode store",
        description=(
            "Generate NavWorld worlds and expert episodes (with counterfactual behaviours from "
            "shared starts) into an episode store. Deterministic: the same settings write the "
            "same bytes. Resumable: run again with the same --out and settings."
        ),
    )
    add_arguments(gen, GenerateCommand, flatten=("generator",))
    gen.set_defaults(build=_build, run=_run, parser=gen)
    nav.set_defaults(handler=lambda args: nav.print_help() or 2)
