"""compose.yaml without a Docker engine: the file against the compose specification, every
service's command started here with its environment, the dashboard's metrics in the services'
/metrics, a real Prometheus server (Debian's package) scraping them with deploy/prometheus.yml, and
docs/DEPLOY.md's two hosts as two network namespaces, one of them cut off mid-run."""

import json
import os
import re
import shutil
import shlex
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

from maopose.plumbing.bus import zenoh_config
from maopose.plumbing.security import write_certs, write_router_config
from maopose.stack import free_port

pytestmark = pytest.mark.slow  # real services, a real bus: make test-fast leaves these out

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((ROOT / "compose.yaml").read_text())
ONBOARD = yaml.safe_load((ROOT / "deploy/compose.onboard.yaml").read_text())
REALTIME = yaml.safe_load((ROOT / "deploy/compose.realtime.yaml").read_text())
ONE_PROCESS = yaml.safe_load((ROOT / "deploy/compose.one-process.yaml").read_text())
SECURE = yaml.safe_load((ROOT / "deploy/compose.secure.yaml").read_text())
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


def test_the_realtime_override_gives_every_service_that_may_run_sched_fifo_a_budget_within_the_daemons():
    jsonschema.validate(REALTIME, compose_spec())
    merged = merge(COMPOSE, REALTIME)
    jsonschema.validate(merged, compose_spec())
    may = {name for name, s in COMPOSE["services"].items() if "MAOPOSE_RT_PRIORITY" in s.get("environment", {})}
    assert set(REALTIME["services"]) == may and len(may) == 12
    assert all(merged["services"][name]["environment"]["MAOPOSE_RT_PRIORITY"] == "${MAOPOSE_RT_PRIORITY:-50}"
               and merged["services"][name]["environment"]["MAOPOSE_SCENE"] for name in may)
    # the budget deploy/compose.realtime.yaml tells dockerd to share (--cpu-rt-runtime=950000)
    assert sum(s["cpu_rt_runtime"] for s in REALTIME["services"].values()) <= 950_000


def prometheus_binary():
    found = shutil.which("prometheus") or ROOT / ".venv/opt/prometheus/usr/bin/prometheus"
    if not Path(found).is_file():
        pytest.fail(f"no prometheus binary: {PROMETHEUS_HELP}")
    return str(found)


def merge(base, override, key=None):
    """A compose file with an override file merged in, as `docker compose -f base -f override` merges
    them: mappings key by key, volumes by their path in the container, other sequences (profiles)
    appended."""
    if isinstance(base, dict) and isinstance(override, dict):
        return {k: merge(base[k], override[k], k) if k in base and k in override else override.get(k, base.get(k))
                for k in {**base, **override}}
    if isinstance(base, list) and isinstance(override, list):
        if key == "volumes":
            return list({interpolate(v, {}).split(":")[1]: v for v in base + override}.values())
        return base + [v for v in override if v not in base]
    return override


def active_services(compose, profiles=()):
    """Our services that `docker compose [--profile P ...] up` starts."""
    return [name for name, s in compose["services"].items() if name in OURS
            and (not s.get("profiles") or set(s["profiles"]) & set(profiles))]


def start_service(compose, name, outside, logs, prefix=(), **changes):
    """One of our services of `compose` as a local process (behind `prefix`, such as `ip netns exec
    NS`), with the environment compose gives it, `outside` standing for the host's environment.
    Changed: the variables in `changes` (the metrics port: one network here, not one per container)
    and the session directory."""
    s = compose["services"][name]
    env = {k: interpolate(v, outside) for k, v in s["environment"].items()}
    env.update(changes)
    if name == "recorder":
        env.update(MAOPOSE_RECORD=str(logs / "sessions") + "/")
    command = [sys.executable if c == "python" else interpolate(c, outside) for c in s["command"]]
    with open(logs / f"{name}.log", "wb") as log:
        return subprocess.Popen([*prefix, *command], env={**os.environ, **env}, cwd=ROOT, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)


