"""argparse generated from frozen config dataclasses, so that no flag is declared twice.

Each field ``name`` becomes ``--name`` (underscores as dashes), typed from its annotation: bool →
``--name/--no-name``, ``Literal[...]`` → choices, ``Optional[X]`` → X or ``none``, ``Tuple[X, ...]`` →
several values. Help text is the field's ``metadata["help"]``, which ``config.option(default, help)`` sets;
a field without one is a TypeError when the parser is built. Every flag defaults to "not given", so that
callers can tell explicit flags from defaults (presets and ``--resume`` need that); the help shows the
dataclass default.

User errors (bad flags, bad values, ``ValueError`` from a config's ``validate()``) end the program with one
line on stderr and exit status 2, never a traceback.
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import math
import os
import re
import signal
import sys
import tempfile
import typing
from typing import Any, Callable, Iterable, Mapping, NoReturn, Sequence


class Interrupted(Exception):
    """SIGINT or SIGTERM stopped a command. ``str(e)`` is the one line for the user (where it stopped, how to go
    on); ``status`` the exit status, 128 + the signal: 130, 143."""

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.status = 128 + signum


def exit_on_signals(prog: str, what: str = "stopped outside the epochs, with the checkpoints on disk as they were"
                    ) -> None:
    """SIGINT and SIGTERM end the program at once, in one line (``prog: SIGINT: what``) and status 128 + signal: a
    command's handling while it has nothing to save (starting, loading, a rollout that writes at its end); long
    work that has something to save installs handlers of its own and then restores these."""
    def handle(signum, frame):
        print(f"{prog}: {signal.Signals(signum).name}: {what}", file=sys.stderr, flush=True)
        os._exit(128 + signum)

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, handle)


def ignore_signals_at_exit() -> None:
    """After a command's work, as the program ends: SIGINT and SIGTERM are ignored. Python's teardown resets a
    Python handler to the default one, which a signal in that window would die by (status −2), with nothing left
    to save; an ignored signal is not reset. Only for a program's own end, never inside a caller's process."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)


CACHE_ENV = "MJX_DECLUTTER_JAX_CACHE"  # the folder of compile_cache's persistent cache, or "off"


def compile_cache(min_compile_secs: float = 1.0) -> str | None:
    """Turns on JAX's persistent compilation cache for a command, so that a second run of the same shapes loads
    its programs from disk instead of compiling them again (minutes on a CPU): ``$MJX_DECLUTTER_JAX_CACHE``,
    default ``~/.cache/mjx_declutter/jax``; ``off`` leaves it off. A cache folder JAX was given already
    (``JAX_COMPILATION_CACHE_DIR``) is kept. Returns the folder in use, or None."""
    import jax
    folder = jax.config.jax_compilation_cache_dir
    if not folder:
        folder = os.environ.get(CACHE_ENV) or os.path.join(os.path.expanduser("~"), ".cache", "mjx_declutter", "jax")
        if folder.lower() == "off":
            return None
        jax.config.update("jax_compilation_cache_dir", folder)
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:  # JAX's own setting, where given, stays
        jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_secs)
    return folder


class ArgumentParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr and exit status 2.

    A value refused by a bound type (``at_least``, ``above``, ``finite``) reads as train's config errors do:
    ``--steps must be >= 1, got 0``, not argparse's ``argument --steps: must be >= 1, got 0``."""

    def error(self, message: str) -> NoReturn:
        fail(self.prog, re.sub(r"^argument ([^:/]+)(?:/[^:]+)?: (must be .*)$", r"\1 \2", message))


def fail(prog: str, message: Any, status: int = 2) -> NoReturn:
    """Print ``prog: error: message`` as one line on stderr and exit with ``status`` (2: a refused input)."""
    text = " ".join(str(message).split())
    sys.stderr.write(f"{prog}: error: {text}\n")
    sys.exit(status)


def sizer(quick: bool) -> Callable[[Any, Any, Any], Any]:
    """A script's defaults that ``--quick`` shrinks: ``pick = cli.sizer(a.quick)``, then ``pick(a.scenes, 4, 128)``
    is the flag's value where given, else the quick or the full default."""
    return lambda value, small, full: value if value is not None else (small if quick else full)


def parse_size(s: str) -> tuple[int, int]:
    """argparse type for an image size ``HxW`` (e.g. 240x320): (rows, columns), both positive."""
    try:
        h, w = (int(v) for v in s.lower().split("x"))
        assert h > 0 and w > 0
    except (ValueError, AssertionError):
        raise argparse.ArgumentTypeError(f"size must look like HxW (e.g. 240x320), got {s!r}") from None
    return h, w


def _problem(value, low, strict: bool) -> str | None:
    """What ``value`` breaks of "finite, and >= low (> low if strict)", or None."""
    if isinstance(value, float) and not math.isfinite(value):
        return "finite" if low is None else f"finite and {'>' if strict else '>='} {low}"
    if low is not None and (value <= low if strict else value < low):
        return f"{'>' if strict else '>='} {low}"
    return None


