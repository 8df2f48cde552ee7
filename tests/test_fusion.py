import numpy as np
import pytest

from maopose.fusion.filters import OneEuroFilter
from maopose.fusion.reconstruct import FusionConfig, Reconstructor
from maopose.fusion.triangulation import Cameras, solve_views, triangulate, triangulate_pairwise_median, undistort
from maopose.metrics import mpjpe_mm
from maopose.world.detector import project
from maopose.world.scenes import make_people
from maopose.world.simulation import World

VIEWS = [0, 4, 9, 15, 22]


@pytest.fixture(scope="module")
def scene(hd_dome):
    people = make_people("mafia", 5, seed=0)
    return people, World(people, hd_dome, seed=0)


def _clean(obs):
    """Noise-free detections: the true projections of every joint, confidence 1."""
    V, P, J, _ = obs.uv_px.shape
    return np.concatenate([obs.uv_px, np.ones((V, P, J, 1))], -1).reshape(V, P * J, 3)


def test_noise_free_detections_triangulate_back_to_the_truth(hd_dome, scene):
    people, world = scene
    cams = Cameras.from_dome(hd_dome, VIEWS)
    points = _clean(world.observe(0, VIEWS))
    truth = people.joints_cm[0].reshape(-1, 3)
    X, used = triangulate(cams, points)
    assert np.abs(X - truth).max() < 1e-6 and used.all()
    X, _ = triangulate_pairwise_median(cams, points)
    assert np.abs(X - truth).max() < 1e-6


def test_undistort_inverts_the_distortion_to_machine_precision(hd_dome, scene):
    people, world = scene
    obs = world.observe(0, VIEWS)
    xy = undistort(obs.uv_px.reshape(len(VIEWS), -1, 2), hd_dome.K[VIEWS], hd_dome.dist[VIEWS])
    cam = np.einsum("vij,nj->vni", hd_dome.R[VIEWS], people.joints_cm[0].reshape(-1, 3)) + hd_dome.t[VIEWS][:, None]
    np.testing.assert_allclose(xy, cam[..., :2] / cam[..., 2:], atol=1e-12)


def test_nan_and_inf_are_excluded_not_propagated(hd_dome, scene):
    people, world = scene
    cams = Cameras.from_dome(hd_dome, VIEWS)
    points = _clean(world.observe(0, VIEWS))
    truth = people.joints_cm[0].reshape(-1, 3)
    bad = points.copy()
    bad[0, :10, 0] = np.nan
    bad[1, :10, 1] = np.inf
    bad[2, 5:15, 2] = np.nan
    X, used = triangulate(cams, bad)
    assert np.isfinite(X).all() and np.abs(X - truth).max() < 1e-6
    assert not used[0, :10].any() and not used[1, :10].any()
    X, _ = triangulate_pairwise_median(cams, bad)
    assert np.isfinite(X).all() and np.abs(X - truth).max() < 1e-6
    # A joint no two views see has no estimate.
    bad[1:, 0] = np.nan
    X, _ = triangulate(cams, bad)
    assert np.isnan(X[0]).all()


def test_an_outlier_view_is_dropped(hd_dome, scene):
    people, world = scene
    cams = Cameras.from_dome(hd_dome, VIEWS)
    points = _clean(world.observe(0, VIEWS))
    points[2, :, :2] += 150.0  # one view confidently wrong on every joint
    X, used = triangulate(cams, points)
    assert not used[2].any()
    assert np.abs(X - people.joints_cm[0].reshape(-1, 3)).max() < 1e-6


def test_batched_solve_equals_one_set_at_a_time(hd_dome, scene):
    _, world = scene
    sets = np.array([[0, 4, 9], [3, 9, 22], [1, 2, 30]])
    cams = Cameras.from_dome(hd_dome, np.arange(hd_dome.size))
    dets = world.observe(1).detections.reshape(hd_dome.size, -1, 3)
    xy = undistort(dets[..., :2], cams.K, cams.dist)
    w = np.nan_to_num(dets[..., 2])
    batched, _ = solve_views(cams.P[sets], xy[sets], w[sets], cams.focal_px[sets])
    for k, s in enumerate(sets):
        single, _ = solve_views(cams.P[s], xy[s], w[s], cams.focal_px[s])
        np.testing.assert_allclose(batched[k], single, equal_nan=True)


