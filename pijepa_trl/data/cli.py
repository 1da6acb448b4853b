"""``pijepa data ...``: import datasets into an episode store, summarise a store, and
check it.

The flags are generated from :class:`ImportCommand`, :class:`InfoCommand` and
:class:`VerifyCommand`.
``data import`` nests the importers' own configs,
:class:`~pijepa_trl.data.cast.CastConfig` and :class:`~pijepa_trl.data.gnm.GNMConfig`
(their fields flat: ``--white-threshold``, ``--holdout-fraction``,
``--labels.horizon``), so their defaults exist once; ``--image-size`` and
``--resize`` apply to both formats.

An import writes no ``config.json``: several imports may go into one store
(one CAST dataset after another, or GNM datasets side by side), each recorded
with its settings in the store's ``import.json``, and a resumed import checks
episode by episode that what is stored is what it would write (other options:
an error naming the episode, or ``--overwrite``).

Examples::

    pijepa data import --format cast ~/CAST --out data/cast --image-size 128 128
    pijepa data import --format cast ~/CAST --out data/cast --datasets cast_filtered_dataset
    pijepa data import --format gnm ~/gnm/recon --out data/recon --splits ~/gnm/data_splits/recon \
        --dataset recon --metres-per-step 0.25 --image-size 96 96 --test-as val
    pijepa data import --format gnm ~/gnm/recon --out data/recon  # 10% val hold-out, labels
    pijepa data info data/cast [--json]
    pijepa data verify data/cast [--delete-damaged]  # exit 1 when some are damaged
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Literal

from pijepa_trl.configuration import (
    POSITIONAL,
    ReuseRefused,
    add_arguments,
    check_folder_owner,
    check_writable,
    from_namespace,
)
from pijepa_trl.data.cast import CastConfig, import_cast
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.data.gnm import GNMConfig, import_gnm
from pijepa_trl.data.info import format_summary, store_summary
from pijepa_trl.data.resize import DEFAULT_RESIZE
from pijepa_trl.data.sources import check_import_source, check_resumed_import
from pijepa_trl.data.verify import verify_store
from pijepa_trl.folder_lock import folder_lock, input_lock
from pijepa_trl.navworld.generator import is_generated_store

#: Importer fields set from the command's own (shared by both formats).
SHARED = ("image_size", "resize", "skip_damaged")


@dataclass(kw_only=True)
class ImportCommand:
    """What ``pijepa data import`` runs."""

    src: str = field(metadata=POSITIONAL)
    """CAST: a dataset folder or a folder of datasets; GNM: a dataset folder of trajectories."""
    format: Literal["cast", "gnm"]
    """Source format: ``cast`` (RLDS / TFRecord) or ``gnm`` (trajectory folders)."""
    out: str
    """Episode store folder (created; running again resumes)."""
    image_size: tuple[int, int] | None = None
    """Bring frames to H W with --resize (None keeps the stored size)."""
    resize: str = DEFAULT_RESIZE
    """How --image-size is reached: ``crop`` (centre crop to the aspect ratio, then resize)
    or ``squash``."""
    overwrite: bool = False
    """Rewrite episodes already in the store (otherwise they are checked and skipped)."""
    skip_damaged: bool = False
    """Leave out the episodes (GNM: trajectories) that break the format, listed with why in
    the store's import.json, instead of stopping at the first."""
    memory_budget_mb: float | None = None
    """Refuse any single episode larger than this in memory (MiB; None: no limit)."""
    progress: bool = True
    """Show progress."""
    datasets: tuple[str, ...] | None = None
    """CAST only: import these dataset names (None: every one found)."""
    rlds_splits: tuple[str, ...] | None = None
    """CAST only: import these RLDS splits (None: all)."""
    cast: CastConfig = field(default_factory=CastConfig)
    """CAST conversion options (--format cast)."""
    gnm: GNMConfig = field(default_factory=GNMConfig)
    """GNM conversion options (--format gnm)."""

    def __post_init__(self) -> None:
        if self.format not in ("cast", "gnm"):
            raise ValueError(f"format: expected cast or gnm, found {self.format!r}")
        if self.memory_budget_mb is not None and not self.memory_budget_mb > 0:
            raise ValueError(
                f"memory_budget_mb: expected none or > 0, found {self.memory_budget_mb}"
            )
        self.import_config()  # validates image_size and resize

    def import_config(self) -> CastConfig | GNMConfig:
        """The importer's config of :attr:`format`, with the shared fields (:data:`SHARED`)."""
        base = self.cast if self.format == "cast" else self.gnm
        return dataclasses.replace(base, **{name: getattr(self, name) for name in SHARED})


@dataclass(kw_only=True)
class InfoCommand:
    """What ``pijepa data info`` prints."""

    dir: str = field(metadata=POSITIONAL)
    """Episode store folder."""
    json: bool = False
    """Print JSON rather than text."""
    actions: bool = True
    """Include the action statistics of the train split (--no-actions is faster)."""


@dataclass(kw_only=True)
class VerifyCommand:
    """What ``pijepa data verify`` checks."""

    dir: str = field(metadata=POSITIONAL)
    """Episode store folder."""
    delete_damaged: bool = False
    """Delete the damaged episodes' folders once all are checked; running the import or
    the generation again then writes them back."""
    json: bool = False
    """Print JSON rather than text."""
    progress: bool = True
    """Show progress."""


