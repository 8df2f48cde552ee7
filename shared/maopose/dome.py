"""The dome of candidate viewpoints: Panoptic calibrations (official JSON) or a synthetic sphere.

Angles: azimuth in the horizontal plane, elevation above it, both in radians, measured from the
sphere's centre. Panoptic's world has y pointing down, so `up` is -y. Positions and radii are in cm.
"""

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError

PANOPTIC_UP = np.array([0.0, -1.0, 0.0])
DATA_DIR = Path(__file__).resolve().parents[2] / "data"
DEFAULT_CALIBRATION = DATA_DIR / "panoptic" / "160906_band1" / "calibration_160906_band1.json"


@dataclass
class Dome:
    names: list
    K: np.ndarray            # (V, 3, 3) intrinsics, px
    dist: np.ndarray         # (V, 5) OpenCV distortion k1 k2 p1 p2 k3
    R: np.ndarray            # (V, 3, 3) world -> camera rotation
    t: np.ndarray            # (V, 3) world -> camera translation, cm
    resolution: np.ndarray   # (V, 2) width, height in px
    grid_w: int = 9
    grid_h: int = 5
    up: np.ndarray = field(default_factory=PANOPTIC_UP.copy)
    known_center: np.ndarray = None   # the centre the viewpoints are placed round, where it is not a sphere's

    def __post_init__(self):
        self.positions = -np.einsum("vji,vj->vi", self.R, self.t)  # camera centres C = -R^T t
        if self.known_center is None:
            self.center, self.radius_cm = _fit_sphere(self.positions)
        else:
            self.center = np.asarray(self.known_center, float)
            self.radius_cm = float(np.linalg.norm(self.positions - self.center, axis=1).mean())
        d = self.positions - self.center
        self.unit = d / np.linalg.norm(d, axis=1, keepdims=True)
        self._east = _horizontal_axis(self.up)
        self._north = np.cross(self.up, self._east)
        self.azimuth, self.elevation = self.angles_of(self.unit)
        self._unit_enu = self.unit @ self.axes().T  # (V, 3): each viewpoint in east, north, up
        pad = 1e-6
        self.elevation_range = (self.elevation.min() - pad, self.elevation.max() + pad)

    @property
    def size(self):
        return len(self.names)

    def axes(self):
        """(3, 3) rows: the dome's east, north and up directions (a right-handed, up-as-z frame)."""
        return np.stack([self._east, self._north, self.up])

    # --- angles and bins ---------------------------------------------------------------------------
    def angles_of(self, unit):
        """Azimuth, elevation (rad) of unit directions from the centre, shape (..., 3)."""
        el = np.arcsin(np.clip(unit @ self.up, -1.0, 1.0))
        az = np.arctan2(unit @ self._north, unit @ self._east) % (2 * np.pi)
        return az, el

    def unit_of(self, azimuth, elevation):
        """Unit direction for angles; broadcasts."""
        azimuth, elevation = np.asarray(azimuth), np.asarray(elevation)
        ce = np.cos(elevation)[..., None]
        return (ce * (np.cos(azimuth)[..., None] * self._east + np.sin(azimuth)[..., None] * self._north)
                + np.sin(elevation)[..., None] * self.up)

    def bin_of(self, azimuth, elevation, reference_azimuth=0.0):
        """Flat bin index (row = elevation bin, col = azimuth bin) in the w x h grid.

        With `reference_azimuth` the azimuth bin is taken in that camera's local frame, where the camera
        itself sits in the middle column (w // 2).
        """
        local = (np.asarray(azimuth) - reference_azimuth + np.pi) % (2 * np.pi)
        col = np.minimum((local / (2 * np.pi) * self.grid_w).astype(int), self.grid_w - 1)
        lo, hi = self.elevation_range
        row = np.clip(((np.asarray(elevation) - lo) / (hi - lo) * self.grid_h).astype(int), 0, self.grid_h - 1)
        return row * self.grid_w + col

    def availability(self, reference_azimuth=0.0):
        """C2: (h, w) count of viewpoints in each bin, in the frame of a camera at `reference_azimuth`."""
        b = self.bin_of(self.azimuth, self.elevation, reference_azimuth)
        return np.bincount(b, minlength=self.grid_w * self.grid_h).reshape(self.grid_h, self.grid_w)

    def local_bins(self):
        """(V, V): flat bin of viewpoint u in the local frame of a camera at viewpoint v, and
        (V, h, w): C2 as seen from each viewpoint. Cached: agents look these up every tick."""
        if not hasattr(self, "_local_bins"):
            self._local_bins = np.stack([self.bin_of(self.azimuth, self.elevation, az) for az in self.azimuth])
            self._local_c2 = np.stack([self.availability(az) for az in self.azimuth]).astype(np.float32)
        return self._local_bins, self._local_c2

    def to_local(self, azimuth, elevation, reference):
        """Global angles -> offsets relative to viewpoint(s) `reference`: azimuth wrapped to [-pi, pi)."""
        d_az = (np.asarray(azimuth) - self.azimuth[reference] + np.pi) % (2 * np.pi) - np.pi
        return d_az, np.asarray(elevation) - self.elevation[reference]

    def to_global(self, d_azimuth, d_elevation, reference):
        return (self.azimuth[reference] + d_azimuth) % (2 * np.pi), self.elevation[reference] + d_elevation

    # --- moving on the dome ------------------------------------------------------------------------
    def snap(self, azimuth, elevation, available=None):
        """Nearest viewpoint (by angle on the sphere) to each requested direction.

        `available` is a boolean mask (..., V) of viewpoints that may be taken; broadcasts.
        """
        score = self.unit_of(azimuth, elevation) @ self.unit.T  # cosine of the angle to every viewpoint
        if available is not None:
            score = np.where(available, score, -np.inf)
        return np.argmax(score, axis=-1)

    def snap_one(self, azimuth, elevation):
        """snap() for one direction in plain floats: one numpy call, where snap() makes a dozen on
        arrays of one (a learned agent's plan does this inside Consensus, where each call counts)."""
        ce = math.cos(elevation)
        score = self._unit_enu @ (ce * math.cos(azimuth), ce * math.sin(azimuth), math.sin(elevation))
        return int(score.argmax())

    def geodesic_cm(self, a, b):
        """Great-circle distance (cm) between viewpoints a and b on the dome's fitted sphere."""
        return self._arc_cm(np.linalg.norm(self.unit[a] - self.unit[b], axis=-1))

    @property
    def spacing_cm(self):
        """The median distance from a viewpoint to its nearest neighbour (125 cm on the HD dome)."""
        d = self.pairwise_geodesic_cm()
        np.fill_diagonal(d, np.inf)
        return float(np.median(d.min(1)))

    def pairwise_geodesic_cm(self):
        return self._arc_cm(np.linalg.norm(self.unit[:, None] - self.unit[None], axis=-1))

    def _arc_cm(self, chord):
        # 2 asin(chord / 2) rather than acos(dot): exact 0 for a camera that stays, stable when close.
        return 2 * self.radius_cm * np.arcsin(np.clip(chord / 2, 0.0, 1.0))

    def check_cameras(self, n):
        if n > self.size:
            raise InputError(f"--cameras {n}: the dome has only {self.size} viewpoints")
        if n < 2:
            raise InputError(f"--cameras {n}: need at least 2 cameras to triangulate")