def wait_for(commits, ticks, procs, logs, until=lambda: True, timeout=180):
    """Until `ticks` commits came (and `until()`), failing at once if a service exited."""
    deadline = time.monotonic() + timeout
    while (len(commits) < ticks or not until()) and time.monotonic() < deadline:
        dead = [n for n, p in procs.items() if p.poll() is not None]
        assert not dead, f"{dead} exited: " + (logs / f"{dead[0]}.log").read_text()[-2000:]
        time.sleep(0.2)


def stop_all(procs):
    """SIGTERM to every process; the names of those that had to be killed 15 s later."""
    for p in procs.values():
        p.send_signal(signal.SIGTERM)
    killed = []
    for name, p in procs.items():
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            p.kill()
            killed.append(name)
    return killed


# compose's router as a process of its own (zenoh-python, as the eclipse/zenoh image runs zenohd):
# its config file, listening on the endpoint given
ROUTER_PROCESS = """
import signal, sys, zenoh
config = zenoh.Config.from_file(sys.argv[1])
config.insert_json5("listen/endpoints", '["' + sys.argv[2] + '"]')
session = zenoh.open(config)
signal.sigwait({signal.SIGTERM})
"""


def start_router(endpoint, logs):
    with open(logs / "router.log", "ab") as log:
        return subprocess.Popen([sys.executable, "-c", ROUTER_PROCESS, str(ROOT / "deploy/zenoh/router.json5"),
                                 endpoint], stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


@contextmanager
def local_stack(compose, names, logs, ticks=40, router_process=False, router_config=None, **changes):
    """The services `names` of `compose` as local processes on one loopback router (in this process,
    or with `router_process` one of its own, "router_proc", that a test may kill; `router_config`:
    this process's router from that file, on TLS), each with the variables in `changes` changed.
    Yields once `ticks` commits came."""
    endpoint = f"{'tls/localhost' if router_config else 'tcp/127.0.0.1'}:{free_port()}"
    if router_config:
        config = zenoh.Config.from_file(str(router_config))
        config.insert_json5("listen/endpoints", json.dumps([endpoint]))
        router_proc, router = None, zenoh.open(config)
    elif router_process:
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})  # the router's sigwait inherits it
        router_proc = start_router(endpoint, logs)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
        router = zenoh.open(zenoh_config("peer", connect=endpoint))   # a peer, as the services are
    else:
        router_proc, router = None, zenoh.open(zenoh_config("router", listen=endpoint))
    commits = []
    sub = router.declare_subscriber("maopose/commit", lambda s: commits.append(time.monotonic()))
    ports, procs = {}, {}
    for name in names:
        ports[name] = free_port(taken=set(ports.values()))
        live = {"MAOPOSE_LIVE_HOST": "127.0.0.1", "MAOPOSE_LIVE_PORT": str(free_port(taken=set(ports.values())))}
        procs[name] = start_service(compose, name, {"MAOPOSE_ROUTER": endpoint}, logs,
                                    MAOPOSE_METRICS_PORT=str(ports[name]), **(live if name == "recorder" else {}),
                                    **changes)
    stack = {"ports": ports, "procs": procs, "commits": commits, "logs": logs, "router": router,
             "endpoint": endpoint, "router_proc": router_proc}
    try:
        wait_for(commits, ticks, procs, logs)
        yield stack
    finally:
        killed = stop_all(procs)
        sub.undeclare()
        router.close()
        if stack["router_proc"]:
            stop_all({"router": stack["router_proc"]})
    assert not killed, f"{killed} did not end within 15 s of SIGTERM (logs in {logs})"


def ticks_at_10_hz(stack):
    commits = stack["commits"]
    assert len(commits) >= 40, f"only {len(commits)} ticks (logs in {stack['logs']})"
    rate = (len(commits) - 1) / (commits[-1] - commits[0])
    assert 5 < rate < 15, rate  # the 10 Hz clock of the compose environment (a loose bound: not a benchmark)
    assert all(p.poll() is None for p in stack["procs"].values())


