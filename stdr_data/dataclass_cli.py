"""Command lines from documented argument dataclasses (the recipes' CleanRL-style `Args`)."""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from pathlib import Path


def parse_dataclass[T](cls: type[T], argv: list[str] | None = None, description: str | None = None) -> T:
    """--field-name flags for every field of `cls`; booleans get --x/--no-x; `X | None` fields take X."""
    hints = typing.get_type_hints(cls)
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(cls):
        flag = f"--{f.name.replace('_', '-')}"
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        kind = hints[f.name]
        if typing.get_origin(kind) in (typing.Union, types.UnionType):  # `X | None` takes X
            kind = next(a for a in typing.get_args(kind) if a is not type(None))
        if kind is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default)
        elif typing.get_origin(kind) is list:
            parser.add_argument(flag, nargs="+", type=typing.get_args(kind)[0], default=default)
        else:
            parser.add_argument(flag, type=Path if kind is Path else kind, default=default)
    return cls(**vars(parser.parse_args(argv)))
