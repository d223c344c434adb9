"""``dgcloc`` command line: thin argument parsing over the library, one module per group.

:mod:`.stages` holds the pipeline's stage commands, :mod:`.data` the dataset checks,
:mod:`.train` the trainer, :mod:`.weights` the weights files, :mod:`.benchmark` the
benchmarks and :mod:`.demo` the demo. Every command imports what it runs when it runs, so
``dgcloc --help`` and a ``sift-nn`` run never import torch.

:class:`DgclocGroup` renders what goes wrong as one line on stderr, for the console entry
point and for in-process callers (``typer.testing.CliRunner``) alike; :func:`main` adds what
only a whole process may do (Ctrl-C, the allocator setting).
"""

from __future__ import annotations

import logging
import signal
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace
from typing import Annotated, Any, get_args, get_origin

import typer
from rich.console import Console
from rich.markup import escape
from typer.core import TyperGroup, TyperOption

from ..errors import DgclocError
from . import benchmark, data, demo, localize, stages, train, weights


class _WarningHandler(logging.Handler):
    """dgcloc's warnings as ``warning: …`` lines on stderr."""

    def emit(self, record: logging.LogRecord) -> None:
        Console(stderr=True).print(f"[yellow]warning:[/] {escape(record.getMessage())}",
                                   highlight=False, soft_wrap=True, markup=True)


@contextmanager
def _warnings_on_stderr() -> Iterator[None]:
    """The library's warnings printed as lines during one command, and only then (a test
    process keeps its own logging afterwards)."""
    from ..log import logger

    handler, propagate = _WarningHandler(), logger.propagate
    logger.addHandler(handler)
    logger.propagate = False
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.propagate = propagate


def _error(message: str) -> None:
    Console(stderr=True).print(f"[bold red]error:[/] {message}", highlight=False,
                               soft_wrap=True, markup=True)


# How --help names a value, as a user types it (typer's own names are Python's: <list[str]>).
_METAVARS = {Path: "PATH", str: "TEXT", int: "INT", float: "NUMBER"}


def _user_metavars(command: Any) -> None:
    """Flags show no value; lists show their element (the help says "Repeatable")."""
    # --help itself is made on first use; made now (the only context field it reads), it is a
    # flag like the others.
    help_option = command.get_help_option(SimpleNamespace(help_option_names=["--help"]))
    for param in [*command.params, *([help_option] if help_option is not None else [])]:
        if not isinstance(param, TyperOption) or param.metavar is not None:
            continue
        if param.is_flag:
            param.metavar = ""
            continue
        annotation = getattr(param, "type_descriptor", None)
        annotation = getattr(annotation, "annotation", None)
        if get_origin(annotation) is list:
            (annotation,) = get_args(annotation)
        if annotation in _METAVARS:
            param.metavar = _METAVARS[annotation]
    for sub in getattr(command, "commands", {}).values():
        _user_metavars(sub)


class DgclocGroup(TyperGroup):
    """The ``dgcloc`` group: user errors become one line on stderr and exit code 1, usage
    errors one line naming the ``--help`` to read and exit code 2 (in standalone mode, the
    mode of the console and of ``CliRunner``)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        _user_metavars(self)

    def main(self, args: Sequence[str] | None = None, prog_name: str | None = None,
             complete_var: str | None = None, standalone_mode: bool = True,
             **extra: Any) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, False, **extra)
        args = sys.argv[1:] if args is None else list(args)
        with _warnings_on_stderr():
            try:
                code = super().main(args, prog_name, complete_var, False, **extra)
            except typer.TyperException as err:  # a usage error: unknown option, bad value
                message = err.format_message()
                if message:  # (no message: the help was shown because no arguments were given)
                    _error(f"{escape(message)} (see `{self._help_command(args)}`)")
                sys.exit(getattr(err, "exit_code", 2))
            except DgclocError as err:
                _error(escape(str(err)))
                sys.exit(1)
            except OSError as err:
                where = f"{err.filename}: " if err.filename else ""
                _error(escape(f"{where}{err.strerror or err}"))
                sys.exit(1)
        sys.exit(code if isinstance(code, int) else 0)  # a command's typer.Exit(code)

    def _help_command(self, args: Sequence[str]) -> str:
        """``dgcloc [group] [command] --help`` for the command line being run."""
        words, command = ["dgcloc"], self
        for arg in args:
            command = getattr(command, "commands", {}).get(arg)
            if command is None:
                break
            words.append(arg)
        return " ".join([*words, "--help"])


app = typer.Typer(
    cls=DgclocGroup,
    help="Descriptor-free 2D-3D matching (DGC-GNN) and visual localization on a CPU.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
def _print_version(given: bool) -> None:
    if given:
        from importlib.metadata import version

        typer.echo(f"dgcloc {version('dgcloc')}")
        raise typer.Exit()


@app.callback()
def _options(
    version: Annotated[bool, typer.Option("--version", callback=_print_version, is_eager=True,
                                          help="Print dgcloc's version and exit.")] = False,
) -> None:
    """Descriptor-free 2D-3D matching (DGC-GNN) and visual localization on a CPU."""


app.command()(stages.extract)
app.command("map")(stages.map_)
app.command()(stages.pairs)
app.command()(stages.match)
app.command()(localize.localize)
app.command()(stages.report)
app.command()(demo.demo)
app.command("train-data")(train.train_data)
app.command()(train.train)
app.command()(train.adapt)
app.command("evaluate-matching")(benchmark.evaluate_matching)
app.command()(benchmark.bench)
app.command("matchers")(stages.list_matchers)
app.add_typer(data.app, name="data")
app.add_typer(weights.app, name="weights")
app.add_typer(benchmark.app, name="benchmark")


class Interrupted(BaseException):
    """Ctrl-C, raised instead of KeyboardInterrupt, which typer turns into a silent exit."""


def _interrupt(signum, frame) -> None:
    raise Interrupted


def main() -> None:
    """Console entry point. Ctrl-C is one line and exit code 130 (every output is written
    atomically, so nothing is half done); the rest is :class:`DgclocGroup`'s."""
    from ..performance.allocator import keep_freed_memory

    signal.signal(signal.SIGINT, _interrupt)
    keep_freed_memory()  # a command line run opts in; the library leaves the process alone
    try:
        app()
    except Interrupted:
        Console(stderr=True).print("interrupted: finished outputs are kept, the unfinished "
                                   "one was not written", highlight=False, soft_wrap=True)
        sys.exit(130)
