import json

import numpy as np
import pytest

from maopose.errors import InputError
from maopose.skeleton import BONES, INDEX
from maopose.world.people import body_sizes_cm, load_panoptic_poses
from maopose.world.scenes import SCENES, SEATED_SCENES, make_people, shift_floor


def test_real_panoptic_frames_load_and_downsample(poses_dir):
    full = load_panoptic_poses(poses_dir, fps=29.97)
    assert full.joints_cm.shape == (20, 3, 19, 3)
    ten = load_panoptic_poses(poses_dir, fps=10)
    assert ten.frames == 7  # frames 0, 3, 6, ... of 20 at 29.97 fps
    np.testing.assert_array_equal(ten.joints_cm[1], full.joints_cm[3])
    # Joints Panoptic marks with confidence -1 (written as 0, 0, 0) are invalid, not zero.
    missing = (full.joints_cm == 0).all(-1)
    assert missing.any() and not full.valid[missing].any()


def test_bad_pose_files(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_panoptic_poses(tmp_path / "nope")
    (tmp_path / "body3DScene_00000001.json").write_text(json.dumps({"bodies": [{"id": 0, "joints19": [1, 2]}]}))
    with pytest.raises(InputError, match="joints19"):
        load_panoptic_poses(tmp_path)


@pytest.mark.parametrize("scene", SCENES)
def test_procedural_scenes_are_seeded_and_have_real_body_sizes(scene):
    a = make_people(scene, 40, fps=10, seed=3)
    b = make_people(scene, 40, fps=10, seed=3)
    c = make_people(scene, 40, fps=10, seed=4)
    np.testing.assert_array_equal(a.joints_cm, b.joints_cm)
    assert not np.allclose(a.joints_cm, c.joints_cm)
    assert np.isfinite(a.joints_cm).all()
    sizes = body_sizes_cm()
    thigh = np.linalg.norm(a.joints_cm[:, :, 6] - a.joints_cm[:, :, 7], axis=-1)
    assert abs(np.median(thigh) - sizes["thigh"]) < 0.15 * sizes["thigh"]
    # On the floor (y = 0, y down) with the head up high: standing, or seated (mafia)
    ankles = a.joints_cm[:, :, [8, 14], 1]
    assert ankles.max() < 2 and ankles.min() > -40
    assert np.median(a.joints_cm[:, :, 1, 1]) < (-100 if scene in SEATED_SCENES else -140)
    bones = np.linalg.norm(a.joints_cm[:, :, BONES[:, 0]] - a.joints_cm[:, :, BONES[:, 1]], axis=-1)
    assert bones.std(0).max() < 1e-6 + 0.05 * bones.mean()  # rigid limbs: lengths hold over time


def test_groups_stand_where_their_seed_puts_them_and_stay():
    pelvis = INDEX["body_center"]
    floor = [make_people("groups", 200, seed=s).joints_cm[:, :, pelvis][..., [0, 2]] for s in range(4)]
    for f in floor:  # everyone keeps to their place in their group
        assert np.linalg.norm(f - f.mean(0), axis=-1).max() < 30
    centres = np.array([f.mean((0, 1)) for f in floor])  # the crowd's middle moves with the seed
    assert np.linalg.norm(centres - centres.mean(0), axis=-1).max() > 20


def test_scene_time_does_not_depend_on_fps():
    ten = make_people("mafia", 31, fps=10, seed=1)
    one = make_people("mafia", 4, fps=1, seed=1)
    # The same instants (0, 1, 2, 3 s): the same people in the same places (gait, derived from
    # sampled velocity, differs by a few cm).
    diff = np.abs(ten.joints_cm[::10] - one.joints_cm)
    assert diff[..., 2, [0, 2]].max() < 0.5 and diff.max() < 5.0


@pytest.mark.parametrize("scene", ["ultimatum", "walk", "mingle"])
def test_nobody_walks_through_another_and_the_rate_still_changes_nothing(scene):
    from maopose.world.scenes import PERSONAL_SPACE_CM
    pelvis = INDEX["body_center"]
    ten = make_people(scene, 301, fps=10, seed=2)
    floor = ten.joints_cm[:, :, pelvis][..., [0, 2]]
    apart = np.linalg.norm(floor[:, :, None] - floor[:, None], axis=-1)
    apart[:, np.arange(ten.count), np.arange(ten.count)] = np.inf
    assert apart.min() > PERSONAL_SPACE_CM - 5          # the relaxation leaves a few cm at worst
    steps = np.linalg.norm(np.diff(floor, axis=0), axis=-1) * 10     # cm/s
    assert steps.max() < 450                            # they step around each other: no jumps
    two = make_people(scene, 61, fps=2, seed=2)
    diff = np.abs(ten.joints_cm[::5, :, pelvis] - two.joints_cm[:, :, pelvis])[..., [0, 2]]
    assert diff.max() < 2.0


def test_mingling_groups_form_and_part_and_the_crowd_size_is_drawn_per_seed():
    from maopose.world.scenes import CROWD_SIZES
    sizes = {make_people("mingle", 2, seed=s).count for s in range(12)}
    assert len(sizes) >= 3 and min(sizes) >= CROWD_SIZES[0] and max(sizes) < CROWD_SIZES[1]
    assert make_people("mingle", 2, people=4, seed=0).count == 4
    people = make_people("mingle", 600, seed=1)
    floor = people.joints_cm[:, :, INDEX["body_center"]][..., [0, 2]]
    span = np.linalg.norm(floor - floor[:1], axis=-1).max(0)
    assert (span > 100).sum() >= people.count // 2      # most of them walk to another group within 60 s


def test_people_override_and_bad_scene():
    assert make_people("mafia", 5, people=11).count == 11
    for impossible in (0, 500):
        with pytest.raises(InputError, match=f"--people {impossible}: expected 1 to 40"):
            make_people("walk", 5, people=impossible)
    with pytest.raises(InputError, match="--frames 0"):
        make_people("mafia", 0)
    with pytest.raises(InputError, match="mafia, ultimatum"):
        make_people("disco", 5)


def test_shift_floor_moves_everyone_together_on_the_floor():
    people = make_people("mafia", frames=5, seed=3)
    offsets = []
    for seed in range(20):
        moved = shift_floor(people, 80.0, seed)
        d = (moved.joints_cm - people.joints_cm).reshape(-1, 3)
        assert np.allclose(d, d[0]) and d[0, 1] == 0.0  # one offset for all, along the floor
        assert np.hypot(d[0, 0], d[0, 2]) <= 80.0
        offsets.append(d[0])
    assert np.allclose(shift_floor(people, 80.0, 7).joints_cm, shift_floor(people, 80.0, 7).joints_cm)
    assert np.ptp(np.array(offsets)[:, [0, 2]], axis=0).min() > 40.0  # the seeds spread over the disk
