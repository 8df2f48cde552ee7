"""Sessions on disk: a real stack recorded to a real MCAP file, read back, inspected, replayed onto
zenoh and fused again; the live Foxglove server; bad files; a recorder killed, and one whose disk fills."""

import importlib.util
import json
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
import zenoh
from websockets.sync.client import connect

from maopose.plumbing.bus import zenoh_config
from maopose.errors import InputError
from maopose.record.inspect import inspect_session
from maopose.record.replay import fusion_only
from maopose.record.scene import drawn_topics
from maopose.record.session import Session
from maopose.record.studio import StudioServer, disagreements, open_in_studio, studio_dir
from maopose.stack import StackOptions, free_port, run

pytestmark = pytest.mark.slow  # real services, a real bus: make test-fast leaves these out

FRAMES = 30
ROOT = Path(__file__).resolve().parents[1]
DRAWN = {"/pose3d": "foxglove.SceneUpdate", "/truth": "foxglove.SceneUpdate", "/dome": "foxglove.SceneUpdate",
         "/cameras": "foxglove.SceneUpdate", "/tf": "foxglove.FrameTransform",
         "/camera_0/keypoints": "foxglove.ImageAnnotations", "/camera_0/calibration": "foxglove.CameraCalibration"}


def watch_live(port, seen):
    """A Foxglove client: collect the advertised channels, subscribe to /pose3d, wait for data."""
    for _ in range(100):
        try:
            ws = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=2)
            break
        except OSError:
            time.sleep(0.2)
    with ws:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and "data" not in seen:
            try:  # channels are advertised at once, data comes from the first tick (seconds away)
                message = ws.recv(timeout=1)
            except TimeoutError:
                continue
            if isinstance(message, bytes):
                seen["data"] = message[0]  # opcode 1: message data
                continue
            message = json.loads(message)
            if message["op"] == "advertise":
                for channel in message["channels"]:
                    seen.setdefault("topics", {})[channel["topic"]] = channel["schemaName"]
                    if channel["topic"] == "/pose3d":
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": channel["id"]}]}))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("session") / "run.mcap"
    live = {}
    port = free_port()

    def started(stack, monitor):
        threading.Thread(target=watch_live, args=(port, live), daemon=True).start()

    summary, _ = run(StackOptions(frames=FRAMES, record=str(path), live=True, live_port=port), on_start=started)
    return path, summary, live


def test_the_file_holds_every_message_of_every_tick(recorded):
    path, summary, _ = recorded
    s = inspect_session(path)
    assert s["ticks"] == FRAMES and s["complete_ticks"] == FRAMES and s["missing_messages"] == {}
    channels = {c["topic"]: c for c in s["channels"]}
    for cam in range(5):
        for kind in ("frame", "pose2d", "feature"):
            c = channels[f"maopose/{kind}/{cam}"]
            assert (c["schema"], c["encoding"], c["messages"]) == (f"maopose.{kind}", "msgpack", FRAMES)
    for topic, schema_name in DRAWN.items():
        assert channels[topic]["schema"] == schema_name and channels[topic]["encoding"] == "protobuf"
    assert s["mpjpe_mm"] == pytest.approx(summary["mpjpe_mm"], abs=1e-9)
    assert (s["deadline_misses"], s["fallbacks"]) == (summary["deadline_misses"], summary["fallbacks"])
    assert {k: s["latency_ms"][k] for k in ("capture_to_commit", "consensus")} == \
        {k: summary["latency_ms"][k] for k in ("capture_to_commit", "consensus")}
    assert s["metadata"]["scene"] == "mafia" and s["metadata"]["cameras"] == "5"


