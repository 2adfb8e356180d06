"""Online memory refinement: look at an object through the map, have a vision-language model say what it shows, keep it.

For what a query cannot tell (what a display shows, the text on a label), :meth:`Refiner.refine` locates the
information's carrier (an instance id, or a text located with :meth:`MapTools.locate`), renders its view from the
map (:meth:`MapTools.render_view`: the field's color, framing the instance), sends the PNG to a vision-capable
OpenAI-compatible chat endpoint (an ``image_url`` content part with a ``data:image/png;base64,...`` URL) with a
question, and stores the reply as an annotation of that instance (:class:`~o2vmap.agent.memory.AnnotationMemory`:
the text, its text-encoder embedding, the view's pose, the time; written to the run folder at once). Later queries
see it: ``locate("world map")`` then finds the display whose annotation says so.

The endpoint config is a :class:`~o2vmap.agent.planner.PlannerConfig` (any vision model: e.g. Qwen2.5-VL on vLLM,
llava or gemma3 on Ollama, a llama.cpp server started with its ``--mmproj`` projector).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

from o2vmap.agent.arguments import ToolArgumentError, check_int, check_text
from o2vmap.agent.chat import chat_completion, image_message
from o2vmap.agent.planner import PlannerConfig

DEFAULT_QUESTION = (
    "Describe the object in the centre of this view in one short sentence: what it is, and any information it "
    "carries (what a screen or picture shows, text on it)."
)
"""Question asked when the caller gives none."""
VISION_PROMPT = """This image is a view rendered from a 3D map of a scene, looking at one object (instance {object_id}{located}).
{question}
Answer with plain text only (no JSON, no lists), at most two sentences."""
"""The text sent with the image; ``{object_id}``, ``{located}`` and ``{question}`` are filled in."""
MAX_REPLY = 600
"""Longest reply kept, in characters."""


class RefineReplyError(ValueError):
    """The vision model's reply holds no usable text."""


class Refiner:
    """Looks at instances through the map with a vision-language model and keeps what it says.

    Thread-safe through the map tools' lock and the memory's.
    """

    def __init__(self, config: PlannerConfig, tools: Any, chat: Callable[..., str] = chat_completion) -> None:
        """Bind a vision endpoint and the map tools.

        Args:
            config: The vision endpoint (checked when refining; nothing is sent unless it is configured).
            tools: A :class:`~o2vmap.agent.tools.MapTools` (its ``locate``, ``render_view`` and ``memory``).
            chat: The chat-completions client (a stand-in for tests).
        """
        self.config = config
        self.tools = tools
        self.chat = chat

    def refine(
        self,
        object_id: object = None,
        text: object = None,
        question: object = None,
        width: object = None,
        height: object = None,
    ) -> dict[str, Any]:
        """Look at one instance, ask the vision model about it, store its answer as an annotation.

        Args:
            object_id: The instance to look at; or
            text: what to locate (its best instance is looked at; it must be found).
            question: What to find out (default :data:`DEFAULT_QUESTION`).
            width: View width in pixels (default: the run camera's, at most 640x480 pixels in all).
            height: View height in pixels.

        Returns:
            ``{"object_id", "text" (the answer), "annotation" (the stored record without its embedding),
            "persisted" (written to the run folder), "located" (the locate answer, for ``text``), "view" (the
            rendered view's info), "model"}``.

        Raises:
            ToolArgumentError: Neither or both of ``object_id`` / ``text``, an unknown id, a text that is not found,
                an empty question, a bad size, or a run without a neural field (no color view).
            PlannerNotConfiguredError: No vision endpoint (nothing is sent).
            ChatEndpointError: The endpoint failed.
            RefineReplyError: An empty reply.
            AnnotationsError: The run's annotations file cannot be used.
        """
        if (object_id is None) == (text is None):
            raise ToolArgumentError("object_id, text: give exactly one (an instance id, or what to locate)")
        asked = DEFAULT_QUESTION if question is None else check_text(question, "question")
        self.config.check()
        located = None
        if text is not None:
            target = check_text(text, "text")
            located = self.tools.locate(target)
            if not located["found"]:
                raise ToolArgumentError(f"text: {located['message']}")
            ident = int(located["object_id"])
        else:
            ident = check_int(object_id, "object_id", 0)
        view = self.tools.render_view(object_id=ident, width=width, height=height)
        where = "" if located is None else f", found for {located['query']!r}"
        prompt = VISION_PROMPT.format(object_id=ident, located=where, question=asked)
        config = self.config
        reply = self.chat(
            str(config.base_url).strip(),
            str(config.model).strip(),
            [image_message(prompt, view.png)],
            api_key=config.api_key(),
            timeout_s=float(config.timeout_s),
            temperature=float(config.temperature),
            json_mode=False,
        )
        answer = clean_reply(reply)
        source = {
            "model": config.model,
            "question": asked,
            "located": None if located is None else located["query"],
            "view": {k: view.info[k] for k in ("mode", "width", "height", "reference_frame")},
        }
        annotation = self.tools.memory.add(ident, answer, view.info["pose"], source=source)
        record = annotation.to_json()
        del record["embedding"]
        return {
            "object_id": ident,
            "text": answer,
            "annotation": record,
            "persisted": self.tools.memory.run_dir is not None,
            "located": located,
            "view": view.info,
            "model": config.model,
        }


def clean_reply(reply: object) -> str:
    """The answer of a vision reply: code fences, surrounding quotes and blank runs removed.

    At most :data:`MAX_REPLY` characters are kept.

    Raises:
        RefineReplyError: No text left.
    """
    if not isinstance(reply, str):
        raise RefineReplyError(f"vision reply: expected a text, got {type(reply).__name__}")
    text = re.sub(r"```[a-zA-Z]*", " ", reply)
    text = " ".join(text.split()).strip().strip("\"'` ").strip()
    if not text:
        raise RefineReplyError(f"vision reply: empty (the model said {reply[:80]!r})")
    return text[:MAX_REPLY]
