"""Command-line options of the planner's endpoint, shared by ``o2vmap plan`` and ``o2vmap serve-mcp``."""

from __future__ import annotations

import argparse

from o2vmap.agent.planner import PlannerConfig


def add_planner_options(parser: argparse.ArgumentParser, prefix: str = "") -> None:
    """Add ``--{prefix}base-url``, ``--{prefix}model``, ``--{prefix}api-key-env``, ``--{prefix}timeout``.

    Args:
        parser: The command's parser.
        prefix: Option name prefix, e.g. ``"planner-"``.
    """
    defaults = PlannerConfig()
    parser.add_argument(
        f"--{prefix}base-url",
        default=None,
        metavar="URL",
        help="OpenAI-compatible API root, e.g. http://127.0.0.1:8000/v1 (/chat/completions is appended)",
    )
    parser.add_argument(f"--{prefix}model", default=None, metavar="NAME", help="model name sent to the endpoint")
    parser.add_argument(
        f"--{prefix}api-key-env",
        default=defaults.api_key_env,
        metavar="VAR",
        help="environment variable with the API key, sent as a Bearer token to the endpoint (default: no key is "
        "sent; e.g. OPENAI_API_KEY for api.openai.com)",
    )
    parser.add_argument(
        f"--{prefix}timeout",
        type=float,
        default=defaults.timeout_s,
        metavar="S",
        help=f"seconds to wait for the endpoint (default {defaults.timeout_s:g})",
    )
    parser.add_argument(
        f"--{prefix}max-steps",
        type=int,
        default=defaults.max_steps,
        metavar="N",
        help=f"most candidate steps asked for (default {defaults.max_steps})",
    )


def planner_config_from_args(args: argparse.Namespace, prefix: str = "") -> PlannerConfig:
    """The :class:`PlannerConfig` of the options added by :func:`add_planner_options` with the same ``prefix``."""
    key = prefix.replace("-", "_")
    return PlannerConfig(
        base_url=getattr(args, f"{key}base_url"),
        model=getattr(args, f"{key}model"),
        api_key_env=getattr(args, f"{key}api_key_env"),
        timeout_s=float(getattr(args, f"{key}timeout")),
        max_steps=int(getattr(args, f"{key}max_steps")),
    )
