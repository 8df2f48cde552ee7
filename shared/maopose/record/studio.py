"""`maopose view`: a session, or a live run, in Foxglove Studio served from this machine, with no
account and nothing fetched from elsewhere.

Foxglove Studio 1.48 is the last release of the app published open source (MPL-2.0); its npm
package @foxglove/studio-base carries the app's own web bundle. deploy/foxglove/studio pins it
(`make studio` installs it into .venv/opt/foxglove-studio) with a page that starts it on the
MAO-Pose layout. This module serves that page, the bundle and a session file over HTTP (or points
the page at a live run's WebSocket); `--png` opens it in headless Chromium (playwright), saves
what the app shows and reads back what it listed."""

import io
import json
import os
import re
import shutil
import socket
import sys
import threading
import time
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import quote, urlsplit

from ..errors import InputError
from .layout import maopose_layout

ROOT = Path(__file__).resolve().parents[3]
PAGE_DIR = ROOT / "deploy" / "foxglove" / "studio"
STUDIO_ENV = "MAOPOSE_FOXGLOVE_STUDIO"  # a folder holding node_modules/@foxglove/studio-base
LAYOUT_ID = "maopose"
# Studio 1.48's names for the panel types of foxglove-sdk's layouts. Its Image panel draws
# annotations only over an image, and a session has none, so that panel is left out.
PANEL_TYPES = {"ThreeDee": "3D", "Plot": "Plot"}
LEFT_OUT = {"Image"}


def studio_dir():
    """The folder whose node_modules hold the pinned bundle; InputError naming how to get it."""
    candidates = [Path(os.environ[STUDIO_ENV])] if os.environ.get(STUDIO_ENV) else [
        ROOT / ".venv" / "opt" / "foxglove-studio", PAGE_DIR]
    for folder in candidates:
        if (folder / "node_modules" / "@foxglove" / "studio-base" / "assets" / "index.js").is_file():
            return folder
    raise InputError(f"Foxglove Studio: no node_modules/@foxglove/studio-base under "
                     f"{' or '.join(map(str, candidates))}; expected `make studio` (npm) to have installed it")


def legacy_layout(layout):
    """foxglove-sdk's layout JSON (today's app) -> Studio 1.48's layout data: the same panels and
    configs, less those it cannot draw, in a binary split tree of panel ids."""
    config_by_id = {}

    def node(content):
        if content["type"] == "panel":
            if content["panelType"] in LEFT_OUT:
                return None
            kind = PANEL_TYPES.get(content["panelType"])
            if kind is None:
                raise InputError(f"layout: panel type {content['panelType']!r} has no Studio 1.48 "
                                 f"equivalent; expected one of {', '.join(PANEL_TYPES)}")
            config = dict(content.get("config", {}))
            if kind == "Plot":
                config["paths"] = [{"enabled": True, "timestampMethod": "receiveTime", **p} for p in config["paths"]]
            if content.get("title"):
                config["foxglovePanelTitle"] = content["title"]
            panel_id = f"{kind}!{len(config_by_id)}"
            config_by_id[panel_id] = config
            return panel_id
        kept = [(node(item["content"]), item.get("proportion", 1.0)) for item in content["items"]]
        return split([(child, weight) for child, weight in kept if child is not None], content["direction"])

    def split(children, direction):
        """[(node, weight)] side by side -> nested pairs, the first beside the rest."""
        if len(children) <= 1:
            return children[0][0] if children else None
        (first, weight), rest = children[0], children[1:]
        return {"direction": direction, "first": first, "second": split(rest, direction),
                "splitPercentage": 100.0 * weight / (weight + sum(w for _, w in rest))}

    return {"configById": config_by_id, "layout": node(layout["content"]), "globalVariables": {},
            "userNodes": {}, "linkedGlobalVariables": [], "playbackConfig": {"speed": 1.0}}


