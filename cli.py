"""cli.py — one dataclass -> argparse helper for every script (train, evaluate, teleop, pretrain).

A script's command line is a dataclass whose fields carry their --help line in metadata (`doc` below): `help`,
`group` (the --help section), and optionally `flag` (the flag's name), `nargs`, `choices`. Types map to flags:
Literal -> choices, bool -> --x / --no-x, tuple -> nargs="+", `X | None` -> X. Any bad flag or value is ONE line,
`prog: error: ...`, and exit status 2.

    @dataclass
    class Args:
        episodes: int = doc(30, "episodes per box set", "protocol")
    args = cli.parse(Args, argv, prog="evaluate.py")          # -> Args(episodes=...)

Imports nothing of the project (scripts and libraries may all use it).
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import sys
import types
import typing
from dataclasses import field
from typing import Literal


def doc(default, help: str, group: str | None = None, **kw):
    """A dataclass field with its --help line and --help group; kw: flag, nargs, choices. Lists/dicts get a
    default_factory."""
    meta = {"help": help, "group": group, **kw}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: copy.deepcopy(default), metadata=meta)
    return field(default=default, metadata=meta)


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (`prog: error: message`, exit 2), without the usage block."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def flag(f: dataclasses.Field) -> str:
    """The flag of a field: metadata "flag", else --name with "_" -> "-" (a trailing "_" dropped: async_)."""
    return f.metadata.get("flag", "--" + f.name.rstrip("_").replace("_", "-"))


def default_of(f: dataclasses.Field):
    return f.default if f.default is not dataclasses.MISSING else f.default_factory()


def _argument(f: dataclasses.Field, t, shown=dataclasses.MISSING) -> dict:
    """add_argument kwargs for a field of type t; --help shows `shown` as the default where given."""
    d = default_of(f)
    s = d if shown is dataclasses.MISSING else shown
    kw = dict(dest=f.name, help=f.metadata.get("help", "") + ("" if s in ("", ()) else f" (default: {s})"))
    if typing.get_origin(t) in (typing.Union, types.UnionType):              # X | None -> X
        t = next(a for a in typing.get_args(t) if a is not type(None))
    args = typing.get_args(t)
    if t is bool:
        kw["action"] = argparse.BooleanOptionalAction
    elif typing.get_origin(t) is Literal:
        kw.update(choices=list(args), type=type(args[0]))
    elif t in (tuple, list) or typing.get_origin(t) in (tuple, list):      # element type: hint, else the default's
        kw.update(nargs="+", type=args[0] if args else type(d[0]) if d else str)
    else:
        kw["type"] = t
    for k in ("nargs", "choices"):
        if k in f.metadata:
            kw[k] = list(f.metadata[k]) if k == "choices" else f.metadata[k]
    return kw


def build_parser(cls, prog: str, description: str = "", epilog: str = "", groups: tuple = (),
                 choices: dict | None = None, usage: str | None = None, shown: dict | None = None) -> OneLineParser:
    """One flag per field of `cls`, in --help sections by the fields' `group` (`groups` first, in that order, then
    the others as they appear). Defaults are not set on the parser (argparse.SUPPRESS): parse_args returns only
    the flags given. `choices` {field name: values} adds choices a field's type cannot say. `usage` replaces
    argparse's list of every flag (default: "PROG [FLAGS]", the flags being in --help). `shown` {field name:
    value}: the default --help shows for that field (a script whose defaults come from a recipe)."""
    p = OneLineParser(prog=prog, description=description, epilog=epilog, argument_default=argparse.SUPPRESS,
                      formatter_class=argparse.RawDescriptionHelpFormatter, usage=usage or f"{prog} [FLAGS]")
    hints = typing.get_type_hints(cls)
    fs = dataclasses.fields(cls)
    order = list(groups) + [g for g in dict.fromkeys(f.metadata.get("group") or "options" for f in fs)
                            if g not in groups]
    sections = {g: p.add_argument_group(g) for g in order}
    for f in fs:
        kw = _argument(f, hints[f.name], (shown or {}).get(f.name, dataclasses.MISSING))
        if choices and f.name in choices:
            kw["choices"] = list(choices[f.name])
        sections[f.metadata.get("group") or "options"].add_argument(flag(f), **kw)
    return p


def given(parser: argparse.ArgumentParser, argv=None) -> dict:
    """{field name: value} of the flags given on the command line only (nargs lists as tuples)."""
    ns = vars(parser.parse_args(sys.argv[1:] if argv is None else argv))
    return {k: tuple(v) if isinstance(v, list) else v for k, v in ns.items()}


def parse(cls, argv=None, prog: str = "", description: str = "", epilog: str = "", groups: tuple = (),
          choices: dict | None = None, usage: str | None = None):
    """argv -> an instance of the dataclass `cls` (its defaults where a flag is not given)."""
    return cls(**given(build_parser(cls, prog, description, epilog, groups, choices, usage), argv))


def die(prog: str, message: str, code: int = 2):
    """A usage error found after parsing, in the parser's one-line form."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    sys.exit(code)
