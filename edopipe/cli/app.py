"""The `edopipe` command line: each command parses its arguments and calls one library function.

The commands live by what they work on (:mod:`~edopipe.cli.episodes`,
:mod:`~edopipe.cli.datasets`, :mod:`~edopipe.cli.pipelines`), registered on the one
application of :mod:`~edopipe.cli.base`; :func:`main` is the single entry point, which maps
every exception to an exit code."""

from __future__ import annotations

import logging
import sys
from typing import Annotated

import typer
import typer._click as click  # typer 0.29 vendors its own click
from rich.markup import escape

from edopipe import __version__
from edopipe.cli import datasets, episodes, pipelines
from edopipe.cli import options as o
from edopipe.cli.base import console, out, plain_help
from edopipe.cli.output import configure_logging
from edopipe.errors import (
    EdopipeError,
    ExitCode,
)
from edopipe.runtime.allocator import tune_allocator

app = typer.Typer(
    name="edopipe",
    help="Data and training toolchain for learning cloth elasticity from graph dynamics.\n\n"
    "Example: edopipe ingest recordings/bag_01 --sample-id t01 --out data/episodes",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help is plain text: "[m]" and "[[stages]]" must show as written
)


def _version(value: bool) -> None:
    if value:
        out.print(f"edopipe {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Show the version.")
    ] = False,
    verbose: o.VerboseOpt = 0,
    quiet: o.QuietOpt = 0,
) -> None:
    """Data and training toolchain for learning cloth elasticity from graph dynamics."""
    configure_logging(console, verbose, quiet)


# In the order `--help` lists them: episodes, then datasets and models, then pipelines.
for group in (episodes.commands, datasets.commands, pipelines.commands):
    app.add_typer(group)

__all__ = ["app", "main"]


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; map exceptions to exit codes (0 ok, 1 error, 2 usage, 3 lossy).

    The ``edopipe`` logger is set up for the command and put back as it was afterwards, so a
    script (or a test) that calls ``main`` keeps its own logging.
    """
    logger = logging.getLogger("edopipe")
    saved = (list(logger.handlers), logger.level, logger.propagate)
    try:
        return _main(argv)
    finally:
        logger.handlers[:] = saved[0]
        logger.setLevel(saved[1])
        logger.propagate = saved[2]


def _error(message: str) -> None:
    """Print ``message`` as every error is printed: ``error:`` and the text as written."""
    console.print(f"[red]error:[/] {escape(message)}", highlight=False, markup=True)


def _main(argv: list[str] | None) -> int:
    tune_allocator()
    command = plain_help(typer.main.get_command(app))
    try:
        rc = command.main(args=argv, prog_name="edopipe", standalone_mode=False)
    except click.exceptions.UsageError as err:  # in the style of every other error
        where = err.ctx.command_path if err.ctx is not None else "edopipe"
        _error(f"{err.format_message().rstrip('.')}. See `{where} --help`.")
        return int(ExitCode.USAGE)
    except click.exceptions.ClickException as err:
        _error(err.format_message())
        return int(ExitCode.ERROR)
    except typer.Abort:
        console.print("aborted")
        return int(ExitCode.ERROR)
    except typer.Exit as err:
        return int(err.exit_code)
    except EdopipeError as err:
        _error(str(err))
        return int(err.exit_code)
    except OSError as err:  # a path that cannot be created or read, a lost disk
        from edopipe.cli.checks import os_error_message

        _error(os_error_message(err))
        return int(ExitCode.ERROR)
    except KeyboardInterrupt:
        console.print("interrupted")
        return 130
    return int(rc) if isinstance(rc, int) else 0


if __name__ == "__main__":
    sys.exit(main())
