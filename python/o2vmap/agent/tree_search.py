"""Grounded tree search: an LLM rolls out a task as a tree of steps, and the map decides which steps are feasible.

The root is the task. Expanding a node sends one request to an OpenAI-compatible chat endpoint (the planner's
:class:`~o2vmap.agent.planner.PlannerConfig`): :data:`TREE_SYSTEM_PROMPT`, then the task, the path of steps so far
with what the map found for each of their key objects, the objects the map does not have (with the nearest
instances it does have), and what was learned by looking at objects. The reply is the planner's strict JSON with two
optional fields (:func:`~o2vmap.agent.planner.parse_expansion`)::

    {"steps": [{"step": "<imperative sentence>", "objects": ["<object>", ...]}, ...],
     "done": false,
     "refine": [{"object": "<object to look at>", "question": "<what to find out>"}]}

- ``done: true``: the steps so far complete the task; the node ends its branch (``steps`` may then be empty).
- ``refine``: objects whose information the map's features cannot ground (what a display shows, a label's text).
  Each is looked at before the reply's steps are grounded (:meth:`o2vmap.agent.refine.Refiner.refine`: located,
  its view rendered and captioned by the vision endpoint, the caption kept as an annotation), so a step naming what
  the caption says ("world map") can then be grounded; each costs one call of the budget. ``{"object_id": N}``
  names an instance instead of a text (and ``"text"`` is read for ``"object"``).

Grounding and scoring (:func:`~o2vmap.agent.planner.rank_steps`): each key object is located in the map (annotations
included); an object is *present* when its best instance's relevancy beats the canonical negatives. A step's
``score`` is the mean relevancy of its key objects. A child with an absent key object is *pruned*: the absence,
with the nearest instances the map does have (their ids, centroids, relevancies and best-matching known labels:
the run's class names, the objects found so far, the annotations), goes into every later expansion's prompt. A child
naming no object is pruned too (nothing to ground). Of the grounded children, the ``beam`` best (by score, ties in
the LLM's order) are kept; the others are marked ``beyond_beam``.

Search order: best-first. The open node of the highest ``path_score`` (the mean step score along its path; ties:
the node made first) is expanded next, until no open node is left above ``depth`` or ``budget`` calls (expansions
and refinements together) are spent. Nodes at ``depth`` are leaves (not expanded). For fixed endpoint replies the
search is deterministic.

The plan is the path to the best end node: a node whose reply said ``done`` first, then the deepest, then the
highest ``path_score``, then the node made first.

Node ``status``: ``expanded`` (its reply gave children), ``done``, ``pruned`` (a key object is absent, or it names
none: ``pruned`` says why), ``beyond_beam``, ``leaf`` (at ``depth``), ``unexpanded`` (the budget ran out first),
``failed`` (its expansion call or reply failed: ``error``; a failure at the root is raised instead).
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from o2vmap.agent.arguments import ToolArgumentError, check_int, check_text
from o2vmap.agent.chat import ChatEndpointError, chat_completion, redact_images
from o2vmap.agent.planner import (
    PlannerConfig,
    PlannerNotConfiguredError,
    PlanReplyError,
    RefineRequest,
    parse_expansion,
    rank_steps,
)
from o2vmap.agent.refine import Refiner, RefineReplyError

TREE_SYSTEM_PROMPT = """You plan the steps of a robot's task, one step at a time, with a 3D map of the objects around it.
Given the task and the steps so far, propose between 1 and {max_steps} alternative candidate NEXT steps, the most
promising first. Each step is one short imperative sentence and names the physical objects it needs (1 to
{max_objects} short noun phrases such as "mug" or "kitchen table", the way one would search for them in the map).
Do not plan with objects the map does not have; use the nearest objects it does have instead.
If the steps so far already complete the task, reply {{"done": true, "steps": []}}.
If a step needs information the map cannot tell from an object's appearance (what a screen or picture shows, the text
on a label), you may ask to look at the object that carries it: add "refine": [{{"object": "<object to look at>",
"question": "<what to find out>"}}]; what is seen is kept in the map and reported in the next request.
Reply with ONLY a JSON object of exactly this form, no prose and no code fences:
{{"steps": [{{"step": "<imperative sentence>", "objects": ["<object>", "..."]}}], "done": false, "refine": []}}"""
"""System prompt of an expansion; ``{max_steps}`` and ``{max_objects}`` are filled in from the planner config."""

MAX_DEPTH = 10
"""Deepest tree searched."""
MAX_BEAM = 10
"""Most children kept per node."""
MAX_BUDGET = 200
"""Most endpoint calls one search may make."""
MAX_NOTES = 10
"""Most annotations (oldest dropped first) listed in a prompt's "learned" section."""

