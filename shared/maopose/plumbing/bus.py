"""The zenoh side of every service: session from flags and environment, typed publish, subscribe
and query with validation, liveliness tokens, and a clean stop on SIGINT/SIGTERM.

zenoh-python runs the callbacks of one session one after another on its own threads, so a callback
does only short work; a service that must wait (a clock, a deadline) does it in its main loop.
"""

import argparse
import json
import logging
import os
import queue
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

from . import schema
from ..errors import InputError
from .keys import DEFAULT_PREFIX, Keys
from .realtime import run_realtime
from .settings import env
from .telemetry import Telemetry


def add_bus_args(parser):
    """Flags every service takes; each defaults to an environment variable (MAOPOSE_*)."""
    g = parser.add_argument_group("bus")
    g.add_argument("--mode", default=env("ZENOH_MODE", "peer"), choices=("peer", "client", "router"),
                   help="zenoh mode (env MAOPOSE_ZENOH_MODE)")
    g.add_argument("--connect", default=env("ZENOH_CONNECT", ""),
                   help="comma-separated endpoints to connect to, e.g. tcp/10.0.0.1:7447 (env MAOPOSE_ZENOH_CONNECT)")
    g.add_argument("--listen", default=env("ZENOH_LISTEN", ""),
                   help="comma-separated endpoints to listen on (env MAOPOSE_ZENOH_LISTEN)")
    g.add_argument("--zenoh-config", default=env("ZENOH_CONFIG"), help="a zenoh JSON5 config file (env MAOPOSE_ZENOH_CONFIG)")
    g.add_argument("--prefix", default=env("PREFIX", DEFAULT_PREFIX), help="key prefix (env MAOPOSE_PREFIX)")
    g.add_argument("--metrics-port", type=int, default=env("METRICS_PORT", -1, int),
                   help="serve Prometheus metrics on this port; 0 picks one, -1 none (env MAOPOSE_METRICS_PORT)")
    g.add_argument("--metrics-host", default=env("METRICS_HOST", "127.0.0.1"),
                   help="the address the metrics are served on: 127.0.0.1 (this machine only, the default) or "
                        "0.0.0.0 (every interface, for a Prometheus elsewhere) (env MAOPOSE_METRICS_HOST)")
    g.add_argument("--secure", default=env("SECURE"), metavar="DIR",
                   help="join a secure bus: TLS with this identity's client certificate from DIR (maopose certs) "
                        "(env MAOPOSE_SECURE)")
    g.add_argument("--identity", default=env("IDENTITY"),
                   help="the certificate's name in --secure DIR (default: the service's name; env MAOPOSE_IDENTITY)")
    g.add_argument("--log-level", default=env("LOG_LEVEL", "INFO"))
    g.add_argument("--rt-priority", type=int, default=env("RT_PRIORITY", 0, int),
                   help="run under SCHED_FIFO at this priority, 1-99 (needs CAP_SYS_NICE); 0: the normal "
                        "scheduler (env MAOPOSE_RT_PRIORITY)")
    return parser


def zenoh_config(mode="peer", connect="", listen="", path=None, tx_queue=None, secure=None, identity=None,
                 access=None):
    """A session's config. `tx_queue`: batches a link may queue before it drops (zenoh's default, 2,
    unless given): every put is its own batch (express), so a service that puts a burst each tick
    needs room for it, or a subscriber of the whole burst (the recorder) loses its tail. Raising it
    for every service made the plan queries' tails worse (more fallbacks), so only those that burst
    raise it. `secure`: the certificates' folder, `identity` this session's certificate, `access`
    (a router's) the access control (plumbing/security.py)."""
    config = zenoh.Config.from_file(path) if path else zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    connect = [e for e in connect.split(",") if e]
    listen = [e for e in listen.split(",") if e]
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(listen))
    if connect or listen:  # explicit endpoints: multicast scouting would only find strangers
        config.insert_json5("scouting/multicast/enabled", "false")
    if connect and not path:
        # a lost router is redialled after a quarter second, then at least every second (zenoh's
        # default backs off to 4 s): a restarted router has every service back within about a second
        config.insert_json5("connect/retry", json.dumps({"period_init_ms": 250, "period_max_ms": 1000}))
    # small payloads: shared memory gave worse tails here
    config.insert_json5("transport/shared_memory/enabled", "false")
    if tx_queue:
        config.insert_json5("transport/link/tx/queue/size/data", str(int(tx_queue)))
    if secure:
        from .security import check_secure_dir, insert
        check_secure_dir(secure, [identity])
        insert(config, secure, identity, listening=mode == "router", access=access)
    return config


