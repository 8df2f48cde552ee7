"""Fitting the simulated detector to a 2D backbone (`maopose fit-detector`).

The backbone reads rendered views of every camera of the dome (scenes at the backbone's training
seeds, never the evaluation ones, at pairs of consecutive ticks); each person it should find is
matched to what it found, and its errors are kept beside what the view shows: the camera's elevation
above the person, the person's height in pixels, whether the person faces the camera, and how much of
the body is hidden. The detector's parameters are fitted to them: the visible joints' noise by the
median of its errors (a 2D Gaussian's radial error has median 1.1774 sigma), the rate and size of
confident mistakes beyond four sigmas, each effect as a multiplier on a few knots fitted by
backfitting (every effect's table in turn, the others held), the hidden joints' guesses, swaps and
misses by their rates, and how long mistakes last by comparing each joint's state from one tick to
the next. The fitted detector then runs on the same views, so that the table and the plot show the
backbone and the model side by side.
"""

import time
from dataclasses import dataclass, replace

import numpy as np

from ..errors import InputError
from ..metrics import assign, mean_joint_distance
from ..skeleton import FLIP, J
from ..world.detector import (ELEVATION_KNOTS_DEG, FACING_KNOTS, HEIGHT_KNOTS_PX, HIDDEN_KNOTS, JOINT_NOISE_SCALE,
                              DetectorConfig, detect, what_a_view_shows)
from ..world.render import Camera, Renderer, encode_jpeg
from ..world.scenes import make_people
from ..world.simulation import World

FIT_SCENES = ("mafia", "ultimatum", "haggling")
FIT_SEED_BASE = 3000          # the CNN's training seeds (train/backbone.py): never the evaluation seeds
MIN_VIEWS = 300
MIN_PER_BIN = 30              # fewer samples in a bin: its factor is its neighbour's
MIN_JOINTS = 4                # people with fewer joints in the image are not to be found
MATCH_PX = 160.0              # at 1080 lines: a detection further off (mean over joints) is nobody's
RAYLEIGH_MEDIAN = 1.1774      # median radial error of a 2D Gaussian of sigma 1
OUTLIER_SIGMAS = 4.0
SWAP_RATIO = 0.6              # a detection this much closer to the flipped truth is a swap
HOLD_CANDIDATES_PX = (0.0, 10.0, 20.0, 40.0, 80.0, 160.0, 320.0, 640.0)
EFFECTS = {                   # covariate -> its knots, and the config tables it sets
    "elevation_deg": (ELEVATION_KNOTS_DEG, "sigma_by_elevation", "outlier_by_elevation"),
    "height_px": (HEIGHT_KNOTS_PX, "sigma_by_height", "outlier_by_height"),
    "facing_cos": (FACING_KNOTS, "sigma_by_facing", "outlier_by_facing"),
    "hidden_fraction": (HIDDEN_KNOTS, None, "outlier_by_hidden"),
}
MISS_EFFECTS = {"elevation_deg": "miss_by_elevation", "height_px": "miss_by_height", "hidden_fraction": "miss_by_hidden"}


@dataclass
class Capture:
    """One tick of one scene through every viewpoint: what the detector model reads."""
    scene: int
    seed: int
    tick: int
    uv_px: np.ndarray           # (V, P, J, 2) at the dome's resolution
    in_view: np.ndarray         # (V, P, J)
    seen: np.ndarray
    valid: np.ndarray           # (P, J)
    elevation_deg: np.ndarray   # (V, P)
    facing_cos: np.ndarray
    resolution: np.ndarray      # (V, 2)


