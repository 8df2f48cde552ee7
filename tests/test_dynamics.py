"""Human dynamics: planted feet and true contacts in the world, contact estimation, the MuJoCo
character and its inverse kinematics, tracking in physics, and `maopose refine` end to end."""

import json
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("mujoco")

from maopose.dynamics.character import Bones, Character, to_sim, from_sim, MASS_FRACTION  # noqa: E402
from maopose.dynamics.contacts import rule_contacts, scores  # noqa: E402
from maopose.dynamics.reference import fill_gaps, make_reference, round_gaps  # noqa: E402
from maopose.dynamics.refine import gaps, windows_of  # noqa: E402
from maopose.dynamics.tracking import Tracker  # noqa: E402
from maopose.plumbing import schema  # noqa: E402
from maopose.record.session import Session, SessionWriter  # noqa: E402
from maopose.skeleton import INDEX  # noqa: E402
from maopose.world.scenes import make_people  # noqa: E402

FEET = [INDEX["l_ankle"], INDEX["r_ankle"]]


@pytest.mark.parametrize("scene", ["mafia", "ultimatum", "walk", "street"])
def test_planted_feet_do_not_slide_and_walkers_step(scene):
    people = make_people(scene, 200, 10.0, seed=5)
    feet = people.joints_cm[:, :, FEET]
    planted = people.contacts[1:, :, :2] & people.contacts[:-1, :, :2]
    slide = np.linalg.norm(np.diff(feet[..., [0, 2]], axis=0), axis=-1)[planted]
    # cm per frame: a planted foot stays put (but for a few cm where `walk` turns back at once and a
    # leg reaches its length)
    assert slide.mean() < 0.05 and np.percentile(slide, 99) < 2.0
    assert (-feet[..., 1]).min() > 7.9                        # never into the floor
    assert not people.contacts[..., 2:].any()                 # no one leans on anything with a hand
    assert (~people.contacts[..., :2].any(-1)).mean() < 0.01  # hardly ever both feet up (walking, not running)
    if scene != "mafia":
        assert 0.3 < people.contacts[..., :2].mean() < 0.95   # they step


def test_the_feet_land_in_the_same_places_at_any_rate():
    ten = make_people("ultimatum", 101, 10.0, seed=1)
    two = make_people("ultimatum", 21, 2.0, seed=1)
    diff = np.abs(ten.joints_cm[::5][:, :, FEET] - two.joints_cm[:, :, FEET])
    assert np.median(diff) < 1.0


def test_contact_scores_and_the_rule_on_the_truth():
    people = make_people("ultimatum", 120, 10.0, seed=3)
    truth = people.contacts[:, 0]
    s = scores(truth, truth)
    assert s == {"precision": 1.0, "recall": 1.0, "f1": 1.0}
    assert scores(~truth, truth)["f1"] == 0.0
    assert scores(rule_contacts(people.joints_cm[:, 0], 10.0), truth)["f1"] > 0.8


def test_the_character_has_the_persons_bones_and_anthropometric_masses():
    people = make_people("mafia", 20, 10.0, seed=1)
    joints = people.joints_cm[:, 0]
    bones = Bones.measure(joints)
    assert abs(bones.thigh - np.linalg.norm(joints[0, INDEX["l_hip"]] - joints[0, INDEX["l_knee"]]) / 100) < 0.005
    character = Character(bones)
    total = character.model.body_subtreemass[1]
    assert abs(total - bones.mass_kg) < 1e-3 * bones.mass_kg
    sides = {k: 1 if k in ("head", "trunk") else 2 for k in MASS_FRACTION}   # limbs: per side
    assert abs(sum(f * sides[k] for k, f in MASS_FRACTION.items()) - 1.0) < 0.001
    assert character.nu == len(character.hinges) == 26
    assert np.allclose(from_sim(to_sim(joints)), joints)


