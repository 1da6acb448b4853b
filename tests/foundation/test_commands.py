"""Every converted ``pijepa`` subcommand is generated from its dataclasses (docs/architecture.md).

For each command: ``--help`` lists one flag per dataclass field (nested ones
included) with its docstring, the flags' defaults are the library's own
(nothing is copied), and a bad value is one ``error:`` line with exit status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import typing

import pytest

from pijepa_trl.cli import build_parser, main
from pijepa_trl.configuration import field_docs, from_namespace
from pijepa_trl.data.cast import CastConfig
from pijepa_trl.data.cli import SHARED, ImportCommand, InfoCommand
from pijepa_trl.data.gnm import GNMConfig
from pijepa_trl.encoders import DEFAULT_ENCODER
from pijepa_trl.encoders.cache import DEFAULT_BATCH_SIZE, DEFAULT_DTYPE
from pijepa_trl.encoders.cli import EncodeCommand
from pijepa_trl.encoders.learned_encoder import LearnedEncoderConfig
from pijepa_trl.encoders.self_supervised import EncoderTrainingConfig
from pijepa_trl.encoders.train_cli import TrainEncoderCommand
from pijepa_trl.evaluation.config import PlanCastConfig
from pijepa_trl.navworld.cli import GenerateCommand
from pijepa_trl.navworld.generator import GeneratorConfig
from pijepa_trl.policy.train import PolicyTrainingConfig
from pijepa_trl.training.inputs import TrainingInputs
from pijepa_trl.world_model.cli import EXCLUDE as WM_EXCLUDE
from pijepa_trl.world_model.train import WorldModelTrainingConfig

#: (command words, [(dataclass, flattened paths, excluded paths, namespace prefix)]).
COMMANDS = {
    "navworld generate": [(GenerateCommand, {"generator"}, set(), "")],
    "data import": [
        (ImportCommand, set(), {"cast", "gnm"}, ""),
        (CastConfig, set(), {f"cast.{s}" for s in SHARED}, "cast."),
        (GNMConfig, set(), {f"gnm.{s}" for s in SHARED}, "gnm."),
    ],
    "data info": [(InfoCommand, set(), set(), "")],
    "encode": [(EncodeCommand, set(), set(), "")],
    "train-encoder": [(TrainEncoderCommand, {"training"}, set(), "")],
    "train-wm": [
        (TrainingInputs, set(), set(), ""),
        (WorldModelTrainingConfig, {"predictor", "loss", "trainer"}, set(WM_EXCLUDE), ""),
    ],
    "train-policy": [
        (TrainingInputs, set(), set(), ""),
        (PolicyTrainingConfig, {"trainer"}, {"trainer.out_dir"}, ""),
    ],
}


def _fields(cls, flatten, exclude, dest="", prefix=""):
    """(dotted path, flag or positional name, docstring) of every leaf field of ``cls``."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    for f in dataclasses.fields(cls):
        path = dest + f.name
        if path in exclude:
            continue
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            inner = "" if path in flatten else f"{prefix}{f.name}."
            yield from _fields(tp, flatten, exclude, path + ".", inner)
        elif f.metadata.get("positional"):
            yield path, f.name.upper(), docs.get(f.name)
        else:
            yield path, "--" + (prefix + f.name).replace("_", "-"), docs.get(f.name)


def _help(words: str, capsys) -> str:
    with pytest.raises(SystemExit) as e:
        main([*words.split(), "--help"])
    assert e.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("words", sorted(COMMANDS))
def test_help_lists_every_field_with_its_docstring(words, capsys):
    text = _help(words, capsys)
    flat = " ".join(text.split())
    for cls, flatten, exclude, dest in COMMANDS[words]:
        for path, flag, doc in _fields(cls, flatten, exclude, dest):
            assert re.search(rf"(?<![\w.-]){re.escape(flag)}(?![\w.-])", text), (words, flag)
            assert doc, f"{cls.__name__}.{path} has no docstring (its --help text)"
            assert " ".join(doc.split()[:3]) in flat, (words, path)


def _parse(words: str, argv: list[str]) -> argparse.Namespace:
    return build_parser().parse_args([*words.split(), *argv])


def test_defaults_are_the_librarys_own(tmp_path):
    generate = from_namespace(GenerateCommand, _parse("navworld generate", ["--out", "x"]))
    assert generate.generator == GeneratorConfig() and generate.workers is None
    args = _parse("data import", ["s", "--format", "gnm", "--out", "x"])
    imp = from_namespace(ImportCommand, args)
    assert imp.import_config() == GNMConfig() and imp.cast == CastConfig()
    imp = dataclasses.replace(imp, format="cast")
    assert imp.import_config() == CastConfig()
    encode = from_namespace(EncodeCommand, _parse("encode", ["--data", "d", "--out", "x"]))
    assert (encode.batch_size, encode.dtype) == (DEFAULT_BATCH_SIZE, DEFAULT_DTYPE)
    assert encode.encoder_options() == {}  # the cache records only the options given
    # a pipeline built by hand from the commands encodes like the main job
    assert encode.encoder == PlanCastConfig().encoder == DEFAULT_ENCODER == "navworld_learned"
    info = from_namespace(InfoCommand, _parse("data info", ["d"]))
    assert info == InfoCommand(dir="d", json=False, actions=True)
    inputs = ["--data", "d", "--features", "f", "--out", "x"]
    for words, cls in (
        ("train-wm", WorldModelTrainingConfig),
        ("train-policy", PolicyTrainingConfig),
    ):
        args = _parse(words, inputs)
        assert from_namespace(TrainingInputs, args) == TrainingInputs(
            data="d", features="f", out="x"
        )
        assert from_namespace(cls, args) == cls()
    train = from_namespace(
        TrainEncoderCommand, _parse("train-encoder", ["--data", "d", "--out", "e.pt"])
    )
    assert (train.training, train.arch) == (EncoderTrainingConfig(), LearnedEncoderConfig())
    assert train.progress