def scrape(port):
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
        return r.read().decode()


def query(port, expr, host="127.0.0.1"):
    url = f"http://{host}:{port}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    with urllib.request.urlopen(url, timeout=5) as r:
        return json.loads(r.read())


def targets_up(port, count, host="127.0.0.1", timeout=60):
    """Prometheus' `up` per target, once `count` targets are up (or as it was at the timeout)."""
    up = {}
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            up = {r["metric"]["instance"]: r["value"][1] for r in query(port, "up", host)["data"]["result"]}
            if len(up) == count and set(up.values()) == {"1"}:
                break
        except OSError:
            pass
        time.sleep(0.5)
    return up


def alive(stack, service):
    """The liveliness tokens of `service` on the bus (an agent's, a backbone's: one per camera)."""
    return {str(r.ok.key_expr) for r in stack["router"].liveliness().get(f"maopose/alive/{service}/*", timeout=5)
            if r.ok is not None}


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
        assert alive(stack, "backbone") == {f"maopose/alive/backbone/{i}" for i in range(5)}
        # the backbone stage, measured where it now runs, on most of the ticks so far (the first of
        # the 40 commits opens the run, before any frame; the scrape may come before a tick's stage)
        for name in agents:
            counts = [s.value for f in text_string_to_metric_families(scrape(stack["ports"][name]))
                      if f.name == "maopose_stage_seconds" for s in f.samples
                      if s.name.endswith("_count") and s.labels.get("stage") == "backbone"]
            assert counts and counts[0] >= 30, (name, counts)


def test_the_one_process_override_runs_every_camera_in_agent_0(tmp_path):
    jsonschema.validate(ONE_PROCESS, compose_spec())
    compose = merge(COMPOSE, ONE_PROCESS)
    jsonschema.validate(compose, compose_spec())
    names = active_services(compose)
    assert sorted(names) == ["agent-0", "coordinator", "fusion", "world"]
    assert sorted(active_services(compose, ["per-camera"])) == sorted(active_services(COMPOSE))
    with local_stack(compose, names, tmp_path) as stack:
        ticks_at_10_hz(stack)
        for service in ("backbone", "agent"):
            assert alive(stack, service) == {f"maopose/alive/{service}/{i}" for i in range(5)}


def documented_hosts(block):
    """The hosts of docs/DEPLOY.md's "Several hosts", as the commands of its `block`-th code block
    start them: per host, the environment set before `docker compose`, the compose files (`-f`), the
    profiles and the services named after `up`."""
    section = (ROOT / "docs/DEPLOY.md").read_text().split("## Several hosts")[1].split("\n## ")[0]
    hosts = []
    for line in section.split("```")[1 + 2 * block].replace("\\\n", " ").splitlines():
        words = shlex.split(line, comments=True)
        if "docker" in words:
            up = words.index("up")
            hosts.append({"env": dict(w.split("=", 1) for w in words[:words.index("docker")]),
                          "files": [words[i + 1] for i in range(up) if words[i] == "-f"] or ["compose.yaml"],
                          "profiles": [words[i + 1] for i in range(up) if words[i] == "--profile"],
                          "services": words[up + 1:]})
    return hosts


def published_port(service):
    """The host port compose publishes a service's first container port on."""
    return int(service["ports"][0].split(":")[0])


