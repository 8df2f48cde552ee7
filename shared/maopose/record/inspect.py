"""`maopose inspect`: what a session file holds, whether every tick is whole, its MPJPE and how
the ticks kept time."""

import numpy as np

from ..plumbing.keys import Keys
from ..plumbing.schema import BadMessage, decode
from ..timing import commit_timing
from .session import SESSION_METADATA, Session, TruncatedSession


def inspect_session(path, truncated_ok=False):
    """A summary of a session; SessionError if the file cannot be read to its end, unless it is
    only truncated and `truncated_ok`: then it sums up what was read, and "truncated" says how far."""
    session = Session(path)
    channels, ticks_of = {}, {}
    first_ns = last_ns = None
    mpjpe, messages, bad = [], 0, 0
    commits = []
    keys = None
    truncated = None
    try:
        for m in session.messages():
            if keys is None:
                keys = Keys(session.metadata.get(SESSION_METADATA, {}).get("prefix", "maopose"))
            messages += 1
            c = channels.setdefault(m.topic, {"topic": m.topic, "schema": m.schema, "encoding": m.encoding,
                                              "messages": 0})
            c["messages"] += 1
            first_ns = m.log_ns if first_ns is None else min(first_ns, m.log_ns)
            last_ns = m.log_ns if last_ns is None else max(last_ns, m.log_ns)
            if m.encoding != "msgpack":
                continue
            kind = keys.kind_of(m.topic)
            try:
                fields = decode(kind, m.data) if kind else {}
            except BadMessage:  # recorded as it came; counted, not used
                bad += 1
                continue
            if fields.get("tick", -1) >= 0:
                ticks_of.setdefault(m.topic, set()).add(fields["tick"])
            if kind == "eval":
                mpjpe.append(fields["mpjpe_mm"])
            elif kind == "commit" and fields["tick"] >= 0:
                commits.append(fields)
    except TruncatedSession as exc:
        if not truncated_ok:
            raise
        truncated = str(exc)
    committed = ticks_of.get(keys.commit, set()) if keys else set()
    captured = ticks_of.get(keys.truth, set()) if keys else set()
    # every tick the coordinator committed should be on every per-tick channel of the session; a
    # capture after the last commit was in flight when the run stopped
    missing = {topic: len(committed - ticks) for topic, ticks in sorted(ticks_of.items()) if committed - ticks}
    complete = sum(all(t in ticks for ticks in ticks_of.values()) for t in committed)
    in_flight = sum(t > max(committed, default=-1) for t in captured)
    timing = commit_timing(commits)
    return {
        "path": str(path),
        "bytes": session.size,
        "messages": messages,
        "start_ns": first_ns,
        "duration_s": (last_ns - first_ns) / 1e9 if messages else 0.0,
        "ticks": len(committed),
        "complete_ticks": complete,
        "in_flight_at_stop": in_flight,
        "missing_messages": missing,
        "mpjpe_mm": float(np.mean(mpjpe)) if mpjpe else None,
        "deadline_misses": timing["deadline_misses"],
        "fallbacks": timing["fallbacks"],
        # the world's clock to the coordinator's: across hosts, their offset counts too
        "latency_ms": {"capture_to_commit": timing["capture_to_commit"], "consensus": timing["consensus"]},
        "bad_messages": bad,
        "metadata": session.metadata.get(SESSION_METADATA, {}),
        **({"truncated": truncated} if truncated else {}),
        "channels": sorted(channels.values(), key=lambda c: c["topic"]),
    }


def format_summary(s):
    width = max((len(c["topic"]) for c in s["channels"]), default=5)
    lat, rnd = s["latency_ms"]["capture_to_commit"], s["latency_ms"]["consensus"]
    lines = [f"{s['path']}: {s['messages']} messages, {s['bytes'] / 1e6:.1f} MB, {s['duration_s']:.1f} s",
             f"{s['ticks']} ticks committed, {s['complete_ticks']} with every message"
             + (f"; missing: {s['missing_messages']}" if s["missing_messages"] else "")
             + (f"; {s['in_flight_at_stop']} more captured as the run stopped" if s["in_flight_at_stop"] else ""),
             "MPJPE over the session: " + ("-" if s["mpjpe_mm"] is None else f"{s['mpjpe_mm']:.2f} mm")
             + (f"; {s['bad_messages']} bad messages recorded as they came" if s["bad_messages"] else ""),
             f"{s['deadline_misses']} deadline misses, {s['fallbacks']} fallbacks"
             + ("; capture to commit p50 {p50:.2f} ms, p99 {p99:.2f} ms".format(**lat) if lat["p50"] is not None else "")
             + ("; Consensus round p50 {p50:.2f} ms, p99 {p99:.2f} ms".format(**rnd) if rnd["p50"] is not None else ""),
             "session: " + ", ".join(f"{k}={v}" for k, v in s["metadata"].items() if v != ""),
             "", f"{'topic':<{width}}  {'schema':<28} {'encoding':<9} messages"]
    lines += [f"{c['topic']:<{width}}  {c['schema']:<28} {c['encoding']:<9} {c['messages']:8d}" for c in s["channels"]]
    return "\n".join(lines)
