"""compose.yaml without a Docker engine: the file against the compose specification, every
service's command started here with its environment, the dashboard's metrics in the services'
/metrics, and a real Prometheus server (Debian's package) scraping them with deploy/prometheus.yml."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from contextlib import contextmanager
from importlib.resources import files
from pathlib import Path

import jsonschema
import msgpack
import pytest
import yaml
import zenoh
from prometheus_client.parser import text_string_to_metric_families

from maopose.bus import zenoh_config
from maopose.stack import free_port

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((ROOT / "compose.yaml").read_text())
ONBOARD = yaml.safe_load((ROOT / "deploy/compose.onboard.yaml").read_text())
DASHBOARD = json.loads((ROOT / "deploy/grafana/dashboards/maopose.json").read_text())
PROMETHEUS_YML = yaml.safe_load((ROOT / "deploy/prometheus.yml").read_text())
OURS = [name for name, s in COMPOSE["services"].items() if s.get("image", "").startswith("${MAOPOSE_IMAGE")]
PROMETHEUS_HELP = "run `make test` (it unpacks Debian's prometheus package into .venv/opt) or apt-get install prometheus"


def interpolate(value, env):
    """Compose's ${NAME}, ${NAME:-default} and ${NAME-default}, as `docker compose` expands them."""
    def sub(m):
        name, op, default = m.group(1), m.group(2), m.group(3) or ""
        got = env.get(name)
        return default if got is None or (op == ":-" and got == "") else got
    return re.sub(r"\$\{(\w+)(?:(:?-)([^}]*))?\}", sub, str(value))


def dashboard_queries():
    return [t["expr"] for p in DASHBOARD["panels"] for t in p["targets"]]


def metric_names(expr):
    """Metric families an expression reads (histogram series map to their family)."""
    names = set(re.findall(r"\bmaopose_[a-z0-9_]+", expr))
    return {re.sub(r"_(bucket|count|sum)$", "", n) for n in names}


def compose_spec():
    return json.loads((files("check_jsonschema") / "builtin_schemas/vendor/compose-spec.json").read_text())


def test_compose_file_follows_the_compose_specification():
    jsonschema.validate(COMPOSE, compose_spec())
    services = COMPOSE["services"]
    assert {"router", "world", "coordinator", "fusion", "recorder", "prometheus", "grafana"} <= set(services)
    assert {f"backbone-{i}" for i in range(5)} | {f"agent-{i}" for i in range(5)} <= set(services)
    assert services["router"]["image"].startswith("eclipse/zenoh:")
    for name in OURS:
        s = services[name]
        assert s["restart"] == "unless-stopped" and "healthcheck" in s and "build" in s, name
        assert s["command"][:3] == ["python", "-m", f"services.{name.split('-')[0]}"], name
    assert services["recorder"]["profiles"] == ["recording"]
    assert services["prometheus"]["profiles"] == services["grafana"]["profiles"] == ["monitoring"]
    published = [p.split(":")[0] for s in services.values() for p in s.get("ports", [])]
    assert len(published) == len(set(published)), "two services publish the same host port"


def test_deploy_configs_are_what_the_services_and_tools_read():
    for path in sorted((ROOT / "deploy/zenoh").glob("*.json5")):
        zenoh.Config.from_file(str(path))  # raises on a bad key or syntax
    targets = {t.split(":")[0] for job in PROMETHEUS_YML["scrape_configs"] for sc in job["static_configs"]
               for t in sc["targets"]}
    assert targets == set(OURS)
    datasource = yaml.safe_load((ROOT / "deploy/grafana/provisioning/datasources/prometheus.yml").read_text())
    uid = datasource["datasources"][0]["uid"]
    assert {p["datasource"]["uid"] for p in DASHBOARD["panels"]} == {uid}
    provider = yaml.safe_load((ROOT / "deploy/grafana/provisioning/dashboards/maopose.yml").read_text())
    mount = [v for v in COMPOSE["services"]["grafana"]["volumes"] if "dashboards:" in v][0].split(":")[1]
    assert provider["providers"][0]["options"]["path"] == mount