@contextmanager
def network_namespaces(count):
    """`count` hosts as network namespaces on one bridge (a LAN that this process is on too, as an
    operator's machine would be). In each, `router` names its own router and HOST_A, HOST_B ... the
    hosts, as compose's network and the docs' placeholders do (`ip netns exec` mounts
    /etc/netns/NS/hosts over /etc/hosts)."""
    if os.geteuid() != 0 or not shutil.which("ip"):
        pytest.skip("network namespaces need root and iproute2 (`ip netns`)")
    tag = f"mp{os.getpid() % 100000}"
    subnet = f"10.{200 + os.getpid() % 50}.{os.getpid() % 250}"
    names = [f"{tag}{chr(ord('a') + i)}" for i in range(count)]
    addresses = [f"{subnet}.{i + 1}" for i in range(count)]
    hosts = "127.0.0.1 localhost router\n" + "".join(f"{a} HOST_{chr(ord('A') + i)}\n" for i, a in enumerate(addresses))

    def ip(*args):
        subprocess.run(["ip", *args], check=True, capture_output=True)

    iptables, accept = shutil.which("iptables"), ["FORWARD", "-i", tag, "-o", tag, "-j", "ACCEPT"]

    try:
        ip("link", "add", tag, "type", "bridge")
        ip("addr", "add", f"{subnet}.254/24", "dev", tag)
        ip("link", "set", tag, "up")
        for name, address in zip(names, addresses):
            ip("netns", "add", name)
            ip("link", "add", name, "type", "veth", "peer", "name", "eth0", "netns", name)
            ip("link", "set", name, "master", tag, "up")
            ip("-n", name, "addr", "add", f"{address}/24", "dev", "eth0")
            ip("-n", name, "link", "set", "eth0", "up")
            ip("-n", name, "link", "set", "lo", "up")
            Path(f"/etc/netns/{name}").mkdir(parents=True, exist_ok=True)
            Path(f"/etc/netns/{name}/hosts").write_text(hosts)
        if iptables:  # a Docker engine sets FORWARD's policy to DROP, and bridged frames pass through it
            subprocess.run([iptables, "-I", *accept], capture_output=True)
        yield [{"netns": n, "address": a, "cable": n, "prefix": ["ip", "netns", "exec", n]}
               for n, a in zip(names, addresses)]
    finally:
        for name in names:
            subprocess.run(["ip", "netns", "del", name], capture_output=True)
            shutil.rmtree(f"/etc/netns/{name}", ignore_errors=True)
        subprocess.run(["ip", "link", "del", tag], capture_output=True)
        if iptables:
            subprocess.run([iptables, "-D", *accept], capture_output=True)


def open_when_up(config, timeout=30):
    """A zenoh session to a router that may still be starting."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return zenoh.open(config)
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


# the eclipse/zenoh router container's stand-in: a zenoh session in router mode with its config file
ROUTER_STAND_IN = ("import signal, sys, zenoh; signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM}); "
                   "s = zenoh.open(zenoh.Config.from_file(sys.argv[1])); signal.sigwait({signal.SIGTERM}); s.close()")


def certificates(folder, addresses=()):
    """What deploy/zenoh's TLS configs read from /certs: a CA, the routers' certificate (for the
    names the services and a second router dial, and `addresses`) and the users' dictionary."""
    def openssl(*args):
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=folder)
    if not shutil.which("openssl"):
        pytest.fail("no openssl: apt-get install openssl")
    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.crt", "-days", "2",
            "-subj", "/CN=maopose-ca")
    openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "router.key", "-out", "router.csr", "-subj", "/CN=router")
    names = ["DNS:router", "DNS:localhost", "DNS:HOST_A"] + [f"IP:{a}" for a in addresses]
    (folder / "ext.cnf").write_text(f"subjectAltName={','.join(names)}\nextendedKeyUsage=serverAuth,clientAuth\n")
    openssl("x509", "-req", "-in", "router.csr", "-CA", "ca.crt", "-CAkey", "ca.key", "-CAcreateserial",
            "-out", "router.crt", "-days", "2", "-extfile", "ext.cnf")
    (folder / "users.txt").write_text("maopose:change-me\n")


def local_copy(source, certs, folder, replace=None):
    """A config file compose mounts (`./deploy/...`), copied into `folder` with /certs/ at `certs`
    (and each key of `replace` by its value)."""
    folder.mkdir(exist_ok=True)
    text = (ROOT / source).read_text().replace("/certs/", f"{certs}/")
    for old, new in (replace or {}).items():
        text = text.replace(old, new)
    path = folder / Path(source).name
    path.write_text(text)
    return path