STATUSES = ("expanded", "done", "pruned", "beyond_beam", "leaf", "unexpanded", "failed")
"""Node statuses (see the module docstring)."""


@dataclass
class SearchConfig:
    """Shape and cost of a tree search."""

    depth: int = 3
    """Most steps in a plan (tree levels below the root)."""
    beam: int = 2
    """Grounded children kept per expanded node."""
    budget: int | None = None
    """Most endpoint calls, expansions and refinements together; None: one per node of the full tree above
    ``depth`` (``sum(beam**d for d < depth)``) plus ``max_refine``."""
    max_refine: int = 2
    """Most refinements one reply may ask for (extra requests are dropped)."""
    nearest: int = 3
    """Nearest instances reported for an absent object."""

    def check(self) -> None:
        """Check the values.

        Raises:
            ToolArgumentError: A value out of range (the message starts with its name).
        """
        check_int(self.depth, "depth", 1, MAX_DEPTH)
        check_int(self.beam, "beam", 1, MAX_BEAM)
        if self.budget is not None:
            check_int(self.budget, "budget", 1, MAX_BUDGET)
        check_int(self.max_refine, "max_refine", 0, 10)
        check_int(self.nearest, "nearest", 1, 20)

    def call_budget(self) -> int:
        """The budget in effect (``budget``, or the default of its docstring, at most :data:`MAX_BUDGET`)."""
        if self.budget is not None:
            return int(self.budget)
        full = sum(int(self.beam) ** d for d in range(int(self.depth)))
        return min(MAX_BUDGET, full + int(self.max_refine))


@dataclass(eq=False)
class Node:
    """One node of the search tree: a step and how the map grounds it (the root holds the task, no step)."""

    id: int
    """Creation order (0 = the root)."""
    depth: int
    """Steps from the root."""
    step: str | None
    """The step (None at the root)."""
    objects: list[dict[str, Any]]
    """Its key objects as grounded by the map (:func:`~o2vmap.agent.planner.rank_steps`'s ``objects``)."""
    score: float
    """Mean relevancy of its key objects."""
    path_score: float
    """Mean step score along the path from the root."""
    parent: Node | None = None
    """The node it was proposed from."""
    llm_rank: int | None = None
    """Its position in the reply that proposed it (1 = first)."""
    status: str = "open"
    """One of :data:`STATUSES` once the search ends."""
    pruned: str | None = None
    """Why the search dropped it (``pruned`` / ``beyond_beam`` / ``unexpanded``), else None."""
    call: int | None = None
    """Number (1-based) of the endpoint call that expanded it."""
    error: str | None = None
    """Why its expansion failed."""
    refinements: list[dict[str, Any]] = field(default_factory=list)
    """The looks its reply asked for, and what was seen or why not."""
    children: list[Node] = field(default_factory=list)
    """The steps its reply proposed, in the order of their grounding rank."""

    def path(self) -> list[Node]:
        """The nodes from the root's first child down to this one."""
        nodes: list[Node] = []
        node: Node | None = self
        while node is not None and node.parent is not None:
            nodes.append(node)
            node = node.parent
        return nodes[::-1]

    def to_json(self) -> dict[str, Any]:
        """The subtree as nested JSON-able dicts."""
        return {
            "id": self.id,
            "depth": self.depth,
            "step": self.step,
            "objects": [_plan_object(o) for o in self.objects],
            "score": round(self.score, 6),
            "path_score": round(self.path_score, 6),
            "llm_rank": self.llm_rank,
            "status": self.status,
            "pruned": self.pruned,
            "llm_call": self.call,
            "error": self.error,
            "refinements": self.refinements,
            "children": [c.to_json() for c in self.children],
        }