def test_bones_of_a_noisy_estimate_keep_the_persons_size():
    """Noise and misplaced ankles lengthen bones measured one by one; the character's do not."""
    people = make_people("ultimatum", 40, 10.0, seed=5)
    truth = people.joints_cm[:, 2]
    rng = np.random.default_rng(0)
    noisy = truth + rng.normal(0.0, 3.0, truth.shape)
    wrong = rng.random(len(noisy)) < 0.6                         # most frames: an ankle 30 cm off
    noisy[wrong, INDEX["r_ankle"]] += rng.normal(0.0, 30.0, (wrong.sum(), 3))
    true_bones, bones = Bones.measure(truth), Bones.measure(noisy)
    shin = np.linalg.norm(noisy[:, INDEX["r_knee"]] - noisy[:, INDEX["r_ankle"]], axis=-1)
    assert np.median(shin) / 100 > 1.15 * true_bones.shin          # one bone alone: over 15 % long
    for name in ("thigh", "shin", "torso", "upper_arm", "forearm", "hip_half"):
        assert abs(getattr(bones, name) / getattr(true_bones, name) - 1) < 0.04, name


def test_inverse_kinematics_reaches_the_estimate_and_fills_gaps_linearly():
    people = make_people("ultimatum", 21, 10.0, seed=2)
    joints = people.joints_cm[:, 1].copy()
    holed = joints.copy()
    holed[5:10] = np.nan
    filled, seen = fill_gaps(holed)
    assert not seen[5:10].any() and seen[:5].all()
    assert np.allclose(filled[7], filled[4] + (filled[10] - filled[4]) * 3 / 6)
    character = Character(Bones.measure(joints))
    ref = make_reference(character, joints, people.contacts[:, 1], 10.0)
    assert ref.frames == 61                                   # 2 s at the 30 Hz control rate
    error_mm = np.linalg.norm(ref.fit_m - ref.joints_m, axis=-1).mean() * 1000
    assert error_mm < 15


def test_a_gaps_kinks_are_rounded_off_and_the_seen_frames_away_from_it_kept():
    # a walker at 100 cm/s who stops dead where the estimate loses them: the interpolation's kink
    t = np.arange(40) / 10.0
    x = np.zeros((40, 19, 3))
    x[..., 0] = np.minimum(t, 2.0)[:, None] * 100.0
    unseen = np.zeros(40, bool)
    unseen[15:25] = True
    rounded = round_gaps(x, unseen, 10.0)
    assert np.abs(rounded[:10] - x[:10]).max() < 1e-3
    assert np.abs(rounded[30:] - x[30:]).max() < 1e-3
    kink = np.abs(np.diff(x[..., 0], 2, axis=0))[15:25].max()
    assert np.abs(np.diff(rounded[..., 0], 2, axis=0))[15:25].max() < 0.5 * kink
    assert np.array_equal(round_gaps(x, np.zeros(40, bool), 10.0), x)


def test_a_standing_character_tracks_its_reference_in_physics_and_a_bad_one_falls():
    people = make_people("ultimatum", 21, 10.0, seed=2)   # person 0 stands on both feet throughout
    joints = people.joints_cm[:, 0]
    character = Character(Bones.measure(joints))
    ref = make_reference(character, joints, people.contacts[:, 0], 10.0)
    env = Tracker(character, ref, 0, ref.frames, 2)
    env.reset(0, 0)
    for _ in range(ref.frames - 1):
        _, reward, done, fell, terms = env.step(0, np.zeros(character.nu))
        assert 0.0 <= reward <= 1.0 and set(terms) == {"q", "v", "ori", "contact", "reg"}
    assert not fell and done
    assert env.contacts(0)[:2].all()                          # standing on both feet
    assert np.abs(env.data[0].site_xpos[character.soles][:, 2]).max() < 0.01
    lying = ref.qpos[0].copy()
    lying[2], lying[3:7] = 0.15, [np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0]   # on its side
    env.reset(1, 0, qpos=lying)
    assert env.fallen(1, 0)


def test_windows_cover_the_clip_and_gaps_are_long_unseen_runs():
    assert windows_of(121) == [(0, 30), (15, 45), (30, 60), (45, 75), (60, 90), (75, 105), (90, 120), (91, 121)]
    with pytest.raises(ValueError):
        windows_of(20)
    fresh = np.ones((30, 19), bool)
    fresh[3:5] = False           # 0.2 s: not a gap
    fresh[10:16] = False         # 0.6 s of the whole person: a gap of every joint
    fresh[20:25, 5] = False      # 0.5 s of a wrist: a gap of that joint
    found = gaps(fresh, 10.0)
    assert np.flatnonzero(found.all(1)).tolist() == list(range(10, 16))
    assert np.flatnonzero(found[:, 5]).tolist() == list(range(10, 16)) + list(range(20, 25))
    assert found.sum() == 6 * 19 + 5


