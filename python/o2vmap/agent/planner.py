"""Grounded step ranking (one level of the paper's LLM-grounded tree search): LLM-proposed steps ranked by the map.

Given a task, :class:`Planner` asks an OpenAI-compatible chat-completions endpoint (:class:`PlannerConfig`;
nothing is sent unless ``base_url`` and ``model`` are set) for candidate next steps, each naming the physical
objects it needs, in the strict JSON format of :data:`SYSTEM_PROMPT`. Each key object is located in the map
(:meth:`o2vmap.agent.tools.MapTools.locate`), and the steps are ranked by how well the map grounds them:

- ``score`` = mean over the step's key objects of the relevancy of the best-ranked instance for that object
  (LERF relevancy in [0, 1], 0.5 = no better than the canonical negatives; 0 when the map has no instance);
- an object is *present* when that relevancy is above ``FOUND_RELEVANCY`` (``locate``'s ``found``);
- order: steps whose key objects are all present first, then steps with an absent object (or no key object),
  each group by descending score; ties keep the LLM's order.

This is one level: the grounded tree search (:mod:`o2vmap.agent.tree_search`) expands the steps and re-plans from
them, with this module's config, reply parsing (:func:`parse_expansion`: the same JSON plus the optional ``done``
and ``refine`` fields) and grounding (:func:`rank_steps`); its depth-1 tree ranks the children as :meth:`Planner.plan`
does.

The API key: none is sent unless ``api_key_env`` names an environment variable (``--api-key-env VAR``); then its
value goes as a Bearer token to ``base_url``, and only there.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from o2vmap.agent.arguments import check_text
from o2vmap.agent.chat import chat_completion

SYSTEM_PROMPT = """You plan the next step of a robot that has a 3D map of the objects around it.
Propose between 1 and {max_steps} alternative candidate next steps for the user's task, the most promising first.
Each step is one short imperative sentence and names the physical objects it needs (1 to {max_objects} short noun
phrases such as "mug" or "kitchen table", the way one would search for them in the map).
Reply with ONLY a JSON object of exactly this form, no prose and no code fences:
{{"steps": [{{"step": "<imperative sentence>", "objects": ["<object>", "..."]}}]}}"""
"""System prompt; ``{max_steps}`` and ``{max_objects}`` are filled in from the config."""

REPLY_SNIPPET = 200
"""Characters of a malformed reply quoted in error messages."""


@dataclass
class PlannerConfig:
    """Where and how to ask the LLM. The planner is off (no network call) unless ``base_url`` and ``model`` are set."""

    base_url: str | None = None
    """Root of an OpenAI-compatible API, e.g. ``http://127.0.0.1:8000/v1`` (``/chat/completions`` is appended)."""
    model: str | None = None
    """Model name sent with each request."""
    api_key_env: str | None = None
    """Environment variable holding the API key, sent as a Bearer token to ``base_url``; None (the default): no key
    is sent (local servers need none). Never read implicitly, so a key is not leaked to a server it was not meant
    for."""
    timeout_s: float = 30.0
    """Seconds to wait for the connection and for the reply."""
    max_steps: int = 5
    """Most candidate steps asked for (extra ones in a reply are dropped)."""
    max_objects: int = 4
    """Most key objects per step asked for (extra ones are dropped)."""
    temperature: float = 0.0
    """Sampling temperature."""
    json_mode: bool = False
    """Also request ``response_format = {"type": "json_object"}`` (for servers that support it)."""

    @property
    def configured(self) -> bool:
        """True when ``base_url`` and ``model`` are both set."""
        return bool(self.base_url and self.base_url.strip() and self.model and self.model.strip())

    def check(self) -> None:
        """Check the values.

        Raises:
            PlannerNotConfiguredError: ``base_url`` or ``model`` is missing.
            ValueError: A value out of range, or ``api_key_env`` names an unset or empty variable (the message
                names the field).
        """
        if not self.configured:
            missing = [name for name in ("base_url", "model") if not (getattr(self, name) or "").strip()]
            raise PlannerNotConfiguredError(
                f"planner: not configured ({', '.join(missing)} missing); give the endpoint's base URL and a model"
            )
        if not re.match(r"https?://", str(self.base_url).strip()):
            raise ValueError(f"base_url: expected an http:// or https:// URL, got {self.base_url!r}")
        if not self.timeout_s > 0:
            raise ValueError(f"timeout_s: expected > 0 seconds, got {self.timeout_s}")
        if self.max_steps < 1:
            raise ValueError(f"max_steps: expected >= 1, got {self.max_steps}")
        if self.max_objects < 1:
            raise ValueError(f"max_objects: expected >= 1, got {self.max_objects}")
        if self.api_key_env is not None and not os.environ.get(self.api_key_env):
            raise ValueError(
                f"api_key_env: the environment variable {self.api_key_env!r} is not set (or empty); set it, or "
                "leave the option out to send no key"
            )

    def api_key(self) -> str | None:
        """The key to send: the value of ``api_key_env`` when it is given, else None (nothing is sent)."""
        if self.api_key_env is None:
            return None
        return os.environ.get(self.api_key_env) or None


