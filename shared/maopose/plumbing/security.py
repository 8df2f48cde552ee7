"""A bus only the rig can write to: certificates for every service (`maopose certs DIR`), zenoh's TLS
with client certificates (mTLS) on the router, and an access-control list that lets each service put
only on its own keys.

Every service is a zenoh client of one router; the router refuses a link without a certificate the
rig's CA signed, and checks each message a client sends against the ACL, the subject being the
certificate's common name (the service's name: `coordinator`, `agent-2`, `backbone-0-4`, ...). With
`default_permission` deny: anyone with a certificate may subscribe and query (a dashboard), only the
coordinator may put `commit`, only the process of agent i may put `agent/{i}/ready` and answer
`agent/{i}/plan`, only the process of camera i's backbone may put `pose2d/{i}` and `feature/{i}`,
only the world (or camera i's service) may put `frame/{i}`, and so on. What the router sends to its
clients is not restricted: reading is not the danger.
"""

import datetime
import ipaddress
import json
from pathlib import Path

from ..errors import InputError
from .keys import Keys

CA_NAME = "ca"
ROUTER = "router"
DASHBOARD = "dashboard"   # read-only: subscribes and queries, puts nothing
READS = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
EVERY_MESSAGE = READS + ["put", "delete", "declare_queryable", "reply", "liveliness_token"]


def identities(cameras):
    """The names certificates are made for: one per service process of every layout `maopose up`
    chooses for `cameras` (per camera, and all cameras in one process), the router, the dashboard
    and a real camera's service per camera."""
    everyone = f"0-{cameras - 1}" if cameras > 1 else "0"
    names = [ROUTER, "up", "world", "coordinator", "fusion", "recorder", DASHBOARD]
    for i in range(cameras):
        names += [f"backbone-{i}", f"agent-{i}", f"camera-{i}"]
    return names + ([f"backbone-{everyone}", f"agent-{everyone}"] if cameras > 1 else [])