class _Handler(SimpleHTTPRequestHandler):
    """The page, the bundle, the layout and the session. Foxglove reads a remote MCAP file by byte
    ranges (its index first), which http.server does not serve, so ranges are answered here."""

    routes = {}  # URL path prefix -> file or folder, set per server
    layout_json = b""

    def translate_path(self, path):
        path = urlsplit(path).path
        for prefix, target in self.routes.items():
            if path == prefix:
                return str(target)
            if prefix.endswith("/") and prefix != "/" and path.startswith(prefix):
                resolved = (target / path[len(prefix):]).resolve()
                if resolved.is_relative_to(target):  # nothing outside the folder
                    return str(resolved)
        return str(PAGE_DIR / "missing")

    def do_GET(self):
        if urlsplit(self.path).path == "/layout.json":
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(self.layout_json)))
            self.end_headers()
            self.wfile.write(self.layout_json)
            return
        super().do_GET()

    def send_head(self):
        path = self.translate_path(self.path)
        byte_range = re.fullmatch(r"bytes=(\d+)-(\d*)", self.headers.get("Range", ""))
        if byte_range is None or not os.path.isfile(path):
            return super().send_head()
        size = os.path.getsize(path)
        start, end = int(byte_range[1]), min(int(byte_range[2] or size - 1), size - 1)
        if start >= size or end < start:
            self.send_error(416, f"range {start}-{end} of a file of {size} bytes")
            return None
        f = open(path, "rb")
        f.seek(start)
        self.send_response(206)
        self.send_header("Content-Type", self.guess_type(path))
        self.send_header("Content-Range", f"bytes {start}-{end}/{size}")
        self.send_header("Content-Length", str(end - start + 1))
        self.end_headers()
        self.range_left = end - start + 1
        return f

    def copyfile(self, source, outputfile):
        left = getattr(self, "range_left", None)
        if left is None:
            return super().copyfile(source, outputfile)
        while left > 0 and (chunk := source.read(min(1 << 16, left))):
            outputfile.write(chunk)
            left -= len(chunk)

    def end_headers(self):
        self.send_header("Accept-Ranges", "bytes")
        super().end_headers()

    def log_message(self, *args):  # a page load is ~100 requests
        pass


class _Server(ThreadingHTTPServer):
    daemon_threads = True

    def handle_error(self, request, client_address):
        """The app drops range reads it no longer needs; that is not an error."""
        if not isinstance(sys.exc_info()[1], (ConnectionError, TimeoutError)):
            super().handle_error(request, client_address)


class StudioServer:
    """Serves Foxglove Studio on host:port (port 0: any free one; host 0.0.0.0: every interface)
    from a thread, opening either a session file (served beside the app) or a live run's Foxglove
    WebSocket (`live_url`)."""

    def __init__(self, session_path=None, port=0, host="127.0.0.1", live_url=None):
        modules = studio_dir() / "node_modules"
        routes = {"/": PAGE_DIR / "index.html", "/main.js": PAGE_DIR / "main.js",
                  "/studio/": modules / "@foxglove" / "studio-base" / "assets",
                  "/react/": modules / "react" / "umd", "/react-dom/": modules / "react-dom" / "umd"}
        if session_path is not None:
            routes["/session.mcap"] = Path(session_path).resolve()
        handler = type("Handler", (_Handler,), {
            "routes": routes, "layout_json": json.dumps(legacy_layout(json.loads(maopose_layout().to_json()))).encode()})
        try:
            self.httpd = _Server((host, port), handler)
        except OSError as exc:
            raise InputError(f"Foxglove Studio: cannot serve on {host}:{port} ({exc.strerror}); "
                             "expected a free port (0: any)") from None
        self.source = live_url or str(session_path)
        self.port = self.httpd.server_address[1]
        every_interface = host in ("", "0.0.0.0", "::")
        self.host = socket.gethostname() if every_interface else host  # what a browser elsewhere reaches
        self.local_host = "127.0.0.1" if every_interface else host  # what a browser here reaches
        # the session by its path on this server: the page completes it with the address it came from
        self.data_source = (f"ds=foxglove-websocket&ds.url={quote(live_url, safe='')}" if live_url else
                            f"ds=remote-file&ds.url={quote('/session.mcap', safe='')}")
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def url(self, time_rfc3339=None, host=None):
        url = f"http://{host or self.host}:{self.port}/?{self.data_source}&layoutId={LAYOUT_ID}"
        return url + (f"&time={quote(time_rfc3339)}" if time_rfc3339 else "")

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


def rfc3339(ns):
    """ns since the epoch -> the `time=` of the app's URL."""
    seconds, rest = divmod(int(ns), 1_000_000_000)
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(seconds)) + f".{rest:09d}Z"


# The app's sidebar lists (MUI list items): the Topics tab's rows read "topic, schema, count, rate";
# the Problems tab's rows each say one problem.
_LIST_ITEMS = "[...document.querySelectorAll('li.MuiListItem-root')].map((li) => li.innerText)"


def _count(text):
    """A Topics row's message count: "3,005", or "—" before the first message of a live topic."""
    digits = text.replace(",", "")
    return int(digits) if digits.isdigit() else None