@dataclass
class Observed:
    """Per person to be found in a view (n rows): the view, the person, and what the backbone made
    of each joint. Pixels at 1080 lines."""
    key: np.ndarray             # (n, 5) scene, seed, tick, viewpoint, person
    elevation_deg: np.ndarray   # (n,)
    height_px: np.ndarray
    facing_cos: np.ndarray
    hidden_fraction: np.ndarray
    found: np.ndarray           # (n,) bool
    swapped: np.ndarray
    state: np.ndarray           # (n, J) 0 outside the image, 1 visible, 2 hidden
    offset_px: np.ndarray       # (n, J, 2) detected - true, NaN where not reported
    confidence: np.ndarray      # (n, J)
    uv_px: np.ndarray           # (n, J, 2) the truth

    @property
    def error_px(self):
        return np.linalg.norm(self.offset_px, axis=-1)


def captures(dome, scenes, seeds, ticks):
    """(Capture, world) for every scene, seed and tick; ticks come in pairs t, t + 1 (for how long
    mistakes last)."""
    vps = np.arange(dome.size)
    for s, scene in enumerate(scenes):
        for seed in seeds:
            world = World(make_people(scene, max(ticks) + 2, 10.0, None, seed), dome, seed=seed, cache=False)
            for tick in ticks:
                for t in (tick, tick + 1):
                    uv, _, inside, seen = world.capture(t, vps)
                    elevation, facing = world.geometry(t, vps)
                    yield Capture(s, seed, t, uv, inside, seen, world.truth(t)[1], elevation, facing,
                                  dome.resolution.astype(float)), world


def backbone_detections(backend, dome, capture, world, renderer, size_px):
    """What `backend` finds in every viewpoint's rendered image of the capture: (V, P, J, 3) at the
    dome's resolution, each found person in the row of the true person it was matched to."""
    joints, valid = world.truth(capture.tick)
    frames = [{"image": encode_jpeg(renderer.render(joints, valid, Camera.of(dome, vp, size_px), vp)),
               "image_encoding": "jpeg", "camera": vp % 8, "viewpoint": vp, "tick": capture.tick,
               "resolution_px": [int(x) for x in dome.resolution[vp]]} for vp in range(dome.size)]
    out = np.full(capture.uv_px.shape[:3] + (3,), np.nan)
    for start in range(0, len(frames), 8):
        for i, inferred in enumerate(backend.infer_batch(frames[start:start + 8])):
            out[start + i] = _matched(inferred.people, capture, start + i)
    return out


def _matched(people, capture, vp):
    """Detected people (n, J, 3) -> (P, J, 3) in the rows of the true people they match."""
    P = capture.valid.shape[0]
    rows = np.full((P, J, 3), np.nan)
    present = (capture.in_view[vp] & capture.valid).sum(1) >= MIN_JOINTS
    if len(people) == 0 or not present.any():
        return rows
    scale = 1080.0 / capture.resolution[vp, 1]
    cost = mean_joint_distance(people[..., :2], capture.uv_px[vp], capture.in_view[vp]) * scale
    cost = np.where(present[None], cost, np.inf)
    found, truth = assign(cost, MATCH_PX)
    rows[truth] = people[found]
    return rows


def model_detections(config, capture):
    """The detector model's (V, P, J, 3) on the capture, each reported person in its own row."""
    return detect(capture.uv_px, capture.seen, capture.in_view, capture.valid, capture.resolution, capture.seed,
                  capture.tick, np.arange(len(capture.uv_px)), config, (capture.elevation_deg, capture.facing_cos))