def write_certs(directory, cameras, hosts=("localhost", "127.0.0.1"), days=365):
    """A CA and a certificate with its key for every identity, in `directory` (PEM: NAME.pem,
    NAME.key; the CA's ca.pem, ca.key). The router's certificate names `hosts` (DNS names or IP
    addresses the services connect to)."""
    # cryptography: the well-kept X.509 library; hand-rolled certificates are how TLS goes wrong
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc)

    def name(common):
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common),
                          x509.NameAttribute(NameOID.ORGANIZATION_NAME, "maopose rig")])

    def save(stem, key, cert):
        (directory / f"{stem}.key").write_bytes(key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
        (directory / f"{stem}.key").chmod(0o600)
        (directory / f"{stem}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(name("maopose rig CA")).issuer_name(name("maopose rig CA"))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    save(CA_NAME, ca_key, ca)
    alt = [x509.IPAddress(ipaddress.ip_address(h)) if _is_ip(h) else x509.DNSName(h) for h in hosts]
    for ident in identities(cameras):
        key = ec.generate_private_key(ec.SECP256R1())
        builder = (x509.CertificateBuilder().subject_name(name(ident)).issuer_name(ca.subject)
                   .public_key(key.public_key()).serial_number(x509.random_serial_number())
                   .not_valid_before(now - datetime.timedelta(minutes=5))
                   .not_valid_after(now + datetime.timedelta(days=days))
                   .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH,
                                                         ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
                   .add_extension(x509.SubjectAlternativeName(alt if ident == ROUTER else [x509.DNSName(ident)]),
                                  critical=False))
        save(ident, key, builder.sign(ca_key, hashes.SHA256()))
    return identities(cameras)


def _is_ip(text):
    try:
        ipaddress.ip_address(text)
        return True
    except ValueError:
        return False


def check_secure_dir(directory, names):
    """One line naming what is missing, where a secure run needs it."""
    directory = Path(directory)
    if not directory.is_dir():
        raise InputError(f"--secure {directory}: not a directory; expected the folder `maopose certs DIR` writes")
    for needed in [f"{CA_NAME}.pem"] + [f"{n}.{ext}" for n in names for ext in ("pem", "key")]:
        if not (directory / needed).is_file():
            raise InputError(f"--secure {directory}: {needed} is missing; expected a certificate for every "
                             f"service of this layout (maopose certs {directory} --cameras N)")


def tls_settings(directory, identity, listening):
    """zenoh's `transport/link/tls` for `identity`: the rig's CA, client certificates required, and
    the identity's certificate as a listener (the router) or as a client."""
    directory = Path(directory)
    side = "listen" if listening else "connect"
    return {"root_ca_certificate": str(directory / f"{CA_NAME}.pem"), "enable_mtls": True,
            f"{side}_private_key": str(directory / f"{identity}.key"),
            f"{side}_certificate": str(directory / f"{identity}.pem")}


def _cameras_of(name):
    """The camera or agent ids a process name serves: agent-3 -> [3], backbone-0-4 -> [0..4]."""
    parts = name.split("-")[1:]
    if not parts:
        return []
    ids = [int(p) for p in parts]
    return list(range(ids[0], ids[-1] + 1))


def owned_keys(name, keys, onboard_backbones=False):
    """{"put": [...], "queryable": [...]}: the key expressions a service may put on, and those it
    may answer queries on; an agent process with its cameras' backbones on board puts theirs too."""
    role = name.split("-")[0]
    cams = _cameras_of(name)
    backbone = [k for c in cams for k in (keys.pose2d(c), keys.feature(c))]
    puts = {"world": [keys.frame(), keys.truth, keys.drones], "coordinator": [keys.commit],
            "fusion": [keys.pose3d, keys.quality, keys.eval], "backbone": backbone,
            "agent": [k for i in cams for k in (keys.ready(i), keys.planned(i))]
            + (backbone if onboard_backbones else []),
            "camera": [keys.frame(c) for c in cams]}.get(role, [])
    queryables = {"world": [keys.world_state], "agent": [keys.plan(i) for i in cams]}.get(role, [])
    return {"put": puts, "queryable": queryables}


def acl(names, keys=Keys(), onboard_backbones=False):
    """The router's `access_control` for the rig's processes `names` (and the dashboard)."""
    everything = f"{keys.prefix}/**"
    rules = [{"id": "read", "permission": "allow", "flows": ["ingress"], "messages": READS,
              "key_exprs": [everything]},
             {"id": "deliver", "permission": "allow", "flows": ["egress"], "messages": EVERY_MESSAGE,
              "key_exprs": [everything]},
             {"id": "alive", "permission": "allow", "flows": ["ingress"], "messages": ["liveliness_token"],
              "key_exprs": [f"{keys.prefix}/alive/**"]}]
    subjects = [{"id": "anyone", "cert_common_names": sorted(set(names) | {DASHBOARD})}]
    policies = [{"rules": ["read", "deliver"], "subjects": ["anyone"]}]
    for name in names:
        owned = owned_keys(name, keys, onboard_backbones)
        mine = []
        if owned["put"]:
            rules.append({"id": f"put {name}", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
                          "key_exprs": owned["put"]})
            mine.append(f"put {name}")
        if owned["queryable"]:
            rules.append({"id": f"answer {name}", "permission": "allow", "flows": ["ingress"],
                          "messages": ["declare_queryable", "reply"], "key_exprs": owned["queryable"]})
            mine.append(f"answer {name}")
        if name != DASHBOARD:
            mine.append("alive")
        if mine:
            subjects.append({"id": name, "cert_common_names": [name]})
            policies.append({"rules": mine, "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def write_router_config(directory, cameras, mounted_at="/certs"):
    """`directory`/router-secure.json5: a zenoh router's config (zenohd, compose's `router`) for this
    folder mounted at `mounted_at`: TLS on 7447 with client certificates, and the access control of
    acl() for every identity of `cameras`. deploy/compose.secure.yaml mounts it."""
    config = {"mode": "router", "listen": {"endpoints": ["tls/0.0.0.0:7447"]},
              "scouting": {"multicast": {"enabled": False}},
              # as deploy/zenoh/router.json5: room for a tick's burst on each link, a 3 s lease
              "transport": {"link": {"tx": {"queue": {"size": {"data": 16}}, "lease": 3000},
                                     "tls": tls_settings(mounted_at, ROUTER, listening=True)}},
              "access_control": acl(identities(cameras))}
    path = Path(directory) / "router-secure.json5"
    path.write_text(json.dumps(config, indent=2) + "\n")   # JSON is JSON5
    return path


def insert(config, directory, identity, listening, access=None):
    """Put the TLS settings (and, on the router, the `access_control` of acl()) into a zenoh.Config."""
    config.insert_json5("transport/link/tls", json.dumps(tls_settings(directory, identity, listening)))
    if access is not None:
        config.insert_json5("access_control", json.dumps(access))
