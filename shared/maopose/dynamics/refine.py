"""Refining one person's captured motion with physics: contacts estimated, a character fitted to
the person, the estimate turned into a reference q̂, a sequence of tracking policies trained over
short overlapping windows, each window played from where the last one left the character; and the
figures that say what it changed."""

import copy
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..skeleton import INDEX
from ..world.gait import ANKLE_CM
from . import scene
from .character import CONTROL_HZ, Bones, Character, from_sim, to_sim
from .contacts import SOLE_CM, learned_contacts, rule_contacts, scores
from .ppo import PPOArgs, train_window, run_policy
from .reference import FEET, fill_gaps, make_reference
from .tracking import Tracker

WINDOW_S, HOP_S = 1.0, 0.5
GAP_S = 0.5                 # a joint (or a person) unseen this long is a gap
CONVERGED_REWARD = 0.6      # a window whose played policy averages less (or falls) did not converge


@dataclass
class Clip:
    """One person's estimate as the system gave it, and the truth where the world knows it."""
    raw_cm: np.ndarray            # (T, J, 3) as published (joints carried from earlier ticks included)
    fresh: np.ndarray             # (T, J) triangulated at that tick
    fps: float
    person: int
    truth_cm: np.ndarray = None   # (T, J, 3)
    contacts: np.ndarray = None   # (T, 4) true END_EFFECTORS contacts
    about: dict = field(default_factory=dict)
    capture_ns: np.ndarray = None  # (T,) when each frame was captured (a session's), else from fps
    seat: object = None           # dynamics.scene.Seat: what the person truly sits on (the world's chair)

    @property
    def seconds(self):
        return len(self.raw_cm) / self.fps


@dataclass
class Refined:
    joints_cm: np.ndarray         # (T, J, 3) the character's motion at the clip's frames
    contacts: np.ndarray          # (T, 4) estimated contacts (what the character was asked to touch)
    touched: np.ndarray           # (T, 4) what the character touched
    windows: list                 # per window: start_s, end_s, converged, fell, mean_reward, steps
    assist_fraction: float        # the root assist's mean force over body weight
    seconds: float
    seat: object = None           # the seat the motion was played on (None: the person never sits)
    seat_estimate: object = None  # the first estimate of the seat
    seat_fit: dict = None         # the seats fitted (by the played values and by the critics), their
    #                               sums of f_n beside the first estimate's, and which seat was played


def windows_of(frames, hz=CONTROL_HZ, window_s=WINDOW_S, hop_s=HOP_S):
    """[(start, end)] control steps of overlapping windows covering `frames` steps."""
    size, hop = int(round(window_s * hz)), int(round(hop_s * hz))
    if frames < size:
        raise ValueError(f"{frames / hz:.2f} s is shorter than one window ({window_s:g} s)")
    starts = list(range(0, frames - size + 1, hop))
    if starts[-1] + size < frames:
        starts.append(frames - size)
    return [(s, s + size) for s in starts]