def observe(capture, detections):
    """Observed rows of one capture's people to be found, from detections (V, P, J, 3) in the true
    people's rows."""
    V, P = capture.uv_px.shape[:2]
    inside = capture.in_view & capture.valid[None]
    todo = inside.sum(-1) >= MIN_JOINTS                                              # (V, P)
    v, p = np.nonzero(todo)
    scale = (1080.0 / capture.resolution[v, 1])[:, None, None]
    uv, det = capture.uv_px[v, p] * scale, detections[v, p]
    xy, conf = det[..., :2] * scale, np.nan_to_num(det[..., 2])
    found = np.isfinite(xy[..., 0]).any(-1)
    seen = capture.seen[v, p] & capture.valid[p]
    state = np.where(seen, 1, np.where(inside[v, p], 2, 0)).astype(np.int8)
    direct = _mean_where(np.linalg.norm(xy - uv, axis=-1), seen)
    flipped = _mean_where(np.linalg.norm(xy[:, FLIP] - uv, axis=-1), seen & seen[:, FLIP])
    swapped = found & (flipped < SWAP_RATIO * direct)
    height, hidden_fraction = what_a_view_shows(uv, capture.seen[v, p], capture.in_view[v, p], capture.valid[p])
    key = np.stack([np.full(len(v), capture.scene), np.full(len(v), capture.seed), np.full(len(v), capture.tick),
                    v, p], -1)
    return Observed(key, capture.elevation_deg[v, p], height,
                    capture.facing_cos[v, p], hidden_fraction, found, swapped, state,
                    np.where(np.isfinite(xy), xy - uv, np.nan), conf, uv)


def _mean_where(x, mask):
    """Row means of x (n, J) over mask's finite entries; inf where there are none."""
    use = mask & np.isfinite(x)
    return np.where(use.any(-1), np.where(use, x, 0.0).sum(-1) / np.maximum(use.sum(-1), 1), np.inf)


def concat(observed):
    return Observed(*(np.concatenate([getattr(o, f) for o in observed]) for f in Observed.__dataclass_fields__))


def _nearest_knot(x, knots):
    return np.abs(np.asarray(x)[..., None] - np.asarray(knots)).argmin(-1)


def _filled(factors, counts):
    """Bins with too few people take their nearest populated neighbour's factor (1 if none)."""
    ok = counts >= MIN_PER_BIN
    if not ok.any():
        return np.ones_like(factors)
    idx = np.flatnonzero(ok)
    return factors[idx[np.abs(np.arange(len(factors))[:, None] - idx).argmin(1)]]


def backfit(covariates, fit_bin, rounds=4):
    """Multiplicative factors per covariate (name -> (x, knots)) by backfitting: each covariate's
    table in turn, as fit_bin(mask, other_factors) -> factor, with the others held."""
    bins = {k: _nearest_knot(x, knots) for k, (x, knots) in covariates.items()}
    tables = {k: np.ones(len(knots)) for k, (_, knots) in covariates.items()}
    for _ in range(rounds):
        for k in covariates:
            others = np.prod([tables[o][bins[o]] for o in covariates if o != k] + [np.ones(len(bins[k]))], axis=0)
            counts = np.bincount(bins[k], minlength=len(tables[k]))
            raw = np.array([fit_bin(bins[k] == b, others) if counts[b] >= MIN_PER_BIN else 1.0
                            for b in range(len(tables[k]))])
            tables[k] = np.clip(_filled(raw, counts), 0.2, 5.0)
    return tables


def rate_tables(covariates, happened, rate):
    """Backfitted multipliers of `rate` for events `happened` (n,) bool (ones where nothing happens)."""
    if rate <= 0:
        return {k: np.ones(len(knots)) for k, (_, knots) in covariates.items()}
    return backfit(covariates, lambda m, other: happened[m].sum() / max(rate * other[m].sum(), 1e-9))