def start_host(compose, host, machine, folder):
    """A host's router and services in its namespace, as its `docker compose up` starts them: the
    config files compose mounts copied (certificates in `folder`), metrics on the ports compose
    publishes (one network per host here, not one per container)."""
    copies = folder / machine["netns"]

    def mounted(name, path):
        volumes = [interpolate(v, host["env"]).split(":") for v in compose["services"][name].get("volumes", [])]
        return local_copy({target: source for source, target, *_ in volumes}[path], folder, copies)

    procs = {f"router@{machine['netns']}": subprocess.Popen(
        [*machine["prefix"], sys.executable, "-c", ROUTER_STAND_IN, str(mounted("router", "/etc/zenoh/router.json5"))],
        stdout=open(folder / f"router@{machine['netns']}.log", "wb"), stderr=subprocess.STDOUT)}
    for name in host["services"][1:]:
        if name in OURS:
            changes = {"MAOPOSE_METRICS_PORT": str(published_port(compose["services"][name]))}
            zenoh_file = interpolate(compose["services"][name]["environment"].get("MAOPOSE_ZENOH_CONFIG", ""), {})
            if zenoh_file:
                changes["MAOPOSE_ZENOH_CONFIG"] = str(mounted(name, zenoh_file))
            procs[name] = start_service(compose, name, host["env"], folder, machine["prefix"], **changes)
    return procs


def start_prometheus(target, listen, folder, prefix=()):
    """A real Prometheus with deploy/prometheus.yml's jobs, scraping every second, each service at
    `target(service)` (host:port), serving its API on `listen` (host:port)."""
    config = json.loads(json.dumps(PROMETHEUS_YML))
    config["global"]["scrape_interval"] = "1s"
    for job in config["scrape_configs"]:
        for sc in job["static_configs"]:
            sc["targets"] = [target(t.split(":")[0]) for t in sc["targets"]]
    (folder / "prometheus.yml").write_text(yaml.safe_dump(config))
    return subprocess.Popen([*prefix, prometheus_binary(), f"--config.file={folder / 'prometheus.yml'}",
                             f"--storage.tsdb.path={folder / 'data'}", f"--web.listen-address={listen}"],
                            stdout=open(folder / "prometheus.log", "wb"), stderr=subprocess.STDOUT)


CUTS_S = [float(c) for c in os.environ.get("MAOPOSE_TEST_CUTS_S", "1,5").split(",")]


