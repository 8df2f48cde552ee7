import cv2
import numpy as np
import pytest

from maopose.errors import InputError
from maopose.skeleton import INDEX
from maopose.world import features
from maopose.world.detector import JOINT_NOISE_SCALE, DetectorConfig, in_image, project
from maopose.world.people import load_panoptic_poses
from maopose.world.scenes import make_people
from maopose.world.sight import occluded, point_segment_distance, segment_distance
from maopose.world.simulation import World


def test_segment_distance_matches_dense_sampling(rng):
    p1, q1, p2, q2 = (rng.normal(size=(3, 50)) * 50 for _ in range(4))
    s = np.linspace(0, 1, 301)
    a = p1[:, :, None] + (q1 - p1)[:, :, None] * s
    b = p2[:, :, None] + (q2 - p2)[:, :, None] * s
    brute = np.linalg.norm(a[:, :, :, None] - b[:, :, None, :], axis=0).min((1, 2))
    got = segment_distance(p1, q1, p2, q2)
    assert np.all(got <= brute + 1e-6) and np.all(brute - got < 0.5)
    x = rng.normal(size=(3, 50)) * 50
    d = point_segment_distance(x, p1, q1)
    assert np.all(d <= np.linalg.norm(a - x[:, :, None], axis=0).min(1) + 1e-6)


def test_people_hide_each_other_and_themselves():
    people = make_people("mafia", 1, seed=0)
    joints, valid = people.joints_cm[0], people.valid[0]
    # A camera on the line through two people's chests sees the far one's chest hidden.
    near, far = joints[0, INDEX["neck"]], joints[3, INDEX["neck"]]
    cam = near + (near - far) / np.linalg.norm(near - far) * 250
    hidden = occluded(joints, valid, cam[None])[0]
    assert hidden[3, INDEX["neck"]] and not hidden[0, INDEX["neck"]]
    # Seen from behind, a person's own head hides the nose; from the front it does not.
    one, ok = joints[:1], valid[:1]
    face = one[0, INDEX["nose"]] - 0.5 * (one[0, INDEX["l_ear"]] + one[0, INDEX["r_ear"]])
    face[1] = 0
    face /= np.linalg.norm(face)
    head = one[0, INDEX["nose"]]
    front, back = head + 250 * face, head - 250 * face
    h = occluded(one, ok, np.stack([front, back]))
    assert not h[0, 0, INDEX["nose"]] and h[1, 0, INDEX["nose"]]


def test_projection_matches_opencv(hd_dome):
    X = make_people("mafia", 1, seed=0).joints_cm[0].reshape(-1, 3)
    uv, _, _ = project(X, hd_dome.K, hd_dome.dist, hd_dome.R, hd_dome.t)
    for v in range(hd_dome.size):
        ref, _ = cv2.projectPoints(X, cv2.Rodrigues(hd_dome.R[v])[0], hd_dome.t[v], hd_dome.K[v], hd_dome.dist[v])
        np.testing.assert_allclose(uv[v], ref[:, 0], atol=1e-6)


def test_real_panoptic_frames_project_inside_the_hd_images(hd_dome, poses_dir):
    people = load_panoptic_poses(poses_dir, fps=29.97)
    X, ok = people.joints_cm.reshape(-1, 3), people.valid.ravel()
    uv, z, rn = project(X[ok], hd_dome.K, hd_dome.dist, hd_dome.R, hd_dome.t)
    inside = in_image(uv, z, rn, hd_dome.K, hd_dome.resolution)
    # Cameras facing the people: the centre of the people is in front of them.
    centre = X[ok].mean(0)
    facing = (np.einsum("vij,j->vi", hd_dome.R, centre) + hd_dome.t)[:, 2] > 0
    assert facing.sum() > 25
    # Most joints land inside 1920x1080 (the band spreads wider than some cameras' field of view).
    per_camera = inside[facing].mean(1)
    assert inside[facing].mean() > 0.85 and np.median(per_camera) > 0.85 and per_camera.min() > 0.6