def refine_clip(clip, ppo=PPOArgs(), classifier=None, progress=None, objects=True, seat_choice="fitted"):
    """Refine `clip` with PPO budget `ppo` per window; contacts by `classifier` (a ContactNet, as
    contacts.load_classifier gives) or, where None, the height/speed rule. A person who sits gets a
    seat: first estimated from their pelvis, then fitted by the windows' values, and the motion is
    played on the fitted seat (`seat_choice` "estimate": on the first estimate). `objects` False: no
    seat, the root assist alone holds a sitter up. Returns Refined."""
    started = time.perf_counter()
    seen = np.where(clip.fresh[..., None], clip.raw_cm, np.nan)
    filled, seen_at_all = fill_gaps(seen)
    contacts = (learned_contacts(filled, clip.fps, classifier) if classifier is not None
                else rule_contacts(filled, clip.fps))
    bones = Bones.measure(seen)
    first_seat = scene.estimate_seat(to_sim(filled), ANKLE_CM / 100.0 + bones.thigh + bones.shin, clip.fps) \
        if objects else None
    character = Character(bones, seat=first_seat is not None)
    seated = scene.in_use(first_seat, to_sim(filled)[:, INDEX["body_center"]]) if first_seat is not None else None
    reference = make_reference(character, filled, contacts, clip.fps, seated=seated, unseen=~seen_at_all)
    spans = windows_of(reference.frames)
    agents, results, agent = [], [], None
    for start, end in spans:
        result = train_window(character, reference, start, end, ppo, agent, progress, first_seat)
        agent = result.agent
        agents.append(copy.deepcopy(agent))   # the next window trains on from it; its value function is kept
        results.append(result)
    seat, fit = first_seat, None
    if first_seat is not None:
        played = _play(character, reference, spans, agents, first_seat)
        windows = [(_values(a), s, e) for a, (s, e) in zip(agents, played["states"])]
        critic, critic_sum, critic_first = scene.fit_by_critic(first_seat, windows)
        fitted, fitted_sum, first_sum = scene.fit_by_returns(
            first_seat, lambda e: _play(character, reference, spans, agents, e)["return"])
        fit = {"played": seat_choice, "fitted": fitted, "critic": critic,
               "value_sums": {"fitted": fitted_sum, "first_estimate": first_sum},
               "critic_value_sums": {"fitted": critic_sum, "first_estimate": critic_first}}
        seat = fitted if seat_choice == "fitted" else first_seat
    played = _play(character, reference, spans, agents, seat)
    windows = [{"start_s": start / CONTROL_HZ, "end_s": end / CONTROL_HZ, "fell": fell,
                "mean_reward": float(np.mean(rewards)) if len(rewards) else 0.0,
                "converged": bool(not fell and len(rewards) and np.mean(rewards) >= CONVERGED_REWARD),
                "steps": r.steps, "training_falls": r.falls, "training_episodes": r.episodes}
               for (start, end), r, (rewards, fell) in zip(spans, results, played["outcomes"])]
    joints = np.array(played["joints"][:reference.frames])
    at = np.clip(np.round(np.arange(len(clip.raw_cm)) / clip.fps * CONTROL_HZ).astype(int), 0, len(joints) - 1)
    weight = character.bones.mass_kg * 9.81
    assist = played["assist"]
    push = np.linalg.norm(np.array(assist)[:, :3], axis=-1).mean() / weight if assist else 0.0
    return Refined(from_sim(joints[at]), contacts, np.array(played["touched"])[at], windows, float(push),
                   time.perf_counter() - started, seat, first_seat, fit)


def _values(agent):
    def values(obs):
        with torch.no_grad():
            return agent.value(torch.from_numpy(np.asarray(obs, np.float32))).numpy()
    return values


def _play(character, reference, spans, agents, seat):
    """The windows' policies played in turn on `seat` (or none), each from where the last left the
    character, up to the next window's start: the joints, contacts and root assist of every control
    step, each window's (rewards, fell), its states at its start and end (the state without the
    seat, and the pelvis) and the rewards' sum ("return") for scene fitting."""
    player = Tracker(character, reference, 0, reference.frames, 1, seat)
    player.reset(0, 0)
    joints, touched = [character.joints_m(player.data[0])], [player.contacts(0)]
    out = {"assist": [], "outcomes": [], "states": []}
    for n, ((start, end), agent) in enumerate(zip(spans, agents)):
        stop = spans[n + 1][0] if n + 1 < len(spans) else reference.frames - 1
        player.start, player.end = start, end
        at_start = (player.state(0), player.data[0].xpos[character.pelvis].copy())
        played, touching, pushed, rewards, fell = run_policy(player, agent, 0, stop - start)
        joints += list(played)
        touched += list(touching)
        out["assist"] += list(pushed)
        out["states"].append((at_start, (player.state(0), player.data[0].xpos[character.pelvis].copy())))
        if fell:      # the rest of the window is the reference's, the next starts from it, and it is said
            joints += list(reference.joints_m[start + len(played) + 1:stop + 1])
            touched += list(reference.contacts[start + len(played) + 1:stop + 1])
            player.reset(0, stop)
        out["outcomes"].append((rewards, bool(fell)))
    out.update(joints=joints, touched=touched, **{"return": float(sum(np.sum(r) for r, _ in out["outcomes"]))})
    return out


# --- the figures (NaN where the raw estimate had nothing yet: means over what is there) ----------------
def _mean(x):
    x = np.asarray(x, float)
    return float(np.nanmean(x)) if np.isfinite(x).any() else None


def mpjpe_mm(a_cm, b_cm, frames=None, joints=None):
    """Mean joint error (mm) over `frames` (bool (T,)) and `joints` (bool (T, J)), all by default."""
    e = np.linalg.norm(a_cm - b_cm, axis=-1) * 10.0
    if joints is not None:
        e = np.where(joints, e, np.nan)
    return _mean(e if frames is None else e[frames])


def foot_skate_cm_s(joints_cm, contacts, fps):
    """Mean floor speed of the feet while in contact (contacts (T, 4), feet first)."""
    v = np.linalg.norm(np.diff(joints_cm[:, FEET][..., [0, 2]], axis=0), axis=-1) * fps
    planted = contacts[1:, :2] & contacts[:-1, :2]
    return _mean(v[planted])


