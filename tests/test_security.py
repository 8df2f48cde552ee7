"""A bus only the rig can write to: real zenoh sessions over TLS with client certificates, and the
router's access control."""

import shutil
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from maopose.errors import InputError
from maopose.plumbing.bus import zenoh_config
from maopose.plumbing.keys import Keys
from maopose.plumbing.security import acl, identities, write_certs
from maopose.stack.processes import free_port

KEYS = Keys("secure-test")


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("certs")
    write_certs(folder, 2)
    return folder


@pytest.fixture
def router(certs):
    port = free_port()
    session = zenoh.open(zenoh_config("router", listen=f"tls/127.0.0.1:{port}", secure=str(certs), identity="router",
                                      access=acl(identities(2), KEYS)))
    yield f"tls/localhost:{port}"
    session.close()


def client(endpoint, certs, identity):
    return zenoh.open(zenoh_config("client", connect=endpoint, secure=str(certs), identity=identity))


def received_on(session, key):
    got, event = [], threading.Event()

    def on_sample(sample):
        got.append(sample.payload.to_bytes())
        event.set()
    subscriber = session.declare_subscriber(key, on_sample)
    return got, event, subscriber


def test_a_client_without_a_certificate_of_the_rig_is_refused(router, certs, tmp_path):
    stranger = zenoh.Config()
    stranger.insert_json5("mode", '"client"')
    stranger.insert_json5("connect/endpoints", f'["{router}"]')
    stranger.insert_json5("transport/link/tls/root_ca_certificate", f'"{certs / "ca.pem"}"')
    with pytest.raises(zenoh.ZError):
        zenoh.open(stranger)
    # nor one whose certificate another CA signed
    other = tmp_path / "other"
    write_certs(other, 1)
    forged = zenoh_config("client", connect=router, secure=str(other), identity="coordinator")
    forged.insert_json5("transport/link/tls/root_ca_certificate", f'"{certs / "ca.pem"}"')
    with pytest.raises(zenoh.ZError):
        zenoh.open(forged)


def test_only_the_coordinator_may_commit_and_a_dashboard_only_reads(router, certs):
    listener = client(router, certs, "world")          # the world waits for commits
    got, event, _ = received_on(listener, KEYS.commit)
    time.sleep(0.5)
    for impostor in ("fusion", "agent-1", "dashboard"):
        session = client(router, certs, impostor)
        time.sleep(0.3)
        session.put(KEYS.commit, impostor.encode())
        session.put(KEYS.pose2d(0), impostor.encode())  # nor another's 2D poses
        time.sleep(0.3)
        session.close()
    time.sleep(0.3)
    assert got == []
    coordinator = client(router, certs, "coordinator")
    time.sleep(0.3)
    coordinator.put(KEYS.commit, b"coordinator")
    assert event.wait(3) and got == [b"coordinator"]
    # agent 1 answers its own plan queries, not agent 0's; backbone-0 puts camera 0's poses only
    backbone = client(router, certs, "backbone-0")
    poses, poses_event, _ = received_on(listener, KEYS.pose2d())
    time.sleep(0.5)
    backbone.put(KEYS.pose2d(1), b"not mine")
    backbone.put(KEYS.pose2d(0), b"mine")
    assert poses_event.wait(3)
    time.sleep(0.3)
    assert poses == [b"mine"]
    for s in (listener, coordinator, backbone):
        s.close()


def test_the_acl_grants_each_process_its_own_keys():
    rules = {r["id"]: r for r in acl(identities(5), Keys("m"))["rules"]}
    assert rules["put coordinator"]["key_exprs"] == ["m/commit"]
    assert rules["answer agent-2"]["key_exprs"] == ["m/agent/2/plan"]
    assert set(rules["put agent-0-4"]["key_exprs"]) >= {"m/agent/0/ready", "m/agent/4/ready"}
    assert "m/pose2d/0" not in rules["put agent-0-4"]["key_exprs"]      # backbones apart
    with_onboard = {r["id"]: r for r in acl(identities(5), Keys("m"), onboard_backbones=True)["rules"]}
    assert "m/pose2d/3" in with_onboard["put agent-0-4"]["key_exprs"]
    assert rules["put backbone-3"]["key_exprs"] == ["m/pose2d/3", "m/feature/3"]
    assert "put dashboard" not in rules


def test_a_missing_certificate_is_one_line(certs, tmp_path):
    with pytest.raises(InputError, match="fusion.key is missing"):
        partial = tmp_path / "partial"
        shutil.copytree(certs, partial)
        (partial / "fusion.key").unlink()
        zenoh_config("client", connect="tls/localhost:1", secure=str(partial), identity="fusion")
    r = subprocess.run([sys.executable, "-m", "maopose.cli", "up", "--secure", str(tmp_path / "none"), "--frames", "2"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "not a directory" in r.stderr
    r = subprocess.run([sys.executable, "-m", "maopose.cli", "certs", str(certs)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "expected a new or empty folder" in r.stderr


@pytest.mark.slow
def test_the_rig_on_a_secure_bus_keeps_parity_with_eval(certs, tmp_path):
    folder = tmp_path / "rig"
    write_certs(folder, 5)
    r = subprocess.run([sys.executable, "-m", "maopose.cli", "up", "--secure", str(folder), "--frames", "12",
                        "--parity", "--policy", "greedy", "--summary-json", str(tmp_path / "s.json")],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "-> OK" in r.stdout and "bad messages 0" in r.stdout
