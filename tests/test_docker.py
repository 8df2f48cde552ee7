"""compose.yaml under a real Docker engine, where MAOPOSE_TEST_DOCKER=1 asks for it (`make
test-docker`; it builds the image and pulls the router's and Prometheus' images). The stack, the
recorder and Prometheus come up healthy in their containers and tick; an agent whose process dies
is restarted and plans again; Prometheus scrapes every service at the names deploy/prometheus.yml
gives and answers the dashboard; `docker compose stop` ends every container by SIGTERM, exit code
0, and the session it closed reads whole and replays exactly. deploy/compose.realtime.yaml runs the
tick's services under SCHED_FIFO (on a cgroup-v1 host, with dockerd started with
--cpu-rt-runtime=950000). Grafana is left out: its provisioning is checked by test_compose.py."""

import json
import os
import signal
import subprocess
import sys
import time

import msgpack
import pytest
import zenoh
from prometheus_client.parser import text_string_to_metric_families

from maopose.plumbing.bus import zenoh_config
from test_compose import COMPOSE, OURS, ROOT, dashboard_queries, query, scrape, targets_up

pytestmark = [pytest.mark.slow, pytest.mark.skipif(os.environ.get("MAOPOSE_TEST_DOCKER") != "1",
                                                   reason="compose.yaml under a Docker engine: `make test-docker`")]

PROJECT = "maopose-test"
SERVICES = ["router", *OURS, "prometheus"]  # every one but Grafana
PROMETHEUS_PORT = 9090


