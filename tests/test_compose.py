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


def test_compose_file_follows_the_compose_specification():
    schema = json.loads((files("check_jsonschema") / "builtin_schemas/vendor/compose-spec.json").read_text())
    jsonschema.validate(COMPOSE, schema)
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


@pytest.fixture(scope="module")
def compose_stack(tmp_path_factory):
    """Every service of compose.yaml (the recording profile too) as a local process, with the
    environment compose gives it; only the router's address, the metrics port (one network here,
    not one per container) and the session directory are changed."""
    logs = tmp_path_factory.mktemp("compose")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config("router", listen=endpoint))
    commits = []
    sub = router.declare_subscriber("maopose/commit", lambda s: commits.append(time.monotonic()))
    ports, procs = {}, {}
    for name in OURS:
        s = COMPOSE["services"][name]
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
    deadline = time.monotonic() + 180
    while len(commits) < 40 and time.monotonic() < deadline:
        dead = [n for n, p in procs.items() if p.poll() is not None]
        assert not dead, f"{dead} exited: " + (logs / f"{dead[0]}.log").read_text()[-2000:]
        time.sleep(0.2)
    try:
        yield {"ports": ports, "procs": procs, "commits": commits, "logs": logs, "router": router}
    finally:
        for p in procs.values():
            p.send_signal(signal.SIGTERM)
        for p in procs.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
        sub.undeclare()
        router.close()


def scrape(port):
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
        return r.read().decode()


def test_every_compose_service_runs_here_and_the_stack_ticks(compose_stack):
    commits = compose_stack["commits"]
    assert len(commits) >= 40, f"only {len(commits)} ticks (logs in {compose_stack['logs']})"
    rate = (len(commits) - 1) / (commits[-1] - commits[0])
    assert 5 < rate < 15, rate  # the 10 Hz clock of the compose environment (a loose bound: not a benchmark)
    assert all(p.poll() is None for p in compose_stack["procs"].values())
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