def test_detections_are_deterministic_per_seed_tick_and_viewpoint(hd_dome):
    people = make_people("mafia", 3, seed=2)
    a = World(people, hd_dome, seed=7, cache=False).observe(2, [4, 9, 17])
    b = World(people, hd_dome, seed=7).observe(2)  # all viewpoints at once, cached
    np.testing.assert_array_equal(a.detections, b.detections[[4, 9, 17]])
    c = World(people, hd_dome, seed=8, cache=False).observe(2, [4, 9, 17])
    assert not np.allclose(np.nan_to_num(a.detections), np.nan_to_num(c.detections))


def test_detector_noise_follows_its_config(hd_dome):
    people = make_people("mafia", 20, seed=1)
    cfg = DetectorConfig()
    world = World(people, hd_dome, seed=0, detector=cfg)
    err, conf_hidden, reported_visible = [], [], []
    for t in range(20):
        o = world.observe(t)
        visible, hidden = o.seen, o.in_view & ~o.seen
        d = np.linalg.norm(o.detections[..., :2] - o.uv_px, axis=-1)
        err.append(d[visible & np.isfinite(d)])
        conf_hidden.append(o.detections[..., 2][hidden & np.isfinite(d)])
        reported_visible.append(np.isfinite(d)[visible].mean())
        missing = ~np.isfinite(o.detections[..., 0])
        assert np.all(o.detections[..., 2][missing] == 0)
    err = np.concatenate(err)
    # Rayleigh median of a 10 px sigma is 11.8 px; wrists/ankles are worse, faces better.
    assert 9 < np.median(err) < 16
    assert np.mean(err > 100) < 0.05  # confident mistakes are rare ...
    assert np.mean(err > 30) > 0.02   # ... but there
    conf_hidden = np.concatenate(conf_hidden)
    # Hidden joints come with low confidence, but for people whose left and right were swapped.
    assert np.mean(conf_hidden > cfg.hidden_confidence[1]) < 2 * cfg.swap_prob
    assert np.mean(reported_visible) > 0.8


def _kept(world, mask_of, ticks=12):
    """Per pair of consecutive ticks, the fraction of joints (where mask_of(obs) holds at both) whose
    detection lies at the same offset from the truth on the same viewpoint."""
    obs = [world.observe(t) for t in range(ticks)]
    offset = [o.detections[..., :2] - o.uv_px for o in obs]
    kept = []
    for t in range(ticks - 1):
        both = (mask_of(obs[t]) & mask_of(obs[t + 1])
                & np.isfinite(offset[t][..., 0]) & np.isfinite(offset[t + 1][..., 0]))
        kept.append(np.all(np.abs(offset[t] - offset[t + 1]) < 1e-6, axis=-1)[both].mean())  # px
    return np.array(kept)


def test_mistakes_last_while_the_view_and_the_pose_last(hd_dome):
    people = make_people("mafia", 12, seed=1)   # seated people: joints move a few px a tick

    def hidden(o):
        return o.in_view & ~o.seen

    def visible(o):
        return o.seen

    def world(**changes):
        return World(people, hd_dome, seed=0, detector=DetectorConfig(**changes))

    assert _kept(world(error_hold_px=0), hidden).max() < 0.01          # fresh each tick
    # held in cells of the image: a joint that stays in its cell keeps its mistake, one that moves
    # out of it draws a new one (each joint's grid at its own offset: never all at once)
    kept = _kept(world(error_hold_px=40), hidden)
    assert 0.6 < kept.min() and kept.max() < 0.99
    # a pose that lasts keeps its mistakes (but for swapped people, whose offsets move with the pose)
    assert _kept(world(error_hold_px=1e6), hidden).min() > 0.95
    assert _kept(world(error_hold_px=1e6, swap_prob=0.0), hidden).min() > 0.999
    # the small noise on visible joints stays fresh unless a share of it is held too
    assert _kept(world(error_hold_px=1e6), visible).max() < 0.15
    assert _kept(world(error_hold_px=1e6, noise_hold=1.0, noise_hold_px=1e6, swap_prob=0.0), visible).min() > 0.999
    # another viewpoint of the same joint draws its own mistakes
    o = world(error_hold_px=1e6).observe(0)
    offsets = o.detections[..., :2] - o.uv_px
    both = hidden(o)[3] & hidden(o)[4] & np.isfinite(offsets[3, ..., 0]) & np.isfinite(offsets[4, ..., 0])
    assert not np.allclose(offsets[3][both], offsets[4][both])
    with pytest.raises(InputError, match="error_hold_px=x"):
        DetectorConfig.from_overrides("error_hold_px=x")