def fit(obs, base=DetectorConfig()):
    """The detector's parameters fitted to a backbone's Observed rows (the persistence ones aside:
    fit_persistence)."""
    ok = obs.found & ~obs.swapped
    per_joint = {k: np.broadcast_to(getattr(obs, k)[:, None], obs.state.shape) for k in EFFECTS}
    err = obs.error_px
    vis = (obs.state == 1) & ok[:, None] & np.isfinite(err)
    scaled = err / JOINT_NOISE_SCALE
    sigma0 = np.median(scaled[vis]) / RAYLEIGH_MEDIAN
    inlier, outlier = vis & (scaled < OUTLIER_SIGMAS * sigma0), vis & (scaled >= OUTLIER_SIGMAS * sigma0)
    sigma = float(np.median(scaled[inlier]) / RAYLEIGH_MEDIAN)
    p_out = float(outlier.sum() / vis.sum())

    noise = backfit({k: (per_joint[k][inlier], EFFECTS[k][0]) for k in EFFECTS if EFFECTS[k][1]},
                    lambda m, other: np.median((scaled[inlier] / other)[m]) / RAYLEIGH_MEDIAN / sigma)
    rates = rate_tables({k: (per_joint[k][vis], EFFECTS[k][0]) for k in EFFECTS}, outlier[vis], p_out)

    hid = (obs.state == 2) & ok[:, None]
    reported_hidden = hid & np.isfinite(err)
    vis_conf = obs.confidence[vis]
    hid_conf = obs.confidence[reported_hidden]

    # whole people: missed when this hidden (the threshold that explains most misses), else at a rate by height
    missed = ~obs.found
    thresholds = np.round(np.arange(0.5, 1.01, 0.05), 2)
    accuracy = [np.mean((obs.hidden_fraction >= h) == missed) for h in thresholds]
    h_miss = float(thresholds[int(np.argmax(accuracy))])
    below = obs.hidden_fraction < h_miss
    p_miss = float(missed[below].mean()) if below.any() else 0.0
    misses = rate_tables({k: (getattr(obs, k)[below], EFFECTS[k][0]) for k in MISS_EFFECTS}, missed[below], p_miss)
    found = obs.found
    p_swap = float(obs.swapped[found].mean())
    swap_by_facing = rate_tables({"facing_cos": (obs.facing_cos[found], FACING_KNOTS)}, obs.swapped[found], p_swap)

    def tup(a):
        return tuple(float(round(x, 3)) for x in a)

    return replace(
        base, visible_sigma_px=round(sigma, 2), outlier_prob=round(p_out, 4),
        outlier_px=tup(np.percentile(err[outlier], [10, 90])) if outlier.any() else base.outlier_px,
        visible_confidence=tup(np.percentile(vis_conf, [5, 95])),
        hidden_miss_prob=round(float(1 - reported_hidden.sum() / max(hid.sum(), 1)), 4),
        hidden_sigma_px=round(float(np.median(err[reported_hidden]) / RAYLEIGH_MEDIAN), 1) if reported_hidden.any()
        else base.hidden_sigma_px,
        hidden_confidence=tup(np.percentile(hid_conf, [5, 95])) if hid_conf.size else base.hidden_confidence,
        swap_prob=round(p_swap, 4), swap_by_facing=tup(swap_by_facing["facing_cos"]),
        person_miss_hidden_fraction=h_miss, person_miss_prob=round(p_miss, 4),
        **{MISS_EFFECTS[k]: tup(misses[k]) for k in misses},
        **{EFFECTS[k][1]: tup(noise[k]) for k in noise}, **{EFFECTS[k][2]: tup(rates[k]) for k in rates})


def pairs(obs):
    """Row indices (a, b) of the same person in the same view at ticks t and t + 1."""
    index = {tuple(k): i for i, k in enumerate(obs.key.tolist())}
    a, b = [], []
    for i, (s, seed, t, v, p) in enumerate(obs.key.tolist()):
        j = index.get((s, seed, t + 1, v, p))
        if j is not None:
            a.append(i), b.append(j)
    return np.array(a, int), np.array(b, int)


