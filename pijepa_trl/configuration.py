"""Config dataclasses as the one source of every setting: command lines, saved configs, reuse.

Each stage of the library is configured by one ``@dataclass`` whose fields
carry their default and a one-line docstring. This module turns such a
dataclass (nested ones included) into ``argparse`` flags, builds the
dataclass back from the parsed flags, writes the resolved config as JSON
beside a run's outputs, and decides whether a finished run may be reused by
comparing its saved config with the requested one (see
``docs/architecture.md``, "Configuration").

Why a helper of ours and not tyro / draccus / jsonargparse / hydra: all of
them can generate flags from dataclasses, but each adds a dependency and its
own error format and flag spelling (``--budget.windows`` with tyro, config
files first with hydra), while this is ~200 lines over ``argparse``:
``error: ...`` with exit status 2 on a bad value (argparse's own behaviour),
flat flag names where a nested config is "flattened" (``--windows`` rather
than ``--budget.windows``), and the attribute docstrings we already write as
``--help`` text.

Flag spelling: field ``wm_steps`` is ``--wm-steps``; a field of nested config
``trainer`` is ``--trainer.lr`` unless ``trainer`` is flattened; a bool field
``progress`` (default True) is ``--progress / --no-progress``; ``None`` is
written ``none``; tuples take several values (a union with a tuple, such as
``tuple[int, int] | int | None``, is set in its tuple form); dicts take JSON.
A field with no default is a required flag; a field whose ``metadata`` has
``positional=True`` (see :data:`POSITIONAL`) is a positional argument.

Fields whose ``metadata`` has ``runtime=True`` (see :data:`RUNTIME`) do not
change a result (progress bars, logging cadence, the device): they are saved
but ignored when deciding reuse.

Example:
    >>> import argparse, dataclasses
    >>> @dataclasses.dataclass
    ... class Opt:
    ...     lr: float = 1e-3
    ...     '''Peak learning rate.'''
    ...     seeds: tuple[int, ...] = (0,)
    ...     '''Seeds.'''
    >>> p = argparse.ArgumentParser()
    >>> add_arguments(p, Opt)
    >>> from_namespace(Opt, p.parse_args(["--lr", "0.1", "--seeds", "1", "2"]))
    Opt(lr=0.1, seeds=(1, 2))
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import json
import os
import textwrap
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from functools import cache
from pathlib import Path
from typing import Any

import torch

from pijepa_trl.io import atomic_write_json

#: ``field(metadata=RUNTIME)``: a setting that never changes a result (ignored by reuse checks).
RUNTIME = types.MappingProxyType({"runtime": True})
#: ``field(metadata=POSITIONAL)``: a positional argument rather than a flag (``pijepa data info DIR``).
POSITIONAL = types.MappingProxyType({"positional": True})
#: Name of the resolved config written beside a run's outputs.
CONFIG_NAME = "config.json"


# --------------------------------------------------------------------------- introspection


@cache
def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass (``x: int = 1`` followed by ``'''doc'''``)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            source = textwrap.dedent(inspect.getsource(klass))
        except (OSError, TypeError):
            continue
        body = ast.parse(source).body[0].body
        for node, after in zip(body, body[1:]):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)
            ):
                docs[node.target.id] = " ".join(after.value.value.split())
    return docs


@cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _strip_optional(tp) -> tuple[Any, bool]:
    args = typing.get_args(tp)
    if typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return (rest[0] if len(rest) == 1 else tp), True
    return tp, False


def _tuple_member(tp):
    """The tuple type of a union that has one (``tuple[int, int] | int``), else ``tp``."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        tuples = [a for a in typing.get_args(tp) if typing.get_origin(a) is tuple]
        if tuples:
            return tuples[0]
    return tp


def _is_dataclass_type(tp) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _value_fits(tp, value) -> bool:
    """Whether ``value`` (JSON data or a Python value) is of annotation ``tp``; types this
    check does not know (tensors' dtypes, nested configs, dicts) are left to their owner."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return any(_value_fits(a, value) for a in args)
    if tp is type(None):
        return value is None
    if origin is typing.Literal:
        return value in args
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if tp is str:
        return isinstance(value, str)
    if origin is tuple:  # JSON gives lists
        if not isinstance(value, (list, tuple)):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_value_fits(args[0], v) for v in value)
        return len(value) == len(args) and all(map(_value_fits, args, value))
    return True


def _kind(tp) -> str:
    """How an annotation reads in an error message."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_kind(a) for a in args)
    if tp is type(None):
        return "null"
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if tp is bool:
        return "true or false"
    if tp in (int, float, str):
        return {int: "an integer", float: "a number", str: "a string"}[tp]
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_plural(args[0])}"
        if len(set(args)) == 1:
            return f"a list of {len(args)} {_plural(args[0])}"
        return f"a list of {len(args)} ({', '.join(_kind(a) for a in args)})"
    return getattr(tp, "__name__", str(tp))