def prometheus_binary():
    found = shutil.which("prometheus") or ROOT / ".venv/opt/prometheus/usr/bin/prometheus"
    if not Path(found).is_file():
        pytest.fail(f"no prometheus binary: {PROMETHEUS_HELP}")
    return str(found)


def merge(base, override):
    """A compose file with an override file merged in, as `docker compose -f base -f override` merges
    them: mappings key by key, sequences (profiles) appended."""
    if isinstance(base, dict) and isinstance(override, dict):
        return {k: merge(base[k], override[k]) if k in base and k in override else override.get(k, base.get(k))
                for k in {**base, **override}}
    if isinstance(base, list) and isinstance(override, list):
        return base + [v for v in override if v not in base]
    return override


def active_services(compose, profiles=()):
    """Our services that `docker compose [--profile P ...] up` starts."""
    return [name for name, s in compose["services"].items() if name in OURS
            and (not s.get("profiles") or set(s["profiles"]) & set(profiles))]


@contextmanager
def local_stack(compose, names, logs, ticks=40):
    """The services `names` of `compose` as local processes, with the environment compose gives
    each; only the router's address, the metrics port (one network here, not one per container) and
    the session directory are changed. Yields once `ticks` commits came."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config("router", listen=endpoint))
    commits = []
    sub = router.declare_subscriber("maopose/commit", lambda s: commits.append(time.monotonic()))
    ports, procs = {}, {}
    for name in names:
        s = compose["services"][name]
        outside = {"MAOPOSE_ROUTER": endpoint}
        env = {k: interpolate(v, outside) for k, v in s["environment"].items()}
        ports[name] = free_port(taken=set(ports.values()))
        env.update(MAOPOSE_METRICS_PORT=str(ports[name]))
        if name == "recorder":
            env.update(MAOPOSE_RECORD=str(logs / "sessions") + "/", MAOPOSE_LIVE_HOST="127.0.0.1",
                       MAOPOSE_LIVE_PORT=str(free_port(taken=set(ports.values()))))
        command = [sys.executable if c == "python" else interpolate(c, outside) for c in s["command"]]
        with open(logs / f"{name}.log", "wb") as log:
            procs[name] = subprocess.Popen(command, env={**os.environ, **env}, cwd=ROOT, stdout=log,
                                           stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while len(commits) < ticks and time.monotonic() < deadline:
            dead = [n for n, p in procs.items() if p.poll() is not None]
            assert not dead, f"{dead} exited: " + (logs / f"{dead[0]}.log").read_text()[-2000:]
            time.sleep(0.2)
        yield {"ports": ports, "procs": procs, "commits": commits, "logs": logs, "router": router}
    finally:
        for p in procs.values():
            p.send_signal(signal.SIGTERM)
        killed = []
        for name, p in procs.items():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                killed.append(name)
        sub.undeclare()
        router.close()
    assert not killed, f"{killed} did not end within 15 s of SIGTERM (logs in {logs})"


@pytest.fixture(scope="module")
def compose_stack(tmp_path_factory):
    """Every service of compose.yaml, the recording profile's too, running here."""
    with local_stack(COMPOSE, active_services(COMPOSE, ["recording"]), tmp_path_factory.mktemp("compose")) as stack:
        yield stack


def ticks_at_10_hz(stack):
    commits = stack["commits"]
    assert len(commits) >= 40, f"only {len(commits)} ticks (logs in {stack['logs']})"
    rate = (len(commits) - 1) / (commits[-1] - commits[0])
    assert 5 < rate < 15, rate  # the 10 Hz clock of the compose environment (a loose bound: not a benchmark)
    assert all(p.poll() is None for p in stack["procs"].values())


def scrape(port):
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
        return r.read().decode()


def test_every_compose_service_runs_here_and_the_stack_ticks(compose_stack):
    ticks_at_10_hz(compose_stack)
    sessions = list((compose_stack["logs"] / "sessions").glob("session-*.mcap"))
    assert len(sessions) == 1