def penetration_cm(joints_cm):
    """Mean depth of the soles below the floor (a flat foot puts its ankle SOLE_CM up)."""
    return _mean(np.clip(SOLE_CM[0] - (-joints_cm[:, FEET, 1]), 0.0, None))


def jerk_cm_s3(joints_cm, fps):
    if len(joints_cm) < 4:
        return None
    return _mean(np.linalg.norm(np.diff(joints_cm, n=3, axis=0) * fps ** 3, axis=-1))


def gaps(fresh, fps, gap_s=GAP_S):
    """(T, J) bool: the joint-frames inside runs of at least gap_s in which that joint (or the whole
    person) was not triangulated."""
    unseen = ~fresh
    change = np.vstack([np.ones((1, unseen.shape[1]), bool), unseen[1:] != unseen[:-1]])
    run = np.cumsum(change, 0)                      # (T, J) which run of its column a frame is in
    out = np.zeros_like(unseen)
    for j in range(unseen.shape[1]):                # 19 columns, once per clip
        length = np.bincount(run[:, j])
        out[:, j] = unseen[:, j] & (length[run[:, j]] >= gap_s * fps - 1e-9)
    return out


def figures(clip, refined):
    """The issue's figures, refined ÷ raw where a ratio, against the truth where the clip has it."""
    raw = clip.raw_cm
    interpolated, _ = fill_gaps(np.where(clip.fresh[..., None], raw, np.nan))
    truth_contacts = clip.contacts if clip.contacts is not None else refined.contacts
    f = {"seconds": refined.seconds, "clip_s": clip.seconds,
         "foot_skate_ratio": _ratio(foot_skate_cm_s(refined.joints_cm, truth_contacts, clip.fps),
                                    foot_skate_cm_s(raw, truth_contacts, clip.fps)),
         "penetration_cm": penetration_cm(refined.joints_cm), "raw_penetration_cm": penetration_cm(raw),
         "jerk_ratio": _ratio(jerk_cm_s3(refined.joints_cm, clip.fps), jerk_cm_s3(raw, clip.fps)),
         "no_fall_fraction": float(np.mean([not w["fell"] for w in refined.windows])),
         "windows": len(refined.windows), "converged_windows": int(sum(w["converged"] for w in refined.windows)),
         "root_assist_fraction_of_weight": refined.assist_fraction}
    if clip.truth_cm is not None:
        in_gap = gaps(clip.fresh, clip.fps)
        known = np.isfinite(raw).all(-1)        # both scored on the joints the raw estimate had
        raw_mm, refined_mm = mpjpe_mm(raw, clip.truth_cm), mpjpe_mm(refined.joints_cm, clip.truth_cm, joints=known)
        f.update({"mpjpe_ratio": _ratio(refined_mm, raw_mm), "raw_mpjpe_mm": raw_mm, "refined_mpjpe_mm": refined_mm,
                  "gap_joint_frames": int(in_gap.sum()),
                  "gap_mpjpe_ratio_vs_interpolation": _ratio(mpjpe_mm(refined.joints_cm, clip.truth_cm, joints=in_gap),
                                                             mpjpe_mm(interpolated, clip.truth_cm, joints=in_gap))})
    if refined.seat_estimate is not None:
        fit = refined.seat_fit
        seats = {"first_estimate": refined.seat_estimate, "fitted": fit["fitted"], "critic_fitted": fit["critic"]}
        f["seat"] = {"played": fit["played"], **{k: s.to_world() for k, s in seats.items()},
                     "value_sums": fit["value_sums"], "critic_value_sums": fit["critic_value_sums"]}
        if clip.seat is not None:    # how far each is from the chair the person sits on
            for name, seat in seats.items():
                f["seat"][name].update(_seat_errors(seat, clip.seat))
    if clip.contacts is not None:
        s = scores(refined.contacts, clip.contacts)
        f.update({"contact_f1": s["f1"], "contact_precision": s["precision"], "contact_recall": s["recall"],
                  "contact_f1_rule": scores(rule_contacts(interpolated, clip.fps), clip.contacts)["f1"]})
    return f


def _seat_errors(seat, truth):
    """A seat's height error and the floor distance of its target zone from the true seat's (cm)."""
    return {"height_error_cm": round(100 * (seat.height_m - truth.height_m), 2),
            "place_error_cm": round(100 * float(np.linalg.norm(seat.target_m()[:2] - truth.target_m()[:2])), 2)}


def _ratio(a, b):
    return None if a is None or b is None or b == 0 else float(a / b)