class TreeSearch:
    """Best-first grounded tree search of a task over a map (see the module docstring)."""

    def __init__(
        self,
        planner: PlannerConfig,
        tools: Any,
        search: SearchConfig | None = None,
        *,
        vision: PlannerConfig | None = None,
        chat: Callable[..., str] = chat_completion,
    ) -> None:
        """Bind the endpoints, the map tools and the search shape.

        Args:
            planner: The endpoint that proposes steps.
            tools: A :class:`~o2vmap.agent.tools.MapTools`.
            search: Depth, beam, budget (default :class:`SearchConfig`).
            vision: The vision endpoint for refinements; None: refine requests are recorded as skipped.
            chat: The chat-completions client (a stand-in for tests).
        """
        self.planner = planner
        self.tools = tools
        self.config = search or SearchConfig()
        self.vision = vision
        self.chat = chat

    def search(self, task: object) -> dict[str, Any]:
        """Search a plan for a task.

        Returns:
            ``{"task", "model", "config": {"depth", "beam", "budget"}, "plan": [{"step", "score", "objects":
            [{"text", "id", "centroid", "relevancy", "found", "confidence", "matched"}]}], "done", "tree" (nested
            :meth:`Node.to_json`), "llm_calls", "calls": {"expand", "vision"}, "absent" (object -> nearest
            instances), "transcript" (every request, images redacted, and its reply)}``.

        Raises:
            ToolArgumentError: An empty task or a search value out of range.
            PlannerNotConfiguredError: No planner endpoint or model (nothing is sent).
            ValueError: A planner config value out of range.
            ChatEndpointError, PlanReplyError: The root's expansion failed (deeper failures are recorded on their
                node instead).
        """
        text = check_text(task, "task")
        self.config.check()
        self.planner.check()
        config = self.config
        exact = SearchConfig(
            depth=int(config.depth),
            beam=int(config.beam),
            budget=None if config.budget is None else int(config.budget),
            max_refine=int(config.max_refine),
            nearest=int(config.nearest),
        )
        return _Run(self, text, exact).run()