def persistence(obs, sigma_px):
    """How the errors of visible joints carry from one tick to the next, on pairs of ticks:
    "noise_correlation" of the small errors' offsets, and "outlier_kept": the share of joints with a
    confident mistake (beyond four sigmas) at t that still have one at t + 1."""
    a, b = pairs(obs)
    both = ((obs.state[a] == 1) & (obs.state[b] == 1) & (obs.found & ~obs.swapped)[a][:, None]
            & (obs.found & ~obs.swapped)[b][:, None] & np.isfinite(obs.error_px[a]) & np.isfinite(obs.error_px[b]))
    scaled_a, scaled_b = obs.error_px[a] / JOINT_NOISE_SCALE, obs.error_px[b] / JOINT_NOISE_SCALE
    limit = OUTLIER_SIGMAS * sigma_px
    small = both & (scaled_a < limit) & (scaled_b < limit)
    oa, ob = obs.offset_px[a][small].ravel(), obs.offset_px[b][small].ravel()
    correlation = float(np.corrcoef(oa, ob)[0, 1]) if oa.size > 2 else 0.0
    out_a = both & (scaled_a >= limit)
    kept = float((out_a & (scaled_b >= limit)).sum() / max(out_a.sum(), 1))
    moved = np.linalg.norm(obs.uv_px[b] - obs.uv_px[a], axis=-1)[both]
    return {"noise_correlation": correlation, "outlier_kept": kept, "joint_motion_px": float(np.median(moved))
            if moved.size else 0.0, "pairs": int(both.sum())}


def run(backend, dome, seeds=2, ticks=4, size_px=(456, 256), scenes=FIT_SCENES, progress=None):
    """Fit the detector to `backend` -> (config, report dict with "table", "persistence", "views")."""
    if seeds < 1 or ticks < 1:
        raise InputError(f"fit-detector: --seeds {seeds} and --ticks {ticks}: expected at least 1 each")
    n_views = len(scenes) * seeds * ticks * 2 * dome.size
    if n_views < MIN_VIEWS:
        raise InputError(f"fit-detector: {n_views} views ({len(scenes)} scenes x {seeds} seeds x {ticks} tick pairs x "
                         f"{dome.size} viewpoints) are too few to fit; expected at least {MIN_VIEWS}")
    start = time.perf_counter()
    spacing = 25   # ticks apart: other poses, not the same one again
    caps, cnn = [], []
    renderers = {}
    for capture, world in captures(dome, scenes, range(FIT_SEED_BASE, FIT_SEED_BASE + seeds),
                                   tuple(range(0, spacing * ticks, spacing))):
        renderer = renderers.setdefault((capture.scene, capture.seed), Renderer(capture.seed, size_px,
                                                                                    world.people.chairs))
        detections = backbone_detections(backend, dome, capture, world, renderer, size_px)
        caps.append(capture), cnn.append(observe(capture, detections))
        if progress:
            progress(len(caps) * dome.size, n_views)
    measured = concat(cnn)
    if measured.found.sum() < MIN_PER_BIN:
        raise InputError(f"fit-detector: the backbone found {int(measured.found.sum())} people in {n_views} views; "
                         "too few to fit (is it a trained backbone?)")
    config = fit(measured)
    target = persistence(measured, config.visible_sigma_px)

    def model_persistence(candidate):
        return persistence(concat([observe(c, model_detections(candidate, c)) for c in caps]),
                           config.visible_sigma_px)

    # how long mistakes last: the cell whose kept outliers match the backbone's; the noise: the
    # smallest cell where the noise, all held, is at least as correlated as the backbone's, and the
    # held share that makes it as correlated
    kept = {hold: model_persistence(replace(config, error_hold_px=hold))["outlier_kept"] for hold in HOLD_CANDIDATES_PX}
    config = replace(config, error_hold_px=min(kept, key=lambda h: abs(kept[h] - target["outlier_kept"])))
    for cell in HOLD_CANDIDATES_PX[1:]:
        all_held = model_persistence(replace(config, noise_hold=1.0, noise_hold_px=cell))["noise_correlation"]
        if all_held >= target["noise_correlation"] or cell == HOLD_CANDIDATES_PX[-1]:
            share = np.clip(target["noise_correlation"] / max(all_held, 1e-6), 0, 1)
            config = replace(config, noise_hold_px=cell, noise_hold=round(float(share), 3))
            break
    model = concat([observe(c, model_detections(config, c)) for c in caps])
    return config, {"views": n_views, "people": int(len(measured.found)), "seconds": time.perf_counter() - start,
                    "scenes": list(scenes), "seeds": [FIT_SEED_BASE, FIT_SEED_BASE + seeds - 1],
                    "persistence": {"backbone": target, "model": persistence(model, config.visible_sigma_px)},
                    "table": table(measured, model, config.visible_sigma_px)}


