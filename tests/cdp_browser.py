"""A minimal headless Chromium driven over the Chrome DevTools Protocol (no webdriver), for the viewer's browser test.

Chromium is Debian's ``chromium`` package (``scripts/install_browser.sh``); WebGL runs on its bundled SwiftShader.
The protocol goes over a websocket (``websockets``, a dependency of viser).
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

_CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def find_chromium() -> str | None:
    """Path of a Chromium binary: ``$O2V_CHROMIUM``, else the first of chromium / chromium-browser / google-chrome."""
    explicit = os.environ.get("O2V_CHROMIUM")
    if explicit:
        return explicit if Path(explicit).is_file() else None
    for name in _CANDIDATES:
        found = shutil.which(name)
        if found:
            return found
    return None


def _signal_group(process: subprocess.Popen[bytes], sig: signal.Signals) -> None:
    """Send ``sig`` to the process group led by ``process`` (started with ``start_new_session``), if any is left."""
    try:
        os.killpg(process.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


class HeadlessChromium:
    """One headless Chromium with one page; use as a context manager.

    Chromium runs in its own process group (its zygote, GPU and renderer children included), which is killed on
    exit, and its temporary profile folder is removed; both also when starting fails (no DevTools port, no page,
    no connection), so a failed start leaves nothing behind.
    """

    def __init__(self, binary: str, url: str, width: int = 1024, height: int = 640, timeout: float = 20.0) -> None:
        self.binary, self.url, self.timeout = binary, url, timeout
        self.size = (width, height)
        self._profile = tempfile.mkdtemp(prefix="o2v-chromium-")
        self._process: subprocess.Popen[bytes] | None = None
        self._socket: Any = None
        self._next_id = 0

    def __enter__(self) -> HeadlessChromium:
        try:
            self._start()
        except BaseException:
            self._cleanup()
            raise
        return self

    def _start(self) -> None:
        from websockets.sync.client import connect

        args = [
            self.binary,
            "--headless",
            "--no-sandbox",  # CI runs as root
            "--disable-dev-shm-usage",  # containers often have a 64 MB /dev/shm: use the temporary folder instead
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--no-first-run",
            "--no-default-browser-check",
            "--disable-extensions",
            "--disable-background-networking",
            "--remote-debugging-address=127.0.0.1",
            "--remote-debugging-port=0",
            f"--user-data-dir={self._profile}",
            f"--window-size={self.size[0]},{self.size[1]}",
            self.url,
        ]
        self._process = subprocess.Popen(
            args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
        )
        port_file = Path(self._profile) / "DevToolsActivePort"
        deadline = time.monotonic() + self.timeout
        while not (port_file.is_file() and port_file.read_text().strip()):
            if self._process.poll() is not None:
                raise RuntimeError(f"chromium exited with code {self._process.returncode} before DevTools opened")
            if time.monotonic() > deadline:
                raise TimeoutError("chromium did not open its DevTools port")
            time.sleep(0.05)
        port = int(port_file.read_text().split()[0])
        page = None
        while page is None:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as response:
                targets = json.loads(response.read())
            page = next((t for t in targets if t.get("type") == "page"), None)
            if page is None:
                if time.monotonic() > deadline:
                    raise TimeoutError("chromium opened no page")
                time.sleep(0.05)
        self._socket = connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=self.timeout)
        width, height = self.size
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)

    def __exit__(self, *exc: object) -> None:
        self._cleanup()

    def _cleanup(self) -> None:
        """Close the socket, end Chromium's whole process group (SIGTERM, then SIGKILL), remove the profile."""
        socket, self._socket = self._socket, None
        if socket is not None:
            try:
                socket.close()
            except Exception:  # a broken connection must not keep the browser alive
                pass
        process, self._process = self._process, None
        if process is not None:
            _signal_group(process, signal.SIGTERM)
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
            _signal_group(process, signal.SIGKILL)  # children that outlived the main process, or a stuck one
            process.wait()
        shutil.rmtree(self._profile, ignore_errors=True)

    def call(self, method: str, timeout: float | None = None, **params: Any) -> dict[str, Any]:
        """Send one protocol command and return its result (events in between are dropped).

        ``timeout`` (default: the browser's) bounds the wait for the reply.
        """
        self._next_id += 1
        message_id = self._next_id
        self._socket.send(json.dumps({"id": message_id, "method": method, "params": params}))
        while True:
            reply = json.loads(self._socket.recv(timeout=self.timeout if timeout is None else timeout))
            if reply.get("id") == message_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def evaluate(self, expression: str) -> Any:
        """Value of a JavaScript expression in the page (JSON-able values only)."""
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"JavaScript error: {result['exceptionDetails']}")
        return result.get("result", {}).get("value")

    def wait_for(self, expression: str, timeout: float = 20.0, what: str = "") -> Any:
        """Poll a JavaScript expression until it is truthy; its value (TimeoutError naming ``what`` otherwise)."""
        deadline = time.monotonic() + timeout
        while True:
            value = self.evaluate(expression)
            if value:
                return value
            if time.monotonic() > deadline:
                raise TimeoutError(f"timed out after {timeout:.0f}s waiting for {what or expression}")
            time.sleep(0.1)

    def type_text(self, text: str) -> None:
        """Type into the focused element (real input events, so React sees them)."""
        self.call("Input.insertText", text=text)

    def text(self) -> str:
        """The page's visible text."""
        return str(self.evaluate("document.body.innerText"))

    def screenshot(self, path: Path, timeout: float = 60.0, tries: int = 4) -> Path:
        """Save a PNG of the page once it has settled: two captures in a row are identical (or ``tries`` are done).

        The first capture of a WebGL page comes out half faded in, and on a busy machine software WebGL can take
        many seconds for it (``timeout`` per capture); later ones are quick.
        """
        previous = None
        for _ in range(max(1, tries)):
            data = base64.b64decode(self.call("Page.captureScreenshot", timeout=timeout, format="png")["data"])
            if data == previous:
                break
            previous = data
            time.sleep(0.3)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        return path
