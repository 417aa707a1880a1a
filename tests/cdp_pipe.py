"""Drive headless Chromium over the DevTools protocol on a pipe (--remote-debugging-pipe).

Chromium reads NUL-terminated JSON commands from its fd 3 and writes replies and events to
fd 4; no port, no websocket library. Enough for tests: open a page, evaluate JavaScript,
click, take a screenshot.
"""
from __future__ import annotations

import base64
import fcntl
import json
import os
import select
import subprocess
import time


class ChromiumError(RuntimeError):
    pass


class Chromium:
    def __init__(self, binary: str, flags: list[str], profile, width: int = 1280, height: int = 900) -> None:
        os.makedirs(profile, exist_ok=True)
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()
        # park the child's ends above 10 so that moving them onto 3 and 4 cannot clobber one another
        hi_r = fcntl.fcntl(to_child_r, fcntl.F_DUPFD, 10)
        hi_w = fcntl.fcntl(from_child_w, fcntl.F_DUPFD, 10)
        os.close(to_child_r)
        os.close(from_child_w)

        def onto_3_and_4():
            os.dup2(hi_r, 3)
            os.dup2(hi_w, 4)

        self._log = open(os.path.join(str(profile), "chromium-stderr.log"), "wb")  # noqa: SIM115 - closed in close()
        self.proc = subprocess.Popen(
            [binary, *flags, "--remote-debugging-pipe", f"--user-data-dir={profile}",
             f"--window-size={width},{height}", "about:blank"],
            pass_fds=(3, 4, hi_r, hi_w), preexec_fn=onto_3_and_4,
            stdout=subprocess.DEVNULL, stderr=self._log)
        os.close(hi_r)
        os.close(hi_w)
        self._buf = b""
        self._id = 0
        self.session = None
        targets = self.call("Target.getTargets", session=False)["targetInfos"]
        page = next(t for t in targets if t["type"] == "page")
        self.session = self.call("Target.attachToTarget", {"targetId": page["targetId"], "flatten": True},
                                 session=False)["sessionId"]
        self.call("Page.enable")
        self.call("Emulation.setDeviceMetricsOverride",
                  {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False})

    def call(self, method: str, params: dict | None = None, session=True, timeout: float = 30.0) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session and self.session:
            msg["sessionId"] = self.session
        os.write(self._to_child, json.dumps(msg).encode() + b"\0")
        end = time.monotonic() + timeout
        while True:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._id:
                    if "error" in reply:
                        raise ChromiumError(f"{method}: {reply['error']}")
                    return reply.get("result", {})
            left = end - time.monotonic()
            if left <= 0:
                raise ChromiumError(f"{method}: no reply within {timeout} s")
            r, _, _ = select.select([self._from_child], [], [], left)
            if r:
                chunk = os.read(self._from_child, 1 << 20)
                if not chunk:
                    raise ChromiumError(f"{method}: chromium closed the pipe")
                self._buf += chunk

    def goto(self, url: str) -> None:
        self.call("Page.navigate", {"url": url})

    def js(self, expression: str):
        """The value of a JavaScript expression (awaited when it is a promise)."""
        got = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True, "awaitPromise": True})
        if "exceptionDetails" in got:
            raise ChromiumError(f"{expression[:80]}: {got['exceptionDetails'].get('exception', got['exceptionDetails'])}")
        return got["result"].get("value")

    def wait_for(self, expression: str, timeout: float = 20.0, period: float = 0.1):
        """Poll until the expression is truthy; its value. A script error (the page still loading)
        counts as not yet."""
        end = time.monotonic() + timeout
        error = None
        while time.monotonic() < end:
            try:
                value = self.js(expression)
            except ChromiumError as exc:
                value, error = None, exc
            if value:
                return value
            time.sleep(period)
        raise AssertionError(f"not true within {timeout} s: {expression}" + (f" (last error: {error})" if error else ""))

    def screenshot_png(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", {"format": "png"})["data"])

    def close(self) -> None:
        try:
            self.call("Browser.close", session=False, timeout=5)
        except (ChromiumError, OSError):
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        for fd in (self._to_child, self._from_child):
            try:
                os.close(fd)
            except OSError:
                pass
        self._log.close()