class PlannerNotConfiguredError(ValueError):
    """The planner has no endpoint (``base_url``) or no ``model``; nothing was sent."""


class PlanReplyError(ValueError):
    """The LLM's reply is not the JSON step list the prompt asks for (the message says where and quotes it)."""


@dataclass(frozen=True)
class CandidateStep:
    """One step proposed by the LLM."""

    step: str
    """The step, one imperative sentence."""
    objects: tuple[str, ...]
    """Key objects the step needs (deduplicated, in the LLM's order)."""


ChatFunction = Callable[..., str]
"""``chat(base_url, model, messages, *, api_key, timeout_s, temperature, json_mode) -> reply text``."""


def build_messages(task: str, config: PlannerConfig) -> list[dict[str, str]]:
    """The chat messages of a planning request: the system prompt, then ``Task: ...``."""
    system = SYSTEM_PROMPT.format(max_steps=config.max_steps, max_objects=config.max_objects)
    return [{"role": "system", "content": system}, {"role": "user", "content": f"Task: {task}"}]


def parse_steps(content: str, max_steps: int = 5, max_objects: int = 4) -> list[CandidateStep]:
    """Candidate steps from an LLM reply.

    Accepted: the JSON object of :data:`SYSTEM_PROMPT`, also inside a code fence or surrounded by prose, or a bare
    list of steps; ``key_objects`` for ``objects``; a single text for a one-object list. Steps beyond
    ``max_steps`` and objects beyond ``max_objects`` are dropped; object names are stripped and deduplicated.

    Args:
        content: The reply's message text.
        max_steps: Most steps kept.
        max_objects: Most objects kept per step.

    Returns:
        At least one step.

    Raises:
        PlanReplyError: No JSON, no non-empty ``steps`` list, or a step without a text or with objects that are not
            texts (the message names the place, e.g. ``steps[1].objects``, and quotes the reply).
    """
    data = _extract_json(content)
    steps = data.get("steps") if isinstance(data, dict) else data
    if not isinstance(steps, list) or not steps:
        raise _reply_error("expected a JSON object with a non-empty 'steps' list", content)
    return _step_list(steps, content, max_steps, max_objects)


@dataclass(frozen=True)
class RefineRequest:
    """A reply's request to look at an object and learn what its features cannot tell (online memory refinement)."""

    object: str | None
    """What to look at, free text (located in the map), e.g. ``"wall display"``; None when ``object_id`` is given."""
    question: str | None = None
    """What to find out, e.g. ``"what does the display show?"``; None: a general description."""
    object_id: int | None = None
    """The instance to look at, when the reply names it by id (an id from the map's answers in the prompt)."""


@dataclass(frozen=True)
class Expansion:
    """One reply of the tree search's expansion prompt (:data:`o2vmap.agent.tree_search.TREE_SYSTEM_PROMPT`)."""

    steps: tuple[CandidateStep, ...]
    """Candidate next steps (empty only when ``done``)."""
    done: bool = False
    """The reply says the steps so far complete the task."""
    refine: tuple[RefineRequest, ...] = ()
    """Objects to look at before the steps are grounded."""


