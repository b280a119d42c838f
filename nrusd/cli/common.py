"""Option groups and helpers shared by every subcommand (defined once, not per command)."""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tomllib
import types
import typing
from pathlib import Path

from nrusd.errors import ParameterError


class OneLineErrorParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr and exit code 2."""

    def error(self, message: str) -> typing.NoReturn:
        sys.stderr.write(f"{self.prog}: error: {message} (see {self.prog} --help)\n")
        raise SystemExit(2)


def add_output_arg(parser: argparse.ArgumentParser, what: str = "output layer", required: bool = True) -> None:
    """``-o/--output PATH``: a .usda, .usdc or .usd file (written atomically)."""
    parser.add_argument("-o", "--output", required=required, type=Path, help=f"{what} (.usda, .usdc or .usd)")


def add_progress_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress display on stderr")


def progress_bar(args: argparse.Namespace, total: int, description: str):
    """A tqdm bar on stderr (hidden with --quiet or when stderr is not a terminal)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=description, unit="frame", file=sys.stderr,
                disable=True if getattr(args, "quiet", False) else None, leave=False)


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _scalar_type(annotation) -> type | None:
    """int, float, str or bool for a dataclass field annotation, else None."""
    if isinstance(annotation, str):
        annotation = {"int": int, "float": float, "str": str, "bool": bool}.get(annotation)
    return annotation if annotation in (int, float, str, bool) else None


def add_parameter_args(parser: argparse.ArgumentParser, params_class: type, title: str | None = None,
                       prefix: str = "", only: tuple[str, ...] | None = None) -> None:
    """One ``--field-name`` flag per scalar field of a frozen parameter dataclass (or per field in ``only``).

    Flags default to None so that only what the user gives overrides the
    dataclass default or the ``--params`` file; the help shows the default.
    ``prefix`` (e.g. ``"swap_"``) keeps apart same-named fields of several
    classes on one command (``--swap-alpha``); pass it to :func:`parameters_from_args` too.
    """
    group = parser.add_argument_group(title or f"{params_class.__name__} parameters")
    hints = typing.get_type_hints(params_class)
    for item in dataclasses.fields(params_class):
        if only is not None and item.name not in only:
            continue
        kind = _scalar_type(hints.get(item.name))
        name = prefix + item.name
        default = item.default if item.default is not dataclasses.MISSING else None
        help_text = item.metadata.get("help", "") + f" (default: {default})"
        if kind is bool:
            group.add_argument(_flag(name), dest=name, action=argparse.BooleanOptionalAction,
                               default=None, help=help_text)
        elif kind is not None:
            group.add_argument(_flag(name), dest=name, type=kind, default=None, metavar=kind.__name__.upper(),
                               help=help_text)
        elif typing.get_origin(hints.get(item.name)) in (tuple, types.GenericAlias) or isinstance(default, tuple):
            group.add_argument(_flag(name), dest=name, type=float, nargs="+", default=None,
                               metavar="V", help=help_text)


def add_params_file_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--params", type=Path, metavar="FILE",
                        help="parameter file (.json or .toml); flags given on the command line win")


def load_params_file(path: Path | None) -> dict:
    """The parameter file as a dict (empty when no file is given)."""
    if path is None:
        return {}
    if not path.is_file():
        raise ParameterError(f"{path}: parameter file not found")
    try:
        text = path.read_text()
        data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise ParameterError(f"{path}: not a valid parameter file ({error})") from None
    if not isinstance(data, dict):
        raise ParameterError(f"{path}: parameter file must hold a table of name = value")
    return data


def parameters_from_args(params_class: type, args: argparse.Namespace, section: str | None = None,
                         prefix: str = ""):
    """Build ``params_class`` from its defaults, the --params file (``[section]`` or top level), then flags.

    ``prefix`` is the one given to :func:`add_parameter_args` for these flags.
    """
    file_values = load_params_file(getattr(args, "params", None))
    if section is not None and isinstance(file_values.get(section), dict):
        file_values = file_values[section]
    names = {item.name for item in dataclasses.fields(params_class)}
    values = {key: value for key, value in file_values.items()
              if key in names and not isinstance(value, dict)}  # a [section] is another class's
    for name in names:
        given = getattr(args, prefix + name, None)
        if given is not None:
            values[name] = given
    for name, value in values.items():
        if isinstance(value, list):
            values[name] = tuple(value)
    try:
        return params_class(**values)
    except TypeError as error:
        raise ParameterError(f"{params_class.__name__}: {error}") from None