class _Run:
    """The state of one search."""

    def __init__(self, owner: TreeSearch, task: str, config: SearchConfig) -> None:
        self.owner = owner
        self.task = task
        self.tools = owner.tools
        self.config = config
        self.budget = config.call_budget()
        self.calls = 0
        self.counts = {"expand": 0, "vision": 0}
        self.transcript: list[dict[str, Any]] = []
        self.absent: dict[str, dict[str, Any]] = {}
        self.found_names: list[str] = []
        self.ids = itertools.count()
        self.root = Node(next(self.ids), 0, None, [], 0.0, 0.0)
        self.nodes = [self.root]

    def run(self) -> dict[str, Any]:
        """Expand best-first until nothing is open or the budget is spent; the result of :meth:`TreeSearch.search`."""
        frontier: list[tuple[float, int, Node]] = [(0.0, self.root.id, self.root)]
        while frontier:
            _, _, node = heapq.heappop(frontier)
            if self.calls >= self.budget:
                node.status, node.pruned = "unexpanded", f"the call budget ({self.budget}) was spent first"
                continue
            for child in self.expand(node):
                heapq.heappush(frontier, (-child.path_score, child.id, child))
        best = self.best_end()
        plan = [] if best is None else best.path()
        return {
            "task": self.task,
            "model": self.owner.planner.model,
            "config": {"depth": int(self.config.depth), "beam": int(self.config.beam), "budget": self.budget},
            "plan": [
                {"step": n.step, "score": round(n.score, 6), "objects": [_plan_object(o) for o in n.objects]}
                for n in plan
            ],
            "done": best is not None and best.status == "done",
            "tree": self.root.to_json() | {"task": self.task},
            "llm_calls": self.calls,
            "calls": dict(self.counts),
            "absent": self.absent,
            "transcript": self.transcript,
        }

    # ------------------------------------------------------------------ expansion

    def expand(self, node: Node) -> list[Node]:
        """Ask for the node's next steps, look at what the reply asks, ground and prune; the children kept open."""
        planner = self.owner.planner
        messages = self.messages(node)
        try:
            reply = self.call("expand", node, messages, bool(planner.json_mode))
            expansion = parse_expansion(reply, planner.max_steps, planner.max_objects, self.config.max_refine)
        except (ChatEndpointError, PlanReplyError) as exc:
            if node is self.root:
                raise
            node.status, node.error = "failed", str(exc)
            return []
        if expansion.done:
            node.status = "done"
            node.refinements = [_request(r) | {"skipped": "the reply says the task is done"} for r in expansion.refine]
            return []
        node.refinements = [self.refine(node, r) for r in expansion.refine]
        node.status = "expanded"
        ranked = rank_steps(expansion.steps, self.tools.locate)
        kept: list[Node] = []
        for item in ranked:
            score = float(item["score"])
            path = [n.score for n in node.path()] + [score]
            child = Node(
                next(self.ids),
                node.depth + 1,
                item["step"],
                item["objects"],
                score,
                sum(path) / len(path),
                parent=node,
                llm_rank=int(item["llm_rank"]),
            )
            self.nodes.append(child)
            node.children.append(child)
            if not item["objects"]:
                child.status, child.pruned = "pruned", "names no object to ground in the map"
            elif item["missing"]:
                child.status, child.pruned = "pruned", self.absence(item["missing"])
            elif len(kept) >= int(self.config.beam):
                child.status = "beyond_beam"
                child.pruned = f"beyond the beam: the {self.config.beam} best grounded steps of this node were kept"
            else:
                kept.append(child)
                for o in item["objects"]:
                    if o["name"] not in self.found_names:
                        self.found_names.append(o["name"])
        for child in kept:
            if child.depth >= int(self.config.depth):
                child.status = "leaf"
        return [c for c in kept if c.status == "open"]

    def call(self, kind: str, node: Node, messages: list[dict[str, Any]], json_mode: bool) -> str:
        """One endpoint call, counted against the budget and kept in the transcript."""
        config = self.owner.planner if kind == "expand" else self.owner.vision
        assert config is not None
        self.calls += 1
        self.counts[kind] += 1
        if kind == "expand":
            node.call = self.calls
        entry: dict[str, Any] = {"call": self.calls, "kind": kind, "node": node.id}
        entry["messages"] = redact_images(messages)
        self.transcript.append(entry)
        try:
            reply = self.owner.chat(
                str(config.base_url).strip(),
                str(config.model).strip(),
                messages,
                api_key=config.api_key(),
                timeout_s=float(config.timeout_s),
                temperature=float(config.temperature),
                json_mode=json_mode,
            )
        except ChatEndpointError as exc:
            entry["reply"], entry["error"] = None, str(exc)
            raise
        entry["reply"] = reply
        return reply

    def refine(self, node: Node, request: RefineRequest) -> dict[str, Any]:
        """Look at one object the reply asked about (one vision call), or say why not."""
        record = _request(request)
        vision = self.owner.vision
        if vision is None or not vision.configured:
            return record | {"skipped": "no vision endpoint is configured"}
        if self.calls >= self.budget:
            return record | {"skipped": f"the call budget ({self.budget}) was spent"}

        def counted_chat(base_url: str, model: str, messages: list[dict[str, Any]], **kwargs: Any) -> str:
            return self.call("vision", node, list(messages), False)

        try:
            seen = Refiner(vision, self.tools, chat=counted_chat).refine(
                object_id=request.object_id,
                text=request.object if request.object_id is None else None,
                question=request.question,
            )
        except (ToolArgumentError, ChatEndpointError, RefineReplyError, PlannerNotConfiguredError) as exc:
            return record | {"error": str(exc)}
        except (ValueError, OSError) as exc:  # an unusable annotations file, a failed write
            return record | {"error": f"{type(exc).__name__}: {exc}"}
        return record | {
            "object_id": seen["object_id"],
            "text": seen["text"],
            "annotation": seen["annotation"]["uid"],
            "persisted": seen["persisted"],
        }

    # ------------------------------------------------------------------ prompts

    def messages(self, node: Node) -> list[dict[str, Any]]:
        """The system prompt and the user message of a node's expansion."""
        planner = self.owner.planner
        system = TREE_SYSTEM_PROMPT.format(max_steps=planner.max_steps, max_objects=planner.max_objects)
        return [{"role": "system", "content": system}, {"role": "user", "content": self.user_prompt(node)}]

    def user_prompt(self, node: Node) -> str:
        """Task, path so far with the map's answers, absent objects with their nearest instances, learned notes."""
        lines = [f"Task: {self.task}"]
        path = node.path()
        if not path:
            lines.append("Steps so far: none yet (propose the first step).")
        else:
            lines.append("Steps so far, with what the map found for their objects:")
            for i, step in enumerate(path):
                answers = "; ".join(_object_note(o) for o in step.objects)
                lines.append(f"{i + 1}. {step.step} [map: {answers}]")
        if self.absent:
            lines.append("Not in the map (do not plan with these objects); the nearest instances it does have:")
            for name, info in self.absent.items():
                near = "; ".join(_nearest_note(n) for n in info["nearest"]) or "the map has no instance"
                lines.append(f'- "{name}": {near}')
        notes = self.tools.memory.annotations[-MAX_NOTES:]
        if notes:
            lines.append("Learned by looking at objects:")
            lines.extend(f'- instance {a.object_id}: "{a.text}"' for a in notes)
        lines.append(
            'Reply with the JSON object of candidate next steps, or {"done": true, "steps": []} if the steps so far '
            "complete the task."
        )
        return "\n".join(lines)

    def absence(self, missing: Sequence[str]) -> str:
        """Record absent objects (with their nearest instances) for later prompts; the pruning reason."""
        parts = []
        for name in missing:
            if name not in self.absent:
                self.absent[name] = {"nearest": self.nearest(name)}
            near = self.absent[name]["nearest"]
            best = f"; nearest: {_nearest_note(near[0])}" if near else "; the map has no instance"
            parts.append(f'"{name}"{best}')
        return "absent from the map: " + ", ".join(parts)

    def nearest(self, name: str) -> list[dict[str, Any]]:
        """The instances that best match an absent object, with their best-matching known labels."""
        results = self.tools.query_objects(name, top_k=int(self.config.nearest))["results"]
        labels = self.tools.known_labels() + self.found_names
        described = self.tools.describe([r["id"] for r in results], labels) if results else {}
        out = []
        for r in results:
            about = described.get(r["id"], {})
            out.append(
                {
                    "id": r["id"],
                    "label": about.get("label"),
                    "label_relevancy": about.get("label_relevancy"),
                    "centroid": r["centroid"],
                    "relevancy": r["relevancy"],
                }
            )
        return out

    # ------------------------------------------------------------------ result

    def best_end(self) -> Node | None:
        """The node the plan ends at (see the module docstring), None when no step was kept."""
        ends = [
            n for n in self.nodes if n.parent is not None and n.status in ("expanded", "done", "leaf", "unexpanded")
        ]
        ends += [n for n in self.nodes if n.parent is not None and n.status == "failed"]
        if not ends:
            return None
        return min(ends, key=lambda n: (n.status != "done", -n.depth, -n.path_score, n.id))