def _session(path, frames=25, people=2, scene="ultimatum", seed=4):
    """A session as the recorder writes it: pose3d (fresh and held joints) and truth messages."""
    world = make_people(scene, frames, 10.0, people, seed)
    writer = SessionWriter(path, {"scene": scene, "people": people, "frames": frames, "seed": seed, "fps": 10.0,
                                  "dome": "hd", "prefix": "maopose", "world": "dome", "drones": ""})
    rng = np.random.default_rng(0)
    for t in range(frames):
        ns = int(1e9 + t * 1e8)
        est = world.joints_cm[t] + rng.normal(0, 1.5, world.joints_cm[t].shape)
        conf = np.ones(est.shape[:2])
        if 8 <= t < 14:
            conf[1] = 0.5        # person 1 unseen for 0.6 s: carried
        wire = np.concatenate([est, conf[..., None]], -1)
        writer.raw("maopose/pose3d", "pose3d", schema.encode(
            "pose3d", tick=t, capture_ns=ns, people=wire, ids=np.arange(people, dtype=np.int32), views=[0, 1],
            backbone_s=np.zeros(2), stage_s=0.0, published_ns=ns), ns)
        writer.raw("maopose/truth", "truth", schema.encode(
            "truth", tick=t, capture_ns=ns, joints_cm=world.joints_cm[t], valid=np.ones((people, 19), bool),
            stage_s=0.0), ns)
    writer.close()
    return world


def _refine(*argv):
    return subprocess.run([sys.executable, "-m", "maopose.cli", "refine", *argv], capture_output=True, text=True,
                          timeout=600)


@pytest.mark.slow  # the whole refine: IK, physics and a session written, in a process of its own
def test_refine_a_session_writes_the_refined_skeleton_beside_the_raw_one(tmp_path):
    _session(tmp_path / "s.mcap")
    out = tmp_path / "refined.mcap"
    run = _refine(str(tmp_path / "s.mcap"), "--person", "1", "--steps", "0", "--out", str(out), "--json",
                  "--quiet", "--contacts", "rule")
    assert run.returncode == 0, run.stderr
    figures = json.loads(run.stdout)
    for key in ("foot_skate_ratio", "penetration_cm", "jerk_ratio", "mpjpe_ratio", "gap_mpjpe_ratio_vs_interpolation",
                "contact_f1", "no_fall_fraction", "seconds"):
        assert key in figures
    assert figures["gap_joint_frames"] == 6 * 19 and figures["person"] == 1
    assert figures["penetration_cm"] < 1.0
    assert len(figures["window_report"]) == figures["windows"] >= 2
    assert all({"converged", "fell", "mean_reward"} <= set(w) for w in figures["window_report"])
    topics = {}
    for m in Session(out).messages():
        topics[m.topic] = topics.get(m.topic, 0) + 1
    assert topics["/refined"] == topics["/pose3d"] == topics["/truth"] == topics["/refined/contacts"] == 25
    assert topics["/refined/figures"] == 1


@pytest.mark.slow  # as above, for a person who sits: the seat estimated, fitted and drawn
def test_refine_of_a_sitter_fits_a_seat_near_their_chair_and_draws_it(tmp_path):
    world = _session(tmp_path / "s.mcap", frames=25, people=2, scene="mafia", seed=4)
    out = tmp_path / "refined.mcap"
    run = _refine(str(tmp_path / "s.mcap"), "--person", "0", "--steps", "0", "--out", str(out), "--json",
                  "--quiet", "--contacts", "rule")
    assert run.returncode == 0, run.stderr
    figures = json.loads(run.stdout)
    assert figures["scene_objects"] and figures["no_fall_fraction"] == 1.0 and figures["seat"]["played"] == "fitted"
    first, fitted = figures["seat"]["first_estimate"], figures["seat"]["fitted"]
    assert abs(2 * first["half_cm"][1] - world.chairs.height_cm[0]) < 3.0    # from the pelvis, 1.5 cm of noise
    assert abs(first["height_error_cm"]) < 3.0 and first["place_error_cm"] < 5.0     # the session's own world
    assert abs(fitted["height_error_cm"]) < 3.0 + 5.0 and fitted["place_error_cm"] < 5.0 + 9.0   # the fit's range
    topics = {m.topic for m in Session(out).messages()}
    assert "/refined/objects" in topics
    plain = _refine(str(tmp_path / "s.mcap"), "--person", "0", "--steps", "0", "--json", "--quiet", "--contacts",
                    "rule", "--no-objects")
    assert plain.returncode == 0 and "seat" not in json.loads(plain.stdout)


