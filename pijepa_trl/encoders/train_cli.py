"""``pijepa train-encoder``: train the embedded learned encoder on an episode store's frames.

Flags are generated from :class:`TrainEncoderCommand`: its own fields (``--data``,
``--out``, ``--progress / --no-progress``), the fields of
:class:`~pijepa_trl.encoders.self_supervised.EncoderTrainingConfig` (flat: ``--steps``,
``--threads``...) and of :class:`~pijepa_trl.encoders.learned_encoder.LearnedEncoderConfig`
(``--arch.dim``...). The shipped weights (``pijepa_trl/encoders/weights/navworld_learned.pt``)
were made by the command recorded in their metadata; ``load_encoder("navworld_learned",
weights=OUT)`` loads a file this command writes.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

from pijepa_trl.configuration import ReuseRefused, add_arguments, from_namespace
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.encoders.learned_encoder import LearnedEncoderConfig, load_backbone
from pijepa_trl.encoders.resume import load_progress, settings_differ
from pijepa_trl.encoders.self_supervised import EncoderTrainingConfig, train_encoder


@dataclass(kw_only=True)
class TrainEncoderCommand:
    """What ``pijepa train-encoder`` runs."""

    data: str
    """Episode store folder (NavWorld or any)."""
    out: str
    """Weights file to write (.pt; its folder must exist)."""
    training: EncoderTrainingConfig = field(default_factory=EncoderTrainingConfig)
    """Loss, batches and optimisation."""
    arch: LearnedEncoderConfig = field(default_factory=LearnedEncoderConfig)
    """Architecture of the encoder."""
    progress: bool = True
    """Show progress."""

    def __post_init__(self) -> None:
        if Path(self.out).suffix != ".pt":
            raise ValueError(f"out: expected a .pt file path, found {self.out!r}")

    def open(self) -> EpisodeStore:
        """The episode store, checked; ``out``'s folder must exist (``FileNotFoundError``)."""
        folder = Path(self.out).parent
        if not folder.is_dir():
            raise FileNotFoundError(f"out: expected an existing folder, found {str(folder)!r}")
        return EpisodeStore(self.data)


def register(subparsers) -> None:
    """Add the ``train-encoder`` subcommand."""
    p = subparsers.add_parser(
        "train-encoder",
        help="train the embedded NavWorld encoder self-supervised (frames only), then freeze it",
        description=(
            "Train the embedded learned encoder on the frames of an episode store's train "
            "split (plus rendered exploration sequences in its NavWorld worlds) with the soft "
            "temporal contrastive loss: no poses or actions reach the loss."
        ),
    )
    add_arguments(p, TrainEncoderCommand, flatten=("training",))
    p.set_defaults(build=_build, run=_run, parser=p, out_is_file=True)  # OUT.lock, no folder


def check_out(command: TrainEncoderCommand, store: EpisodeStore) -> None:
    """Refuse an existing ``--out`` unless it is an encoder this command trained with the same
    settings on the same store (then training again writes the same weights), and a stopped
    training's ``OUT.resume`` unless it ran with these settings (then it is resumed).

    Any other file (a world model's ``checkpoint.pt``, another encoder) is never written over:
    ``FileExistsError`` or :class:`~pijepa_trl.configuration.ReuseRefused` name why.
    """
    load_progress(command.out, command.training, command.arch, store.root)
    path = Path(command.out)
    if not path.exists():
        return
    try:
        backbone, metadata = load_backbone(path)
    except (ValueError, KeyError, TypeError) as e:
        raise FileExistsError(
            f"out: {path} exists and is not a learned-encoder checkpoint ({e}); it is never "
            "written over: use another --out"
        ) from None
    saved = {**metadata, "arch": json.loads(json.dumps(asdict(backbone.config)))}
    differ = settings_differ(saved, command.training, command.arch, store.root)
    if differ:
        raise ReuseRefused(
            f"out: {path} holds an encoder trained with other settings ({'; '.join(differ)}); "
            "use another --out, or delete it to train again"
        )


def _build(args: argparse.Namespace):
    command = from_namespace(TrainEncoderCommand, args)
    store = command.open()
    check_out(command, store)
    return store, command


def _run(built) -> int:
    store, command = built
    summary = train_encoder(
        store,
        command.out,
        config=command.training,
        encoder_config=command.arch,
        progress=command.progress,
        command="pijepa " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
    )
    print(json.dumps({k: v for k, v in summary.items() if k != "training"}))
    return 0
