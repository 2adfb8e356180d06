"""An agent session over a freshly built map, written as a transcript (``o2vmap demo --agent-base-url URL``).

:func:`run_agent_session` wraps a mapper (no run folder: the annotations of its refinements stay in memory) in
:class:`~o2vmap.agent.tools.MapTools`, runs the grounded tree search (:mod:`o2vmap.agent.tree_search`, refinements
through the same endpoint unless another vision endpoint is given) and writes ``OUT/agent/plan.json`` (the whole
result: plan, tree, calls, transcript) and ``OUT/agent/transcript.md`` (every request and reply, images redacted,
then the plan).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from o2vmap.agent.chat import ChatEndpointError
from o2vmap.agent.planner import PlannerConfig, PlanReplyError
from o2vmap.agent.tools import MapTools
from o2vmap.agent.tree_search import SearchConfig, TreeSearch
from o2vmap.io.atomic import atomic_write_json, atomic_write_text


def default_task(query_texts: list[str]) -> str:
    """A task over a scene's query objects: put the first one (not a tray or table) on the tray, or find it."""
    movable = [t for t in query_texts if t not in ("tray", "table")]
    if movable and "tray" in query_texts:
        return f"put the {movable[0]} on the tray"
    return f"find the {(movable or query_texts or ['objects'])[0]}"


def run_agent_session(
    mapper: Any,
    dataset: Any,
    out: str | os.PathLike[str],
    planner: PlannerConfig,
    task: str,
    *,
    vision: PlannerConfig | None = None,
    search: SearchConfig | None = None,
) -> dict[str, Any]:
    """Plan a task over a mapper's map and write the transcript.

    Args:
        mapper: The mapper (mapping done).
        dataset: The dataset it mapped (its poses frame the object views; its first frame's camera renders them).
        out: The output folder (``agent/`` is made in it).
        planner: The planner endpoint (checked here).
        task: The task.
        vision: The vision endpoint (default: the planner's).
        search: The search shape (default :class:`~o2vmap.agent.tree_search.SearchConfig`).

    Returns:
        ``{"task", "plan_json", "transcript", "llm_calls", "plan": [step texts], "done", "error"}`` (paths
        relative to ``out``; ``error`` is None unless the search failed at its root, which is then written too).

    Raises:
        PlannerNotConfiguredError, ValueError: A bad endpoint config (nothing is sent).
    """
    planner.check()
    folder = Path(out) / "agent"
    folder.mkdir(parents=True, exist_ok=True)
    first = dataset[0]
    tools = MapTools(
        mapper,
        intrinsics=first.intrinsics,
        camera_poses=np.asarray(dataset.poses, np.float64).reshape(-1, 4, 4),
        camera_frames=np.asarray(dataset.indices, np.int64).reshape(-1),
    )
    searcher = TreeSearch(planner, tools, search, vision=vision or planner)
    try:
        result = searcher.search(task)
        error = None
    except (ChatEndpointError, PlanReplyError) as exc:
        result, error = {"task": task, "model": planner.model, "error": str(exc), "plan": [], "llm_calls": 1}, str(exc)
    atomic_write_json(folder / "plan.json", result)
    atomic_write_text(folder / "transcript.md", _markdown(result))
    return {
        "task": task,
        "plan_json": "agent/plan.json",
        "transcript": "agent/transcript.md",
        "llm_calls": result.get("llm_calls", 0),
        "plan": [s["step"] for s in result["plan"]],
        "done": bool(result.get("done", False)),
        "error": error,
    }


def _markdown(result: dict[str, Any]) -> str:
    """The transcript as Markdown: each call's messages and reply, then the plan."""
    lines = [f"# Agent transcript: {result['task']}", "", f"Model: {result.get('model')}", ""]
    if result.get("error"):
        lines += [f"**The search failed at its root:** {result['error']}", ""]
    for entry in result.get("transcript", []):
        lines.append(f"## Call {entry['call']} ({entry['kind']}, node {entry['node']})")
        for message in entry["messages"]:
            content = message["content"]
            if isinstance(content, list):
                content = "\n".join(p.get("text") or p.get("image_url", {}).get("url", "") for p in content)
            lines += ["", f"**{message['role']}**:", "", "```text", str(content), "```"]
        reply = entry.get("reply")
        lines += ["", "**reply**:", "", "```text", str(reply if reply is not None else entry.get("error")), "```", ""]
    lines.append("## Plan")
    lines.append("")
    for i, step in enumerate(result["plan"]):
        objects = ", ".join(f"{o['text']} -> instance {o['id']} at {o['centroid']}" for o in step["objects"])
        lines.append(f"{i + 1}. {step['step']} ({objects})")
    if not result["plan"]:
        lines.append("(no step was grounded in the map)")
    pruned = _pruned(result.get("tree"))
    if pruned:
        lines += ["", "## Pruned", ""] + [f"- {step}: {why}" for step, why in pruned]
    return "\n".join(lines) + "\n" + ("\n" + json.dumps({"llm_calls": result.get("llm_calls")}) + "\n")


def _pruned(tree: dict[str, Any] | None) -> list[tuple[str, str]]:
    """``(step, why)`` of every pruned node of a tree."""
    out, stack = [], [tree] if tree else []
    while stack:
        node = stack.pop()
        if node["status"] == "pruned":
            out.append((node["step"], node["pruned"]))
        stack.extend(reversed(node["children"]))
    return out
