"""A headless Chromium driven over the DevTools protocol on a pipe (`--remote-debugging-pipe`:
commands on fd 3, replies on fd 4, NUL-separated JSON), so no websocket client is needed.

    with Browser() as b:
        got = b.load("file:///.../index.html", width=1280, height=900)
    got.errors, got.images, got.screenshot (PNG bytes), got.value (of `expression`)
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field


def chromium() -> str | None:
    """The Chromium executable on PATH (Debian's `chromium`), or None."""
    for name in ("chromium", "chromium-browser"):
        if path := shutil.which(name):
            return path
    return None


def version() -> str:
    return subprocess.run([chromium(), "--version"], capture_output=True, text=True, timeout=60).stdout.strip()


# Every <img>: [src prefix, complete, naturalWidth, naturalHeight].
IMAGES = "Array.from(document.images).map(i => [i.src.slice(0, 22), i.complete, i.naturalWidth, i.naturalHeight])"


@dataclass
class Loaded:
    errors: list = field(default_factory=list)    # console errors, exceptions, log entries at level error
    images: list = field(default_factory=list)    # IMAGES' value
    value: object = None                          # the extra expression's value
    screenshot: bytes = b""


class Browser:
    def __init__(self, timeout: float = 60.0):
        self.timeout = timeout

    def __enter__(self):
        self.profile = tempfile.mkdtemp(prefix="chromium-profile-")
        self.log = open(os.path.join(self.profile, "stderr.log"), "w+b")
        cmd_r, cmd_w = os.pipe()   # we write commands, the browser reads fd 3
        out_r, out_w = os.pipe()   # the browser writes fd 4, we read replies

        def fds():  # in the child: the pipe ends onto fds 3 and 4 (via fds >= 10, so neither clobbers the other)
            a, b = fcntl.fcntl(cmd_r, fcntl.F_DUPFD, 10), fcntl.fcntl(out_w, fcntl.F_DUPFD, 10)
            os.dup2(a, 3)
            os.dup2(b, 4)

        self.proc = subprocess.Popen(
            [chromium(), "--headless", "--disable-gpu", "--no-sandbox", "--remote-debugging-pipe",
             "--no-first-run", "--no-default-browser-check", "--disable-extensions", "--disable-background-networking",
             "--hide-scrollbars", "--mute-audio", f"--user-data-dir={self.profile}", "about:blank"],
            close_fds=False, preexec_fn=fds, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=self.log)
        os.close(cmd_r)
        os.close(out_w)
        self.w, self.r = os.fdopen(cmd_w, "wb", buffering=0), os.fdopen(out_r, "rb", buffering=0)
        self.buf, self.next_id, self.events = b"", 0, []
        return self

    def __exit__(self, *exc):
        try:
            self.send("Browser.close")
        except Exception:
            pass
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=20)
        self.w.close()
        self.r.close()
        self.log.close()
        shutil.rmtree(self.profile, ignore_errors=True)

    def _read(self) -> dict:
        while b"\0" not in self.buf:
            chunk = self.r.read(1 << 20)
            if not chunk:
                self.log.seek(0)
                raise RuntimeError(f"chromium closed the pipe: {self.log.read().decode(errors='replace')[-2000:]}")
            self.buf += chunk
        msg, self.buf = self.buf.split(b"\0", 1)
        return json.loads(msg)

    def send(self, method: str, session: str | None = None, **params) -> dict:
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params}
        if session:
            msg["sessionId"] = session
        self.w.write(json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            got = self._read()
            if got.get("id") == self.next_id:
                if "error" in got:
                    raise RuntimeError(f"{method}: {got['error']}")
                return got.get("result", {})
            self.events.append(got)
        raise TimeoutError(method)

    def wait_event(self, method: str, session: str) -> dict:
        deadline = time.monotonic() + self.timeout
        for e in self.events:
            if e.get("method") == method and e.get("sessionId") == session:
                return e
        while time.monotonic() < deadline:
            got = self._read()
            self.events.append(got)
            if got.get("method") == method and got.get("sessionId") == session:
                return got
        raise TimeoutError(method)

    def load(self, url: str, width: int = 1280, height: int = 900, expression: str | None = None,
             full_page: bool = False) -> Loaded:
        """Open url in a new tab at width x height CSS px, wait for its load event, and return
        the errors it logged, its images, `expression`'s value and a PNG screenshot."""
        target = self.send("Target.createTarget", url="about:blank")["targetId"]
        s = self.send("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        for domain in ("Page", "Runtime", "Log"):
            self.send(f"{domain}.enable", s)
        self.send("Emulation.setDeviceMetricsOverride", s, width=width, height=height, deviceScaleFactor=1, mobile=False)
        self.events.clear()
        self.send("Page.navigate", s, url=url)
        self.wait_event("Page.loadEventFired", s)
        out = Loaded()
        out.images = self.send("Runtime.evaluate", s, expression=IMAGES, returnByValue=True)["result"]["value"]
        if expression:
            out.value = self.send("Runtime.evaluate", s, expression=expression, returnByValue=True)["result"].get("value")
        shot = {"format": "png"}
        if full_page:
            size = self.send("Page.getLayoutMetrics", s)["cssContentSize"]
            shot.update(captureBeyondViewport=True,
                        clip={"x": 0, "y": 0, "width": width, "height": size["height"], "scale": 1})
        out.screenshot = base64.b64decode(self.send("Page.captureScreenshot", s, **shot)["data"])
        for e in self.events:
            if e.get("sessionId") != s:
                continue
            m, p = e.get("method"), e.get("params", {})
            if m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                out.errors.append(" ".join(str(a.get("value", a.get("description"))) for a in p.get("args", [])))
            elif m == "Runtime.exceptionThrown":
                out.errors.append(json.dumps(p.get("exceptionDetails", {}))[:500])
            elif m == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
                out.errors.append(f"{p['entry'].get('source')}: {p['entry'].get('text')} {p['entry'].get('url', '')}")
        self.send("Target.closeTarget", targetId=target)
        return out