def _plural(tp) -> str:
    """``integers`` for ``int``: the kind without its article, made plural."""
    kind = _kind(tp)
    for article in ("a ", "an "):
        if kind.startswith(article) and " " not in kind[len(article) :]:
            return kind[len(article) :] + "s"
    return f"values of {kind}"


def check_field_types(config) -> None:
    """Raise ``ValueError`` naming the first field of dataclass ``config`` whose value is not
    of its annotated type (int, float, bool, str, Literal, tuples, optional).

    Called first in a ``__post_init__`` whose values may come from JSON (``--mppi``,
    ``encode --options``), so that ``"temperature": "hot"`` is named as such rather than
    failing later in a comparison.

    Example:
        >>> @dataclasses.dataclass
        ... class Opt:
        ...     temperature: float = 0.8
        >>> check_field_types(Opt(temperature="hot"))
        Traceback (most recent call last):
        ...
        ValueError: temperature: expected a number, found 'hot'
    """
    hints = _hints(type(config))
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if not _value_fits(hints[f.name], value):
            raise ValueError(f"{f.name}: expected {_kind(hints[f.name])}, found {value!r}")


# --------------------------------------------------------------------------- flags


def _scalar(tp, optional: bool, name: str):
    """An argparse ``type`` converter for one value of ``tp``."""

    def convert(text: str):
        if optional and text.lower() == "none":
            return None
        try:
            if tp is bool:
                if text.lower() in ("1", "true", "yes"):
                    return True
                if text.lower() in ("0", "false", "no"):
                    return False
                raise ValueError
            if tp in (dict, typing.Any) or typing.get_origin(tp) is dict:
                value = json.loads(text)
                if not isinstance(value, dict):
                    raise ValueError
                return value
            return tp(text)
        except (ValueError, json.JSONDecodeError):
            kind = "a JSON object" if tp is dict or typing.get_origin(tp) is dict else tp.__name__
            raise argparse.ArgumentTypeError(
                f"expected {kind}{' or none' if optional else ''}, found {text!r}"
            ) from None

    convert.__name__ = getattr(tp, "__name__", name)
    return convert


def _flag(path: str) -> str:
    return "--" + path.replace("_", "-")


def add_arguments(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    cls: type,
    *,
    default: Any = None,
    prefix: str = "",
    dest: str = "",
    flatten: Iterable[str] = (),
    exclude: Iterable[str] = (),
) -> None:
    """Add one flag per field of dataclass ``cls`` (recursing into nested dataclasses).

    Args:
        parser: a parser or argument group.
        cls: the dataclass.
        default: an instance whose values are the flags' defaults (None: ``cls``'s defaults).
        prefix: prepended to flag names (``"trainer."`` gives ``--trainer.lr``).
        dest: prepended to the namespace attributes (dotted path of the field).
        flatten: dotted paths of nested configs whose fields take no prefix.
        exclude: dotted paths of fields left out (set by the caller instead).

    The parsed values land in attributes named by the dotted field path
    (``"budget.windows"``); unset flags keep ``default``'s values.
    """
    flatten, exclude = set(flatten), set(exclude)
    docs = field_docs(cls)
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        path = f"{dest}{f.name}"
        if path in exclude:
            continue
        value = getattr(default, f.name) if default is not None else _default(f)
        tp, optional = _strip_optional(hints[f.name])
        flag = f"{prefix}{f.name}"
        if _is_dataclass_type(tp) and not optional:
            group = parser
            if path not in flatten and isinstance(parser, argparse.ArgumentParser):
                group = parser.add_argument_group(flag, docs.get(f.name))
            add_arguments(
                group,
                tp,
                default=value,
                prefix="" if path in flatten else prefix + f.name + ".",
                dest=path + ".",
                flatten={p for p in flatten},
                exclude=exclude,
            )
            continue
        help_text = docs.get(f.name, "")
        required = value is dataclasses.MISSING
        shown = "none" if value is None else ("required" if required or value == "" else value)
        kwargs: dict[str, Any] = {"dest": path, "default": argparse.SUPPRESS}
        if required:
            kwargs["required"] = True
        tp = _tuple_member(tp)
        origin = typing.get_origin(tp)
        if tp is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif origin is tuple:
            args = typing.get_args(tp)
            inner = args[0]
            kwargs["type"] = _scalar(inner, False, f.name)
            kwargs["nargs"] = "+" if len(args) == 2 and args[1] is Ellipsis else len(args)
            kwargs["metavar"] = getattr(inner, "__name__", "VALUE").upper()
            if optional:
                kwargs["type"] = _scalar(inner, True, f.name)
        elif origin is typing.Literal:
            kwargs["choices"] = typing.get_args(tp)
        else:
            kwargs["type"] = _scalar(tp, optional, f.name)
            kwargs["metavar"] = getattr(tp, "__name__", "VALUE").upper()
        if isinstance(shown, dict):
            shown = json.dumps(shown)
        elif isinstance(shown, tuple):
            shown = " ".join(str(v) for v in shown)
        note = "required" if shown == "required" else f"default: {shown}"
        kwargs["help"] = f"{help_text} ({note})".replace("%", "%%")
        if f.metadata.get("positional"):
            # argparse names a positional by its dest; required unless the field has a default
            del kwargs["dest"]
            if not kwargs.pop("required", False):
                kwargs.setdefault("nargs", "?")
            kwargs["metavar"] = f.name.upper()
            parser.add_argument(path, **kwargs)
        else:
            parser.add_argument(_flag(flag), **kwargs)