def summary(obs, sigma_px, mask):
    """Figures of the rows in `mask`: median visible error, outlier rate, hidden error, people found."""
    ok = obs.found & ~obs.swapped & mask
    err = obs.error_px
    vis = (obs.state == 1) & ok[:, None] & np.isfinite(err)
    hid = (obs.state == 2) & ok[:, None] & np.isfinite(err)
    scaled = err / JOINT_NOISE_SCALE
    return {"people": int(mask.sum()),
            "visible_median_px": float(np.median(err[vis])) if vis.any() else None,
            "outlier_rate": float((scaled[vis] >= OUTLIER_SIGMAS * sigma_px).mean()) if vis.any() else None,
            "hidden_median_px": float(np.median(err[hid])) if hid.any() else None,
            "found": float(obs.found[mask].mean()) if mask.any() else None,
            "swapped": float(obs.swapped[mask & obs.found].mean()) if (mask & obs.found).any() else None}


def table(backbone, model, sigma_px):
    """Rows (effect, knot, backbone's figures, model's) for every effect's bins and overall."""
    rows = [{"effect": "all", "bin": None, "backbone": summary(backbone, sigma_px, np.ones(len(backbone.found), bool)),
             "model": summary(model, sigma_px, np.ones(len(model.found), bool))}]
    for name, (knots, _, _) in EFFECTS.items():
        b_bins, m_bins = _nearest_knot(getattr(backbone, name), knots), _nearest_knot(getattr(model, name), knots)
        for i, knot in enumerate(knots):
            rows.append({"effect": name, "bin": knot, "backbone": summary(backbone, sigma_px, b_bins == i),
                         "model": summary(model, sigma_px, m_bins == i)})
    return rows


FIGURES = ("visible_median_px", "outlier_rate", "found", "swapped")


def write(out, config, report, meta):
    """The fitted config as JSON (`DetectorConfig.fitted` reads it), its table as CSV and a plot of
    the backbone against the model, beside it (same stem)."""
    import csv
    import json
    from pathlib import Path

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"config": config.as_dict(), **meta, **report}, indent=1) + "\n")
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["effect", "bin", "people"] + [f"{who}_{k}" for who in ("backbone", "model") for k in FIGURES])
        for row in report["table"]:
            writer.writerow([row["effect"], row["bin"], row["backbone"]["people"]]
                            + [_fmt(row[who][k]) for who in ("backbone", "model") for k in FIGURES])
    plot(report["table"], out.with_suffix(".png"))


def _fmt(x):
    return "" if x is None else f"{x:.4g}"


def plot(rows, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(FIGURES), len(EFFECTS), figsize=(3.2 * len(EFFECTS), 2.4 * len(FIGURES)),
                             squeeze=False)
    for col, name in enumerate(EFFECTS):
        these = [r for r in rows if r["effect"] == name]
        x = [r["bin"] for r in these]
        for row, figure in enumerate(FIGURES):
            ax = axes[row, col]
            for who, style in (("backbone", "o-"), ("model", "s--")):
                y = [np.nan if r[who][figure] is None else r[who][figure] for r in these]
                ax.plot(x, y, style, label=who)
            ax.set_xlabel(name), ax.set_ylabel(figure)
    axes[0, 0].legend()
    fig.suptitle("2D backbone (rendered views) against the fitted detector model")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
