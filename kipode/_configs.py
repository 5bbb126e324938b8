"""Command lines from config dataclasses (private): one option per field, its help from the field's doc.

A config is a dataclass whose docstring has an ``Attributes:`` section (``name: what it is``, the
continuation lines indented). :func:`add_arguments` adds one ``--name-with-dashes`` option per field
to an ``argparse`` parser, with the field's type, default and doc as its help; a field's
``metadata`` may set the option's ``flag`` (its spelling), ``nargs``, ``metavar``, ``choices`` and
``action`` (``"store_true"``; ``"store_false"`` with a ``--no-...`` flag). :func:`from_args` reads the
parsed namespace back into the config. Library code builds configs directly and never parses
arguments; the command line is the only caller of these two.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import typing

__all__ = ["field_docs", "add_arguments", "from_args"]


def field_docs(cls) -> dict[str, str]:
    """Field name -> its doc, read from the ``Attributes:`` section of ``cls``'s docstring."""
    doc = cls.__doc__ or ""
    if "Attributes:" not in doc:
        return {}
    body = doc.split("Attributes:", 1)[1]
    out: dict[str, str] = {}
    current = None
    for line in body.splitlines():
        m = re.match(r"^\s{4,8}([a-z_][a-z0-9_, ]*):\s*(.*)$", line)
        if m and not line.startswith(" " * 12):
            current = [n.strip() for n in m.group(1).split(",")]
            for n in current:
                out[n] = m.group(2).strip()
        elif current and line.strip():
            for n in current:
                out[n] += " " + line.strip()
        elif not line.strip() and current:
            current = None
    return {k: _plain(" ".join(v.split())) for k, v in out.items()}


def _plain(doc: str) -> str:
    """A field doc as terminal text: reST roles and literals (``:mod:`a.b```, ````x````) as plain words;
    ``%`` doubled, since argparse formats help with it."""
    doc = re.sub(r":\w+:`~?([^`]+)`", r"\1", doc)
    doc = re.sub(r"``([^`]+)``", r"\1", doc)
    return doc.replace("%", "%%")


def _base_type(tp):
    """``int`` of ``int | None``; the element type of ``tuple[int, int]`` or ``list[str]``."""
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    origin = typing.get_origin(tp)
    if origin in (tuple, list):
        return args[0] if args else str
    if args and origin is not None:
        return _base_type(args[0])
    return tp


def add_arguments(parser: argparse.ArgumentParser, cls, *,
                  skip: tuple[str, ...] = ()) -> argparse.ArgumentParser:
    """One option per field of the dataclass ``cls`` (those in ``skip`` left out); returns ``parser``."""
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        meta = dict(f.metadata)
        flag = meta.pop("flag", "--" + f.name.replace("_", "-"))
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        help_text = meta.pop("help", docs.get(f.name, ""))
        kw: dict = {"dest": f.name, "help": help_text}
        action = meta.pop("action", None)
        if action in ("store_true", "store_false"):
            kw.update(action=action)
        else:
            kw.update(type=_base_type(hints[f.name]), default=default)
            if default is not None and default is not dataclasses.MISSING and "nargs" not in meta:
                kw["help"] = f"{help_text} (default: %(default)s)"
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            kw["required"] = True
            kw.pop("default", None)
        kw.update(meta)
        parser.add_argument(flag, **kw)
    return parser


def from_args(cls, args: argparse.Namespace, **overrides):
    """The config ``cls`` of a parsed namespace (tuples for ``nargs`` fields); ``overrides`` win."""
    values = {}
    for f in dataclasses.fields(cls):
        if hasattr(args, f.name):
            v = getattr(args, f.name)
            values[f.name] = tuple(v) if isinstance(v, list) and typing.get_origin(
                typing.get_type_hints(cls)[f.name]) is tuple else v
    values.update(overrides)
    return cls(**values)