def test_one_euro_filter_smooths_noise_follows_motion_and_passes_gaps():
    rng = np.random.default_rng(0)
    truth = np.zeros((2, 19, 3))
    still = OneEuroFilter(min_cutoff_hz=1.0, beta=0.0)
    out = [still(truth + rng.normal(0, 2.0, truth.shape), 0.1) for _ in range(100)]
    assert np.std(out[50:]) < 0.6 * 2.0
    # With beta > 0 the cutoff rises with speed: a person walking at 1 m/s is followed with less lag.
    lag = {}
    for beta in (0.0, 0.5):
        f = OneEuroFilter(min_cutoff_hz=1.0, beta=beta)
        for k in range(30):
            y = f(truth + 10.0 * k, 0.1)
        lag[beta] = 10.0 * 29 - y.mean()
    assert lag[0.5] < 0.5 * lag[0.0]
    gap = truth.copy()
    gap[0, 3] = np.nan
    assert np.isnan(still(gap, 0.1)[0, 3]).all()
    assert np.isfinite(still(truth, 0.1)).all()


def test_gaps_are_filled_from_earlier_ticks(hd_dome, scene):
    people, world = scene
    recon = Reconstructor(FusionConfig(filter=False))
    cams = Cameras.from_dome(hd_dome, VIEWS)
    d0 = world.observe(0, VIEWS).detections
    first = recon.update(cams, d0)
    d1 = world.observe(1, VIEWS).detections.copy()
    d1[:, 2] = np.nan  # nobody sees person 2 at tick 1
    second = recon.update(cams, d1)
    np.testing.assert_array_equal(second[2], first[2])
    # A joint never seen is worth the paper's 500 mm.
    truth, valid = world.truth(1)
    none = np.full_like(second, np.nan)
    assert mpjpe_mm(none, truth, valid) == 500.0


def test_geometric_association_recovers_people_without_ids(hd_dome, scene):
    people, world = scene
    rng = np.random.default_rng(1)
    cams = Cameras.from_dome(hd_dome, VIEWS)
    obs = world.observe(0, VIEWS)
    clean = np.concatenate([obs.uv_px, np.ones(obs.uv_px.shape[:3] + (1,))], -1)
    # Each view lists its people in its own order, without ids.
    shuffled = [clean[v][rng.permutation(clean.shape[1])] for v in range(len(VIEWS))]
    recon = Reconstructor(FusionConfig(known_ids=False, filter=False))
    est = recon.update(cams, shuffled)
    truth = people.joints_cm[0]
    assert len(est) == len(truth)
    d = np.linalg.norm(est[:, None] - truth[None], axis=-1).mean(-1)
    assert np.allclose(np.sort(d.min(1)), 0, atol=1e-6)
    # Identities hold on the next tick.
    obs = world.observe(1, VIEWS)
    clean = np.concatenate([obs.uv_px, np.ones(obs.uv_px.shape[:3] + (1,))], -1)
    est2 = recon.update(cams, [clean[v][rng.permutation(clean.shape[1])] for v in range(len(VIEWS))])
    order = np.argmin(d, axis=1)
    np.testing.assert_allclose(est2, people.joints_cm[1][order], atol=1e-6)


