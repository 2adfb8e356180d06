"""Subcommands of the ``o2vmap`` CLI that work on run folders: ``map``, ``query``, ``render``, ``export``, ``serve-mcp``, ``plan``."""
