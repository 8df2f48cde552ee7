"""How well a 2D backbone finds people in rendered views: the mean error of visible and hidden
joints of the people it found, the share of people found, and both by the camera's elevation and
by the person's height in pixels (the figures real backbones are judged by)."""

import numpy as np

from ..metrics import assign, mean_joint_distance

ELEVATION_BINS_DEG = (-90, 15, 35, 55, 90)
HEIGHT_BINS_PX = (0, 60, 100, 150, 10_000)
MATCH_PX = 40.0        # a detection further than this (mean over joints, at 456 px wide) is nobody's
MIN_JOINTS = 4         # people with fewer joints in the image are not counted as to be found


def match(view, people):
    """[(person index in the view, detected (J, 3) at the view's size)] of one view's detections."""
    present = view.in_image.sum(1) >= MIN_JOINTS
    if len(people) == 0 or not present.any():
        return []
    cost = np.where(present[None], mean_joint_distance(people[..., :2], view.uv_px, view.in_image), np.inf)
    rows, cols = assign(cost, MATCH_PX * view.image.shape[1] / 456)
    return [(c, people[r]) for r, c in zip(rows, cols)]


def score(views, detections):
    """`views` (backbones.views.View) and each one's detected people (n, J, 3) at the view's size ->
    {"visible_joint_error_px", "hidden_joint_error_px", "people_found", "false_people_per_view",
    "by_elevation", "by_height_px"}; false_people_per_view: detections that are nobody (fragments of a
    person the grouping split, or nothing), a view's mean."""
    rows = []   # (elevation, height, found, visible errors, hidden errors) per person to be found
    false_people = []
    for view, people in zip(views, detections):
        found = dict(match(view, people))
        false_people.append(len(people) - len(found))
        for p in np.flatnonzero(view.in_image.sum(1) >= MIN_JOINTS):
            errors = np.full(view.uv_px.shape[1], np.nan)
            if p in found:
                errors = np.linalg.norm(found[p][:, :2] - view.uv_px[p], axis=-1)
            rows.append((view.elevation_deg, view.height_px[p], p in found,
                         errors[view.seen[p]], errors[view.in_image[p] & ~view.seen[p]]))

    def summary(subset):
        vis = np.concatenate([r[3] for r in subset if r[2]] or [np.zeros(0)])
        hid = np.concatenate([r[4] for r in subset if r[2]] or [np.zeros(0)])
        vis, hid = vis[np.isfinite(vis)], hid[np.isfinite(hid)]
        return {"visible_joint_error_px": float(vis.mean()) if vis.size else None,
                "hidden_joint_error_px": float(hid.mean()) if hid.size else None,
                "people_found": float(np.mean([r[2] for r in subset])) if subset else None, "people": len(subset)}

    def binned(key, edges, name):
        return [{name: [edges[i], edges[i + 1]], **summary([r for r in rows if edges[i] <= r[key] < edges[i + 1]])}
                for i in range(len(edges) - 1)]

    return {**summary(rows), "false_people_per_view": float(np.mean(false_people)) if false_people else None,
            "by_elevation": binned(0, ELEVATION_BINS_DEG, "elevation_deg"),
            "by_height_px": binned(1, HEIGHT_BINS_PX, "height_px")}