def parse_expansion(content: str, max_steps: int = 5, max_objects: int = 4, max_refine: int = 2) -> Expansion:
    """An expansion reply: ``{"steps": [...], "done": false, "refine": [{"object", "question"}]}``.

    ``steps`` is read as in :func:`parse_steps` and may be missing or empty only when ``done`` is true. ``done``
    (optional, default false) must be a JSON boolean. ``refine`` (optional) is a list of ``{"object": text,
    "question": text (optional)}`` (``"text"`` is read for ``"object"``; ``{"object_id": N}`` names an instance
    instead), a single such object, or a single text (an object to look at); requests beyond ``max_refine`` are
    dropped, duplicates merged.

    Raises:
        PlanReplyError: No JSON, a ``done`` that is not a boolean, no steps without ``done``, or a malformed step or
            refine request (the message names the place and quotes the reply).
    """
    data = _extract_json(content)
    if isinstance(data, list):
        data = {"steps": data}
    if not isinstance(data, dict):
        raise _reply_error("expected a JSON object with 'steps' (and optionally 'done', 'refine')", content)
    done = data.get("done", False)
    if done is None:
        done = False
    if not isinstance(done, bool):
        raise _reply_error(f"done: expected true or false, got {done!r}", content)
    steps = data.get("steps", [] if done else None)
    if steps is None:
        steps = []
    if not isinstance(steps, list) or (not steps and not done):
        raise _reply_error("expected a non-empty 'steps' list (or \"done\": true)", content)
    parsed = _step_list(steps, content, max_steps, max_objects) if steps else []
    return Expansion(tuple(parsed), done, _refine_requests(data.get("refine"), content, max_refine))


def _step_list(steps: list[Any], content: str, max_steps: int, max_objects: int) -> list[CandidateStep]:
    """The checked :class:`CandidateStep` list of a reply's ``steps`` (at most ``max_steps``)."""
    out = []
    for i, item in enumerate(steps[:max_steps]):
        if not isinstance(item, dict):
            raise _reply_error(f"steps[{i}]: expected an object with 'step' and 'objects'", content)
        text = item.get("step")
        if not isinstance(text, str) or not text.strip():
            raise _reply_error(f"steps[{i}].step: expected a non-empty text", content)
        objects = item.get("objects", item.get("key_objects"))
        if isinstance(objects, str):
            objects = [objects]
        if not isinstance(objects, list) or not all(isinstance(o, str) for o in objects):
            raise _reply_error(f"steps[{i}].objects: expected a list of texts", content)
        names = list(dict.fromkeys(o.strip() for o in objects if o.strip()))[:max_objects]
        out.append(CandidateStep(step=text.strip(), objects=tuple(names)))
    return out


def _refine_requests(value: object, content: str, max_refine: int) -> tuple[RefineRequest, ...]:
    """The checked refine requests of a reply (None, a text, an object or a list of them)."""
    if value is None or value == [] or value == "":
        return ()
    items = value if isinstance(value, list) else [value]
    out: list[RefineRequest] = []
    for i, item in enumerate(items):
        if isinstance(item, str):
            item = {"object": item}
        if not isinstance(item, dict):
            raise _reply_error(f"refine[{i}]: expected an object with 'object' (and 'question')", content)
        question = item.get("question")
        if question is not None and not isinstance(question, str):
            raise _reply_error(f"refine[{i}].question: expected a text", content)
        asked = (question or "").strip() or None
        ident = item.get("object_id")
        if ident is not None and item.get("object", item.get("text")) is None:
            if isinstance(ident, bool) or not isinstance(ident, int) or ident < 0:
                raise _reply_error(f"refine[{i}].object_id: expected an instance id >= 0", content)
            request = RefineRequest(None, asked, ident)
        else:
            target = item.get("object", item.get("text"))
            if not isinstance(target, str) or not target.strip():
                raise _reply_error(f"refine[{i}].object: expected a non-empty text", content)
            request = RefineRequest(target.strip(), asked)
        if request not in out:
            out.append(request)
    return tuple(out[: max(0, int(max_refine))])


def rank_steps(steps: Sequence[CandidateStep], locate: Callable[[str], dict[str, Any]]) -> list[dict[str, Any]]:
    """Ground candidate steps in the map and rank them (the rule is in the module docstring).

    Args:
        steps: The candidate steps, in the LLM's order.
        locate: ``text -> MapTools.locate(text)``-like dict (``found``, ``relevancy``, ``object_id``, ``position``,
            ``confidence``); called once per distinct object name.

    Returns:
        The steps best first: ``rank``, ``llm_rank``, ``step``, ``score``, ``grounded`` (all key objects present),
        ``missing`` (absent key objects) and ``objects`` (per key object: ``name``, ``found``, ``object_id``,
        ``relevancy``, ``confidence``, ``position``).
    """
    cache: dict[str, dict[str, Any]] = {}
    scored = []
    for index, step in enumerate(steps):
        objects = []
        for name in step.objects:
            key = name.lower()
            if key not in cache:
                cache[key] = locate(name)
            where = cache[key]
            objects.append(
                {
                    "name": name,
                    "found": bool(where["found"]),
                    "object_id": where["object_id"],
                    "relevancy": where["relevancy"],
                    "confidence": where["confidence"],
                    "position": where["position"],
                    "matched": where.get("matched"),
                }
            )
        relevancies = [o["relevancy"] if o["relevancy"] is not None else 0.0 for o in objects]
        score = sum(relevancies) / len(relevancies) if relevancies else 0.0
        missing = [o["name"] for o in objects if not o["found"]]
        grounded = bool(objects) and not missing
        scored.append(
            {"llm_rank": index + 1, "step": step.step, "score": round(score, 6), "grounded": grounded}
            | {"missing": missing, "objects": objects}
        )
    scored.sort(key=lambda s: (not s["grounded"], -s["score"], s["llm_rank"]))
    return [{"rank": rank + 1} | s for rank, s in enumerate(scored)]