def _build_import(args: argparse.Namespace) -> ImportCommand:
    command = from_namespace(ImportCommand, args)
    if not Path(command.src).exists():
        raise FileNotFoundError(f"src: expected an existing folder, found {command.src!r}")
    splits = command.gnm.splits if command.format == "gnm" else None
    if splits is not None and not Path(splits).is_dir():
        raise FileNotFoundError(f"splits: expected a folder of split files, found {splits!r}")
    # an import records itself in the store (import.json), never in a config.json: a folder
    # with one holds another command's output (a main-job run, a training, a NavWorld store)
    check_folder_owner(command.out, (), what="out", writes="store.json")
    if is_generated_store(command.out):  # e.g. a main-job run's data/, which has no config.json
        raise ReuseRefused(
            f"out: {command.out} holds a generated NavWorld store; imported episodes go into a "
            "store of their own: use another output folder"
        )
    check_writable(command.out)
    check_import_source(
        command.format, command.src, datasets=command.datasets, splits=command.rlds_splits
    )
    if not command.overwrite:
        check_resumed_import(
            command.format,
            command.src,
            command.out,
            command.import_config(),
            datasets=command.datasets,
        )
    return command


def _run_import(command: ImportCommand) -> int:
    budget = None if command.memory_budget_mb is None else int(command.memory_budget_mb * 2**20)
    common = dict(
        config=command.import_config(),
        overwrite=command.overwrite,
        memory_budget_bytes=budget,
        progress=command.progress,
    )
    if command.format == "cast":
        report = import_cast(
            command.src,
            command.out,
            datasets=command.datasets,
            splits=command.rlds_splits,
            **common,
        )
    else:
        report = import_gnm(command.src, command.out, **common)
    print(
        f"{command.out}: wrote {report.written} episodes ({report.steps} steps), "
        f"skipped {report.skipped} already present; per split {report.per_split}; "
        f"largest episode {report.peak_episode_bytes / 2**20:.1f} MiB"
    )
    return 0


def _build_info(args: argparse.Namespace) -> tuple[InfoCommand, EpisodeStore]:
    command = from_namespace(InfoCommand, args)
    return command, EpisodeStore(command.dir)  # "not an episode store" otherwise


def _run_info(built: tuple[InfoCommand, EpisodeStore]) -> int:
    command, store = built
    summary = store_summary(store, actions=command.actions)
    print(json.dumps(summary, indent=2) if command.json else format_summary(summary))
    return 0


def _build_verify(args: argparse.Namespace) -> tuple[VerifyCommand, EpisodeStore]:
    command = from_namespace(VerifyCommand, args)
    return command, EpisodeStore(command.dir)


def _run_verify(built: tuple[VerifyCommand, EpisodeStore]) -> int:
    """Exit status 0 when every episode is whole, 1 when some are damaged (deleted or not)."""
    command, store = built
    # deleting writes the store: no import or generation may be writing it meanwhile
    lock = folder_lock if command.delete_damaged else partial(input_lock, name="dir")
    with lock(store.root):
        report = verify_store(store, delete=command.delete_damaged, progress=command.progress)
    if command.json:
        print(json.dumps(dataclasses.asdict(report), indent=2))
    else:
        for entry in report.damaged:
            print(f"damaged: {entry['folder']}: {entry['problem']}")
        line = f"{store.root}: {report.episodes} episodes checked, {len(report.damaged)} damaged"
        if report.deleted:
            line += " deleted; run the import or the generation again to write them back"
        elif report.damaged:
            line += " found; --delete-damaged removes them, then the import or the generation "
            line += "writes them back"
        else:
            line += " found"
        if report.unfingerprinted:
            line += (
                f" ({report.unfingerprinted} written without a fingerprint: content not compared)"
            )
        print(line)
    return 1 if report.damaged else 0


def register(subparsers) -> None:
    """Add ``data import``, ``data info`` and ``data verify`` to the ``pijepa`` parser."""
    data = subparsers.add_parser(
        "data", help="import datasets into an episode store; summarise a store"
    )
    sub = data.add_subparsers(dest="data_command", metavar="ACTION", required=True)

    imp = sub.add_parser(
        "import",
        help="convert CAST (RLDS/TFRecord) or GNM folders into an episode store",
        description=(
            "Convert CAST (RLDS / TFRecord) or GNM trajectory folders into an episode store, "
            "streaming one episode at a time. Resumable: run again with the same --out."
        ),
    )
    add_arguments(imp, ImportCommand, exclude=("cast", "gnm"))
    for name, config in (("cast", CastConfig), ("gnm", GNMConfig)):
        group = imp.add_argument_group(name, f"{name.upper()} conversion (--format {name} only)")
        add_arguments(group, config, dest=f"{name}.", exclude=[f"{name}.{s}" for s in SHARED])
    imp.set_defaults(build=_build_import, run=_run_import, parser=imp)

    info = sub.add_parser(
        "info", help="episodes/steps per split, instructions, placeholders, action statistics"
    )
    add_arguments(info, InfoCommand)
    info.set_defaults(build=_build_info, run=_run_info, parser=info)

    verify = sub.add_parser(
        "verify",
        help="check every episode against what was written; delete the damaged ones",
        description=(
            "Read every episode of a store and check it against what was written (its "
            "arrays, their shapes, finite poses, its content fingerprint). Exit status 1 "
            "when some are damaged. With --delete-damaged their folders are removed, so "
            "that running the import or the generation again writes them back."
        ),
    )
    add_arguments(verify, VerifyCommand)
    verify.set_defaults(build=_build_verify, run=_run_verify, parser=verify)
