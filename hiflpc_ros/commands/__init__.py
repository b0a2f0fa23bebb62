"""Subcommands of the `hiflpc` command line (see hiflpc_ros.cli)."""