def test_view_geometry_elevation_and_facing(hd_dome):
    from maopose.world.detector import view_geometry
    people = make_people("mafia", 1, people=1, seed=0)
    joints, valid = people.joints_cm[0], people.valid[0]
    centre = joints.mean(1)[0]
    left = joints[0, INDEX["l_shoulder"]] - joints[0, INDEX["r_shoulder"]]
    up = np.array([0.0, -1.0, 0.0])
    forward = np.cross(left, up)
    forward /= np.linalg.norm(forward)
    cameras = np.stack([centre + 300 * forward, centre - 300 * forward, centre + 300 * up + 1e-3 * forward,
                        centre + 300 * (forward + up) / np.sqrt(2)])
    elevation, facing = view_geometry(joints, valid, cameras)
    np.testing.assert_allclose(elevation[:, 0], [0, 0, 90, 45], atol=1.5)
    np.testing.assert_allclose(facing[[0, 1, 3], 0], [1, -1, 1], atol=0.02)


def test_view_effects_scale_the_errors_where_the_config_says(hd_dome):
    """A detector twice as noisy from above: the visible joints' errors at high elevation are about
    twice those at eye level; with flat tables they are alike."""
    people = make_people("haggling", 10, seed=2)

    def median_error(config, lo, hi):
        world = World(people, hd_dome, seed=1, detector=config)
        errors = []
        for t in range(10):
            o = world.observe(t)
            elevation, _ = world.geometry(t, np.arange(hd_dome.size))
            d = np.linalg.norm(o.detections[..., :2] - o.uv_px, axis=-1) / JOINT_NOISE_SCALE
            band = ((elevation >= lo) & (elevation < hi))[..., None] & o.seen & np.isfinite(d)
            errors.append(d[band])
        return np.median(np.concatenate(errors))

    flat = DetectorConfig(outlier_prob=0.0, swap_prob=0.0)
    steep = DetectorConfig(outlier_prob=0.0, swap_prob=0.0, sigma_by_elevation=(1, 1, 1, 2, 2))
    assert 0.8 < median_error(flat, 50, 90) / median_error(flat, -10, 20) < 1.25
    assert 1.6 < median_error(steep, 50, 90) / median_error(steep, -10, 20) < 2.4


def test_the_fitted_detector_is_the_default_and_a_bad_one_is_refused(tmp_path):
    from maopose.world.detector import FITTED, default_detector
    assert FITTED.exists() and default_detector() == DetectorConfig.fitted()
    assert DetectorConfig.from_overrides("") == DetectorConfig.fitted()
    assert DetectorConfig.from_overrides("error_hold_px=5").error_hold_px == 5
    bad = tmp_path / "bad.json"
    bad.write_text('{"config": {"no_such_key": 1}}')
    with pytest.raises(InputError, match="not a fitted detector config"):
        DetectorConfig.fitted(bad)
    with pytest.raises(InputError, match="expected 5 numbers"):
        DetectorConfig.from_overrides("sigma_by_elevation=1:2")


def test_fitting_recovers_a_known_detector(hd_dome):
    """fit() on what a known detector model reports recovers its noise, mistake rate and the steep
    elevation effect (the CNN's fit, `maopose fit-detector`, is the same code on the CNN's output)."""
    from maopose.backbones import fit_detector as fd
    # mistakes far enough off to tell from the noise (the fit counts those beyond four sigmas)
    truth = DetectorConfig(visible_sigma_px=14.0, outlier_prob=0.06, outlier_px=(100.0, 200.0), swap_prob=0.05,
                           sigma_by_elevation=(1.0, 1.0, 1.0, 1.5, 2.0))
    observed = [fd.observe(c, fd.model_detections(truth, c))
                for c, _ in fd.captures(hd_dome, ("mafia", "haggling"), (3000,), (0, 25, 50))]
    fitted = fd.fit(fd.concat(observed))
    eye_level = fitted.visible_sigma_px * fitted.sigma_by_elevation[1]
    assert abs(eye_level - 14.0) < 1.5
    assert abs(fitted.outlier_prob - 0.06) < 0.015
    assert 90 < fitted.outlier_px[0] and fitted.outlier_px[1] < 210
    assert abs(fitted.swap_prob - 0.05) < 0.02
    # the effect from above is found (flattened a little by binning to the nearest knot)
    assert fitted.sigma_by_elevation[4] / fitted.sigma_by_elevation[1] > 1.4
    assert fitted.sigma_by_elevation[3] / fitted.sigma_by_elevation[1] > 1.2
    assert max(fitted.sigma_by_facing) / min(fitted.sigma_by_facing) < 1.1   # and none where there is none