class Planner:
    """Asks the LLM for candidate steps of a task and ranks them against the map."""

    def __init__(self, config: PlannerConfig, tools: Any, chat: ChatFunction = chat_completion) -> None:
        """Bind a config and the map tools.

        Args:
            config: The endpoint (checked when planning; an unconfigured planner never calls ``chat``).
            tools: A :class:`~o2vmap.agent.tools.MapTools` (its ``locate`` grounds the key objects).
            chat: The chat-completions client (a stand-in for tests).
        """
        self.config = config
        self.tools = tools
        self.chat = chat

    def propose(self, task: object) -> list[CandidateStep]:
        """The LLM's candidate steps for a task (one request).

        Raises:
            ToolArgumentError: Empty ``task``.
            PlannerNotConfiguredError: No ``base_url`` / ``model`` (nothing is sent).
            ValueError: A config value out of range, or an unset ``api_key_env`` variable.
            ChatEndpointError: Unreachable endpoint, timeout, HTTP error.
            PlanReplyError: A reply that is not the asked-for JSON.
        """
        text = check_text(task, "task")
        self.config.check()
        config = self.config
        reply = self.chat(
            str(config.base_url).strip(),
            str(config.model).strip(),
            build_messages(text, config),
            api_key=config.api_key(),
            timeout_s=float(config.timeout_s),
            temperature=float(config.temperature),
            json_mode=bool(config.json_mode),
        )
        return parse_steps(reply, config.max_steps, config.max_objects)

    def plan(self, task: object) -> dict[str, Any]:
        """Candidate steps of a task ranked by the map.

        Returns:
            ``{"task", "model", "steps": [...]}`` with the steps of :func:`rank_steps`.

        Raises:
            The errors of :meth:`propose`.
        """
        text = check_text(task, "task")
        steps = self.propose(text)
        return {"task": text, "model": self.config.model, "steps": rank_steps(steps, self.tools.locate)}


def _extract_json(content: object) -> Any:
    """The JSON value of a reply: the whole text, a fenced block, or the first ``{...}`` / ``[...]`` in prose."""
    if not isinstance(content, str) or not content.strip():
        raise _reply_error("empty reply (expected a JSON object)", str(content or ""))
    text = content.strip()
    fenced = re.search(r"```(?:json|JSON)?\s*(.*?)```", text, re.DOTALL)
    if fenced:
        text = fenced.group(1).strip()
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        first = min((i for i in (text.find("{"), text.find("[")) if i >= 0), default=-1)
        if first >= 0:
            try:
                return json.JSONDecoder().raw_decode(text, first)[0]
            except json.JSONDecodeError:
                pass
        cut = " (the reply ends inside the JSON: cut short?)" if first >= 0 and _unclosed(text[first:]) else ""
        raise _reply_error(f"not JSON ({exc.msg} at character {exc.pos}){cut}", content) from exc


def _unclosed(text: str) -> bool:
    """True when a JSON text ends inside a string, an object or a list (a reply cut short)."""
    depth, in_string, escaped = 0, False, False
    for char in text:
        if in_string:
            if escaped:
                escaped = False
            elif char == "\\":
                escaped = True
            elif char == '"':
                in_string = False
        elif char == '"':
            in_string = True
        elif char in "{[":
            depth += 1
        elif char in "}]":
            depth -= 1
    return in_string or depth > 0


def _reply_error(what: str, content: str) -> PlanReplyError:
    """A :class:`PlanReplyError` saying what is wrong and quoting the start of the reply."""
    snippet = content[:REPLY_SNIPPET] + ("..." if len(content) > REPLY_SNIPPET else "")
    return PlanReplyError(f"planner reply: {what}; the reply began: {snippet!r}")
