import json

import numpy as np
import pytest

from maopose import dome as dome_mod
from maopose.errors import InputError


def test_panoptic_hd_and_vga_load_from_the_official_json(hd_dome):
    assert hd_dome.size == 31
    assert 265 < hd_dome.radius_cm < 285  # the Panoptic sphere
    assert hd_dome.availability().sum() == 31
    vga = dome_mod.load_panoptic(kind="vga")
    assert vga.size == 479 and tuple(vga.resolution[0]) == (640, 480)
    # The 160422 calibration (another capture day, no panel/node fields) loads too.
    other = dome_mod.load_panoptic(dome_mod.DATA_DIR / "panoptic" / "mmpose_demo_160422" / "camera_parameters.json")
    assert other.size == 31


def test_synthetic_sphere_cameras_look_at_the_centre():
    d = dome_mod.synthetic(12, 4)
    assert d.size == 48
    target = np.array([0.0, -100.0, 0.0])
    cam = np.einsum("vij,j->vi", d.R, target) + d.t
    pix = np.einsum("vij,vj->vi", d.K, cam)
    np.testing.assert_allclose(pix[:, :2] / pix[:, 2:], np.tile([960.0, 540.0], (48, 1)), atol=1e-6)
    assert d.availability().sum() == 48


def test_own_bin_is_the_middle_column_of_the_local_frame(hd_dome):
    own = hd_dome.bin_of(hd_dome.azimuth, hd_dome.elevation, hd_dome.azimuth)
    assert np.all(own % hd_dome.grid_w == hd_dome.grid_w // 2)
    # Local availability is the global one rotated: the same counts per row.
    for v in (0, 7, 19):
        np.testing.assert_array_equal(hd_dome.availability(hd_dome.azimuth[v]).sum(1), hd_dome.availability().sum(1))


def test_local_global_round_trip_and_snap(hd_dome):
    ref = 3
    d_az, d_el = hd_dome.to_local(hd_dome.azimuth, hd_dome.elevation, ref)
    assert np.all(np.abs(d_az) <= np.pi)
    az, el = hd_dome.to_global(d_az, d_el, ref)
    np.testing.assert_allclose(np.cos(az), np.cos(hd_dome.azimuth), atol=1e-12)
    np.testing.assert_allclose(el, hd_dome.elevation, atol=1e-12)
    assert np.all(hd_dome.snap(hd_dome.azimuth, hd_dome.elevation) == np.arange(31))
    taken = np.ones(31, bool)
    taken[5] = False
    other = hd_dome.snap(hd_dome.azimuth[5], hd_dome.elevation[5], taken)
    assert other != 5
    # ... and it is the nearest other viewpoint.
    g = hd_dome.pairwise_geodesic_cm()[5]
    g[5] = np.inf
    assert other == np.argmin(g)


def test_snap_one_direction_is_snap(hd_dome):
    rng = np.random.default_rng(0)
    az, el = rng.uniform(0, 2 * np.pi, 500), rng.uniform(-0.3, 1.2, 500)
    assert [hd_dome.snap_one(float(a), float(e)) for a, e in zip(az, el)] == hd_dome.snap(az, el).tolist()


def test_geodesic_distance(hd_dome):
    g = hd_dome.pairwise_geodesic_cm()
    np.testing.assert_allclose(np.diag(g), 0, atol=1e-4)
    np.testing.assert_allclose(g, g.T)
    assert g.max() <= np.pi * hd_dome.radius_cm + 1e-9
    assert hd_dome.geodesic_cm(0, 1) == pytest.approx(g[0, 1])


def test_bad_calibrations_say_what_and_where(tmp_path):
    with pytest.raises(InputError, match="not found"):
        dome_mod.load_panoptic(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="bad.json"):
        dome_mod.load_panoptic(bad)
    cam = {"name": "00_00", "type": "hd", "resolution": [1920, 1080], "K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
           "distCoef": [0, 0, 0, 0, 0], "R": [[1, 0, 0], [0, 1, 0]], "t": [[0], [0], [1]]}
    bad.write_text(json.dumps({"cameras": [cam]}))
    with pytest.raises(InputError, match="'R'"):
        dome_mod.load_panoptic(bad)
    bad.write_text(json.dumps({"cameras": [dict(cam, type="vga")]}))
    with pytest.raises(InputError, match="no cameras of type 'hd'"):
        dome_mod.load_panoptic(bad)
    with pytest.raises(InputError, match="WxH"):
        dome_mod.from_spec("huge")
    with pytest.raises(InputError, match="only 31"):
        dome_mod.load_panoptic().check_cameras(32)