def test_feature_maps_have_the_declared_shape_and_peaks(hd_dome):
    people = make_people("mafia", 1, seed=0)
    o = World(people, hd_dome, seed=0).observe(0, [0, 5])
    f = features.render(o.detections, o.depth_cm)
    shape = features.feature_shape()
    assert f.shape == (2,) + shape.as_tuple() and f.dtype == np.float32
    assert 0 <= f.min() and f.max() <= 1
    # The neck heat map peaks in the cell of a detected neck (one inside the map).
    cells = np.rint(o.detections[0, :, 0, :2] / (1920 / features.INPUT_WIDTH_PX * features.STRIDE) - 0.5)
    _, H, W = shape.as_tuple()
    inside = np.isfinite(cells).all(-1) & (cells >= 0).all(-1) & (cells < [W, H]).all(-1)
    x, y = cells[np.flatnonzero(inside)[0]].astype(int)
    assert f[0, 0, y, x] > 0.5
    assert f[:, -2].max() > 0 and f[:, -1].max() > 0  # skeleton and occlusion cue drawn


@pytest.mark.parametrize("detector", [DetectorConfig(), None])   # None: the fitted default
def test_sim_backbone_sees_what_the_world_sees(hd_dome, detector):
    from maopose.backbones import make_backend
    people = make_people("mafia", 30, people=5, seed=3)
    world = World(people, hd_dome, seed=4, detector=detector, cache=False)
    backend = make_backend("sim", detector=detector)
    viewpoints = [3, 11, 20]

    def frames_of(tick):
        uv, depth, in_view, seen = world.capture(tick, viewpoints)
        elevation, facing = world.geometry(tick, viewpoints)
        return [dict(tick=tick, camera=c, viewpoint=vp, seed=4, resolution_px=list(hd_dome.resolution[vp]),
                     uv_px=uv[c], depth_cm=depth[c], in_view=in_view[c], seen=seen[c], valid=people.valid[tick],
                     elevation_deg=elevation[c], facing_cos=facing[c])
                for c, vp in enumerate(viewpoints)]

    frames = frames_of(5)
    # a worker's cameras inferred together (one tick's, in one pass; and with a frame of another
    # tick in the batch, run apart): each camera's output as if alone, bit for bit
    for batch in (frames, frames + frames_of(6)[:1]):
        for together, frame in zip(backend.infer_batch(batch), batch):
            alone = backend.infer(frame)
            for field in ("people", "ids", "feature"):
                np.testing.assert_array_equal(getattr(together, field), getattr(alone, field))
            assert (together.n_people, together.id_space) == (alone.n_people, alone.id_space)
    for c, (vp, frame) in enumerate(zip(viewpoints, frames)):
        out = backend.infer(frame)
        observed = world.observe(5, [vp])
        detected = np.isfinite(observed.detections[0, ..., 0]).any(-1)
        np.testing.assert_array_equal(out.people, observed.detections[0][detected])
        np.testing.assert_array_equal(out.ids, np.flatnonzero(detected))
        assert out.id_space == 5 and out.n_people == detected.sum() > 0
        rendered = features.render(observed.detections, observed.depth_cm, tuple(hd_dome.resolution[vp]))[0]
        np.testing.assert_array_equal(out.feature, rendered.astype(np.float16))
        assert out.feature.shape == backend.feature_shape(hd_dome.resolution[vp]) and out.feature.max() > 0