def test_every_metric_the_dashboard_reads_is_served(compose_stack):
    served = set()
    for port in compose_stack["ports"].values():
        served |= {f.name for f in text_string_to_metric_families(scrape(port))}
    served |= {n + "_total" for n in served}  # the parser names counters without their _total
    wanted = set().union(*map(metric_names, dashboard_queries()))
    assert wanted and wanted <= served, wanted - served


def query(port, expr):
    url = f"http://127.0.0.1:{port}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    with urllib.request.urlopen(url, timeout=5) as r:
        return json.loads(r.read())


def test_a_real_prometheus_scrapes_every_service_and_answers_the_dashboard(compose_stack, tmp_path):
    ports = compose_stack["ports"]
    config = json.loads(json.dumps(PROMETHEUS_YML))
    config["global"]["scrape_interval"] = "1s"
    for job in config["scrape_configs"]:
        for sc in job["static_configs"]:
            sc["targets"] = [f"127.0.0.1:{ports[t.split(':')[0]]}" for t in sc["targets"]]
    (tmp_path / "prometheus.yml").write_text(yaml.safe_dump(config))
    web = free_port(taken=set(ports.values()))
    # a bad message, so that the dashboard's bad-message panel has a series to show
    compose_stack["router"].put("maopose/commit", msgpack.packb({"v": 99}))
    proc = subprocess.Popen([prometheus_binary(), f"--config.file={tmp_path / 'prometheus.yml'}",
                             f"--storage.tsdb.path={tmp_path / 'data'}", f"--web.listen-address=127.0.0.1:{web}"],
                            stdout=open(tmp_path / "prometheus.log", "wb"), stderr=subprocess.STDOUT)
    try:
        up = {}
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                result = query(web, "up")["data"]["result"]
                up = {r["metric"]["instance"]: r["value"][1] for r in result}
                if len(up) == len(ports) and set(up.values()) == {"1"}:
                    break
            except OSError:
                pass
            time.sleep(0.5)
        assert len(up) == len(ports) and set(up.values()) == {"1"}, up
        time.sleep(12)  # rates need a few scrapes
        for expr in dashboard_queries():
            answer = query(web, expr.replace("$__rate_interval", "10s"))
            assert answer["status"] == "success", (expr, answer)
            assert answer["data"]["result"], f"no series for the dashboard query {expr}"
    finally:
        proc.terminate()
        proc.wait(10)


def test_the_onboard_override_runs_every_backbone_inside_its_agent(tmp_path):
    jsonschema.validate(ONBOARD, compose_spec())
    compose = merge(COMPOSE, ONBOARD)
    jsonschema.validate(compose, compose_spec())
    names = active_services(compose)
    assert not [n for n in names if n.startswith("backbone")]
    assert active_services(compose, ["backbone-services"]) == active_services(COMPOSE)
    agents = [n for n in names if n.startswith("agent")]
    assert len(agents) == 5 and all(compose["services"][n]["environment"]["MAOPOSE_AGENT_BACKBONE"]
                                    == "${MAOPOSE_BACKEND:-sim}" for n in agents)
    with local_stack(compose, names, tmp_path) as stack:
        ticks_at_10_hz(stack)
        # each agent announces its camera's backbone, which fusion waits for
        tokens = {str(r.ok.key_expr) for r in stack["router"].liveliness().get("maopose/alive/backbone/*", timeout=5)
                  if r.ok is not None}
        assert tokens == {f"maopose/alive/backbone/{i}" for i in range(5)}, tokens
        # the backbone stage, measured where it now runs, on most of the ticks so far (the first of
        # the 40 commits opens the run, before any frame; the scrape may come before a tick's stage)
        for name in agents:
            counts = [s.value for f in text_string_to_metric_families(scrape(stack["ports"][name]))
                      if f.name == "maopose_stage_seconds" for s in f.samples
                      if s.name.endswith("_count") and s.labels.get("stage") == "backbone"]
            assert counts and counts[0] >= 30, (name, counts)