def _fit_sphere(points):
    """Least-squares sphere through points (the Panoptic cameras sit on a sphere of ~278 cm)."""
    a = np.c_[2 * points, np.ones(len(points))]
    sol = np.linalg.lstsq(a, (points ** 2).sum(1), rcond=None)[0]
    center = sol[:3]
    if len(points) < 5 or not np.isfinite(sol).all():  # too few points for a sphere: use the centroid
        center = points.mean(0)
        return center, float(np.linalg.norm(points - center, axis=1).mean())
    return center, float(np.sqrt(sol[3] + center @ center))


def _horizontal_axis(up):
    seed = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    east = seed - (seed @ up) * up
    return east / np.linalg.norm(east)


# --- loading ---------------------------------------------------------------------------------------
def load_panoptic(path=DEFAULT_CALIBRATION, kind="hd", grid=(9, 5)):
    """Dome from a Panoptic `calibration_<seq>.json`: the cameras of one type (`hd`, `vga`)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: calibration file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not a Panoptic calibration JSON ({exc})") from None
    cams = doc.get("cameras") if isinstance(doc, dict) else None
    if not isinstance(cams, list):
        raise InputError(f"{path}: expected a JSON object with a 'cameras' list")
    chosen = [c for c in cams if isinstance(c, dict) and c.get("type") == kind]
    if not chosen:
        types = sorted({str(c.get("type")) for c in cams if isinstance(c, dict)})
        raise InputError(f"{path}: no cameras of type '{kind}' (types present: {', '.join(types) or 'none'})")
    fields = {"K": (3, 3), "distCoef": (5,), "R": (3, 3), "t": (3,), "resolution": (2,)}
    arrays = {k: [] for k in fields}
    for i, cam in enumerate(chosen):
        for key, shape in fields.items():
            try:
                value = np.asarray(cam[key], dtype=float).reshape(shape)
            except (KeyError, TypeError, ValueError):
                raise InputError(f"{path}: camera {cam.get('name', i)!r} field '{key}' missing or not "
                                 f"{'x'.join(map(str, shape))} numbers") from None
            if not np.isfinite(value).all():
                raise InputError(f"{path}: camera {cam.get('name', i)!r} field '{key}' is not finite")
            arrays[key].append(value)
    return Dome(names=[str(c.get("name", i)) for i, c in enumerate(chosen)],
                K=np.array(arrays["K"]), dist=np.array(arrays["distCoef"]), R=np.array(arrays["R"]),
                t=np.array(arrays["t"]), resolution=np.array(arrays["resolution"]),
                grid_w=grid[0], grid_h=grid[1])


def look_at(positions, targets, up=PANOPTIC_UP):
    """(V, 3, 3) world -> camera rotations of cameras at `positions` (V, 3) looking at `targets`
    ((V, 3) or (3,)): image x to the right, y down (towards +y world, as up is -y), no roll."""
    z = np.asarray(targets, float) - positions
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    return np.stack([x, np.cross(z, x), z], axis=-2)


def from_positions(positions, look_at_cm, K, resolution, names=None, grid=(9, 5), center_cm=None):
    """A dome of undistorted cameras at `positions` (V, 3) cm, all looking at `look_at_cm`, with one
    intrinsic matrix K (3, 3) and resolution (w, h); `center_cm` its centre, where the positions are
    not on a sphere (else fitted)."""
    positions = np.asarray(positions, float)
    n = len(positions)
    R = look_at(positions, look_at_cm)
    t = -np.einsum("vij,vj->vi", R, positions)
    return Dome(names=names or [f"s{i:03d}" for i in range(n)], K=np.tile(np.asarray(K, float), (n, 1, 1)),
                dist=np.zeros((n, 5)), R=R, t=t, resolution=np.tile(resolution, (n, 1)), grid_w=grid[0],
                grid_h=grid[1], known_center=center_cm)


def sphere_positions(w, h, radius_cm, center, elevation_deg):
    """(w * h, 3) points on a sphere: w azimuths, h elevations (degrees above the horizon), up as -y."""
    az = (np.arange(w) + 0.5) / w * 2 * np.pi
    el = np.radians(np.linspace(*elevation_deg, h))
    az, el = np.meshgrid(az, el)
    east, north, up = np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), PANOPTIC_UP
    pos = np.asarray(center, float) + radius_cm * (
        np.cos(el)[..., None] * (np.cos(az)[..., None] * east + np.sin(az)[..., None] * north)
        + np.sin(el)[..., None] * up)
    return pos.reshape(-1, 3)


def synthetic(w, h, radius_cm=278.0, center=(2.1, -134.9, 0.4), elevation_deg=(-10.0, 50.0),
              look_at=(0.0, -100.0, 0.0), grid=(9, 5)):
    """A w x h sphere of HD cameras (Panoptic HD intrinsics, no distortion) looking at `look_at`."""
    K = np.array([[1633.0, 0, 960.0], [0, 1630.0, 540.0], [0, 0, 1]])
    return from_positions(sphere_positions(w, h, radius_cm, center, elevation_deg), look_at, K, (1920, 1080),
                          grid=grid)


def from_spec(spec="hd", calibration=None, grid=(9, 5)):
    """`hd`, `vga` (from a Panoptic calibration) or `WxH` (synthetic sphere)."""
    if spec in ("hd", "vga"):
        return load_panoptic(calibration or DEFAULT_CALIBRATION, spec, grid)
    try:
        w, h = (int(v) for v in spec.lower().split("x"))
        if w < 1 or h < 1:
            raise ValueError
    except ValueError:
        raise InputError(f"--dome {spec!r}: expected hd, vga or WxH (for example 12x4)") from None
    return synthetic(w, h, grid=grid)
