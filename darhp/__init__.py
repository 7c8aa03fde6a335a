"""darhp: the command-line entry point. Each subcommand's module loads only when it runs."""

__version__ = "0.1.0"