def test_encode_takes_the_main_jobs_short_encoder_names(tmp_path):
    """``--encoder dinov2`` (the README's main-job form) means the same to ``encode``, and
    its config records the registry name, so both spellings reuse one cache."""
    weights = tmp_path / "w.pth"
    weights.write_bytes(b"")  # only its existence is checked before any work
    for short, full in (("dinov2", "dinov2_vits14"), ("vjepa2", "vjepa2_vitl")):
        args = _parse("encode", ["--data", "d", "--out", "x", "--encoder", short])
        args.weights = str(weights)
        assert from_namespace(EncodeCommand, args).encoder == full
        plan = PlanCastConfig(encoder=short, weights=str(weights))
        assert plan.encoder_name == full
    with pytest.raises(ValueError, match=r"expected one of navworld, dinov2, vjepa2 or a reg"):
        from_namespace(
            EncodeCommand, _parse("encode", ["--data", "d", "--out", "x", "--encoder", "dino"])
        )


def test_cli_store_equals_the_librarys(tmp_path):
    """``navworld generate`` writes the bytes ``generate_dataset`` writes with the same settings."""
    from pijepa_trl.data.episodes import EpisodeStore
    from pijepa_trl.navworld.generator import generate_dataset

    settings = ["--episodes", "3", "--resolution", "32", "--seed", "4"]
    assert main(["navworld", "generate", "--out", str(tmp_path / "cli"), *settings]) == 0
    generate_dataset(tmp_path / "lib", episodes=3, resolution=32, seed=4, progress=False)
    cli, lib = EpisodeStore(tmp_path / "cli"), EpisodeStore(tmp_path / "lib")
    assert cli.episode_ids() == lib.episode_ids()
    for i in range(len(cli)):
        assert cli.fingerprint(i) == lib.fingerprint(i)


GNM = "data import {out} --format gnm --out {out}/s"
TRAIN = "--data {out} --features {out} --out {out}/s"


@pytest.mark.parametrize(
    "argv, expected",
    [
        ("navworld generate --out {out} --val-fraction 1", "val_fraction"),
        ("navworld generate --out {out} --world.size 3 2", "size"),
        (f"{GNM} --resize x", "resize"),
        (f"{GNM} --memory-budget-mb 0", "memory_budget_mb"),
        (f"{GNM} --splits /no/such", "splits: expected a folder"),
        ("data import /no/such --format cast --out {out}/s", "src: expected"),
        ("data info {out}", "not an episode store"),
        ("encode --data {out} --out {out}/f", "not an episode store"),
        ("encode --data {out} --out {out}/f --dtype int8", "dtype: expected"),
        (f"train-wm {TRAIN} --threads 0", "threads: expected"),
        (f"train-wm {TRAIN} --threads 100000", "(the CPUs this process may use), found 100000"),
        ("navworld generate --out {out}/s --workers 100000", "workers: expected none or 1 to"),
        (f"train-wm {TRAIN} --width 0", "width"),
        (f"train-wm {TRAIN}", "not an episode store"),
        (f"train-policy {TRAIN} --threads 0", "threads: expected"),
        ("train-encoder --data {out} --out {out}/f", "out: expected a .pt file"),
        ("train-encoder --data {out} --out {out}/f/e.pt", "out: expected an existing folder"),
        ("train-encoder --data {out} --out {out}/e.pt --threads 0", "threads: expected"),
        ("train-encoder --data {out} --out {out}/e.pt --threads 100000", "threads: expected"),
        ("train-encoder --data {out} --out {out}/e.pt --steps 0", "steps: expected"),
        ("train-encoder --data {out} --out {out}/e.pt --arch.pool 3", "divisible"),
        ("train-encoder --data {out} --out {out}/e.pt", "not an episode store"),
    ],
)
def test_a_bad_value_is_one_error_line_and_status_2(tmp_path, capsys, argv, expected):
    assert main(argv.replace("{out}", str(tmp_path)).split()) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error:" in err[0] and expected in err[0], err
    assert not (tmp_path / "s").exists() and not (tmp_path / "f").exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["navworld", "generate"],  # --out is required
        ["data", "import", "src", "--out", "x"],  # --format is required
        ["data", "import", "src", "--format", "rlds", "--out", "x"],
        ["data", "info"],  # DIR is required
        ["encode", "--data", "d", "--out", "x", "--options", "[1]"],
        ["train-wm", "--data", "d", "--out", "x"],  # --features is required
        ["train-encoder", "--data", "d", "--quiet"],  # --quiet is now --no-progress
    ],
)
def test_argparse_refusals_are_status_2_too(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and "error:" in capsys.readouterr().err