def compose(*args, env, project=PROJECT, timeout=900):
    done = subprocess.run(["docker", "compose", "-p", project, *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout)
    assert done.returncode == 0, f"docker compose {' '.join(args)}: {done.stderr[-3000:]}"
    return done.stdout


def containers(env):
    """Each service's container state: {service: {"State": ..., "Health": ..., "ExitCode": ...}}."""
    out = compose("ps", "--all", "--format", "json", env=env)
    rows = json.loads(out) if out.lstrip().startswith("[") else [json.loads(line) for line in out.splitlines() if line]
    return {r["Service"]: r for r in rows}


def inspect(container, template):
    return subprocess.run(["docker", "inspect", "-f", template, container], capture_output=True, text=True,
                          check=True).stdout.strip()


def counter(port, name, **labels):
    return next(s.value for f in text_string_to_metric_families(scrape(port)) for s in f.samples
                if s.name == name and labels.items() <= s.labels.items())


def ticks(port):
    return counter(port, "maopose_ticks_total")


def maopose(*args):
    done = subprocess.run([sys.executable, "-m", "maopose.cli", *args], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


COORDINATOR_PORT = int(COMPOSE["services"]["coordinator"]["ports"][0].split(":")[0])


def coordinator_ticks(env, project, timeout=60):
    """The coordinator's tick count once it ticks (its logs in the failure where it does not)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if count := ticks(COORDINATOR_PORT):
                return count
        except (OSError, StopIteration):
            pass
        time.sleep(1)
    pytest.fail("the coordinator does not tick: " + compose("logs", "--tail", "5", env=env, project=project)[-2000:])


@pytest.fixture(scope="module")
def image():
    """The environment our services' image is built for (one image for all of them)."""
    info = subprocess.run(["docker", "info", "--format", "{{.ServerVersion}}"], capture_output=True, text=True)
    if info.returncode != 0:
        pytest.fail(f"MAOPOSE_TEST_DOCKER=1 but no Docker engine answers: {info.stderr.strip()[:300]}")
    env = {**os.environ, "MAOPOSE_IMAGE": "maopose:test"}
    compose("build", "world", env=env)
    return env


def test_the_realtime_override_runs_the_tick_services_under_sched_fifo(image):
    """It runs first: its stack publishes the host ports the module's stack takes after it."""
    project, files = f"{PROJECT}-realtime", ["-f", "compose.yaml", "-f", "deploy/compose.realtime.yaml"]
    try:
        compose(*files, "up", "--detach", "--no-build", env=image, project=project)
        coordinator_ticks(image, project)
        for name in [n for n in OURS if n != "recorder"]:  # the recorder's profile is not started
            policy = compose(*files, "exec", "-T", name, "python", "-c", "import os; print(os.sched_getscheduler(1))",
                             env=image, project=project)
            assert int(policy) == (os.SCHED_OTHER if name == "fusion" else os.SCHED_FIFO), (name, policy)
    finally:
        compose(*files, "down", "--timeout", "15", env=image, project=project)


@pytest.fixture(scope="module")
def docker_stack(image, tmp_path_factory):
    sessions = tmp_path_factory.mktemp("sessions")
    env = {**image, "MAOPOSE_SESSIONS": str(sessions)}
    try:
        compose("up", "--detach", "--no-build", *SERVICES, env=env)
        yield {"env": env, "sessions": sessions}
    finally:
        compose("down", "--timeout", "15", env=env)


def test_every_container_comes_up_healthy_and_the_stack_ticks(docker_stack):
    env = docker_stack["env"]
    deadline = time.monotonic() + 120
    while True:
        state = containers(env)
        unhealthy = {n: (s["State"], s.get("Health")) for n, s in state.items()
                     if s["State"] != "running" or (n != "router" and s.get("Health") != "healthy")}
        if not unhealthy or time.monotonic() > deadline:
            break
        time.sleep(2)
    assert set(state) == set(SERVICES) and not unhealthy, unhealthy
    first, t0 = coordinator_ticks(env, PROJECT), time.monotonic()
    time.sleep(5)
    rate = (coordinator_ticks(env, PROJECT) - first) / (time.monotonic() - t0)
    assert 5 < rate < 15, rate  # the 10 Hz clock (a loose bound: not a benchmark)


def test_an_agent_that_crashes_is_restarted_and_plans_again(docker_stack):
    """Its process killed from the host, as a crash ends it (`docker kill` would count as stopped by
    hand, which `restart: unless-stopped` leaves stopped)."""
    if os.geteuid() != 0:
        pytest.skip("killing a container's process from the host needs root")
    container = f"{PROJECT}-agent-2-1"
    os.kill(int(inspect(container, "{{.State.Pid}}")), signal.SIGKILL)
    time.sleep(5)  # measured: restarted 0.5 s after the kill, and planning again 0.6 s later
    assert inspect(container, "{{.RestartCount}} {{.State.Status}}") == "1 running"
    # back in the Consensus: its camera no longer holds (the 10 Hz tick went on throughout)
    held = counter(COORDINATOR_PORT, "maopose_agent_fallback_total", agent="2")
    time.sleep(3)
    assert counter(COORDINATOR_PORT, "maopose_agent_fallback_total", agent="2") == held
    assert held >= 1  # it was missed while it was away


def test_prometheus_in_its_container_scrapes_every_service_by_its_compose_name(docker_stack):
    # a bad message through the router's published port, so that the bad-message panel has a series
    with zenoh.open(zenoh_config("client", connect="tcp/127.0.0.1:7447")) as session:
        session.put("maopose/commit", msgpack.packb({"v": 99}))
    up = targets_up(PROMETHEUS_PORT, len(OURS))
    assert sorted(up) == sorted(f"{name}:9100" for name in OURS) and set(up.values()) == {"1"}, up
    time.sleep(12)  # rates need a few scrapes
    for expr in dashboard_queries():
        answer = query(PROMETHEUS_PORT, expr.replace("$__rate_interval", "10s"))
        assert answer["status"] == "success", (expr, answer)
        assert answer["data"]["result"], f"no series for the dashboard query {expr}"


def test_stop_ends_every_container_by_sigterm_and_the_session_replays_exactly(docker_stack):
    env = docker_stack["env"]
    compose("stop", "--timeout", "15", env=env)
    state = containers(env)
    # 137 would be the SIGKILL that follows a SIGTERM left unanswered
    assert {n: s["ExitCode"] for n, s in state.items() if s["ExitCode"] != 0} == {}
    [session] = docker_stack["sessions"].glob("session-*.mcap")
    summary = maopose("inspect", str(session), "--json")
    # the one bad message is the test's own, on maopose/commit
    assert summary["complete_ticks"] >= 100 and summary["bad_messages"] == 1, summary
    replayed = maopose("replay", "--fusion-only", str(session), "--json")
    assert replayed["ticks"] >= summary["complete_ticks"] and replayed["max_abs_diff_mm"] == 0.0, replayed