class Bus:
    """One zenoh session with the project's keys, codec and metrics."""

    def __init__(self, service, ident, args, tx_queue=None, block=False):
        """`block`: a put waits for room instead of dropping (a replay, which must lose nothing,
        rather than a live service, which must never wait)."""
        run_realtime(getattr(args, "rt_priority", 0))  # first: the threads started below inherit it
        logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO),
                            format=f"%(asctime)s {service}[{ident}] %(levelname)s %(message)s")
        self.log = logging.getLogger(f"{service}.{ident}")
        self.service, self.ident = service, ident
        self.keys = Keys(args.prefix)
        port = None if args.metrics_port < 0 else args.metrics_port
        self.telemetry = Telemetry(service, port, self.log, getattr(args, "metrics_host", "127.0.0.1"))
        secure = getattr(args, "secure", None)
        identity = getattr(args, "identity", None) or service
        config = zenoh_config(args.mode, args.connect, args.listen, args.zenoh_config, tx_queue, secure, identity,
                              getattr(args, "access", None))
        try:
            self.session = zenoh.open(config)
        except zenoh.ZError as exc:
            where = f" with the certificate {identity} of {secure}" if secure else ""
            raise InputError(f"{service}: cannot join the bus at {args.connect or args.listen}{where}: "
                             f"{str(exc).splitlines()[0]}") from None
        self._keep = []     # subscribers, queryables and tokens live as long as the bus
        self._publishers = {}
        self._congestion = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP

    def put(self, key, kind, **fields):
        # every message is made, even one no subscriber matches yet: zenoh's matching status lags
        # the subscribers' declarations (a peer's first ticks) and a client never learns them
        self.put_raw(key, schema.encode(kind, **fields))

    def decode(self, key, kind, payload):
        """The fields of a message, or None after counting and logging it as bad."""
        try:
            return schema.decode(kind, payload)
        except schema.BadMessage as exc:
            self.telemetry.bad_message(str(key), str(exc))
            return None

    def subscribe(self, key, kind, handler):
        """handler(key, fields) for every good message on `key`; bad ones are counted and dropped."""
        def on_sample(sample):
            k = str(sample.key_expr)
            kind_here = kind or self.keys.kind_of(k)
            message = self.decode(k, kind_here, sample.payload.to_bytes())
            if message is not None:
                try:
                    handler(k, message)
                except Exception:  # a bug in one message's handling must not stop the service
                    self.telemetry.bad_message(k, "handler failed")
                    self.log.exception("handling a message on %s failed", k)
        self._keep.append(self.session.declare_subscriber(key, on_sample))

    def subscribe_raw(self, keys, handler, capacity=16, batch_wait_s=None):
        """handler(key, payload bytes, received_ns) for every sample on `keys` (one or a list),
        undecoded, one at a time on a thread of its own: samples wait in a channel, so slow handling
        never holds up the session's receiving (a held-up session makes the router drop what it
        sends us), and several keys (a backbone's cameras) are handled in turn, not by threads
        fighting over the GIL.

        With `batch_wait_s`, handler(list of (key, payload, received_ns)) instead: the samples that
        came within batch_wait_s of the first, as many as there are keys at most (a tick's frames of
        the cameras a process serves, handled together)."""
        keys = [keys] if isinstance(keys, str) else list(keys)
        if len(keys) == 1:
            subscriber = self.session.declare_subscriber(keys[0], zenoh.handlers.FifoChannel(capacity))
            self._keep.append(subscriber)
            receive = subscriber.recv
        else:  # zenoh reads no set of channels: each key's callback feeds one queue
            samples = queue.Queue(capacity * len(keys))

            def enqueue(sample):  # on zenoh's thread, which must never wait: a full queue drops, counted
                try:
                    samples.put_nowait(sample)
                except queue.Full:
                    self.telemetry.bad_message(str(sample.key_expr), f"dropped: its handler is {samples.maxsize} "
                                                                     "samples behind")
            for key in keys:
                self._keep.append(self.session.declare_subscriber(key, direct(enqueue)))
            self._keep.append(_Closer(samples))
            receive = samples.get

        def batch_of(first):
            batch = [first]
            deadline = time.monotonic() + batch_wait_s
            while len(batch) < len(keys):
                try:
                    sample = samples.get(timeout=max(0.0, deadline - time.monotonic()))
                except queue.Empty:
                    break
                if sample is None:
                    samples.put(None)  # closing: end after this batch
                    break
                batch.append(sample)
            return batch

        def read():
            while True:
                try:
                    sample = receive()
                except Exception:  # the subscriber was undeclared: the service is stopping
                    return
                if sample is None:  # the queue was closed
                    return
                batch = [sample] if batch_wait_s is None or len(keys) == 1 else batch_of(sample)
                received = [(str(s.key_expr), s.payload.to_bytes(), now_ns()) for s in batch]
                try:
                    if batch_wait_s is None:
                        handler(*received[0])
                    else:
                        handler(received)
                except Exception:  # as in subscribe(): one message's failure must not end the reading
                    for k, _, _ in received:
                        self.telemetry.bad_message(k, "handler failed")
                    self.log.exception("handling a message on %s failed", received[0][0])
        threading.Thread(target=read, daemon=True).start()

    def put_raw(self, key, payload):
        """Bytes as they are (a replayed message)."""
        self._publisher(key).put(payload)

    def _publisher(self, key):
        publisher = self._publishers.get(key)
        if publisher is None:
            publisher = self._publishers[key] = self.session.declare_publisher(  # express: no batching delay
                key, express=True, congestion_control=self._congestion)
        return publisher

    def queryable(self, key, handler, request_kind="plan_request", reply_kind="plan_reply"):
        """handler(request fields, respond) for every good request (a plan request by default);
        respond(reply fields, an error string, or None for no reply) may be called at once or later,
        from another thread (the query stays open until then). respond(..., key=K, last=False): a
        reply on another key K (a query asked with replies()) and more to come."""
        def on_query(query):
            k = str(query.key_expr)
            request = self.decode(k, request_kind, query.payload.to_bytes() if query.payload else b"")
            if request is None:
                query.reply_err(f"bad {request_kind.replace('_', ' ')}")
                query.drop()
                return

            def respond(result, key=key, last=True):
                if isinstance(result, str):
                    query.reply_err(result)
                elif result is not None:
                    query.reply(key, schema.encode(reply_kind, **result), express=True)
                if last:
                    query.drop()  # the query's end: the asker stops waiting
            handler(request, respond)
        self._keep.append(self.session.declare_queryable(key, direct(on_query)))

    def ask(self, key, request, timeout_s):
        """The first reply (ok or error) to a query on `key`, or None by the timeout."""
        return first_reply(self.session, key, request, timeout_s)

    def replies(self, key, request, timeout_s):
        """Every reply to a query on `key` as it comes, until the answering end or the timeout.
        Replies on any key are let through (a process answers for each of its agents on that
        agent's key, which a secure bus's access control checks): the asker checks each key."""
        return replies(self.session, key, request, timeout_s, any_key=True)

    def announce(self, service=None, ident=None):
        """A liveliness token: present while this process lives."""
        token = self.session.liveliness().declare_token(
            self.keys.alive(service or self.service, self.ident if ident is None else ident))
        self._keep.append(token)
        return token

    def watch_alive(self, service, on_change):
        """on_change(ident, alive) for every `service` token, those present now included."""
        def on_sample(sample):
            ident = str(sample.key_expr).rsplit("/", 1)[-1]
            on_change(ident, sample.kind == zenoh.SampleKind.PUT)
        self._keep.append(self.session.liveliness().declare_subscriber(self.keys.alive(service), on_sample,
                                                                        history=True))

    def close(self):
        for thing in reversed(self._keep):
            try:
                thing.undeclare()
            except Exception:
                pass
        self._keep.clear()
        self.session.close()