@pytest.mark.parametrize("block", [0, 1], ids=["tcp", "tls"])
def test_the_documented_two_host_deployment_ticks_and_survives_a_cut_cable(block, tmp_path):
    """docs/DEPLOY.md's two hosts as its commands start them (plain, then over TLS with
    deploy/compose.tls.yaml), each a network namespace with its own router on the docs' config and
    its services (Grafana, not here, aside), Prometheus on A scraping B as the docs say. Then B's
    cable is pulled for 1 s and for 5 s (within and past the routers' 3-s lease): A's clock goes on
    with every camera holding, and B's agents plan again."""
    hosts = documented_hosts(block)
    assert len(hosts) == 2 and all(h["services"][0] == "router" for h in hosts)
    assert hosts[0]["files"] == hosts[1]["files"] and hosts[0]["files"][0] == "compose.yaml"
    compose = COMPOSE
    for path in hosts[0]["files"][1:]:
        override = yaml.safe_load((ROOT / path).read_text())
        jsonschema.validate(override, compose_spec())
        compose = merge(compose, override)
    jsonschema.validate(compose, compose_spec())
    placed = [n for h in hosts for n in h["services"][1:]]
    wanted = active_services(compose, hosts[0]["profiles"]) + ["prometheus", "grafana"]
    assert sorted(placed) == sorted(wanted), "DEPLOY.md's hosts should place every service once"
    over = interpolate(compose["services"]["world"]["environment"]["MAOPOSE_ZENOH_CONNECT"], {}).split("/")[0]
    with network_namespaces(2) as machines:
        a = machines[0]
        if over == "tls":
            certificates(tmp_path, [a["address"]])
        procs, watcher = {}, None
        try:
            for host, machine in zip(hosts, machines):
                procs.update(start_host(compose, host, machine, tmp_path))
            # Prometheus on A, its targets as the docs say: A's services on A, B's at HOST_B
            on_b, prometheus_port = set(hosts[1]["services"]), published_port(compose["services"]["prometheus"])
            procs["prometheus"] = start_prometheus(
                lambda name: f"{'HOST_B' if name in on_b else '127.0.0.1'}:{published_port(compose['services'][name])}",
                f"0.0.0.0:{prometheus_port}", tmp_path, a["prefix"])
            # this process watches the commits from the LAN, as a client of A's router
            client_file = local_copy("deploy/zenoh/client-tls.json5", tmp_path, tmp_path) if over == "tls" else None
            watcher = open_when_up(zenoh_config("client", connect=f"{over}/{a['address']}:7447", path=client_file))
            ticks = {}  # tick -> (when its first commit came, the agents that held); a repeat is not a tick

            def on_commit(sample):
                m = msgpack.unpackb(sample.payload.to_bytes())
                ticks.setdefault(m["tick"], (time.monotonic(), m["fallbacks"]))
            watcher.declare_subscriber("maopose/commit", on_commit)
            commits = lambda: [ticks[k] for k in sorted(ticks) if k >= 0]  # noqa: E731
            # every agent planning: of the last 10 ticks, 8 with no fallback (two cores: one may be late)
            planning = lambda: len(ticks) > 10 and sum(bool(f) for _, f in commits()[-10:]) <= 2  # noqa: E731
            wait_for(ticks, 41, procs, tmp_path, until=planning)  # tick -1 opens the run
            assert planning(), f"B's agents never planned for A's coordinator: {commits()[-10:]} (logs in {tmp_path})"
            ticks_at_10_hz({"commits": [t for t, _ in commits()], "procs": procs, "logs": tmp_path})

            up = targets_up(prometheus_port, len(OURS), host=a["address"])
            assert len(up) == len(OURS) and set(up.values()) == {"1"}, f"Prometheus on A: {up}"

            for cut_s in CUTS_S:
                subprocess.run(["ip", "link", "set", machines[1]["cable"], "down"], check=True)
                cut = time.monotonic()
                time.sleep(cut_s)
                subprocess.run(["ip", "link", "set", machines[1]["cable"], "up"], check=True)
                back = time.monotonic()
                wait_for(ticks, 0, procs, tmp_path, until=lambda: commits()[-1][0] > back + 1 and planning(),
                         timeout=30)
                during = [f for t, f in commits() if cut + 1 < t < back]  # a tick already in flight may end well
                assert len(during) >= 2 * (cut_s - 1), f"A's clock stopped while B was cut off: {len(during)} ticks"
                assert all(f == list(range(5)) for f in during), during
                assert planning(), f"B's agents did not plan again after the cable was back: {commits()[-10:]}"
                replanned = next(t for t, f in commits() if t > back and not f)
                print(f"cut {cut_s} s: {len(during)} ticks during, planning again {replanned - back:.2f} s after")
        finally:
            killed = stop_all(procs)
            if watcher is not None:
                watcher.close()
    assert not killed, f"{killed} did not end within 15 s of SIGTERM (logs in {tmp_path})"
    session = list((tmp_path / "sessions").glob("session-*.mcap"))
    assert len(session) == 1