def from_namespace(cls: type, namespace: argparse.Namespace | Mapping, *, default=None, dest=""):
    """Build ``cls`` from parsed flags (see :func:`add_arguments`); unset fields keep ``default``'s.

    Validation runs in the dataclasses' ``__post_init__`` (a ``ValueError``
    names the bad field and value).
    """
    values = vars(namespace) if isinstance(namespace, argparse.Namespace) else dict(namespace)
    hints = _hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        path = f"{dest}{f.name}"
        base = getattr(default, f.name) if default is not None else _default(f)
        tp, optional = _strip_optional(hints[f.name])
        if _is_dataclass_type(tp) and not optional:
            kwargs[f.name] = from_namespace(tp, values, default=base, dest=path + ".")
        elif path in values:
            v = values[path]
            kwargs[f.name] = tuple(v) if isinstance(v, list) else v
        elif base is not dataclasses.MISSING:
            kwargs[f.name] = base
    return cls(**kwargs)


# --------------------------------------------------------------------------- common checks


def check_device(device: str) -> None:
    """Raise ``ValueError`` unless ``device`` is ``cpu``, or a CUDA device this machine has
    (``cuda``, ``cuda:N``), or ``mps`` where PyTorch has it. ``cpu:3`` parses in torch but
    tags every tensor saved from it, so its checkpoints did not load back."""
    expected = "expected cpu, cuda or cuda:N"
    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"device: {expected}, found {device!r} ({e})") from None
    if parsed.type == "cpu" and parsed.index is not None:
        raise ValueError(f"device: {expected} (cpu takes no index), found {device!r}")
    if parsed.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device: {device!r} asked, but this machine has no CUDA device")
        count = torch.cuda.device_count()
        if parsed.index is not None and parsed.index >= count:
            raise ValueError(
                f"device: {device!r} asked, but this machine has {count} CUDA device(s)"
            )
    elif parsed.type == "mps":
        if not torch.backends.mps.is_available():
            raise ValueError(f"device: {device!r} asked, but this PyTorch has no MPS device")
    elif parsed.type != "cpu":
        raise ValueError(f"device: {expected}, found {device!r}")


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # no affinity masks (macOS, Windows)
        return os.cpu_count() or 1


def check_threads(threads: int | None, name: str = "threads") -> None:
    """Raise ``ValueError`` unless ``threads`` is None or 1 to :func:`usable_cpus`: more
    intra-op threads than CPUs only make them wait for each other (5000 on 2 cores
    stalled a training for minutes before its first step)."""
    if threads is None:
        return
    cpus = usable_cpus()
    if not 1 <= threads <= cpus:
        raise ValueError(
            f"{name}: expected none or 1 to {cpus} (the CPUs this process may use), found {threads}"
        )


def check_writable(folder: str | Path, name: str = "out") -> None:
    """Raise ``ValueError`` (one line) when ``folder`` cannot be created or written."""
    path = Path(folder)
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write-test-{os.getpid()}"  # per process: ranks check at once
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise ValueError(
            f"{name}: expected a writable folder, found {str(folder)!r} ({e.strerror or e})"
        ) from None


