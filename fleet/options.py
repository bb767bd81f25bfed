"""Command-line building blocks shared by the CLI, the launcher and every fleet process.

Value types for argparse (a bad number exits 2 with a clear message instead of starting a
run that cannot work), the :class:`Many` list action, and :func:`option_words`, which
writes the command lines of child processes; settings dataclasses as options
(:func:`add_options`, :func:`settings_from`, :func:`settings_argv`: a field's default, help and
value type are written once, on the field, and the parser, the settings a process builds from
it and the command line a parent writes for it all follow from that); and the option groups
that a process and the ``fleet`` CLI share, so that a process module never imports the CLI. It
sits at the bottom of ``fleet/``: it imports nothing else from the package.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys
import types
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

from world.grid import Cell

TOKEN_ENV = "FLEET_TOKEN"  # the dashboard's kill/add token: the environment keeps it out of ps listings


def parse_cell(text: str) -> Cell:
    """``"60,60"`` -> (60, 60)."""
    try:
        r, c = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ROW,COL (two integers), got {text!r}") from None
    return r, c


def format_cell(cell: Cell) -> str:
    """(60, 60) -> ``"60,60"``: the inverse of :func:`parse_cell`, for a child's command line."""
    r, c = cell
    return f"{r},{c}"


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def _float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text}")
    return v


def positive_int(text: str) -> int:
    """An integer >= 1 (counts, sizes)."""
    v = _int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return v


def nonnegative_int(text: str) -> int:
    """An integer >= 0 (ids, seeds, limits where 0 means none or derived)."""
    v = _int(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text}")
    return v


def nonnegative_float(text: str) -> float:
    """A finite number >= 0 (distances, speeds, durations where 0 means off)."""
    v = _float(text)
    if v < 0.0:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text}")
    return v


def positive_float(text: str) -> float:
    """A finite number > 0 (periods, timeouts, learning rates)."""
    v = _float(text)
    if v <= 0.0:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text}")
    return v


def probability(text: str) -> float:
    """A number in [0, 1]."""
    v = _float(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a probability in [0, 1], got {text}")
    return v


def port(text: str) -> int:
    """A TCP port to serve on, 1-65535."""
    v = _int(text)
    if not 1 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"expected a TCP port in 1..65535, got {text}")
    return v


class Many(argparse.Action):
    """``nargs="+"`` that also adds up over repeats: ``--connect A B`` and ``--connect=A --connect=B`` both give
    ``[A, B]``, and the first use replaces the default.

    Generated command lines use the second form: only ``--opt=value`` keeps a value that starts with '-'
    from being read as an option.
    """

    def __init__(self, option_strings: Sequence[str], dest: str, nargs: str = "+", **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=nargs, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        current = getattr(namespace, self.dest, None)
        before = [] if current is None or current is self.default else list(current)
        setattr(namespace, self.dest, [*before, *values])


def option_words(**options: object) -> list[str]:
    """Command-line words for a child process, in the order given (``policy_name`` -> ``--policy-name``).

    Every value is written as ``--name=value``, so a run name, a path or a negative number that starts with
    '-' can never be mistaken for an option; a list gives one such word per item (the receiving option uses
    :class:`Many`); ``True`` gives a bare flag; ``None`` and ``False`` give nothing.
    """
    words: list[str] = []
    for name, value in options.items():
        flag = "--" + name.replace("_", "-")
        if value is None or value is False:
            continue
        if value is True:
            words.append(flag)
        elif isinstance(value, list | tuple):
            words += [f"{flag}={v}" for v in value]
        else:
            words.append(f"{flag}={value}")
    return words


# ---------------------------------------------------------------- settings dataclasses as options
#
# A field is a command-line option when its metadata has a "help" key (None: an option without help
# text). The metadata is a plain dict, so agents/ can declare its own settings without importing fleet/.
# Keys: "help"; "flag" (default --<field-name>); "type" (a value type above; Path fields get Path);
# "check" ("positive", "nonnegative" or "probability": the value type for the field's int or float);
# "negate" (a bool field true by default, given as a --no-... flag); anything else goes to add_argument
# (choices, metavar, required, ...). A list or tuple field takes one or more values (Many).

T = TypeVar("T")

_CHECKS: dict[tuple[str, type], Callable[[str], Any]] = {
    ("positive", int): positive_int, ("positive", float): positive_float,
    ("nonnegative", int): nonnegative_int, ("nonnegative", float): nonnegative_float,
    ("probability", float): probability,
}
_SHOW: dict[Callable[[str], Any], Callable[[Any], str]] = {parse_cell: format_cell}  # a value type's inverse
_OWN_KEYS = {"help", "flag", "type", "check", "negate"}


def opt(help: str | None = None, **spec: Any) -> dict[str, Any]:
    """A settings field's option metadata: ``field(default=..., metadata=opt("help text", ...))``."""
    return {"help": help, **spec}


def like(cls: type, name: str, **spec: Any) -> Any:
    """A field with the default and option metadata of ``cls``'s field ``name`` (``spec`` adds or replaces
    metadata keys): one declaration for a setting that two dataclasses hold."""
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    meta = {**f.metadata, **spec}
    if f.default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=f.default_factory, metadata=meta)
    return dataclasses.field(default=f.default, metadata=meta)