def test_the_tls_configs_carry_the_bus_between_two_hosts_routers_and_keep_strangers_out(tmp_path):
    """router-tls.json5 (host A) and router-remote-tls.json5 (host B) on loopback, with certificates
    made here where the configs read /certs: services as zenoh clients with client-tls.json5 reach
    each other across the two routers (puts, queries, liveliness); a wrong password is refused, and a
    key outside maopose/** does not cross A's access-control list."""
    certificates(tmp_path)
    port_a = free_port()
    port_b = free_port(taken={port_a})

    def config(name, replace=None):
        return zenoh.Config.from_file(str(local_copy(f"deploy/zenoh/{name}", tmp_path, tmp_path, replace)))

    router_a = zenoh.open(config("router-tls.json5", {"0.0.0.0:7447": f"127.0.0.1:{port_a}"}))
    router_b = zenoh.open(config("router-remote-tls.json5", {"0.0.0.0:7447": f"127.0.0.1:{port_b}",
                                                             "HOST_A:7447": f"localhost:{port_a}"}))
    client_file = local_copy("deploy/zenoh/client-tls.json5", tmp_path, tmp_path)
    client = lambda port, path=client_file: zenoh.open(  # noqa: E731
        zenoh_config("client", connect=f"tls/localhost:{port}", path=str(path)))
    on_a, on_b = client(port_a), client(port_b)
    try:
        got = []
        for key in ("maopose/**", "elsewhere/**"):
            on_a.declare_subscriber(key, lambda s: got.append(str(s.key_expr)))
        on_a.declare_queryable("maopose/agent/0/plan", lambda q: q.reply("maopose/agent/0/plan", b"plan"))
        token = on_b.liveliness().declare_token("maopose/alive/agent/0")  # before the routers have met
        deadline = time.monotonic() + 20
        replies = []
        while not replies and time.monotonic() < deadline:  # until the routers have met
            replies = [r.ok.payload.to_bytes() for r in on_b.get("maopose/agent/0/plan", timeout=1) if r.ok]
            time.sleep(0.2)
        assert replies == [b"plan"], "no reply across the two TLS routers"
        alive = [str(r.ok.key_expr) for r in on_a.liveliness().get("maopose/alive/**", timeout=2) if r.ok]
        assert alive == ["maopose/alive/agent/0"], alive
        token.undeclare()
        on_b.put("maopose/commit", b"1")
        on_b.put("elsewhere/commit", b"1")
        time.sleep(1.0)
        assert got == ["maopose/commit"], got  # A's access-control list lets maopose/** through, only

        stranger = tmp_path / "stranger.json5"
        stranger.write_text(client_file.read_text().replace("change-me", "guess"))
        with pytest.raises(zenoh.ZError):
            client(port_a, stranger).close()
    finally:
        for session in (on_a, on_b, router_b, router_a):
            session.close()