def check_output_file(path: str | Path | None, name: str) -> None:
    """Raise ``ValueError`` (one line) unless ``path`` can be written as a file: not a folder,
    in a folder that can be created and written (None: nothing asked, nothing to check).
    Checked before a long job, so its result is never lost at the end to a bad path."""
    if path is None:
        return
    if Path(path).is_dir():
        raise ValueError(f"{name}: expected a file path, found the folder {str(path)!r}")
    parent = Path(path).parent
    if parent.is_dir():
        check_writable(parent, name)
        return
    # the folder is made when the file is written: a command refused later leaves none
    ancestor = next(p for p in (parent, *parent.parents) if p.exists())
    if not ancestor.is_dir() or not os.access(ancestor, os.W_OK | os.X_OK):
        raise ValueError(
            f"{name}: expected a file path in a folder that can be created, found "
            f"{str(path)!r} ({str(ancestor)!r} is not a writable folder)"
        )


# --------------------------------------------------------------------------- saved configs


def to_dict(config) -> dict:
    """The config as plain JSON data (nested dataclasses as dicts, tuples as lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config), default=str))


def from_dict(cls: type, data: Mapping):
    """Rebuild ``cls`` from :func:`to_dict`'s output (unknown keys ignored, tuples restored)."""
    hints = _hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if not f.init or f.name not in data:
            continue
        tp, optional = _strip_optional(hints[f.name])
        v = data[f.name]
        if v is not None and _is_dataclass_type(tp):
            v = from_dict(tp, v)
        elif v is not None and typing.get_origin(tp) is tuple:
            v = tuple(v)
        kwargs[f.name] = v
    return cls(**kwargs)


