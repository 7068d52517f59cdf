"""CLI subcommands. Each module here defines ``register(subparsers)``; ``daemon.cli`` finds them.

A command that reports figures takes ``--json`` and then prints one JSON object as its last line.
"""
