"""The drones' world: a crowd walking over open space, drones flying within their limits to a virtual
dome that follows the target's estimate, and the baselines a practitioner would fly."""

import numpy as np
import pytest

from maopose.cli import main
from maopose.evaluate import EvalSettings, evaluate, make_world, run_episode
from maopose.fusion.reconstruct import Reconstructor
from maopose.policy.planner import make_planner
from maopose.skeleton import INDEX
from maopose.world.drones import DroneConfig, DroneWorld, fly, Flight
from maopose.world.scenes import make_people

SETTINGS = EvalSettings(scene="street", cameras=(4,), frames=40, seeds=1, world="drones")


def test_the_target_walks_across_the_whole_area_and_nobody_through_anyone():
    people = make_people("street", 300, 10.0, None, seed=5, area_m=12.0)
    floor = people.joints_cm[:, :, INDEX["body_center"]][..., [0, 2]]
    assert np.ptp(floor[:, 0, 0]) > 0.7 * 1200 or np.ptp(floor[:, 0, 1]) > 0.7 * 1200   # edge to edge
    assert np.abs(floor).max() < 600                                                      # on the floor
    apart = np.linalg.norm(floor[:, :, None] - floor[:, None], axis=-1) + np.eye(people.count) * 1e9
    assert apart.min() > 50


def test_flight_keeps_its_speed_and_acceleration_limits():
    config = DroneConfig()
    flight = Flight(np.array([[0.0, -300.0, 0.0], [500.0, -300.0, 0.0]]))
    goals = np.array([[900.0, -400.0, 0.0], [-400.0, -300.0, 0.0]])       # across each other's paths
    speeds, dt = [], 0.1
    for _ in range(60):
        before = flight.velocities.copy()
        fly(flight, goals, dt, config, np.zeros((0, 3)))
        speeds.append(np.linalg.norm(flight.velocities, axis=-1))
        assert (np.linalg.norm(flight.velocities - before, axis=-1) <= config.max_accel_cm_s2 * dt + 1e-6).all()
        assert np.linalg.norm(flight.positions[0] - flight.positions[1]) >= config.clearance_drones_cm
    assert np.max(speeds) <= config.max_speed_cm_s + 1e-6
    assert np.max(speeds) > 0.9 * config.max_speed_cm_s                  # it does fly at full speed
    assert np.allclose(flight.positions, goals, atol=1.0)                 # and arrives, stopped


def test_the_virtual_dome_follows_the_estimate_and_drones_image_from_where_they_are():
    world = make_world(SETTINGS, seed=2000)
    planner = make_planner("random", "drones")
    planner.reset(world, 4, np.random.default_rng(0))
    recon, previous = Reconstructor(), None
    lagging = 0
    for t in range(12):
        vps = planner.select(t, previous, recon)
        shot = world.shoot(t, vps, previous)
        centres = -np.einsum("vji,vj->vi", shot.cameras.R, shot.cameras.t)
        assert np.allclose(centres, world.flight.positions)               # imaged from the drones themselves
        lagging += np.linalg.norm(world.flight.positions - world.goals(t, vps), axis=-1).max() > 50
        estimate = recon.update(shot.cameras, shot.observation.detections)
        world.follow(t, estimate)
        pelvis = estimate[world.target, INDEX["body_center"]]
        if np.isfinite(pelvis).all():
            assert np.allclose(world.centres[t + 1][[0, 2]], pelvis[[0, 2]])
        previous = vps
    assert lagging > 0   # random goals far apart: the drones are often on their way, not there


def test_follow_beats_the_edge_rig_on_the_target_and_rows_say_it():
    settings = EvalSettings(scene="street", cameras=(4,), frames=40, seeds=1, seed_base=2000, world="drones",
                            policies=("fixed", "follow"))
    _, rows = evaluate(settings)
    by = {r["policy"]: r for r in rows}
    for r in rows:
        assert set(r) >= {"target_mpjpe_mm", "success_rate", "collisions_per_1000_drone_ticks", "max_speed_cm_s"}
        assert r["max_speed_cm_s"] <= DroneConfig().max_speed_cm_s + 1e-6
    assert by["fixed"]["camdist_cm"]["mean"] == 0.0
    assert by["follow"]["camdist_cm"]["mean"] > 5.0                      # the formation travels with the target
    assert by["follow"]["target_mpjpe_mm"]["mean"] < 0.7 * by["fixed"]["target_mpjpe_mm"]["mean"]


def test_the_edge_rig_stands_round_the_edge_looking_in():
    world = make_world(SETTINGS, seed=2000).anchored("edges")
    ep = run_episode(world, make_planner("fixed", "drones"), 4, 2000)
    where = world.dome.positions[ep.viewpoints[0]]
    assert (np.abs(where[:, [0, 2]]).max(1) > 590).all()                 # on the edge of the 12 m floor
    assert (ep.viewpoints == ep.viewpoints[0]).all()