def test_refine_bad_input_says_what_in_one_line(tmp_path, capsys):
    from maopose import cli
    _session(tmp_path / "s.mcap")
    empty = tmp_path / "empty.mcap"
    writer = SessionWriter(empty, {"scene": "mafia", "fps": 10.0, "prefix": "maopose"})
    writer.close()
    cases = [((str(empty),), "no 3D poses"),
             ((str(tmp_path / "s.mcap"), "--person", "7"), "--person 7: not in"),
             ((str(tmp_path / "s.mcap"), "--seconds", "1:9"), "outside"),
             ((str(tmp_path / "s.mcap"), "--seconds", "0:0.8"), "too short"),
             ((str(tmp_path / "s.mcap"), "--seconds", "soon"), "expected A:B"),
             ((str(tmp_path / "nothing.mcap"),), "no such file"),
             ((), "give a SESSION.mcap or --eval SCENE")]
    for argv, said in cases:  # in this process: seven interpreters and imports took 20 s
        assert cli.main(["refine", *argv, "--quiet"]) == 2, argv
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and said in lines[0], (argv, lines)


def test_the_shipped_contact_classifier_beats_the_rule_on_a_held_out_run():
    from maopose.dynamics.clips import eval_clips
    from maopose.dynamics.contacts import learned_contacts, load_classifier
    net = load_classifier()
    learned, rule, truth = [], [], []
    for clip in eval_clips("ultimatum", 2003, "0:8", 5, "fixed"):
        filled, _ = fill_gaps(np.where(clip.fresh[..., None], clip.raw_cm, np.nan))
        learned.append(learned_contacts(filled, clip.fps, net))
        rule.append(rule_contacts(filled, clip.fps))
        truth.append(clip.contacts)
    learned, rule, truth = (np.concatenate(x) for x in (learned, rule, truth))
    assert scores(learned, truth)["f1"] > max(0.85, scores(rule, truth)["f1"] + 0.1)


def test_a_contact_classifier_of_other_inputs_is_refused_in_one_line(tmp_path):
    import torch
    from maopose.dynamics.contacts import load_classifier
    old = tmp_path / "contacts.pt"
    torch.save({"state_dict": {"net.0.weight": torch.zeros(64, 43)}, "window": 6}, old)
    with pytest.raises(ValueError, match="run maopose train-contacts"):
        load_classifier(old)


def test_an_effectors_height_above_its_own_low_ignores_a_constant_offset_of_the_estimate():
    from maopose.dynamics.contacts import WINDOW, windowed
    people = make_people("walk", 60, 10.0, seed=3)
    joints = people.joints_cm[:, 0]
    lifted = joints + np.array([0.0, -4.0, 0.0])          # every joint 4 cm higher (y is down)
    low, lifted_low = (windowed(j, 10.0)[..., -(2 * WINDOW + 1):] for j in (joints, lifted))
    np.testing.assert_allclose(low, lifted_low, atol=1e-6)
    own_height = windowed(joints, 10.0)[..., :2 * WINDOW + 1]
    assert not np.allclose(own_height, windowed(lifted, 10.0)[..., :2 * WINDOW + 1])


