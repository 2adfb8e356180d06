"""The subcommands of the ``o2vmap`` CLI, one module each (registered in :data:`o2vmap.cli.COMMANDS`).

A command module parses its arguments (``add_arguments``) and calls the library (``run``); shared argument
parsing lives in :mod:`o2vmap.commands.arguments`. Nothing imports this package but :mod:`o2vmap.cli`.
"""