@dataclasses.dataclass(frozen=True)
class Option:
    """One settings field as a command-line option: what :func:`add_options` declares and
    :func:`settings_argv` writes."""

    name: str  # the field
    flag: str
    dest: str  # the parsed Namespace's attribute (from the flag, as argparse names it)
    kwargs: dict[str, Any]  # for add_argument
    default: Any  # the parser's default, as the field holds it
    many: bool
    negate: bool
    tuple_: bool  # the field holds a tuple (the parser gives a list)
    show: Callable[[Any], str]

    def value(self, parsed: Any) -> Any:
        """The field's value for what the parser gave."""
        if self.negate:
            return not parsed
        if self.many and parsed is not None:
            return tuple(parsed) if self.tuple_ else list(parsed)
        return parsed

    def words(self, value: Any, every: bool = False) -> list[str]:
        """``value`` as command-line words that parse back to it (none for the default, unless ``every``)."""
        required = self.kwargs.get("required", False)
        if value == self.default and not every and not required:
            return []
        if self.kwargs.get("action") == "store_true":
            return [self.flag] if value != self.negate else []  # the flag off is the parser's default
        if value is None or (self.many and not value):
            if value == self.default and not required:
                return []
            raise ValueError(f"{self.flag}: {value!r} cannot be written as a command line")
        if self.many:
            return [f"{self.flag}={self.show(v)}" for v in value]
        return [f"{self.flag}={self.show(value)}"]


def _unwrap(hint: Any) -> Any:
    """``X | None`` -> ``X``."""
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return args[0] if len(args) == 1 else hint
    return hint


def options(cls: type) -> dict[str, Option]:
    """The option fields of settings dataclass ``cls``, in field order."""
    hints = typing.get_type_hints(cls)
    out: dict[str, Option] = {}
    for f in dataclasses.fields(cls):
        if "help" not in f.metadata:
            continue
        meta = f.metadata
        hint = _unwrap(hints[f.name])
        origin, args = typing.get_origin(hint), typing.get_args(hint)
        many = origin is list or (origin is tuple and len(args) == 2 and args[1] is Ellipsis)  # not a Cell
        item = args[0] if many else hint
        default: Any = None
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        kwargs = {k: v for k, v in meta.items() if k not in _OWN_KEYS}
        kwargs["help"] = meta["help"]
        flag = meta.get("flag", "--" + f.name.replace("_", "-"))
        negate = bool(meta.get("negate"))
        if item is bool:
            kwargs["action"] = "store_true"
            if negate != (default is True):
                raise TypeError(f"{cls.__name__}.{f.name}: a bool option is false by default, or negated")
        else:
            value_type = meta.get("type")
            if value_type is None and "check" in meta:
                value_type = _CHECKS[meta["check"], item]
            if value_type is None and item is Path:
                value_type = Path
            if value_type is None and item in (int, float):
                raise TypeError(f"{cls.__name__}.{f.name}: a number needs a checked type ('check' or 'type')")
            if value_type is not None:
                kwargs["type"] = value_type
            kwargs["default"] = None if meta.get("required") else list(default) if many and default is not None \
                else default
            if many:
                kwargs.update(nargs="+", action=Many)
        show = _SHOW.get(kwargs.get("type"), str)
        out[f.name] = Option(f.name, flag, flag[2:].replace("-", "_"), kwargs, default, many, negate,
                             many and origin is tuple, show)
    return out


def add_options(p: argparse.ArgumentParser | argparse._ArgumentGroup, cls: type,
                names: Sequence[str] | None = None, **overrides: dict[str, Any]) -> None:
    """Declare ``cls``'s option fields on ``p`` (``names``: these, in this order; default all in field order).

    ``overrides`` maps a field to ``add_argument`` keywords that differ in this command (its help, default or
    ``required``); a child process's own parser takes none, so :func:`settings_argv` writes what it reads.
    """
    opts = options(cls)
    for name in names if names is not None else list(opts):
        o = opts[name]
        p.add_argument(o.flag, **{**o.kwargs, **overrides.get(name, {})})


def option_values(cls: type, args: argparse.Namespace, names: Sequence[str] | None = None) -> dict[str, Any]:
    """``cls``'s field values that the parsed options give (those of ``names``, default every one ``args`` has)."""
    parsed = vars(args)
    return {o.name: o.value(parsed[o.dest]) for o in options(cls).values()
            if (names is None or o.name in names) and o.dest in parsed}