def foxglove_decoder(schema):
    """The message class a Foxglove viewer builds from a channel's protobuf schema (a FileDescriptorSet)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def test_the_drawn_channels_decode_with_their_schemas_into_skeletons_cameras_and_the_dome(recorded):
    path, _, _ = recorded
    session = Session(path)
    last = {m.topic: m for m in session.messages()}  # the last message of each channel
    decode = {name: foxglove_decoder(s) for name, s in session.schemas.items() if s.encoding == "protobuf"}
    pose3d = decode["foxglove.SceneUpdate"].FromString(last["/pose3d"].data)
    assert len(pose3d.entities) == 7  # mafia's seven people, each a skeleton
    assert all(len(e.spheres) >= 10 and len(e.lines[0].points) >= 2 and e.frame_id == "dome" for e in pose3d.entities)
    dome = decode["foxglove.SceneUpdate"].FromString(last["/dome"].data)
    assert len(dome.entities[0].spheres) == 31  # every HD viewpoint
    frames = {decode["foxglove.FrameTransform"].FromString(m.data).child_frame_id
              for m in session.messages() if m.topic == "/tf"}
    assert frames == {"dome"} | {f"camera_{i}" for i in range(5)}
    cameras = decode["foxglove.SceneUpdate"].FromString(last["/cameras"].data)
    # every camera's frustum in each update: a player that seeks shows the last one only
    assert [e.id for e in cameras.entities] == [f"camera_{i}" for i in range(5)]
    assert all(e.frame_locked and len(e.lines[0].points) == 16 for e in cameras.entities)
    keypoints = decode["foxglove.ImageAnnotations"].FromString(last["/camera_0/keypoints"].data)
    calibration = decode["foxglove.CameraCalibration"].FromString(last["/camera_0/calibration"].data)
    assert calibration.width == 1920 and len(keypoints.points) > 0
    inside = [0 <= p.x <= 1920 and 0 <= p.y <= 1080 for a in keypoints.points for p in a.points]
    assert sum(inside) >= 0.9 * len(inside)  # pixels of the image (detector noise may step over its edge)


FOXGLOVE_DECODE = Path(__file__).resolve().parents[1] / "deploy" / "foxglove" / "decode"
FOXGLOVE_MODULES = Path(__file__).resolve().parents[1] / ".venv" / "opt" / "foxglove-decode" / "node_modules"


def test_the_session_reads_with_the_javascript_libraries_of_the_foxglove_app(recorded):
    path, _, _ = recorded
    node = shutil.which("node")
    if node is None or not FOXGLOVE_MODULES.is_dir():
        pytest.skip("needs node and the npm packages `make test` installs from deploy/foxglove/decode")
    out = subprocess.run([node, str(FOXGLOVE_DECODE / "decode.js"), str(path)], capture_output=True, text=True,
                         timeout=120, env={**os.environ, "NODE_PATH": str(FOXGLOVE_MODULES)})
    assert out.returncode == 0, out.stderr
    topics = json.loads(out.stdout)
    python_view = {c["topic"]: (c["schema"], c["encoding"], c["messages"]) for c in inspect_session(path)["channels"]}
    assert {t: (v["schema"], v["encoding"], v["messages"]) for t, v in topics.items()} == python_view
    assert topics["/pose3d"]["lines"] >= 7 * (FRAMES - 1) and topics["/pose3d"]["spheres"] >= 10 * 7 * (FRAMES - 1)
    assert topics["/cameras"]["lines"] >= 5 * FRAMES            # a frustum per camera per tick
    assert topics["/dome"]["spheres"] >= 31                     # every HD viewpoint
    assert topics["/tf"]["child_frames"] == [f"camera_{i}" for i in range(5)] + ["dome"]
    assert all(topics[f"/camera_{i}/keypoints"]["points"] > 0 for i in range(5))


def test_fusion_on_the_recorded_2d_poses_gives_the_recorded_3d_poses(recorded):
    path, _, _ = recorded
    assert fusion_only(path) == {"ticks": FRAMES, "max_abs_diff_mm": 0.0, "bad_messages": 0}
    out = subprocess.run([sys.executable, "-m", "maopose.cli", "replay", "--fusion-only", str(path), "--json"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["max_abs_diff_mm"] == 0.0


def test_inspect_renders_a_tick_and_refuses_one_the_session_does_not_hold(recorded, tmp_path, capsys):
    from maopose.cli import main
    path = recorded[0]
    assert main(["inspect", str(path), "--render", str(tmp_path / "tick.png")]) == 0
    assert f"drew tick {FRAMES // 2} to" in capsys.readouterr().err  # the middle one
    assert (tmp_path / "tick.png").stat().st_size > 20_000
    assert main(["inspect", str(path), "--render", str(tmp_path / "late.png"), "--tick", "999"]) == 2
    assert f"--tick 999: {path} has ticks 0-{FRAMES - 1} to draw" in capsys.readouterr().err
    assert main(["inspect", str(path), "--render", "/nonexistent/tick.png"]) == 2
    assert "--render /nonexistent/tick.png: /nonexistent is not a writable directory" in capsys.readouterr().err


def test_replay_puts_every_message_back_on_the_bus_in_order_and_on_time(recorded, tmp_path):
    path, _, _ = recorded
    raw = [m for m in Session(path).messages() if m.encoding == "msgpack"]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config("router", listen=endpoint))
    got = []
    sub = router.declare_subscriber("maopose/**", lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
    try:
        time.sleep(0.5)
        out = subprocess.run([sys.executable, "-m", "maopose.cli", "replay", str(path), "--speed", "4", "--json",
                              "--mode", "peer", "--connect", endpoint], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        time.sleep(1.0)
    finally:
        sub.undeclare()
        router.close()
    result = json.loads(out.stdout)
    assert result["messages"] == len(raw)
    assert result["wall_s"] >= result["recorded_s"] / 4 * 0.95  # spaced as recorded, never faster
    for key in {m.topic for m in raw}:  # byte-exact and in order on every key
        assert [p for k, p in got if k == key] == [m.data for m in raw if m.topic == key]


def bundle_or_skip():
    try:
        studio_dir()
    except InputError as exc:
        pytest.skip(f"needs the Foxglove Studio bundle `make test` installs with npm: {exc}")


def studio_or_skip():
    bundle_or_skip()
    if importlib.util.find_spec("playwright") is None:
        pytest.skip("needs playwright (the dev extras)")
    if not (shutil.which("chromium") or shutil.which("chromium-browser")):
        pytest.skip("needs chromium (`make test` installs Debian's where it runs as root)")


def test_foxglove_studio_opens_the_session_and_draws_it(recorded, tmp_path):
    """The app itself, in a browser: it lists every drawn channel with the file's message count,
    reports nothing but the raw bus channels it does not decode, and its 3D panel draws."""
    studio_or_skip()
    path, _, _ = recorded
    summary = inspect_session(path)
    with StudioServer(path, port=0) as server:
        shown = open_in_studio(server, tmp_path / "studio.png", summary["start_ns"] + int(summary["duration_s"] * 5e8))
    assert disagreements(summary, shown) == []
    assert set(DRAWN) <= set(shown["topics"])
    raw = [c for c in summary["channels"] if c["encoding"] == "msgpack"]
    assert len(shown["problems"]) == len(raw)
    assert shown["drawn_fraction"] > 0.01  # skeletons, frusta and viewpoints over the background
    assert (tmp_path / "studio.png").stat().st_size > 50_000


def test_foxglove_studio_shows_a_live_run(tmp_path):
    """`maopose up --live` watched in the app while it runs: skeletons arrive and are drawn."""
    studio_or_skip()
    port, shown, failed = free_port(), {}, []

    def watch(stack, monitor):
        def look():
            try:  # sized for a loaded 2-core machine: Chromium alone takes tens of seconds there
                with StudioServer(live_url=f"ws://127.0.0.1:{port}") as server:
                    shown.update(open_in_studio(server, tmp_path / "live.png", timeout_s=180, wait_for="/pose3d"))
            except Exception as exc:  # the test's own failure says why, not a KeyError after it
                failed.append(exc)
            finally:
                stop.set()
        threading.Thread(target=look, daemon=True).start()

    stop = threading.Event()
    summary, _ = run(StackOptions(policy="random", seconds=300, live=True, live_port=port), stop=stop, on_start=watch)
    assert not failed, f"opening the live run in Foxglove Studio failed: {failed[0]!r}" if failed else ""
    assert shown["topics"]["/pose3d"] > 0 and shown["topics"]["/stats"] > 0
    assert set(DRAWN) <= set(shown["topics"])
    assert shown["problems"] == [] and disagreements(None, shown) == []
    assert shown["drawn_fraction"] > 0.01


def test_up_view_serves_foxglove_studio_on_its_live_view():
    """`maopose up --view`: the live server, and the app pointed at it, from the one command."""
    bundle_or_skip()
    view_port, live_port = free_port(), free_port()
    up = subprocess.Popen([sys.executable, "-m", "maopose.cli", "up", "--policy", "random", "--frames", "40",
                           "--view", "--view-port", str(view_port), "--live-port", str(live_port)],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    url = ""
    try:
        for line in up.stderr:
            if line.startswith("Foxglove Studio on the live view: "):
                url = line.split(": ", 1)[1].strip()
                break
        assert f"ds.url=ws%3A%2F%2F127.0.0.1%3A{live_port}" in url and f":{view_port}/" in url
        with urllib.request.urlopen(url) as reply:
            assert b"studio/index.js" in reply.read()
        with connect(f"ws://127.0.0.1:{live_port}", subprotocols=["foxglove.sdk.v1"], open_timeout=5) as ws:
            assert json.loads(ws.recv(timeout=5))["op"] == "serverInfo"  # --view turned --live on
    finally:
        out, _ = up.communicate(timeout=120)
    assert up.returncode == 0 and "40 ticks" in out


def test_the_comparison_with_the_app_finds_what_the_app_got_wrong(recorded):
    summary = inspect_session(recorded[0])
    drawn = {c["topic"]: c["messages"] for c in summary["channels"] if c["encoding"] != "msgpack"}
    raw = [f"Error in topic {c['topic']} (channel 1): Unsupported encoding msgpack"
           for c in summary["channels"] if c["encoding"] == "msgpack"]
    good = {"topics": drawn, "problems": raw, "drawn_fraction": 0.05}
    assert disagreements(summary, good) == []
    assert disagreements(summary, {**good, "topics": {**drawn, "/pose3d": drawn["/pose3d"] - 1}}) == [
        f"/pose3d: the file holds {drawn['/pose3d']} messages, the app listed {drawn['/pose3d'] - 1}"]
    broken = "Error in topic /cameras (channel 7): Failed to parse schema"
    assert disagreements(summary, {**good, "problems": raw + [broken]}) == [f"the app reported: {broken}"]
    assert disagreements(summary, {**good, "drawn_fraction": 0.0}) == ["the 3D panel drew nothing"]


def test_the_studio_server_answers_byte_ranges_and_serves_the_layout(recorded):
    """Foxglove reads a remote MCAP file by ranges; the layout is today's, in Studio 1.48's form."""
    path, _, _ = recorded
    bundle_or_skip()
    server = StudioServer(path, port=0)
    data = path.read_bytes()
    with server:
        ranged = urllib.request.Request(f"http://127.0.0.1:{server.port}/session.mcap", headers={"Range": "bytes=8-1031"})
        with urllib.request.urlopen(ranged) as reply:
            assert reply.status == 206 and reply.headers["Content-Range"] == f"bytes 8-1031/{len(data)}"
            assert reply.read() == data[8:1032]
        with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/layout.json") as reply:
            layout = json.load(reply)
        with pytest.raises(urllib.error.HTTPError):  # nothing outside the served folders
            urllib.request.urlopen(f"http://127.0.0.1:{server.port}/studio/../../../../etc/passwd")
        with pytest.raises(InputError, match="Address already in use"):  # one line, not a traceback
            StudioServer(path, port=server.port)
    three_d, plot = layout["configById"]["3D!0"], layout["configById"]["Plot!1"]
    assert layout["layout"]["first"] == "3D!0" and layout["layout"]["second"] == "Plot!1"
    assert all(three_d["topics"][t]["visible"] for t in ("/pose3d", "/truth", "/cameras", "/dome"))
    assert [p["value"] for p in plot["paths"]] == ["/stats.mpjpe_mm", "/stats.capture_to_commit_ms"]


def test_the_live_view_serves_the_drawn_channels(recorded):
    path, _, live = recorded
    assert live.get("data") == 1, live
    for topic, schema_name in DRAWN.items():
        assert live["topics"].get(topic) == schema_name
    # advertised from the start: every channel the recording draws, with the same schema
    drawn = {m.topic: m.schema for m in Session(path).messages() if m.encoding == "protobuf"}
    assert {t: kind.get_schema().name for t, kind in drawn_topics(5)} == drawn == {
        t: live["topics"][t] for t in drawn}
    assert live["topics"]["/stats"] == "maopose.stats"  # the per-tick figures, for Plot panels


@pytest.mark.parametrize("damage", ["empty", "not-mcap", "truncated"])
def test_bad_files_are_refused_with_what_is_wrong(recorded, tmp_path, damage):
    path, _, _ = recorded
    bad = tmp_path / f"{damage}.mcap"
    data = path.read_bytes()
    bad.write_bytes({"empty": b"", "not-mcap": b"PK\x03\x04 a zip, not a session" * 10,
                     "truncated": data[:len(data) // 2]}[damage])
    expected = {"empty": "empty file", "not-mcap": "not an MCAP file", "truncated": "truncated"}[damage]
    commands = [["inspect", str(bad)], ["replay", str(bad), "--as-fast-as-possible"], ["replay", "--fusion-only", str(bad)]]
    if damage != "truncated":  # `view` shows a truncated file (below)
        commands.append(["view", str(bad), "--port", "0"])
    for command in commands:
        out = subprocess.run([sys.executable, "-m", "maopose.cli", *command], capture_output=True, text=True,
                             timeout=60)
        assert out.returncode == 2, out
        assert out.stdout == "" and len(out.stderr.strip().splitlines()) == 1 and expected in out.stderr
        if damage == "truncated":
            assert " messages" in out.stderr  # how much could be read


def test_view_serves_a_truncated_session_with_a_warning(recorded, tmp_path):
    """A killed recorder's file is still worth looking at: `maopose view` says how far it reads and
    serves it; Ctrl-C (SIGINT) or SIGTERM ends it cleanly."""
    path, _, _ = recorded
    bundle_or_skip()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:path.stat().st_size // 2])
    whole = inspect_session(cut, truncated_ok=True)
    assert "truncated" in whole and whole["messages"] == len(Session(cut).read_all()[0]) > 0
    view = subprocess.Popen([sys.executable, "-m", "maopose.cli", "view", str(cut), "--port", "0", "--host", "0.0.0.0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = re.search(r"http://\S+", view.stdout.readline())[0]
        assert "ds.url=%2Fsession.mcap" in url  # on every interface: the page completes the address
        url = re.sub(r"//[^/]+:", "//127.0.0.1:", url)
        with urllib.request.urlopen(url) as reply:
            assert b"studio/index.js" in reply.read()
        with urllib.request.urlopen(url.split("?")[0] + "session.mcap") as reply:
            assert reply.read() == cut.read_bytes()
    finally:
        view.send_signal(signal.SIGTERM)
        assert view.wait(10) == 0
    warning = view.stderr.read()
    assert warning.startswith("maopose: warning:") and "truncated" in warning and " messages" in warning


def limit_file_size(max_bytes):
    def apply():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG, as on a full disk
        resource.setrlimit(resource.RLIMIT_FSIZE, (max_bytes, max_bytes))
    return apply


def test_a_killed_recorder_leaves_a_readable_file_and_a_full_disk_stops_only_the_recording(tmp_path):
    killed, full = tmp_path / "killed.mcap", tmp_path / "full.mcap"
    report = {}

    def faults(stack, monitor):
        stack.spawn("recorder", "recorder", stack.scene_args() + ["--out", str(killed)])
        argv = [sys.executable, "-m", "services.recorder", *stack.bus_args("recorder-full", "recorder"),
                *stack.scene_args(), "--out", str(full)]
        log = open(tmp_path / "recorder-full.log", "wb")
        full_proc = subprocess.Popen(argv + ["--chunk-size-kb", "64"], stdout=log, stderr=subprocess.STDOUT,
                                     preexec_fn=limit_file_size(300_000), cwd=ROOT)
        while monitor.ticks() < 40:
            time.sleep(0.1)
        stack.kill("recorder")  # SIGKILL mid-run
        at_kill = monitor.ticks()
        while monitor.ticks() < at_kill + 20:
            time.sleep(0.1)
        report["full_alive"] = full_proc.poll() is None
        report["full_metrics"] = stack.scrape("recorder-full")
        full_proc.terminate()
        full_proc.wait(10)
        log.close()
        stop.set()

    stop = threading.Event()
    summary, _ = run(StackOptions(policy="random", rate=10), stop=stop, on_start=faults)
    assert summary["ticks"] >= 60  # the stack went on through both faults
    messages, error = Session(killed).read_all()
    assert error is not None and "truncated" in str(error) and len(messages) > 100
    out = subprocess.run([sys.executable, "-m", "maopose.cli", "inspect", str(killed)], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 2 and "truncated" in out.stderr and " messages" in out.stderr

    assert report["full_alive"], "the recorder whose disk filled must keep running"
    assert "maopose_recorder_recording 0.0" in report["full_metrics"]
    log = (tmp_path / "recorder-full.log").read_text()
    assert log.count("recording stopped:") == 1 and "File too large" in log
    assert full.stat().st_size <= 300_000
    messages, error = Session(full).read_all()
    assert error is not None and len(messages) > 0  # complete chunks before the failure are readable


def test_the_shipped_foxglove_layout_is_the_generated_one_and_names_recorded_topics(recorded):
    from maopose.record.layout import maopose_layout
    shipped = (ROOT / "deploy/foxglove/maopose-layout.json").read_text()
    assert json.loads(shipped) == json.loads(maopose_layout().to_json())
    recorded_topics = {c["topic"] for c in inspect_session(recorded[0])["channels"]}
    named = set(re.findall(r'"(/[a-z0-9_/]+)', shipped)) - {"/refined"}   # maopose refine's, not a run's
    assert {t.split(".")[0] for t in named} <= recorded_topics