def _result_leaves(config, prefix: str = ""):
    """``(dotted name, field, value)`` of every non-dataclass field that can change a result
    (not RUNTIME), nested dataclasses walked."""
    for f in dataclasses.fields(config):
        if f.metadata.get("runtime"):
            continue
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            yield from _result_leaves(value, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", f, value


def _json(value):
    return json.loads(json.dumps(value, default=str))


def result_fields(config, prefix: str = "") -> dict[str, Any]:
    """``{dotted field: JSON value}`` of every field that can change a result (not RUNTIME)."""
    return {path: _json(value) for path, _, value in _result_leaves(config, prefix)}


_ABSENT = "<absent>"


def _lookup(data: Mapping, path: str):
    found: Any = data
    for part in path.split("."):
        if not isinstance(found, Mapping) or part not in found:
            return _ABSENT
        found = found[part]
    return found


def field_defaults(cls: type, prefix: str = "") -> dict[str, Any]:
    """``{dotted field: JSON default}`` of every field of the dataclass ``cls`` that declares
    one, nested configs walked, without building ``cls`` (a class with required fields has
    defaults too). A dict-valued field is one leaf: a saved run's keys inside it never match
    a default here, since the dict is replaced whole (``--mppi``)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            value = f.default
        elif f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
        else:
            continue
        out.update(_leaves(value, f"{prefix}{f.name}"))
    return out


def _leaves(value, path: str) -> dict[str, Any]:
    """``{dotted field: JSON value}`` of a config value: a nested config's own fields, any
    other value (a dict-valued field's whole dict included) under ``path`` itself."""
    if not dataclasses.is_dataclass(value):
        return {path: _json(value)}
    out: dict[str, Any] = {}
    for f in dataclasses.fields(value):
        out.update(_leaves(getattr(value, f.name), f"{path}.{f.name}"))
    return out


def config_diff(saved: Mapping, wanted: Mapping[str, Any]) -> list[str]:
    """``"path: saved=... asked=..."`` for every result field of ``wanted`` that ``saved`` differs in.

    ``saved`` is a JSON dict as written by :func:`write_config`, ``wanted``
    maps section names to config dataclasses. A field the saved config does not
    have at all was added to the code after that run; it matches when it is asked
    at its default as the section's class builds it (:func:`field_defaults`, the rule
    ``pijepa pool`` follows too), which is the behaviour that run had (a new field
    defaults to the earlier behaviour: the project's rule for adding one).
    """
    differ = []
    for section, config in wanted.items():
        defaults = field_defaults(type(config), f"{section}.")
        for path, want in result_fields(config, f"{section}.").items():
            found = _lookup(saved, path)
            if found == _ABSENT and path in defaults and defaults[path] == want:
                continue
            if found != want:
                differ.append(f"{path}: saved={found!r} asked={want!r}")
    return differ


def flatten_json(
    data: Mapping, skip: Callable[[tuple[str, ...], Any], bool] | None = None, _parts=()
) -> dict[str, Any]:
    """``{"a.b.c": leaf}`` of nested JSON objects (an empty object is a leaf); keys for which
    ``skip(path parts, value)`` is true are left out, with everything under them."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        parts = (*_parts, key)
        if skip is not None and skip(parts, value):
            continue
        if isinstance(value, Mapping) and value:
            out.update(flatten_json(value, skip, parts))
        else:
            out[".".join(parts)] = value
    return out


def write_config(folder: str | Path, sections: Mapping[str, Any]) -> Path:
    """Write ``{section: resolved config}`` as ``folder/config.json`` (atomic); returns the path."""
    path = Path(folder) / CONFIG_NAME
    atomic_write_json(path, {name: to_dict(c) for name, c in sections.items()})
    return path


class ReuseRefused(ValueError):
    """A finished (or started) stage was run with settings that change its result."""


#: Files that mark a folder as data another command reads: an episode store (``pijepa
#: navworld generate``, ``pijepa data import``) and a feature cache (``pijepa encode``).
#: Neither need have a ``config.json`` (the main job's ``data/`` and ``features/`` have
#: none), so these are looked for on their own.
DATA_MARKERS = {"store.json": "an episode store", "cache.json": "a feature cache"}


def check_not_data_folder(folder: str | Path, *, what: str, writes: str | None = None) -> None:
    """Raise :class:`ReuseRefused` when ``folder`` is an episode store or a feature cache
    (:data:`DATA_MARKERS`) other than the kind ``writes`` names: output written there
    would mix with the data another command reads."""
    for marker, holds in DATA_MARKERS.items():
        if marker != writes and (Path(folder) / marker).is_file():
            raise ReuseRefused(
                f"{what}: {folder} holds {holds} ({marker}); use another output folder"
            )


def check_folder_owner(
    folder: str | Path,
    section: str | Iterable[str],
    *,
    what: str,
    writes: str | None = None,
) -> None:
    """Refuse ``folder`` when it holds another command's output or data.

    Each command records its settings in its output folder under its own section
    (``plan``, ``evaluate``, ``world_model``, ``policy``, ``encode``...). Writing one
    command's results over another's (``pijepa evaluate --out`` a main-job run, ``pijepa
    plan --out`` a training folder) would lose them, and writing them into an episode
    store or a feature cache (``pijepa train-wm --out`` the ``--data`` folder) would mix
    them with the data: raises :class:`ReuseRefused` naming what the folder holds.
    ``writes`` is the marker of :data:`DATA_MARKERS` the command itself writes (a store's
    ``store.json`` for the commands that make one). A new folder, or one of the same
    command, passes.
    """
    check_not_data_folder(folder, what=what, writes=writes)
    path = Path(folder) / CONFIG_NAME
    if not path.is_file():
        return
    saved = json.loads(path.read_text())
    own = {section} if isinstance(section, str) else set(section)
    others = sorted(set(saved) - own) if isinstance(saved, dict) else []
    if others:
        raise ReuseRefused(
            f"{what}: {folder} holds the output of another command ({', '.join(others)} in "
            f"its {CONFIG_NAME}); use another output folder"
        )


def check_reuse(
    folder: str | Path,
    sections: Mapping[str, Any],
    *,
    what: str,
    writes: str | None = None,
) -> bool:
    """Whether ``folder`` holds a run of exactly these settings (the one rule for reuse).

    Returns False when ``folder`` has no saved config (nothing to reuse: run the
    stage), True when its saved config matches ``sections`` in every field that
    can change the result. Raises :class:`ReuseRefused` naming the fields that
    differ otherwise: a finished run is never rewritten with other settings, and
    (:func:`check_folder_owner`, ``writes`` its marker) never into another command's folder.
    """
    check_folder_owner(folder, sections, what=what, writes=writes)
    path = Path(folder) / CONFIG_NAME
    if not path.is_file():
        return False
    saved = json.loads(path.read_text())
    differ = config_diff(saved, sections)
    if differ:
        raise ReuseRefused(
            f"{what} in {folder} was run with other settings ({'; '.join(differ)}); "
            "use another output folder, or delete that one to run it again"
        )
    return True


__all__ = [
    "CONFIG_NAME",
    "DATA_MARKERS",
    "POSITIONAL",
    "RUNTIME",
    "ReuseRefused",
    "add_arguments",
    "check_device",
    "check_field_types",
    "check_folder_owner",
    "check_not_data_folder",
    "check_output_file",
    "check_reuse",
    "check_threads",
    "check_writable",
    "config_diff",
    "field_docs",
    "flatten_json",
    "from_dict",
    "from_namespace",
    "result_fields",
    "to_dict",
    "usable_cpus",
    "write_config",
]