def test_the_secure_override_gives_each_container_its_identity_and_the_rig_ticks_on_the_locked_bus(tmp_path):
    compose = merge(COMPOSE, SECURE)
    jsonschema.validate(SECURE, compose_spec())
    jsonschema.validate(compose, compose_spec())
    names = active_services(compose, ["recording"])
    for name in names:  # every one of our containers: a client over TLS with its own certificate
        env = compose["services"][name]["environment"]
        assert (env["MAOPOSE_IDENTITY"], env["MAOPOSE_SECURE"], env["MAOPOSE_ZENOH_MODE"]) == (name, "/certs", "client")
        assert env["MAOPOSE_ZENOH_CONNECT"] == "${MAOPOSE_ROUTER:-tls/router:7447}"
        assert "${MAOPOSE_CERTS:-./certs}:/certs:ro" in compose["services"][name]["volumes"]
    assert "${MAOPOSE_CERTS:-./certs}/router-secure.json5:/etc/zenoh/router.json5:ro" in \
        compose["services"]["router"]["volumes"]
    certs = tmp_path / "certs"
    write_certs(certs, 5)
    assert json.loads(write_router_config(certs, 5).read_text())["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    # here the folder is where it lies, not mounted at /certs
    config = write_router_config(certs, 5, mounted_at=certs)
    with local_stack(compose, names, tmp_path, router_config=config, MAOPOSE_SECURE=str(certs)) as stack:
        ticks_at_10_hz(stack)
        forged = []
        stack["router"].declare_subscriber("maopose/commit", lambda s: forged.append(s) if
                                           s.payload.to_bytes() == b"forged" else None)
        with pytest.raises(zenoh.ZError):   # no certificate: refused
            zenoh.open(zenoh_config("client", connect=stack["endpoint"])).close()
        # the dashboard's certificate: it reads the commits, and its own are dropped at the router
        seen = []
        with zenoh.open(zenoh_config("client", connect=stack["endpoint"], secure=str(certs),
                                     identity="dashboard")) as dashboard:
            dashboard.declare_subscriber("maopose/commit", lambda s: seen.append(s))
            for _ in range(5):
                dashboard.put("maopose/commit", b"forged")
            time.sleep(1.0)
        assert seen and not forged, (len(seen), len(forged))


def test_a_router_killed_and_restarted_is_rejoined_by_every_service_by_itself(tmp_path):
    """compose's router SIGKILLed mid-run and started again 1 s later (its restart policy): the
    ticks go on, every service's link to it comes back without a restart, and the new router sees
    every service's liveliness token. The time to that is printed (with -s)."""
    with local_stack(COMPOSE, active_services(COMPOSE, ["recording"]), tmp_path, router_process=True) as stack:
        tokens = {str(r.ok.key_expr) for r in stack["router"].liveliness().get("maopose/alive/**", timeout=5)
                  if r.ok is not None}
        assert len(tokens) >= 12, tokens   # world, fusion, the recorder, every camera's backbone and agent
        stack["router_proc"].kill()
        stack["router_proc"].wait()
        killed_at = time.monotonic()
        time.sleep(1.0)
        stack["router_proc"] = start_router(stack["endpoint"], tmp_path)
        restarted_at = time.monotonic()
        # a client of the new router only sees the tokens of the sessions linked to it
        seen, back_at = set(), None
        while time.monotonic() - restarted_at < 30:
            try:
                with zenoh.open(zenoh_config("client", connect=stack["endpoint"])) as client:
                    seen = {str(r.ok.key_expr) for r in client.liveliness().get("maopose/alive/**", timeout=1)
                            if r.ok is not None}
            except zenoh.ZError:  # the router not listening yet
                seen = set()
            if tokens <= seen:
                back_at = time.monotonic()
                break
            time.sleep(0.1)
        assert back_at is not None, f"not back on the new router: {sorted(tokens - seen)} (logs in {tmp_path})"
        count = len(stack["commits"])
        wait_for(stack["commits"], count + 20, stack["procs"], tmp_path)   # and the run goes on
        assert all(p.poll() is None for p in stack["procs"].values())   # nothing restarted by hand
        during = [t for t in stack["commits"] if killed_at < t < restarted_at]
        print(f"router down {restarted_at - killed_at:.2f} s: {len(during)} commits seen meanwhile; every service "
              f"back on the new router {back_at - restarted_at:.2f} s after its start")


@pytest.fixture(scope="module")
def compose_stack(tmp_path_factory):
    """Every service of compose.yaml, the recording profile's too, running here. Its tests come
    last in this file: the stack runs from its first test to the module's end, and must not load
    the two cores under the other stacks' tests."""
    with local_stack(COMPOSE, active_services(COMPOSE, ["recording"]), tmp_path_factory.mktemp("compose")) as stack:
        yield stack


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


def test_a_real_prometheus_scrapes_every_service_and_answers_the_dashboard(compose_stack, tmp_path):
    ports = compose_stack["ports"]
    web = free_port(taken=set(ports.values()))
    # a bad message, so that the dashboard's bad-message panel has a series to show
    compose_stack["router"].put("maopose/commit", msgpack.packb({"v": 99}))
    proc = start_prometheus(lambda name: f"127.0.0.1:{ports[name]}", f"127.0.0.1:{web}", tmp_path)
    try:
        up = targets_up(web, len(ports))
        assert len(up) == len(ports) and set(up.values()) == {"1"}, up
        time.sleep(12)  # rates need a few scrapes
        for expr in dashboard_queries():
            answer = query(web, expr.replace("$__rate_interval", "10s"))
            assert answer["status"] == "success", (expr, answer)
            assert answer["data"]["result"], f"no series for the dashboard query {expr}"
    finally:
        proc.terminate()
        proc.wait(10)
