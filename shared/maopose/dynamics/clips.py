"""Where a person's captured motion comes from: a recorded session's 3D poses (`pose3d`, with its
`truth` where the world recorded it), or an in-process run of the pipeline as `maopose eval` runs it."""

import numpy as np

from ..errors import InputError
from ..fusion.views import HELD_CONFIDENCE
from ..plumbing.keys import Keys
from ..plumbing.schema import BadMessage, decode
from ..record.replay import read_whole
from ..world.scenes import SCENES, make_people
from .refine import WINDOW_S, Clip
from .scene import seat_of

SAME_PERSON_CM = 30.0     # an estimate this near a true person, at the median joint, is that person


def seconds_span(text, flag, example="0:4"):
    """(A, B) seconds of an "A:B" flag value; InputError naming `flag` otherwise."""
    try:
        lo, hi = (float(v) for v in str(text).split(":"))
    except ValueError:
        raise InputError(f"{flag} {text!r}: expected A:B in seconds, e.g. {example}") from None
    return lo, hi


def _span(seconds, fps, frames, where):
    """Frame range [a, b) of a "A:B" seconds string (None: all) within `frames`."""
    if seconds is None:
        a, b = 0, frames
    else:
        lo, hi = seconds_span(seconds, "--seconds")
        a, b = int(round(lo * fps)), int(round(hi * fps))
        if not 0 <= a < b <= frames:
            raise InputError(f"--seconds {seconds}: outside {where}, which holds 0:{frames / fps:g} s")
    if (b - a) / fps < WINDOW_S + 1.0 / fps:
        raise InputError(f"--seconds: {(b - a) / fps:g} s of {where} is too short for one {WINDOW_S:g} s window "
                         "and a step; give a longer clip")
    return a, b


def session_clip(path, person=None, seconds=None):
    """One person's Clip from a session file; `person` the pose3d id (default: the first)."""
    messages, meta = read_whole(path, lambda m: m.topic.endswith("/pose3d") or m.topic.endswith("/truth"))
    keys = Keys(meta.get("prefix", "maopose"))
    poses, truths = {}, {}
    for m in messages:
        kind = "pose3d" if m.topic == keys.pose3d else "truth"
        try:
            fields = decode(kind, m.data)
        except BadMessage:
            continue      # counted by the recorder when it was written; a refine reads what is whole
        (poses if kind == "pose3d" else truths)[fields["tick"]] = fields
    if not poses:
        raise InputError(f"{path}: no 3D poses in this session (no {keys.pose3d} messages)")
    ticks = np.array(sorted(poses))
    ids = sorted({int(i) for p in poses.values() for i in p["ids"]})
    person = ids[0] if person is None else person
    if person not in ids:
        raise InputError(f"--person {person}: not in {path} (its 3D poses have ids {ids})")
    fps = float(meta.get("fps", 10.0))
    a, b = _span(seconds, fps, len(ticks), path)
    ticks = ticks[a:b]
    raw = np.full((len(ticks), 19, 3), np.nan)
    fresh = np.zeros((len(ticks), 19), bool)
    for k, tick in enumerate(ticks):
        p = poses[tick]
        rows = np.flatnonzero(np.asarray(p["ids"]) == person)
        if len(rows):
            joints = np.asarray(p["people"])[rows[0]]
            known = joints[:, 3] > 0
            raw[k, known] = joints[known, :3]
            fresh[k] = joints[:, 3] > HELD_CONFIDENCE
    truth = contacts = seat = None
    if all(t in truths for t in ticks):
        stacked = [np.asarray(truths[t]["joints_cm"]) for t in ticks]
        if person < min(len(s) for s in stacked):     # the sim backbone's ids are the world's people
            truth = np.array([s[person] for s in stacked])
            if np.nanmedian(np.linalg.norm(raw - truth, axis=-1)) > SAME_PERSON_CM:
                truth = None      # ids of a tracker's own (a pixel backbone): not the world's person
            else:
                contacts, seat = _world_contacts(meta, ticks, person, truth)
    return Clip(raw, fresh, fps, person, truth, contacts,
                {"source": str(path), "scene": meta.get("scene"), "seed": meta.get("seed"),
                 "ticks": [int(ticks[0]), int(ticks[-1])]}, np.array([poses[t]["capture_ns"] for t in ticks]), seat)


def _world_contacts(meta, ticks, person, truth):
    """The true contacts of a procedural scene and the person's chair (a Seat, None if they stand),
    from the world the session's metadata names, if it is the one recorded (the joints agree);
    (None, None) otherwise."""
    scene = meta.get("scene", "")
    if scene not in SCENES:
        return None, None
    # session metadata values are strings (MCAP metadata)
    people = make_people(scene, int(ticks[-1]) + 1, float(meta.get("fps", 10.0)),
                         int(meta["people"]) if meta.get("people") else None, int(meta.get("seed", 0)))
    if person >= people.count or np.abs(people.joints_cm[ticks, person] - truth).max() > 1.0:
        return None, None
    return people.contacts[ticks, person], seat_of(people, person)


def eval_clip(scene, seed, seconds, person=0, cameras=5, policy="fixed", fps=10.0):
    """One person's Clip from the pipeline run in one process (what `maopose eval` runs)."""
    clips = eval_clips(scene, seed, seconds, cameras, policy, fps)
    if not 0 <= person < len(clips):
        raise InputError(f"--person {person}: the {scene} scene at seed {seed} has people 0 to {len(clips) - 1}")
    return clips[person]


def eval_clips(scene, seed, seconds, cameras=5, policy="fixed", fps=10.0):
    """Every person's Clip of one in-process run over `seconds` ("A:B")."""
    from ..evaluate import EvalSettings, make_world, run_episode
    from ..policy.planner import make_planner

    end = seconds_span(seconds, "--seconds")[1] if seconds else 4.0
    frames = int(round(end * fps)) + 1
    settings = EvalSettings(scene=scene, cameras=(cameras,), frames=frames, seeds=1, seed_base=seed, fps=fps)
    world = make_world(settings, seed)
    a, b = _span(seconds, fps, frames, f"the {frames / fps:g} s run")
    episode = run_episode(world, make_planner(policy, settings.world), cameras, seed, keep_estimates=True)
    raw, fresh = np.array(episode.estimates_cm)[a:b], np.array(episode.fresh)[a:b]
    truth, contacts = world.people.joints_cm[a:b], world.people.contacts[a:b]
    about = {"source": "eval", "scene": scene, "seed": seed, "policy": policy, "cameras": cameras}
    return [Clip(raw[:, p], fresh[:, p], fps, p, truth[:, p], contacts[:, p], about, seat=seat_of(world.people, p))
            for p in range(world.people.count)]
