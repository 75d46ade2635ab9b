"""argparse generated from frozen config dataclasses, so that no flag is declared twice.

Each field ``name`` becomes ``--name`` (underscores as dashes), typed from its annotation: bool →
``--name/--no-name``, ``Literal[...]`` → choices, ``Optional[X]`` → X or ``none``, ``Tuple[X, ...]`` →
several values. Help text is the field's ``metadata["help"]`` or else its trailing ``# comment`` in the
class source. Every flag defaults to "not given", so that callers can tell explicit flags from defaults
(presets and ``--resume`` need that); the help shows the dataclass default.

User errors (bad flags, bad values, ``ValueError`` from a config's ``validate()``) end the program with one
line on stderr and exit status 2, never a traceback.
"""
from __future__ import annotations

import argparse
import dataclasses
import inspect
import io
import os
import sys
import tempfile
import tokenize
import typing
from typing import Any, Iterable, Mapping, NoReturn, Sequence


class ArgumentParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr and exit status 2."""

    def error(self, message: str) -> NoReturn:
        fail(self.prog, message)


def fail(prog: str, message: Any) -> NoReturn:
    """Print ``prog: error: message`` as one line on stderr and exit with status 2."""
    text = " ".join(str(message).split())
    sys.stderr.write(f"{prog}: error: {text}\n")
    sys.exit(2)


def parse_size(s: str) -> tuple[int, int]:
    """argparse type for an image size ``HxW`` (e.g. 240x320): (rows, columns), both positive."""
    try:
        h, w = (int(v) for v in s.lower().split("x"))
        assert h > 0 and w > 0
    except (ValueError, AssertionError):
        raise argparse.ArgumentTypeError(f"size must look like HxW (e.g. 240x320), got {s!r}") from None
    return h, w


def check_logdir(path: str) -> None:
    """Raise a one-line ValueError unless ``path`` is, or can be created as, a writable directory.

    Probes the directory (or its nearest existing parent) with a temporary directory that it removes again, so
    that nothing is created or changed; unlike ``os.access`` this also answers right for root and read-only mounts.
    """
    if os.path.exists(path) and not os.path.isdir(path):
        raise ValueError(f"--logdir {path} is a file, not a directory")
    parent = os.path.abspath(path)
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise ValueError(f"--logdir {path}: {parent} is a file, not a directory")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".probe-", dir=parent))
    except OSError as e:
        raise ValueError(f"--logdir {path} is not writable: {e.strerror} in {parent}") from None


def field_comments(cls: type) -> dict[str, str]:
    """Trailing ``# comment`` of each ``name: type = default`` line in a dataclass's source, with the comment-only
    lines right below it that continue it."""
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    out, line_start = {}, {}
    last = None  # (field, line) of the comment being continued
    tokens = list(tokenize.generate_tokens(io.StringIO(source).readline))
    for i, tok in enumerate(tokens):
        if tok.type == tokenize.NAME and i + 1 < len(tokens) and tokens[i + 1].string == ":":
            prev = tokens[i - 1] if i else None
            if prev is None or prev.type in (tokenize.INDENT, tokenize.NEWLINE, tokenize.NL, tokenize.DEDENT):
                line_start.setdefault(tok.start[0], tok.string)
        elif tok.type == tokenize.COMMENT:
            text = tok.string.lstrip("#").strip()
            if tok.start[0] in line_start and line_start[tok.start[0]] not in out:
                last = (line_start[tok.start[0]], tok.start[0])
                out[last[0]] = text
            elif last and tok.start[0] == last[1] + 1 and tok.line.lstrip().startswith("#"):
                last = (last[0], tok.start[0])
                out[last[0]] += " " + text
            else:
                last = None
    return out


def _parse_optional(inner):
    def parse(text: str):
        return None if text.lower() in ("none", "null") else inner(text)
    parse.__name__ = getattr(inner, "__name__", "value")
    return parse


def _kwargs(tp: Any, choices: Sequence | None) -> dict:
    """argparse keyword arguments for a field annotation."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Union and type(None) in args:
        (inner,) = [a for a in args if a is not type(None)]
        kw = _kwargs(inner, choices)
        kw["type"] = _parse_optional(kw.get("type", str))
        return kw
    if tp is bool:
        return {"action": argparse.BooleanOptionalAction}
    if origin is typing.Literal:
        return {"type": type(args[0]), "choices": list(args)}
    if origin in (tuple, Sequence) or tp is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return {"type": args[0], "nargs": "+", **({"choices": choices} if choices else {})}
        return {"type": args[0] if args else str, "nargs": len(args) or "+"}
    if tp in (int, float, str):
        return {"type": tp, **({"choices": list(choices)} if choices else {})}
    raise TypeError(f"no CLI mapping for field type {tp!r}")


def add_dataclass(parser: argparse.ArgumentParser, cls: type, title: str,
                  choices: Mapping[str, Sequence] | None = None,
                  defaults: Mapping[str, Any] | None = None,
                  helps: Mapping[str, str] | None = None) -> None:
    """Add one argument group with a flag per field of ``cls``.

    ``choices`` restricts values of plain-typed fields; ``defaults`` replaces the shown default and
    ``helps`` the help text, where the command gives a field a meaning of its own.
    """
    choices, defaults, helps = choices or {}, defaults or {}, helps or {}
    hints = typing.get_type_hints(cls)
    comments = field_comments(cls)
    group = parser.add_argument_group(title)
    for f in dataclasses.fields(cls):
        default = defaults.get(f.name, f.default if f.default is not dataclasses.MISSING else None)
        shown = " ".join(map(str, default)) if isinstance(default, tuple) else default
        text = helps.get(f.name) or f.metadata.get("help") or comments.get(f.name, "")
        kw = _kwargs(hints[f.name], choices.get(f.name))
        help_text = f"{text} (default: {shown})".replace("%", "%%")
        group.add_argument("--" + f.name.replace("_", "-"), dest=f.name, default=None, help=help_text, **kw)


def build_parser(prog: str, description: str, sections: Iterable[tuple]) -> ArgumentParser:
    """A parser with one group per ``(title, dataclass[, choices[, shown defaults[, helps]]])``.

    Field names must be unique across the dataclasses: each is one flag.
    """
    parser = ArgumentParser(prog=prog, description=description)
    seen: dict[str, str] = {}
    for title, cls, *options in sections:
        for f in dataclasses.fields(cls):
            if f.name in seen:
                raise TypeError(f"field {f.name!r} of {cls.__name__} is also in {seen[f.name]}: "
                                "a flag may be declared once only")
            seen[f.name] = cls.__name__
        add_dataclass(parser, cls, title, *options)
    return parser


def given(parser: argparse.ArgumentParser, argv: Sequence[str] | None = None) -> dict[str, Any]:
    """The flags given explicitly on the command line, by field name."""
    ns = parser.parse_args(argv)
    return {k: (tuple(v) if isinstance(v, list) else v) for k, v in vars(ns).items() if v is not None}


def split(values: Mapping[str, Any], cls: type) -> dict[str, Any]:
    """The entries of ``values`` that are fields of ``cls``."""
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: v for k, v in values.items() if k in names}


def from_dict(cls: type, values: Mapping[str, Any]):
    """Rebuild a config dataclass from JSON-like values (lists back to tuples for tuple fields)."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        if f.name not in values:
            continue
        v = values[f.name]
        tp = hints[f.name]
        if isinstance(v, list) and (typing.get_origin(tp) is tuple or tp is tuple):
            v = tuple(v)
        out[f.name] = v
    return cls(**out)