class _Closer:
    """Ends the reader of a queue of samples when the bus closes."""

    def __init__(self, samples):
        self.samples = samples

    def undeclare(self):
        self.samples.put(None)


class StopEvent(threading.Event):
    """Set by SIGINT or SIGTERM. Waiting for it without a timeout wakes twice a second: the kernel
    may hand the process's signal to any of its threads (zenoh's among them), and Python runs its
    handler only in the main thread, when that thread next runs; one asleep in an untimed wait could
    sleep through the signal for ever."""

    def wait(self, timeout=None):
        if timeout is not None:
            return super().wait(timeout)
        while not super().wait(0.5):
            pass
        return True


def stop_event():
    """A StopEvent: a service's main loop runs until SIGINT or SIGTERM sets it, or, started by
    `maopose up` (MAOPOSE_PARENT_PID), until that process is gone."""
    stop = StopEvent()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    parent = env("PARENT_PID", None, int)
    if parent:
        threading.Thread(target=_stop_when_orphaned, args=(parent, stop), daemon=True).start()
    return stop


def _stop_when_orphaned(parent_pid, stop):
    # a `maopose up` killed with SIGKILL cannot stop its services: each sees itself handed to
    # another parent and stops as at SIGTERM, rather than run on alone
    while not stop.wait(0.5):
        if os.getppid() != parent_pid:
            stop.set()


