"""pijepa_trl.configuration: flags from dataclasses, saved configs, the reuse rule."""

import argparse
import json
import re
from dataclasses import dataclass, field

import pytest
import torch

from pijepa_trl.configuration import (
    POSITIONAL,
    RUNTIME,
    ReuseRefused,
    add_arguments,
    check_device,
    check_output_file,
    check_reuse,
    check_threads,
    config_diff,
    field_docs,
    from_dict,
    from_namespace,
    to_dict,
    usable_cpus,
    write_config,
)


@dataclass
class Inner:
    width: int = 8
    """Width."""
    ratio: float | None = None
    """A ratio (None: auto)."""


@dataclass
class Outer:
    name: str = "a"
    """The name."""
    seeds: tuple[int, ...] = (0, 1)
    """Seeds."""
    betas: tuple[float, float] = (0.9, 0.99)
    """Two betas."""
    flag: bool = True
    """A switch."""
    extra: dict = field(default_factory=dict)
    """JSON overrides."""
    inner: Inner = field(default_factory=Inner)
    """Nested."""
    flat: Inner = field(default_factory=lambda: Inner(width=4))
    """Nested, flattened."""
    progress: bool = field(default=True, metadata=RUNTIME)
    """Runtime only."""

    def __post_init__(self):
        if self.inner.width < 1:
            raise ValueError(f"inner.width: expected >= 1, found {self.inner.width}")


def _parser(**kwargs):
    p = argparse.ArgumentParser()
    add_arguments(p, Outer, flatten={"flat"}, exclude={"flat.ratio"}, **kwargs)
    return p


def test_every_field_is_a_flag_with_its_docstring_and_default():
    p = _parser()
    text = p.format_help()
    for flag in ("--name", "--seeds", "--betas", "--no-flag", "--extra", "--inner.width"):
        assert flag in text
    assert "--width" in text and "--ratio" not in text.replace("--inner.ratio", "")
    assert "Width. (default: 4)" in " ".join(text.split())
    assert field_docs(Outer)["seeds"] == "Seeds."


def test_parse_builds_the_dataclass_and_keeps_defaults():
    p = _parser()
    ns = p.parse_args(
        ["--seeds", "3", "4", "--betas", "0.5", "0.6", "--no-flag", "--extra", '{"k": 1}']
        + ["--inner.ratio", "none", "--inner.width", "16", "--width", "2"]
    )
    out = from_namespace(Outer, ns)
    assert out == Outer(
        seeds=(3, 4),
        betas=(0.5, 0.6),
        flag=False,
        extra={"k": 1},
        inner=Inner(width=16, ratio=None),
        flat=Inner(width=2),
    )
    base = Outer(name="preset", inner=Inner(width=3))
    assert from_namespace(Outer, p.parse_args([]), default=base) == base  # a preset as defaults


def test_bad_values_are_argparse_errors_and_validation_runs(capsys):
    with pytest.raises(SystemExit) as e:
        _parser().parse_args(["--inner.width", "x"])
    assert e.value.code == 2 and "expected int, found 'x'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="inner.width: expected >= 1, found 0"):
        from_namespace(Outer, _parser().parse_args(["--inner.width", "0"]))


def test_round_trip_and_the_reuse_rule(tmp_path):
    config = Outer(seeds=(5,), inner=Inner(ratio=0.5))
    assert from_dict(Outer, to_dict(config)) == config
    write_config(tmp_path, {"stage": config})
    assert check_reuse(tmp_path, {"stage": config}, what="the stage")
    quiet = Outer(seeds=(5,), inner=Inner(ratio=0.5), progress=False)
    assert check_reuse(tmp_path, {"stage": quiet}, what="the stage")  # RUNTIME: ignored
    other = Outer(seeds=(5,), inner=Inner(ratio=0.25))
    assert config_diff(to_dict_section(config), {"stage": other}) == [
        "stage.inner.ratio: saved=0.5 asked=0.25"
    ]
    with pytest.raises(ReuseRefused, match="stage.inner.ratio: saved=0.5 asked=0.25"):
        check_reuse(tmp_path, {"stage": other}, what="the stage")
    assert not check_reuse(tmp_path / "empty", {"stage": config}, what="the stage")
    # a field added after the run was saved: its default is what that run did
    saved = to_dict(config)
    del saved["inner"]["width"], saved["name"]
    write_config(tmp_path / "old", {})
    (tmp_path / "old" / "config.json").write_text(json.dumps({"stage": saved}))
    assert check_reuse(tmp_path / "old", {"stage": config}, what="the stage")
    wider = Outer(seeds=(5,), inner=Inner(ratio=0.5, width=16))
    with pytest.raises(ReuseRefused, match="stage.inner.width: saved='<absent>' asked=16"):
        check_reuse(tmp_path / "old", {"stage": wider}, what="the stage")