def test_the_mafia_sit_on_chairs_still_and_the_standing_scenes_have_none():
    from maopose.world.chairs import HIP_ABOVE_SEAT_CM
    from maopose.world.scenes import shift_floor
    people = make_people("mafia", 60, 10.0, seed=4)
    chairs = people.chairs
    assert len(chairs) == people.count
    pelvis = people.joints_cm[:, :, INDEX["body_center"]]
    assert np.allclose(-pelvis[..., 1], chairs.height_cm + HIP_ABOVE_SEAT_CM)    # on the seat
    rel = pelvis[..., [0, 2]] - chairs.centre_cm[:, [0, 2]]
    along = (rel * chairs.forward()[:, [0, 2]]).sum(-1)
    across = (rel * chairs.left()[:, [0, 2]]).sum(-1)
    assert (np.abs(along) < chairs.half_cm[:, 2]).all() and (np.abs(across) < chairs.half_cm[:, 0]).all()
    feet = people.joints_cm[:, :, FEET]
    assert np.abs(feet - feet[0]).max() < 1e-9 and people.contacts[..., :2].all()   # still, on the floor
    rise = people.joints_cm[:, :, INDEX["l_hip"], 1] - people.joints_cm[:, :, INDEX["l_knee"], 1]
    assert (rise > -0.5).all() and (rise < 3.5).all()     # thighs level on the seat, or the knees a little up
    crowd = make_people("mafia", 3, 10.0, people=14, seed=4)           # a wider circle: no two chairs meet
    gaps_cm = np.linalg.norm(crowd.chairs.centre_cm[:, None] - crowd.chairs.centre_cm[None], axis=-1)
    assert gaps_cm[~np.eye(14, dtype=bool)].min() > 2 * crowd.chairs.half_cm[0, 0]
    moved = shift_floor(people, 80.0, seed=1)
    assert np.allclose(moved.chairs.centre_cm - chairs.centre_cm, moved.joints_cm[0, 0, 0] - people.joints_cm[0, 0, 0])
    for scene in ("ultimatum", "haggling", "walk"):
        assert make_people(scene, 5, 10.0, seed=4).chairs is None


def test_a_sitter_rests_on_the_seat_estimated_from_their_pelvis_and_the_assist_carries_less():
    from maopose.dynamics.scene import Seat, estimate_seat
    from maopose.world.gait import ANKLE_CM
    people = make_people("mafia", 31, 10.0, seed=2)
    joints = people.joints_cm[:, 0]
    bones = Bones.measure(joints)
    seat = estimate_seat(to_sim(joints), ANKLE_CM / 100 + bones.thigh + bones.shin, 10.0)
    truth = Seat.from_world(people.chairs, 0)
    assert abs(seat.height_m - truth.height_m) < 0.01 and abs(np.cos(seat.yaw - truth.yaw)) > 0.99
    assert np.linalg.norm(seat.target_m() - truth.target_m()) < 0.03
    standing = make_people("ultimatum", 31, 10.0, seed=2).joints_cm[:, 0]
    assert estimate_seat(to_sim(standing), ANKLE_CM / 100 + bones.thigh + bones.shin, 10.0) is None
    carried = {}
    for with_seat in (False, True):
        character = Character(bones, seat=with_seat)
        ref = make_reference(character, joints, people.contacts[:, 0], 10.0)
        env = Tracker(character, ref, 0, ref.frames, 1, seat if with_seat else None)
        env.reset(0, 0)
        force = []
        for _ in range(ref.frames - 1):
            _, reward, _, fell, terms = env.step(0, np.zeros(character.nu))
            assert not fell and 0.0 <= reward <= 1.0
            force.append(env.assist_n[0][2])
        carried[with_seat] = np.mean(force[30:]) / (bones.mass_kg * 9.81)   # after it has settled
        assert ("scene" in terms) == with_seat
    assert carried[True] < 0.5 * carried[False]      # the seat, not the assist, holds the sitter up


def test_scene_fitting_takes_the_seat_the_values_rate_best():
    from maopose.dynamics.scene import FIT_GRID_M, Seat, fit_by_critic, fit_by_returns
    first = Seat(np.array([0.5, -0.2]), 0.45, 0.3)
    best = first.moved(FIT_GRID_M[0][3], FIT_GRID_M[1][0], FIT_GRID_M[2][1])
    pelvis = np.array([0.4, -0.2, 0.55])

    def miss(target_from_pelvis, height):
        return np.square(target_from_pelvis - (best.target_m() - pelvis)).sum(-1) + np.square(height - best.height_m)

    def values(obs):   # a window's critic at its start: highest on the seat `best`; at its end: 0
        return -100 * obs[:, 0] * miss(obs[:, -7:-4], obs[:, -2])

    start, end = (np.ones(5, np.float32), pelvis), (np.zeros(5, np.float32), pelvis)
    chosen, score, first_score = fit_by_critic(first, [(values, start, end)] * 2)
    assert np.allclose(chosen.target_m(), best.target_m()) and np.isclose(chosen.height_m, best.height_m)
    assert score > first_score
    played = fit_by_returns(first, lambda e: -miss(e.target_m() - pelvis, e.height_m))
    assert np.allclose(played[0].target_m(), best.target_m()) and played[1] > played[2]