def test_a_person_seen_once_goes_at_once_one_seen_again_is_carried_for_3_s_and_ids_hold(hd_dome, scene):
    people, world = scene
    cams = Cameras.from_dome(hd_dome, VIEWS)
    P = len(people.joints_cm[0])

    def views(tick, ghost=False, gone=()):
        tick = min(tick, len(people.joints_cm) - 1)   # the scene's last frame, held
        obs = world.observe(tick, VIEWS)
        clean = np.concatenate([obs.uv_px, np.ones(obs.uv_px.shape[:3] + (1,))], -1)
        if ghost:  # someone seen once, a metre to the side of person 0 in every view
            d = hd_dome
            moved, _, _ = project(people.joints_cm[tick][0] + [100.0, 0.0, 0.0], d.K[VIEWS], d.dist[VIEWS],
                                  d.R[VIEWS], d.t[VIEWS])
            clean = np.concatenate([clean, np.concatenate([moved, np.ones(moved.shape[:-1] + (1,))], -1)[:, None]], 1)
        keep = [p for p in range(clean.shape[1]) if p not in gone]
        return [clean[v][keep] for v in range(len(VIEWS))]

    recon = Reconstructor(FusionConfig(known_ids=False, filter=False), rate_hz=10.0)
    assert len(recon.update(cams, views(0, ghost=True))) == P + 1
    ids = recon.ids[:P].copy()
    assert len(recon.update(cams, views(1))) == P + 1      # carried the tick after
    assert len(recon.update(cams, views(2))) == P          # and gone
    np.testing.assert_array_equal(recon.ids, ids)
    for tick in range(3, 35):  # person 0 unseen from tick 3: carried for 3 s at 10 Hz, then gone
        est = recon.update(cams, views(tick, gone=(0,)))
        assert len(est) == (P if tick < 33 else P - 1), tick
    np.testing.assert_array_equal(recon.ids, ids[1:])
    np.testing.assert_allclose(est, people.joints_cm[-1][1:], atol=1e-6)


def test_two_cameras_on_one_viewpoint_count_as_one_view(hd_dome, scene):
    """A collision (two cameras at one viewpoint, e.g. one holding its position): the copy adds no
    geometry; a joint only those two see is unknown, not triangulated from coinciding rays."""
    people, world = scene
    noisy = world.observe(0, [0, 0, 9]).detections   # detector noise is seeded by viewpoint: identical copies
    recon = Reconstructor(FusionConfig(filter=False))
    both = recon.triangulate_people(Cameras.from_dome(hd_dome, [0, 0, 9]), noisy)
    alone = recon.triangulate_people(Cameras.from_dome(hd_dome, [0, 9]), noisy[[0, 2]])
    np.testing.assert_array_equal(both, alone)
    only_copies = noisy.copy()
    only_copies[2, ..., :2], only_copies[2, ..., 2] = np.nan, 0.0   # the third camera sees nothing
    assert np.isnan(recon.triangulate_people(Cameras.from_dome(hd_dome, [0, 0, 9]), only_copies)).all()


def test_low_confidence_guesses_are_left_out(hd_dome, scene):
    """A backbone's guess at a hidden joint (low confidence, far off) moves nothing by default: the
    fusion's confidence cut is the one at which Q counts a joint as seen."""
    from maopose.metrics import VISIBLE_CONFIDENCE

    people, world = scene
    cams = Cameras.from_dome(hd_dome, VIEWS)
    points = _clean(world.observe(0, VIEWS)).reshape(len(VIEWS), len(people.ids), -1, 3)
    guess = points.copy()
    guess[:2, :, :, :2] += 150.0                         # two views guess every joint 150 px off ...
    guess[:2, :, :, 2] = 0.9 * VISIBLE_CONFIDENCE       # ... with a confidence just under the cut
    truth = people.joints_cm[0]
    cut = Reconstructor(FusionConfig(filter=False)).triangulate_people(cams, guess)
    np.testing.assert_allclose(cut, truth, atol=1e-6)
    kept = Reconstructor(FusionConfig(filter=False, min_confidence=0.0)).triangulate_people(cams, guess)
    assert np.nanmax(np.linalg.norm(kept - truth, axis=-1)) > 1.0


def test_an_unknown_triangulation_method_is_refused():
    from maopose.errors import InputError

    with pytest.raises(InputError, match="triangulation method 'median': expected one of dlt, pairwise-median"):
        FusionConfig(method="median")
