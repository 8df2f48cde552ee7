"""A picture of a session, drawn from its file: the dome, the cameras and the skeletons of one tick
in 3D (what Foxglove's 3D panel shows), and MPJPE over the whole session."""

import numpy as np

from ..errors import InputError
from ..plumbing.keys import Keys
from ..plumbing.schema import BadMessage, decode, joints_from_wire
from ..skeleton import BONES
from .replay import read_whole
from .session import SessionError, session_dome
from .scene import person_color


def render_session(path, out_png, tick=None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    messages, meta = read_whole(path, lambda m: m.encoding == "msgpack" and "/feature/" not in m.topic)
    keys = Keys(meta.get("prefix", "maopose"))
    dome = session_dome(meta)
    wanted = {"pose3d": {}, "truth": {}, "frame": {}, "eval": {}}
    for m in messages:
        kind = keys.kind_of(m.topic)
        if kind in wanted:
            try:
                fields = decode(kind, m.data)
            except BadMessage:
                continue
            if kind == "frame":  # where the camera was: its viewpoint's, or a moving camera's own pose
                pose = fields["camera_pose"]
                at = dome.positions[fields["viewpoint"]] if pose is None else -pose[:, :3].T @ pose[:, 3]
                wanted[kind].setdefault(fields["tick"], {})[fields["camera"]] = at
            else:
                wanted[kind][fields["tick"]] = fields
    ticks = sorted(set(wanted["pose3d"]) & set(wanted["frame"]))
    if not ticks:
        raise SessionError(f"{path}: no tick with both frames and 3D poses to draw")
    if tick is not None and not ticks[0] <= tick <= ticks[-1]:
        raise InputError(f"--tick {tick}: {path} has ticks {ticks[0]}-{ticks[-1]} to draw")
    # a tick the session lost (no frames or no 3D poses) is drawn as the nearest one it has
    tick = ticks[len(ticks) // 2] if tick is None else min(ticks, key=lambda t: abs(t - tick))

    # the dome's own axes, up as z, metres; the drones' world is drawn round its cameras' centroid
    axes = dome.axes()
    cams = np.array(list(wanted["frame"][tick].values()))
    moving = meta.get("world", "dome") == "drones"
    centre = cams.mean(0) * np.array([1.0, 0.0, 1.0]) + dome.center * np.array([0.0, 1.0, 0.0]) if moving \
        else dome.center

    def to_m(p_cm):
        return (np.asarray(p_cm) - centre) @ axes.T / 100.0

    fig = plt.figure(figsize=(12, 6))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    if not moving:
        ax.scatter(*to_m(dome.positions).T, s=6, c="0.6", label=f"dome: {dome.size} viewpoints")
    c = to_m(cams)
    ax.scatter(*c.T, s=60, c="goldenrod", marker="s", label=f"{len(cams)} {'drones' if moving else 'cameras'} "
                                                              f"at tick {tick}")
    for xyz in c:  # each camera looks at the centre
        ax.plot(*np.stack([xyz, xyz * 0.8]).T, c="goldenrod", lw=2)
    truth = wanted["truth"].get(tick)
    if truth is not None:
        for person, valid in zip(to_m(truth["joints_cm"]), truth["valid"]):
            for a, b in BONES[valid[BONES].all(1)]:
                ax.plot(*person[[a, b]].T, c="0.5", lw=1, alpha=0.6)
    estimate = joints_from_wire(wanted["pose3d"][tick]["people"])[..., :3]
    for person, ident in zip(estimate, wanted["pose3d"][tick]["ids"]):
        known = np.isfinite(person).all(-1)
        p = to_m(np.where(known[:, None], person, dome.center))
        for a, b in BONES[known[BONES].all(1)]:
            ax.plot(*p[[a, b]].T, c=person_color(int(ident))[:3], lw=2)
    ax.set_xlabel("x (m)"), ax.set_ylabel("y (m)"), ax.set_zlabel("up (m)")
    ax.set_box_aspect((1, 1, 0.7))
    ax.set_title(f"{meta['scene']} seed {meta['seed']}: estimate (colour) and truth (grey), tick {tick}")
    ax.legend(loc="upper left", fontsize=8)

    ax2 = fig.add_subplot(1, 2, 2)
    evals = sorted(wanted["eval"])
    ax2.plot(evals, [wanted["eval"][t]["mpjpe_mm"] for t in evals], lw=1)
    ax2.axvline(tick, c="goldenrod", ls="--", lw=1)
    ax2.set_xlabel("tick"), ax2.set_ylabel("MPJPE (mm)")
    ax2.set_title(f"MPJPE over the session ({len(evals)} ticks)")
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return tick