def check_number(flag: str, value, low=None, strict: bool = False) -> None:
    """Raise a one-line ValueError unless ``value`` (of ``flag``) is finite and >= ``low`` (> ``low`` if strict):
    for flags that a dataclass declares (the learner benchmarks), checked after parsing."""
    problem = _problem(value, low, strict)
    if problem:
        raise ValueError(f"{flag} must be {problem}, got {value}")


def _bounded(kind: Callable, low, strict: bool) -> Callable:
    def parse(text: str):
        value = kind(text)  # a ValueError here is argparse's "invalid int value: 'abc'"
        problem = _problem(value, low, strict)
        if problem:
            raise argparse.ArgumentTypeError(f"must be {problem}, got {text}")
        return value
    parse.__name__ = kind.__name__
    return parse


def at_least(low, kind: Callable = int) -> Callable:
    """argparse type: a number of ``kind`` (int, or float: finite too) >= ``low``. 0 is never a stand-in for a
    default: a flag whose default depends on other flags defaults to None."""
    return _bounded(kind, low, strict=False)


def above(low, kind: Callable = float) -> Callable:
    """argparse type: a finite number of ``kind`` > ``low``."""
    return _bounded(kind, low, strict=True)


positive_float = above(0)
finite_float = _bounded(float, None, strict=False)


def _probe(path: str, flag: str, shown: str | None = None) -> None:
    """Raise a one-line ValueError (naming ``flag`` and ``shown``, the path as typed, default ``path``) unless the
    nearest existing folder at or above ``path`` takes a new entry.

    The probe is a temporary directory that it removes again, so that nothing is created or changed; unlike
    ``os.access`` this also answers right for root and read-only mounts."""
    shown = path if shown is None else shown
    parent = os.path.abspath(path)
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise ValueError(f"{flag} {shown}: {parent} is a file, not a directory")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".probe-", dir=parent))
    except OSError as e:
        raise ValueError(f"{flag} {shown} is not writable: {e.strerror} in {parent}") from None


def check_logdir(path: str, flag: str = "--logdir") -> None:
    """Raise a one-line ValueError unless ``path`` is, or can be created as, a writable directory."""
    if os.path.exists(path) and not os.path.isdir(path):
        raise ValueError(f"{flag} {path} is a file, not a directory")
    _probe(path, flag)


def check_writable(path: str, flag: str, folder: bool = False) -> None:
    """Raise a one-line ValueError unless ``path`` can be written: an output folder (``folder``, as
    ``check_logdir``) or an output file, whose folders may still be missing (the writer creates them) but which is
    not a directory itself. Call it before any work, so that a bad ``--out`` costs nothing."""
    if folder:
        return check_logdir(path, flag)
    if os.path.isdir(path):
        raise ValueError(f"{flag} {path} is a directory, not a file")
    if os.path.exists(path):
        try:
            open(path, "a").close()  # neither truncates nor changes the file's bytes or mtime
        except OSError as e:
            raise ValueError(f"{flag} {path} is not writable: {e.strerror}") from None
        return
    _probe(os.path.dirname(os.path.abspath(path)), flag, path)


def check_module(module: str, package: str, flag: str) -> None:
    """Raise a one-line ValueError unless ``module`` can be imported (found, not yet imported)."""
    if importlib.util.find_spec(module) is None:
        raise ValueError(f"{flag} needs the {package} package, which is not installed (pip install {package})")


def flag(name: str) -> str:
    """The flag of field ``name``: num_envs -> --num-envs."""
    return "--" + name.replace("_", "-")


def as_flags(values: Mapping[str, Any]) -> str:
    """Field values as the flags that give them (what ``given`` parses back): --name value, --name / --no-name for
    a bool, several values for a tuple, ``none`` for None, a whole float without its ``.0``."""
    def shown(v):
        text = "none" if v is None else repr(v) if isinstance(v, float) else str(v)
        return text[:-2] if isinstance(v, float) and text.endswith(".0") else text
    out = []
    for name, v in values.items():
        if isinstance(v, bool):
            out.append(flag(name) if v else "--no-" + flag(name)[2:])
        else:
            out.append(" ".join([flag(name), *map(shown, v if isinstance(v, tuple) else (v,))]))
    return " ".join(out)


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
    group = parser.add_argument_group(title)
    for f in dataclasses.fields(cls):
        if not f.metadata.get("help"):
            raise TypeError(f"field {f.name!r} of {cls.__name__} has no help: declare it with "
                            "config.option(default, help)")
        default = defaults.get(f.name, f.default if f.default is not dataclasses.MISSING else None)
        shown = " ".join(map(str, default)) if isinstance(default, tuple) else default
        text = helps.get(f.name) or f.metadata["help"]
        kw = _kwargs(hints[f.name], choices.get(f.name))
        help_text = f"{text} (default: {shown})".replace("%", "%%")
        group.add_argument(flag(f.name), dest=f.name, default=None, help=help_text, **kw)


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
