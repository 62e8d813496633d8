"""The `navdata` command: one module per command group, one table from errors to exit codes (`errors`)."""

from navdata.cli.main import build_parser, main

__all__ = ["build_parser", "main"]
