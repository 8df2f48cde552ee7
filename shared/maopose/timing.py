"""Summaries of how a run kept time, shared by `maopose up`, `maopose inspect` and the benchmarks."""

import numpy as np


def percentiles_ms(values_s):
    """p50 and p99 in milliseconds of durations in seconds (None for no durations)."""
    v = np.asarray(values_s, float) * 1e3
    if v.size == 0:
        return {"p50": None, "p99": None}
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99))}


def commit_timing(commits):
    """How committed ticks kept time, from their commit messages alone (`maopose up` reads them off
    the bus, `maopose inspect` from a session): deadline misses, fallbacks, capture→commit and the
    Consensus round."""
    return {"deadline_misses": sum(bool(c["deadline_missed"]) for c in commits),
            "fallbacks": sum(len(c["fallbacks"]) for c in commits),
            "capture_to_commit": percentiles_ms([(c["commit_ns"] - c["capture_ns"]) / 1e9 for c in commits]),
            "consensus": percentiles_ms([c["consensus_s"] for c in commits])}