def _request(request: RefineRequest) -> dict[str, Any]:
    """A refine request as the tree records it."""
    out: dict[str, Any] = {"object": request.object, "question": request.question}
    if request.object_id is not None:
        out["object_id"] = request.object_id
    return out


def _plan_object(grounded: dict[str, Any]) -> dict[str, Any]:
    """A key object as the plan reports it: ``text``, ``id``, ``centroid``, ``relevancy``, ``found``, ..."""
    return {
        "text": grounded["name"],
        "id": grounded["object_id"],
        "centroid": grounded["position"],
        "relevancy": grounded["relevancy"],
        "found": grounded["found"],
        "confidence": grounded["confidence"],
        "matched": grounded.get("matched"),
    }


def _xyz(values: Sequence[float | None] | None) -> str:
    """``(x, y, z)`` in meters with 2 decimals."""
    if not values:
        return "(unknown)"
    return "(" + ", ".join("?" if v is None else f"{v:.2f}" for v in values) + ")"


def _object_note(grounded: dict[str, Any]) -> str:
    """One key object's map answer for a prompt."""
    return f'"{grounded["name"]}" = instance {grounded["object_id"]} at {_xyz(grounded["position"])}, ' + (
        f"relevancy {grounded['relevancy']:.3f}" if grounded["relevancy"] is not None else "relevancy unknown"
    )


def _nearest_note(near: dict[str, Any]) -> str:
    """One nearest instance of an absent object for a prompt."""
    label = f' "{near["label"]}"' if near.get("label") else ""
    rel = near.get("relevancy")
    rel_text = f", relevancy {rel:.3f}" if rel is not None else ""
    return f"instance {near['id']}{label} at {_xyz(near['centroid'])}{rel_text}"
