"""Subcommands of the ``sb3-qmix`` command line (each module: ``add_parser`` and ``run``)."""
