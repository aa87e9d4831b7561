"""The `dvm` command line: a thin Click layer over :mod:`dvmcli.api`, one module per command group.

Exit codes (CONTRACT.md): 0 all good; 1 some batch items failed (the others
are still written); 2 bad usage or bad input. Errors are one line on stderr.
"""

from __future__ import annotations

from dvmcli.cli import batch, data, estimate, evaluate, serve, tools, training  # noqa: F401  (they add the commands)
from dvmcli.cli.app import cli

__all__ = ["cli", "main"]


def main(argv: list[str] | None = None) -> None:
    """Entry point of the `dvm` script."""
    cli.main(args=argv, prog_name="dvm")


if __name__ == "__main__":  # pragma: no cover
    main()