@pytest.mark.parametrize(
    "marker, holds", [("store.json", "an episode store"), ("cache.json", "a feature cache")]
)
def test_a_store_or_a_cache_is_refused_by_all_but_the_command_writing_it(tmp_path, marker, holds):
    (tmp_path / marker).write_text("{}")  # no config.json: a main-job run's data/ or features/
    config = Outer()
    with pytest.raises(ReuseRefused, match=f"the stage: .* holds {holds} \\({marker}\\)"):
        check_reuse(tmp_path, {"stage": config}, what="the stage")
    assert not check_reuse(tmp_path, {"stage": config}, what="the stage", writes=marker)


def test_an_output_file_is_checked_without_making_its_folder(tmp_path):
    check_output_file(tmp_path / "new" / "deeper" / "x.json", "--json")
    assert list(tmp_path.iterdir()) == []  # made when the file is written, not by the check
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="--json: expected a file path in a folder that can be"):
        check_output_file(tmp_path / "file" / "sub" / "x.json", "--json")
    with pytest.raises(ValueError, match="--json: expected a file path in a folder that can be"):
        check_output_file(tmp_path / "file" / "x.json", "--json")  # its folder is a file
    with pytest.raises(ValueError, match="--json: expected a file path, found the folder"):
        check_output_file(tmp_path, "--json")


def test_threads_are_bounded_by_the_cpus_this_process_may_use():
    cpus = usable_cpus()
    for ok in (None, 1, cpus):
        check_threads(ok)
    for bad in (0, cpus + 1):
        with pytest.raises(
            ValueError, match=f"threads: expected none or 1 to {cpus} .*found {bad}"
        ):
            check_threads(bad)


@pytest.mark.parametrize(
    "device, says",
    [
        # cpu:3 parsed, then every checkpoint saved from it failed to load after training
        ("cpu:3", "cpu takes no index"),
        ("xla", "expected cpu, cuda or cuda:N, found 'xla'"),
        ("gpu", "expected cpu, cuda or cuda:N, found 'gpu'"),
    ],
)
def test_devices_are_checked_before_any_work(device, says):
    check_device("cpu")
    with pytest.raises(ValueError, match=re.escape(says)):
        check_device(device)


@pytest.mark.skipif(torch.backends.mps.is_available(), reason="this PyTorch has MPS")
def test_mps_without_it_is_refused():
    with pytest.raises(ValueError, match="has no MPS device"):
        check_device("mps")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA here")
def test_a_cuda_index_beyond_the_devices_is_refused():
    check_device("cuda:0")
    with pytest.raises(ValueError, match="CUDA device"):
        check_device(f"cuda:{torch.cuda.device_count()}")


def to_dict_section(config):
    return {"stage": to_dict(config)}


@dataclass(kw_only=True)
class Command:
    src: str = field(metadata=POSITIONAL)
    """Where from."""
    out: str
    """Where to."""
    size: tuple[int, int] | int | None = None
    """A size, in its tuple form on the command line."""


def test_positional_required_and_tuple_union_fields(capsys):
    p = argparse.ArgumentParser(prog="cmd")
    add_arguments(p, Command)
    text = " ".join(p.format_help().split())
    assert "SRC Where from. (required)" in text and "--out STR Where to. (required)" in text
    assert from_namespace(Command, p.parse_args(["a", "--out", "b", "--size", "3", "4"])) == (
        Command(src="a", out="b", size=(3, 4))
    )
    for argv, missing in ((["a"], "--out"), (["--out", "b"], "SRC")):
        with pytest.raises(SystemExit) as e:
            p.parse_args(argv)
        assert e.value.code == 2 and missing in capsys.readouterr().err
