"""Command lines from documented argument dataclasses (the recipes' CleanRL-style `Args`)."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import types
import typing
from collections.abc import Callable
from pathlib import Path

# What a careless user causes (a bad flag value, a missing or wrong file): one line, exit 2.
USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, FileNotFoundError, FileExistsError, NotADirectoryError,
                                                IsADirectoryError, PermissionError)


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


def run_main(main: Callable[[list[str] | None], object], argv: list[str] | None = None) -> int:
    """Run a recipe's `main` as a command: a user error (USER_ERRORS, or `SystemExit("message")`)
    is one line on stderr and exit status 2; anything else is a bug and keeps its traceback
    (STDR_TRACEBACK=1 shows it for user errors too)."""
    prog = Path(sys.argv[0]).stem if sys.argv and sys.argv[0] else "stdr"
    try:
        main(argv) if argv is not None else main()  # type: ignore[call-arg]
    except SystemExit as e:
        if not isinstance(e.code, str):
            raise
        message = e.code
    except USER_ERRORS as e:
        if os.environ.get("STDR_TRACEBACK"):
            raise
        message = str(e) or type(e).__name__
    else:
        return 0
    print(f"{prog}: error: {' '.join(message.split())}", file=sys.stderr)
    return 2
