"""The ``percopt`` command: one module per subcommand that parses, calls and prints.

Owns: :mod:`.main` (the typer app), :mod:`.common` (options, error lines, progress bars)
and one module per subcommand. Only this package prints, exits or reads the terminal.

Paper: none; each subcommand runs a part of the pipeline (README).

May import: core, world, imaging, control, perception, runs, io.
"""