def run_service(main):
    """A service's entry point: main(), then an immediate exit with code 0; on an uncaught error a
    logged traceback and an immediate exit with code 1 (zenoh's threads would otherwise keep a
    broken service half alive)."""
    try:
        main()
        # main() has closed what it opened (the session, a file) and every other thread is a daemon:
        # skip the interpreter's teardown, whose last garbage collection took 4 s in the agent and
        # coordinator processes here (0.8-1.6 s in the others), and which a stop would wait for
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
    except InputError as exc:  # bad flags or environment: one line, as the CLI says it
        sys.stderr.write(f"{Path(sys.argv[0]).parent.name}: error: {exc}\n")
        sys.stderr.flush()
        os._exit(2)
    except Exception:
        logging.getLogger("maopose").exception("the service failed")
        logging.shutdown()
        sys.stderr.flush()
        os._exit(1)


def service_parser(description):
    return add_bus_args(argparse.ArgumentParser(description=description))


def first_reply(session, key, payload, timeout_s):
    """The first reply to a query (a zenoh Reply), or None by the timeout. Without consolidation:
    zenoh's default holds every reply back until the queryable's end of replies comes; our
    queryables answer once, so the first reply is the answer, ~0.1 ms sooner a query here."""
    for reply in replies(session, key, payload, timeout_s):
        return reply
    return None


def replies(session, key, payload, timeout_s, any_key=False):
    """The replies to a query as they come, unconsolidated; `any_key`: on keys other than the query's too."""
    return session.get(key, payload=payload, timeout=timeout_s, express=True, consolidation=zenoh.ConsolidationMode.NONE,
                       accept_replies=zenoh.ReplyKeyExpr.ANY if any_key else zenoh.ReplyKeyExpr.MATCHING_QUERY)


def direct(callback):
    """`callback` run on zenoh's own receiving thread: zenoh-python otherwise hands every sample to
    a Python thread of the callback's own, one more wake-up a message. Only for callbacks that
    return at once and never wait for the bus (a sample queued, a query's request decoded and
    answered): a callback that waited would hold up everything the session receives."""
    return zenoh.handlers.Callback(callback, indirect=False)


def now_ns():
    return time.time_ns()
