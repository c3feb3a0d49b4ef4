"""Headless Chromium driven over the DevTools protocol on a pipe (standard library only).

Chromium's ``--remote-debugging-pipe`` reads protocol messages from file descriptor 3 and writes
them to 4, each a JSON object ended by a NUL byte: no websocket, no port, no npm package. The
tests of ``surfacenet view`` and ``scripts/view_screenshot.py`` use it.

WebGL without a GPU runs on SwiftShader (``--use-angle=swiftshader --enable-unsafe-swiftshader``).
The browser gets a fresh profile in a temporary folder and no network features (no component
updates, sync or QUIC); the page under test loads nothing from the network anyway.
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import select
import shutil
import signal
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

#: Where Debian's package (``apt-get install chromium``) puts the browser; $SURFACENET_CHROMIUM overrides.
CHROMIUM_CANDIDATES = ("chromium", "chromium-browser", "google-chrome")

FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--disable-quic", "--no-first-run", "--no-default-browser-check", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage", "--mute-audio",
    "--hide-scrollbars", "--remote-debugging-pipe",
)


class BrowserError(RuntimeError):
    """The browser did not start, answered with an error or timed out."""


def find_chromium() -> str | None:
    """The Chromium executable: ``$SURFACENET_CHROMIUM``, else the first of :data:`CHROMIUM_CANDIDATES` on PATH."""
    explicit = os.environ.get("SURFACENET_CHROMIUM")
    if explicit:
        return explicit if os.access(explicit, os.X_OK) else None
    for name in CHROMIUM_CANDIDATES:
        found = shutil.which(name)
        if found:
            return found
    return None


class Page:
    """One browser tab: protocol commands in its session, console messages and exceptions collected."""

    def __init__(self, browser: Browser, session: str):
        self.browser, self.session = browser, session
        self.console: list[dict[str, Any]] = []  # {"level", "text"} of console calls and log entries
        self.exceptions: list[str] = []

    def send(self, method: str, params: dict | None = None, timeout: float = 60.0) -> dict:
        return self.browser.send(method, params, session=self.session, timeout=timeout)

    def evaluate(self, expression: str, timeout: float = 60.0) -> Any:
        """The value of a JavaScript expression (promises awaited); a thrown error raises BrowserError."""
        reply = self.send("Runtime.evaluate", {"expression": expression, "awaitPromise": True,
                                               "returnByValue": True, "timeout": int(timeout * 1000)},
                          timeout=timeout + 5)
        if "exceptionDetails" in reply:
            details = reply["exceptionDetails"]
            text = details.get("exception", {}).get("description") or details.get("text")
            raise BrowserError(f"{expression[:60]}...: {text}")
        return reply["result"].get("value")

    def screenshot(self, *, full_page: bool = False, fmt: str = "png", quality: int = 90) -> bytes:
        """A PNG (or ``fmt="jpeg"``) of the viewport, or of the whole page."""
        params: dict[str, Any] = {"format": fmt}
        if fmt == "jpeg":
            params["quality"] = quality
        if full_page:
            size = self.evaluate("[document.documentElement.scrollWidth, document.documentElement.scrollHeight]")
            params.update(captureBeyondViewport=True,
                          clip={"x": 0, "y": 0, "width": size[0], "height": size[1], "scale": 1})
        return base64.b64decode(self.send("Page.captureScreenshot", params)["data"])

    def errors(self) -> list[str]:
        """Console errors, log entries of level error and uncaught exceptions, so far."""
        self.browser.pump(0.2)
        return [m["text"] for m in self.console if m["level"] == "error"] + self.exceptions

    def _event(self, message: dict) -> None:
        method, params = message.get("method"), message.get("params", {})
        if method == "Runtime.consoleAPICalled":
            text = " ".join(str(a.get("value", a.get("description", ""))) for a in params.get("args", []))
            level = {"warning": "warning", "error": "error", "assert": "error"}.get(params.get("type"), "info")
            self.console.append({"level": level, "text": text})
        elif method == "Log.entryAdded":
            entry = params.get("entry", {})
            self.console.append({"level": entry.get("level", "info"), "text": entry.get("text", "")})
        elif method == "Runtime.exceptionThrown":
            details = params.get("exceptionDetails", {})
            self.exceptions.append(details.get("exception", {}).get("description") or details.get("text", ""))


class Browser:
    """A headless Chromium process and its protocol pipe."""

    def __init__(self, executable: str, profile: str):
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()
        # Above 4, so that the dup2 actions below cannot overwrite one another.
        high = [fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10) for fd in (to_child_r, from_child_w)]
        for fd in (to_child_r, from_child_w):
            os.close(fd)
        self._log = open(os.path.join(profile, "chromium.log"), "wb")  # noqa: SIM115
        devnull = os.open(os.devnull, os.O_RDONLY)
        try:
            self.pid = os.posix_spawn(executable, [executable, *FLAGS, f"--user-data-dir={profile}", "about:blank"],
                                      os.environ, file_actions=[
                                          (os.POSIX_SPAWN_DUP2, devnull, 0),
                                          (os.POSIX_SPAWN_DUP2, self._log.fileno(), 1),
                                          (os.POSIX_SPAWN_DUP2, self._log.fileno(), 2),
                                          (os.POSIX_SPAWN_DUP2, high[0], 3),
                                          (os.POSIX_SPAWN_DUP2, high[1], 4)],
                                      setpgroup=0)
        finally:
            for fd in (*high, devnull):
                os.close(fd)
        self._buffer = b""
        self._next_id = 0
        self._replies: dict[int, dict] = {}
        self.pages: dict[str, Page] = {}

    def _read(self, timeout: float) -> bool:
        ready, _, _ = select.select([self._from_child], [], [], max(0.0, timeout))
        if not ready:
            return False
        chunk = os.read(self._from_child, 1 << 20)
        if not chunk:
            raise BrowserError("Chromium closed its protocol pipe (crashed?)")
        self._buffer += chunk
        while b"\0" in self._buffer:
            raw, self._buffer = self._buffer.split(b"\0", 1)
            message = json.loads(raw)
            if "id" in message:
                self._replies[message["id"]] = message
            elif message.get("sessionId") in self.pages:
                self.pages[message["sessionId"]]._event(message)
        return True

    def pump(self, seconds: float) -> None:
        """Read events for ``seconds``."""
        end = time.monotonic() + seconds
        while self._read(end - time.monotonic()):
            pass

    def send(self, method: str, params: dict | None = None, *, session: str | None = None,
             timeout: float = 60.0) -> dict:
        self._next_id += 1
        ident = self._next_id
        message: dict[str, Any] = {"id": ident, "method": method, "params": params or {}}
        if session is not None:
            message["sessionId"] = session
        os.write(self._to_child, json.dumps(message).encode() + b"\0")
        end = time.monotonic() + timeout
        while ident not in self._replies:
            left = end - time.monotonic()
            if left <= 0:
                raise BrowserError(f"{method}: no answer from Chromium within {timeout:.0f} s")
            self._read(left)
        reply = self._replies.pop(ident)
        if "error" in reply:
            raise BrowserError(f"{method}: {reply['error'].get('message')}")
        return reply.get("result", {})

    def new_page(self, width: int, height: int) -> Page:
        """A tab of ``width × height`` CSS pixels (device scale 1) with console and errors recorded."""
        target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        page = Page(self, session)
        self.pages[session] = page
        for method in ("Page.enable", "Runtime.enable", "Log.enable"):
            page.send(method)
        page.send("Emulation.setDeviceMetricsOverride",
                  {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False})
        return page

    def close(self) -> None:
        try:
            os.write(self._to_child, json.dumps({"id": 0, "method": "Browser.close"}).encode() + b"\0")
        except OSError:
            pass
        end = time.monotonic() + 10
        while time.monotonic() < end:
            pid, _ = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                break
            time.sleep(0.1)
        else:
            try:
                os.killpg(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            os.waitpid(self.pid, 0)
        for fd in (self._to_child, self._from_child):
            os.close(fd)
        self._log.close()


@contextmanager
def chromium(executable: str | None = None) -> Iterator[Browser]:
    """A headless Chromium with a fresh profile, closed (and the profile removed) on exit."""
    executable = executable or find_chromium()
    if executable is None:
        raise BrowserError("Chromium not found (apt-get install chromium, or set SURFACENET_CHROMIUM)")
    with tempfile.TemporaryDirectory(prefix="surfacenet-chromium-") as profile:
        browser = Browser(executable, profile)
        try:
            browser.send("Browser.getVersion", timeout=60)
            yield browser
        except BrowserError as exc:
            log = Path(profile, "chromium.log").read_text(errors="replace")[-2000:]
            raise BrowserError(f"{exc}\n--- chromium's log ---\n{log}") from None
        finally:
            browser.close()


def open_page(browser: Browser, path: str | os.PathLike, *, fragment: str = "", width: int = 1280,
              height: int = 900, timeout: float = 240.0) -> Page:
    """Open a local file (``file://`` URL, plus ``#fragment``) in a new tab; wait for its load event."""
    page = browser.new_page(width, height)
    url = Path(path).resolve().as_uri() + (f"#{fragment}" if fragment else "")
    page.send("Page.navigate", {"url": url})
    page.evaluate("new Promise(r => { const f = () => document.readyState === 'complete' ? r(1) : setTimeout(f, 50);"
                  " f(); })", timeout=timeout)
    return page
