"""Command-line options of the planner's and the vision model's endpoints (``plan``, ``refine``, ``serve-mcp``)."""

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


def add_vision_options(parser: argparse.ArgumentParser, prefix: str = "") -> None:
    """Add ``--{prefix}vision-base-url`` and ``--{prefix}vision-model``: the endpoint that captions rendered views.

    Both default to the planner's endpoint (``--{prefix}base-url`` / ``--{prefix}model``): many current models
    read images. The API key and timeout are the planner's.
    """
    parser.add_argument(
        f"--{prefix}vision-base-url",
        default=None,
        metavar="URL",
        help="OpenAI-compatible API root of the vision model that captions rendered views (default: --base-url)",
    )
    parser.add_argument(
        f"--{prefix}vision-model",
        default=None,
        metavar="NAME",
        help="vision-capable model name (default: --model)",
    )


def vision_config_from_args(
    args: argparse.Namespace, planner: PlannerConfig, prefix: str = "", *, fallback: bool = True
) -> PlannerConfig:
    """The vision endpoint of :func:`add_vision_options`' options.

    The base URL and model are the planner's where not given (when ``fallback``); the key, timeout and temperature
    are the planner's.
    """
    key = prefix.replace("-", "_")
    base_url = getattr(args, f"{key}vision_base_url", None) or (planner.base_url if fallback else None)
    model = getattr(args, f"{key}vision_model", None) or (planner.model if fallback else None)
    return PlannerConfig(
        base_url=base_url,
        model=model,
        api_key_env=planner.api_key_env,
        timeout_s=planner.timeout_s,
        temperature=planner.temperature,
    )