def settings_from(cls: type[T], args: argparse.Namespace, names: Sequence[str] | None = None, **values: Any) -> T:
    """A ``cls`` from the parsed options (those of ``names``, default every one ``args`` has) and ``values``."""
    return cls(**{**option_values(cls, args, names), **values})


def settings_argv(settings: object, names: Sequence[str] | None = None, *, every: bool = False) -> list[str]:
    """``settings``' option fields (those of ``names``, default all) as command-line words for a child process.

    Only values that differ from the default are written, unless ``every``; the child's parser (declared with
    :func:`add_options`) and :func:`settings_from` give the same settings back. Every value is written as
    ``--name=value``, as :func:`option_words` does, so a value that starts with '-' stays a value.
    """
    opts = options(type(settings))
    return [w for name in (names if names is not None else list(opts))
            for w in opts[name].words(getattr(settings, name), every)]


class _Stderr(logging.Handler):
    """Plain lines on whatever ``sys.stderr`` is when a record comes (pytest's capture too)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            sys.stderr.write(self.format(record) + "\n")
            sys.stderr.flush()
        except Exception:  # noqa: BLE001 - logging must never break the process
            self.handleError(record)


def setup_logging(verbosity: int = 0) -> None:
    """Send the fleet's diagnostics (the ``fleet.*`` loggers) to stderr as plain lines.

    Each message carries its own prefix (``fleet: ...``, ``world: ...``, ``robot 1: ...``), so the text is what
    the processes printed before they logged. ``verbosity`` < 0: warnings and errors only; 0: information
    too; > 0: debug messages as well. Calling it again replaces the level.
    """
    handler = _Stderr()
    handler.setFormatter(logging.Formatter("%(message)s"))
    for name in ("fleet", "__main__"):  # a process module run as ``python -m fleet.X`` logs as __main__
        log = logging.getLogger(name)
        for h in [h for h in log.handlers if isinstance(h, _Stderr)]:
            log.removeHandler(h)
        log.addHandler(handler)
        log.setLevel(logging.WARNING if verbosity < 0 else logging.INFO if verbosity == 0 else logging.DEBUG)
        log.propagate = False


def add_verbosity_arguments(p: argparse.ArgumentParser) -> None:
    """``-v/--verbose`` and ``-q/--quiet`` (the ``fleet`` command's, before the subcommand)."""
    p.add_argument("-v", "--verbose", action="count", default=0, help="more diagnostics on stderr (debug messages)")
    p.add_argument("-q", "--quiet", dest="log_quiet", action="store_true",
                   help="only warnings and errors on stderr (a subcommand's own --quiet does this too)")


def verbosity(args: argparse.Namespace) -> int:
    """The :func:`setup_logging` level that ``-v``/``-q`` (and a subcommand's ``--quiet``) ask for."""
    quiet = getattr(args, "log_quiet", False) or getattr(args, "quiet", False)
    return getattr(args, "verbose", 0) - (1 if quiet else 0)


CONNECT_HELP = "Zenoh endpoints, e.g. tcp/127.0.0.1:7447"
LISTEN_HELP = "Zenoh endpoints to listen on (peer mode)"


def add_endpoints_argument(p: argparse.ArgumentParser, flag: str, help: str | None = None, *,
                           required: bool = False, default: list[str] | None = None,
                           metavar: str | None = None) -> None:
    """One option of Zenoh endpoints (``--connect``, ``--listen``, ...): one or more, adding up over repeats
    (:class:`Many`); each command gives it its own help, default or ``required``."""
    p.add_argument(flag, nargs="+", action=Many, required=required, default=default, metavar=metavar, help=help)


def add_zenoh_arguments(p: argparse.ArgumentParser) -> None:
    """``--connect``, ``--listen`` and ``--lease`` of a process that may be a client or a peer (``fleet world``,
    ``fleet robot``).

    :func:`fleet.transport.config_from_args` builds the Zenoh config from them (and from any option that
    :func:`add_endpoints_argument` declared as ``--connect`` or ``--listen``).
    """
    add_endpoints_argument(p, "--connect", CONNECT_HELP, default=[])
    add_endpoints_argument(p, "--listen", LISTEN_HELP, default=[])
    p.add_argument("--lease", type=positive_float, default=None, metavar="SECONDS",
                   help="Zenoh lease: a link silent this long is dropped (default 3; fleet up gives 10 behind lossy "
                        "links)")


DEFAULT_MAP = "office"  # the map of a run given none
DT = 0.1  # seconds per step in ROS stamps (bags and live topics): step k is stamped k * DT
FOXGLOVE_PORT = 8766  # a Foxglove server's port when --foxglove names none