@pytest.mark.parametrize("flag, words", [
    ("area_m=5", "does not fit on the floor"),
    ("target=40", "the crowd has people 0 to 11"),
    ("height_cm=300:600", "no drone could reach them"),
    ("max_speed_cm_s=0", "must be above 0"),
    ("wings=2", "expected key=value"),
])
def test_bad_drone_settings_are_one_line_and_exit_2(flag, words, capsys):
    assert main(["eval", "--world", "drones", "--drones", flag, "--frames", "2", "--seeds", "1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and len(err.splitlines()) == 1


def test_the_training_environment_scores_the_target_with_moving_cameras():
    from maopose.train.env import BatchedEnv

    worlds = [make_world(SETTINGS, seed=s, centre_from="truth") for s in (1000, 1001)]
    assert isinstance(worlds[0], DroneWorld)
    env = BatchedEnv(worlds, 4, reward="supervised", episode_steps=5)
    env.reset(start=0)
    assert not np.allclose(env.caches[0].P[0], env.caches[0].P[30])     # the viewpoints moved with the target
    _, reward, _, info = env.step(env.viewpoints)
    assert reward.shape == (2, 4) and np.isfinite(info["mpjpe_mm"]).all()


@pytest.mark.slow
def test_the_drones_fly_on_the_bus_as_in_maopose_eval_and_fusion_scores_the_target():
    """Real services: the world flies the drones and says where each frame's was, fusion triangulates
    from those poses and the virtual dome follows its estimate of the target; the paths and MPJPE are
    maopose eval's."""
    from maopose.stack import StackOptions, check_parity, run

    options = StackOptions(world="drones", scene="street", cameras=4, policy="follow", frames=20, rate=0,
                           ready_deadline_ms=5000.0, plan_deadline_ms=5000.0, fusion_deadline_ms=5000.0)
    summary, stack = run(options)
    assert summary["ticks"] == 20 and summary["bad_messages"] == 0 and summary["fallbacks"] == 0
    assert summary["target_mpjpe_ticks"] == 20 and summary["target_mpjpe_mm"] > 0
    assert summary["camdist_cm"] > 1.0      # the flown path: the formation follows the walking target
    parity = check_parity(options, summary)
    assert parity["paths_equal"] and parity["max_abs_mpjpe_diff_mm"] <= 1e-6, parity


@pytest.mark.parametrize("args, message", [
    (["--policy", "fixed"], "the fixed rigs run in maopose eval"),
    (["--drones", "target=99"], "the crowd has people 0 to 11"),
    (["--backend", "cnn"], "the sim backbone only"),
])
def test_up_refuses_bad_drone_runs_before_starting_anything(args, message, capsys):
    assert main(["up", "--quiet", "--world", "drones", "--cameras", "4"] + args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_report_rewrites_only_the_drones_table_and_keeps_the_rest(tmp_path):
    from maopose.report import DRONES_HEADING, update_drones

    out = tmp_path / "RESULTS.md"
    out.write_text(f"# Results\n\n## Table 3\n\nkept\n\n{DRONES_HEADING}\n\nold table\n\n## After\n\nkept too\n")
    update_drones(str(out), str(tmp_path), frames=4, seeds=1, jobs=1, progress=None)
    text = out.read_text()
    assert "kept\n" in text and "kept too" in text and "old table" not in text
    assert text.count(DRONES_HEADING) == 1
    rows = [line for line in text.splitlines() if line.startswith("| 4 | ")]
    assert [r.split(" | ")[1] for r in rows] == ["fixed", "fixed-dome", "follow", "anglespread", "random", "greedy"]


def test_the_flying_environment_images_its_drones_where_they_flew_from_the_formation():
    from maopose.baselines import formation
    from maopose.train.env import FlyingEnv

    worlds = [make_world(SETTINGS, seed=s, centre_from="truth") for s in (1000, 1001)]
    env = FlyingEnv(worlds, 4, reward="supervised", episode_steps=6, rollouts_per_scene=2)
    obs = env.reset(start=0)
    start = env.viewpoints.copy()
    rings = np.round(env.dome.elevation[formation(env.dome, 4, 0.0)], 6)
    assert all(len(set(v)) == 4 for v in start) and np.isin(np.round(env.dome.elevation[start], 6), rings).all()
    assert (start[0] == start[1]).all()                                  # the K rollouts of a scene start alike
    far = (start + 24) % env.dome.size                                   # two rings up: a long way to fly
    _, reward, _, info = env.step(far)
    limit = DroneConfig().max_speed_cm_s / 10.0
    assert (info["distance_cm"] > 0).all() and (info["distance_cm"] <= limit + 1e-6).all()
    assert reward.shape == (4, 4) and np.isfinite(reward).all() and np.isfinite(info["mpjpe_mm"]).all()
    assert obs.feature.shape[:2] == (4, 4)


def test_foxglove_draws_each_drone_where_it_flew_and_the_virtual_dome_round_its_target():
    from maopose.record.scene import SceneDrawer, drawings

    world = make_world(SETTINGS, seed=2000)
    vps = np.array([1, 5, 9, 13])
    rig, _ = world.place(3, vps, None)
    drawer = SceneDrawer(world.dome)
    frame = {"camera": 2, "viewpoint": int(vps[2]), "capture_ns": 10**9, "resolution_px": [1280, 720],
             "camera_pose": np.concatenate([rig.R[2], rig.t[2][:, None]], 1)}
    at, looking = drawer.camera_place(frame)
    assert np.allclose(at, rig.positions[2]) and np.allclose(looking.as_matrix(), rig.R[2].T)
    assert len(drawings(drawer, "frame", frame)) == 3                      # its pose, the frusta, its calibration
    centre = world.look_point(3)
    assert len(drawings(drawer, "drones", {"capture_ns": 10**9, "centre_cm": centre})) == 2 and drawer.moving
    placed = drawer.viewpoint_positions(centre)
    assert np.allclose(placed.mean(0)[[0, 2]], centre[[0, 2]], atol=1.0)  # round the target, not the origin
    commit = {"tick": 10, "commit_ns": 1, "capture_ns": 0, "consensus_s": 0.0, "fallbacks": [], "targets": [0]}
    assert len(drawings(drawer, "commit", commit)) == 1                  # no viewpoints redrawn at the origin
