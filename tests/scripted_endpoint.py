"""A scripted OpenAI-compatible chat-completions server on 127.0.0.1 for the agent tests (chat and vision).

Each POST is recorded (path, headers, JSON body). The answer comes from the scripted queue (:meth:`answer`,
:meth:`cut_short`, ``replies``) when it is not empty, else from ``responder(body) -> content`` (a function of the
request, so a test can answer by what was asked, independent of the order), else HTTP 500. A ``responder`` may also
return :data:`CUT_SHORT`: the reply then promises more bytes than it sends (``http.client.IncompleteRead``).
"""

from __future__ import annotations

import base64
import json
import threading
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import cv2
import numpy as np

__all__ = ["CUT_SHORT", "FakeEndpoint", "completion", "image_of", "is_vision", "user_text"]

CUT_SHORT = "\x00cut short\x00"
"""A ``responder`` content that makes the server send a body shorter than its Content-Length."""


def completion(content: str) -> bytes:
    """A chat completion body whose message is ``content``."""
    message = {"role": "assistant", "content": content}
    reply = {"id": "chatcmpl-1", "object": "chat.completion", "choices": [{"index": 0, "message": message}]}
    return json.dumps(reply).encode()


def is_vision(body: dict[str, Any]) -> bool:
    """True when a request carries an image part."""
    return any(
        isinstance(m.get("content"), list) and any(p.get("type") == "image_url" for p in m["content"])
        for m in body["messages"]
    )


def user_text(body: dict[str, Any]) -> str:
    """The text of the last user message (the text part of a vision message)."""
    content = [m for m in body["messages"] if m["role"] == "user"][-1]["content"]
    if isinstance(content, list):
        return "\n".join(p["text"] for p in content if p.get("type") == "text")
    return content


def image_of(body: dict[str, Any]) -> np.ndarray:
    """The decoded image (BGR, as cv2 reads PNGs) of a vision request; asserts it is a base64 PNG data URL."""
    (part,) = [
        p for m in body["messages"] if isinstance(m["content"], list) for p in m["content"] if p["type"] != "text"
    ]
    assert part["type"] == "image_url"
    url = part["image_url"]["url"]
    assert url.startswith("data:image/png;base64,")
    data = base64.b64decode(url.split(",", 1)[1])
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert image is not None
    return image


class FakeEndpoint:
    """An OpenAI-compatible chat-completions server answering scripted replies; records every request."""

    def __init__(self, responder: Callable[[dict[str, Any]], str] | None = None) -> None:
        self.replies: list[tuple[Any, ...]] = []
        self.requests: list[dict[str, Any]] = []
        self.responder = responder
        endpoint = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                body = json.loads(self.rfile.read(int(self.headers.get("Content-Length", 0))))
                endpoint.requests.append({"path": self.path, "headers": dict(self.headers), "body": body})
                declared = None
                if endpoint.replies:
                    status, payload, *rest = endpoint.replies.pop(0)
                    declared = rest[0] if rest else None
                elif endpoint.responder is not None:
                    content = endpoint.responder(body)
                    status, payload = 200, completion(content)
                    if content == CUT_SHORT:
                        payload, declared = payload[:10], 1000
                else:
                    status, payload = 500, b"no reply scripted"
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(payload) if declared is None else declared))
                self.send_header("Connection", "close")
                self.end_headers()
                self.wfile.write(payload)
                self.wfile.flush()
                self.close_connection = True

            def log_message(self, *args: Any) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.server.serve_forever, args=(0.05,), daemon=True)
        self.thread.start()

    def answer(self, content: str) -> None:
        """Script a chat completion whose message is ``content``."""
        self.replies.append((200, completion(content)))

    def cut_short(self) -> None:
        """Script a reply that promises 1000 bytes and sends 10 (the client sees it cut short)."""
        self.replies.append((200, completion("x")[:10], 1000))

    def bodies(self) -> list[dict[str, Any]]:
        """The JSON bodies of the requests so far, in order."""
        return [r["body"] for r in self.requests]

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