def open_in_studio(server, png=None, time_ns=None, size_px=(1600, 1000), timeout_s=120.0, wait_for=None):
    """Opens what `server` serves in Foxglove Studio in headless Chromium and waits until the app
    lists messages (of the topic `wait_for`, if given) and the 3D panel has drawn. Returns what the app shows: {"topics":
    {topic: message count, None before the first}, "problems": [text], "drawn_fraction": share of
    the 3D panel's pixels that are not its background}; saves the window to `png` if given."""
    import numpy as np
    from PIL import Image
    try:
        from playwright.sync_api import Error as BrowserError, sync_playwright
    except ImportError:
        raise InputError("--png: needs playwright (pip install 'maopose[view]' or playwright)") from None

    browser_path = os.environ.get("MAOPOSE_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    with sync_playwright() as playwright:
        try:  # WebGL on the CPU: the 3D panel needs it and a server has no GPU
            browser = playwright.chromium.launch(executable_path=browser_path, args=[
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
        except BrowserError as exc:
            raise InputError(f"Chromium: cannot start {browser_path or 'playwright’s own browser'} "
                             f"({str(exc).splitlines()[0]}); expected Debian's `chromium` package") from None
        try:
            page = browser.new_page(viewport={"width": size_px[0], "height": size_px[1]})
            errors = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(server.url(rfc3339(time_ns) if time_ns else None, host=server.local_host))
            deadline = time.monotonic() + timeout_s
            topics = {}

            def arrived():  # a file's counts come all at once; a live topic's with its first message
                return topics.get(wait_for) if wait_for else any(topics.values())

            while not arrived() and time.monotonic() < deadline:
                rows = [item.split("\n") for item in page.evaluate(_LIST_ITEMS)]
                topics = {row[0]: _count(row[2]) for row in rows if len(row) >= 3 and row[0].startswith("/")}
                page.wait_for_timeout(250)
            if not arrived():
                raise InputError(f"Foxglove Studio showed no {wait_for or 'message'} of {server.source} in "
                                 f"{timeout_s:.0f} s" + (f"; the page said: {errors[0]}" if errors else ""))
            canvas = page.locator("canvas").first
            drawn = 0.0
            while time.monotonic() < deadline:  # the panel draws once its transforms and entities are in
                rgb = np.asarray(Image.open(io.BytesIO(canvas.screenshot())).convert("RGB")).astype(np.uint32)
                colours = rgb[..., 0] << 16 | rgb[..., 1] << 8 | rgb[..., 2]  # one integer a pixel: 15x faster
                drawn_now = 1.0 - np.bincount(colours.ravel()).max() / colours.size  # the commonest: background
                if drawn_now > 0 and abs(drawn_now - drawn) < 0.1 * drawn:  # settled (a live scene moves)
                    break
                drawn = drawn_now
                page.wait_for_timeout(500)
            if png:
                page.screenshot(path=str(png))
            page.get_by_role("tab", name="Problems").click()
            page.wait_for_timeout(250)
            problems = page.evaluate(_LIST_ITEMS)
        finally:
            browser.close()
    return {"topics": topics, "problems": problems, "drawn_fraction": float(drawn)}


def disagreements(summary, shown):
    """What the app showed against what the file holds (`inspect_session`'s summary; None for a
    live run): every drawn channel listed with its message count, and no problem but the bus
    channels' encoding (msgpack, which the app does not decode; they are in the file for exact
    replay) and, for a truncated file, its missing index. [] when they agree."""
    found = []
    channels = summary["channels"] if summary else []
    raw = {c["topic"] for c in channels if c["encoding"] == "msgpack"}
    expected = {"This file is unindexed. Unindexed files may have degraded performance."} if (
        summary and "truncated" in summary) else set()  # a truncated file has no index
    for c in channels:
        if c["encoding"] != "msgpack" and shown["topics"].get(c["topic"]) != c["messages"]:
            found.append(f"{c['topic']}: the file holds {c['messages']} messages, the app listed "
                         f"{shown['topics'].get(c['topic'], 'none')}")
    for problem in shown["problems"]:
        topic = re.match(r"Error in topic (\S+) \(channel \d+\): Unsupported encoding msgpack$", problem)
        if (topic is None or topic[1] not in raw) and problem not in expected:
            found.append(f"the app reported: {problem}")
    if shown["drawn_fraction"] <= 0.0:
        found.append("the 3D panel drew nothing")
    return found
