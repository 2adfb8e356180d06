"""A minimal client of an OpenAI-compatible chat-completions endpoint (standard library only: ``urllib``).

Works with any server speaking ``POST {base_url}/chat/completions`` (OpenAI, vLLM, llama.cpp, Ollama, LM Studio, ...).
Images go as OpenAI-compatible content parts (:func:`image_message`), which vision models behind those servers read.
"""

from __future__ import annotations

import base64
import http.client
import json
import urllib.error
import urllib.request
from collections.abc import Sequence
from typing import Any

REPLY_SNIPPET = 300
"""Characters of a bad reply quoted in error messages."""


class ChatEndpointError(RuntimeError):
    """The endpoint was unreachable, timed out, answered an HTTP error or a reply that is not a chat completion."""


def chat_completion(
    base_url: str,
    model: str,
    messages: Sequence[dict[str, Any]],
    *,
    api_key: str | None = None,
    timeout_s: float = 30.0,
    temperature: float = 0.0,
    json_mode: bool = False,
) -> str:
    """Send one chat completion request and return the first choice's message text.

    Args:
        base_url: API root, e.g. ``http://127.0.0.1:8000/v1`` (``/chat/completions`` is appended).
        model: Model name sent as ``model``.
        messages: ``[{"role": ..., "content": ...}, ...]``; a content is a text or a list of content parts
            (:func:`image_message`).
        api_key: Sent as ``Authorization: Bearer ...`` when given.
        timeout_s: Seconds to wait for the connection and for each read.
        temperature: Sampling temperature.
        json_mode: Also send ``response_format = {"type": "json_object"}`` (not every server supports it).

    Returns:
        ``choices[0].message.content``.

    Raises:
        ChatEndpointError: Unreachable, timed out, HTTP error status, a broken HTTP reply (e.g. cut short: an
            ``http.client.IncompleteRead``), or not a chat completion (the message names the URL and, for a
            timeout, the timeout).
    """
    url = base_url.rstrip("/") + "/chat/completions"
    body: dict[str, Any] = {"model": model, "messages": list(messages), "temperature": temperature}
    if json_mode:
        body["response_format"] = {"type": "json_object"}
    headers = {"Content-Type": "application/json", "Accept": "application/json"}
    if api_key:
        headers["Authorization"] = f"Bearer {api_key}"
    request = urllib.request.Request(url, data=json.dumps(body).encode("utf-8"), headers=headers, method="POST")
    try:
        with urllib.request.urlopen(request, timeout=timeout_s) as response:
            raw = response.read()
    except urllib.error.HTTPError as exc:
        try:
            detail = exc.read()[:REPLY_SNIPPET].decode("utf-8", "replace")
        except (OSError, http.client.HTTPException):  # the error body itself was cut short
            detail = "(no readable body)"
        raise ChatEndpointError(f"base_url: {url} answered HTTP {exc.code} {exc.reason}: {detail}") from exc
    except urllib.error.URLError as exc:
        if isinstance(exc.reason, TimeoutError):
            raise ChatEndpointError(_timeout_message(url, timeout_s)) from exc
        raise ChatEndpointError(f"base_url: cannot reach {url}: {exc.reason} (timeout {timeout_s:g} s)") from exc
    except TimeoutError as exc:
        raise ChatEndpointError(_timeout_message(url, timeout_s)) from exc
    except OSError as exc:
        raise ChatEndpointError(f"base_url: connection to {url} failed: {exc} (timeout {timeout_s:g} s)") from exc
    except http.client.HTTPException as exc:  # not an OSError: IncompleteRead, BadStatusLine, RemoteDisconnected...
        raise ChatEndpointError(f"base_url: {url} sent a broken HTTP reply: {exc!r}") from exc
    return _message_text(raw, url)


def image_message(text: str, png: bytes) -> dict[str, Any]:
    """A user message with a text and a PNG image, as OpenAI-compatible content parts.

    Args:
        text: The question about the image.
        png: PNG file contents.

    Returns:
        ``{"role": "user", "content": [{"type": "text", "text": ...}, {"type": "image_url", "image_url": {"url":
        "data:image/png;base64,..."}}]}``.

    Raises:
        ValueError: ``png`` is not PNG data.
    """
    if not isinstance(png, (bytes, bytearray)) or not bytes(png).startswith(b"\x89PNG\r\n\x1a\n"):
        raise ValueError("png: expected the contents of a PNG file")
    url = "data:image/png;base64," + base64.b64encode(bytes(png)).decode("ascii")
    return {
        "role": "user",
        "content": [{"type": "text", "text": text}, {"type": "image_url", "image_url": {"url": url}}],
    }


def redact_images(messages: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The messages with each image part's data replaced by ``"<image/png, N bytes>"`` (for transcripts, logs)."""
    out = []
    for message in messages:
        content = message.get("content")
        if isinstance(content, list):
            parts = []
            for part in content:
                url = part.get("image_url", {}).get("url", "") if isinstance(part, dict) else ""
                if isinstance(url, str) and url.startswith("data:"):
                    head, _, data = url.partition(",")
                    kind = head[len("data:") :].split(";")[0] or "data"
                    size = len(data) * 3 // 4 - data[-2:].count("=")
                    part = {"type": "image_url", "image_url": {"url": f"<{kind}, {size} bytes>"}}
                parts.append(part)
            message = message | {"content": parts}
        out.append(message)
    return out


def _timeout_message(url: str, timeout_s: float) -> str:
    """The error text of a request that got no answer in time (names the URL and the timeout)."""
    return f"base_url: no answer from {url} within the timeout of {timeout_s:g} s"


def _message_text(raw: bytes, url: str) -> str:
    """``choices[0].message.content`` of a chat completion body."""
    snippet = raw[:REPLY_SNIPPET].decode("utf-8", "replace")
    try:
        reply = json.loads(raw.decode("utf-8"))
        content = reply["choices"][0]["message"]["content"]
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, IndexError, TypeError) as exc:
        raise ChatEndpointError(f"{url}: the reply is not a chat completion ({exc!r}); it began: {snippet!r}") from exc
    if not isinstance(content, str):
        raise ChatEndpointError(f"{url}: choices[0].message.content is not text; the reply began: {snippet!r}")
    return content
