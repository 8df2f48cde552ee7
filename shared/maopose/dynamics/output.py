"""A refined clip as an MCAP session Foxglove opens: the refined skeleton on a channel of its own
(`/refined`), drawn beside the raw estimate (`/pose3d`) and the truth (`/truth`), the contacts asked
for and made (`/refined/contacts`, JSON), the fitted scene objects (`/refined/objects`) and the figures
(`/refined/figures`, JSON)."""

import numpy as np
from foxglove import messages as fg

from ..record.scene import TOPIC_POSE3D, TOPIC_REFINED, TOPIC_TRUTH, TRUTH_COLOR, SceneDrawer, person_color
from ..record.session import SessionWriter
from ..world.chairs import Boxes
from ..world.people import END_EFFECTORS

TOPIC_CONTACTS, TOPIC_FIGURES, TOPIC_OBJECTS = "/refined/contacts", "/refined/figures", "/refined/objects"
REFINED_COLOR = (1.0, 0.55, 0.0, 1.0)
CONTACTS_SCHEMA = {"title": "maopose.refined_contacts", "type": "object",
                   "properties": {"frame": {"type": "integer"},
                                  "estimated": {"type": "object"}, "character": {"type": "object"}}}
FIGURES_SCHEMA = {"title": "maopose.refine_figures", "type": "object"}


def write_refined(path, clip, refined, figures, metadata, dome):
    """Write `path`; `metadata` the source session's (or the run's) plus what was refined; the fitted
    seat the motion was played on (and the true one, where the world knows it) on /refined/objects."""
    writer = SessionWriter(path, {**metadata, "refined_person": clip.person, "refined_from": clip.about.get("source")})
    drawer = SceneDrawer(dome)
    ns = clip.capture_ns if clip.capture_ns is not None else (np.arange(len(clip.raw_cm)) / clip.fps * 1e9).astype(int)
    ident = [clip.person]
    try:
        for k, t_ns in enumerate(int(v) for v in ns):
            for topic, message in drawer.skeletons(TOPIC_REFINED, t_ns, refined.joints_cm[k:k + 1], ident,
                                                   lambda i: REFINED_COLOR):
                writer.drawn(topic, message, t_ns)
            for topic, message in drawer.skeletons(TOPIC_POSE3D, t_ns, clip.raw_cm[k:k + 1], ident, person_color):
                writer.drawn(topic, message, t_ns)
            if clip.truth_cm is not None:
                for topic, message in drawer.skeletons(TOPIC_TRUTH, t_ns, clip.truth_cm[k:k + 1], ident,
                                                       lambda i: TRUTH_COLOR):
                    writer.drawn(topic, message, t_ns)
            writer.json(TOPIC_CONTACTS, CONTACTS_SCHEMA,
                        {"frame": k, "estimated": dict(zip(END_EFFECTORS, map(bool, refined.contacts[k]))),
                         "character": dict(zip(END_EFFECTORS, map(bool, refined.touched[k])))}, t_ns)
        if refined.seat is not None:
            writer.drawn(TOPIC_OBJECTS, fg.SceneUpdate(entities=[
                drawer.boxes(int(ns[0]), "seat", Boxes.from_list([refined.seat.to_world()]), REFINED_COLOR)] + (
                [drawer.boxes(int(ns[0]), "true_seat", Boxes.from_list([clip.seat.to_world()]), TRUTH_COLOR)]
                if clip.seat is not None else [])), int(ns[0]))
        writer.json(TOPIC_FIGURES, FIGURES_SCHEMA, figures, int(ns[-1]))
    finally:
        writer.close()
