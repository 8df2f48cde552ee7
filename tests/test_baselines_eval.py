import itertools
import json
import subprocess
import sys

import numpy as np
import pytest

from maopose.baselines import BASELINES, ExpectedGreedyPlanner, match_identities, make_baseline
from maopose.errors import InputError
from maopose.evaluate import EvalSettings, evaluate, make_world, run_episode
from maopose.world.detector import DetectorConfig


def test_hungarian_matching_minimises_the_distance_travelled(hd_dome, rng):
    g = hd_dome.pairwise_geodesic_cm()
    for _ in range(10):
        prev, chosen = rng.choice(31, 4, replace=False), rng.choice(31, 4, replace=False)
        got = match_identities(hd_dome, prev, chosen)
        assert sorted(got) == sorted(chosen)
        best = min(sum(g[p, c] for p, c in zip(prev, perm)) for perm in itertools.permutations(chosen))
        assert sum(g[p, c] for p, c in zip(prev, got)) == pytest.approx(best)


@pytest.fixture(scope="module")
def short_world(hd_dome):
    return make_world(EvalSettings(scene="mafia", frames=12), seed=0, dome=hd_dome)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(BASELINES))
def test_baselines_choose_distinct_viewpoints(short_world, name):
    ep = run_episode(short_world, make_baseline(name), 5, seed=0)
    assert ep.viewpoints.shape == (12, 5)
    assert all(len(set(v)) == 5 for v in ep.viewpoints)
    assert np.all(np.isfinite(ep.mpjpe_mm)) and np.all(ep.collisions == 0)
    if name == "fixed":
        assert (ep.viewpoints == ep.viewpoints[0]).all() and ep.camdist_cm.sum() == 0


def test_expected_greedy_reads_the_truth_but_not_this_frames_detections(short_world, monkeypatch):
    observe = short_world.observe

    def chosen_views_only(tick, viewpoints=None):
        assert viewpoints is not None, "read the detections of every viewpoint of the frame"
        return observe(tick, viewpoints)

    monkeypatch.setattr(short_world, "observe", chosen_views_only)
    ep = run_episode(short_world, ExpectedGreedyPlanner(draws=2), 5, seed=0)
    assert np.all(np.isfinite(ep.mpjpe_mm))
    with pytest.raises(AssertionError, match="every viewpoint"):
        run_episode(short_world, make_baseline("greedy"), 5, seed=0)


def test_episodes_are_deterministic(short_world):
    a = run_episode(short_world, make_baseline("anglespread"), 5, seed=3)
    b = run_episode(short_world, make_baseline("anglespread"), 5, seed=3)
    np.testing.assert_array_equal(a.viewpoints, b.viewpoints)
    np.testing.assert_array_equal(a.mpjpe_mm, b.mpjpe_mm)


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["mafia", "haggling"])
def test_choosing_views_matters_beyond_spreading_them(scene):
    """The world's realism check, small: Greedy < AngleSpread < Random, Greedy < Fixed, with margins.
    (The full figures come from `maopose eval`; see docs/BENCHMARKS.md.)"""
    settings = EvalSettings(scene=scene, cameras=(5,), frames=25, seeds=2)
    _, rows = evaluate(settings, jobs=2)
    m = {r["policy"]: r["mpjpe_mm"]["mean"] for r in rows}
    assert m["greedy"] < m["anglespread"] < m["random"]
    assert m["greedy"] < m["fixed"]
    assert m["greedy"] <= 0.8 * m["random"] and m["greedy"] <= 0.85 * m["anglespread"]


def test_a_given_rig_holds_its_viewpoints(short_world):
    from maopose.policy.planner import make_planner

    episode = run_episode(short_world, make_planner("fixed=2,4,11,13,19"), 5, seed=0)
    assert (episode.viewpoints == [2, 4, 11, 13, 19]).all() and episode.camdist_cm.max() == 0.0


def test_unknown_policy_is_refused_before_any_work():
    with pytest.raises(InputError, match="random, anglespread, greedy, greedy-expected, greedy-lagged, fixed, best-static"):
        evaluate(EvalSettings(policies=("random", "smart")))


def _maopose(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "maopose.cli", *args], capture_output=True, text=True, cwd=cwd)


@pytest.mark.slow
def test_eval_command_writes_json_markdown_and_plot(tmp_path):
    out = tmp_path / "out.json"
    r = _maopose("eval", "--scene", "haggling", "--cameras", "4", "5", "--frames", "6", "--seeds", "2",
                 "--policy", "random", "--policy", "fixed", "--json", str(out), "--markdown",
                 str(tmp_path / "out.md"), "--plot", str(tmp_path / "out.png"), "--jobs", "1",
                 "--detector", "hidden_sigma_px=60,hidden_confidence=0.3:0.9")
    assert r.returncode == 0, r.stderr
    assert "MPJPE" in r.stdout or "mpjpe_mm" in r.stdout
    doc = json.loads(out.read_text())
    assert doc["settings"]["scene"] == "haggling" and doc["settings"]["cameras"] == [4, 5]
    detector = doc["settings"]["detector"]
    assert detector["hidden_sigma_px"] == 60 and detector["hidden_confidence"] == [0.3, 0.9]
    assert detector["hidden_miss_prob"] == DetectorConfig.fitted().hidden_miss_prob   # the rest as fitted
    assert len(doc["results"]) == 4
    row = doc["results"][0]
    assert set(row) >= {"policy", "cameras", "mpjpe_mm", "camdist_cm"}
    assert set(row["mpjpe_mm"]) == {"mean", "std"} and row["policy"] == "random"
    assert (tmp_path / "out.png").stat().st_size > 1000
    assert "| random |" in (tmp_path / "out.md").read_text()


def test_eval_on_real_panoptic_frames(poses_dir, tmp_path):
    r = _maopose("eval", "--scene", f"panoptic:{poses_dir}", "--cameras", "4", "--frames", "7", "--seeds", "1",
                 "--policy", "greedy", "--json", str(tmp_path / "p.json"), "--quiet")
    assert r.returncode == 0, r.stderr
    row = json.loads((tmp_path / "p.json").read_text())["results"][0]
    assert 0 < row["mpjpe_mm"]["mean"] < 200


@pytest.mark.parametrize("args, needle", [
    (["eval", "--scene", "disco"], "mafia, ultimatum, haggling, walk"),
    (["eval", "--policy", "smart", "--frames", "2"], "random, anglespread"),
    (["eval", "--cameras", "40", "--frames", "2"], "only 31 viewpoints"),
    (["eval", "--policy", "fixed=2,4,x", "--frames", "2"], "expected viewpoint numbers"),
    (["eval", "--policy", "fixed=2,4,4,13,19", "--frames", "2"], "expected 5 distinct viewpoints of 0-30"),
    (["eval", "--policy", "fixed=2,4,6", "--frames", "2"], "expected 5 distinct viewpoints"),
    (["eval", "--calibration", "/nonexistent/calib.json", "--frames", "2"], "/nonexistent/calib.json"),
    (["eval", "--scene", "panoptic:/nonexistent/poses", "--frames", "2"], "/nonexistent/poses"),
    (["eval", "--dome", "huge"], "WxH"),
    (["eval", "--frames", "many"], "invalid int"),
    (["eval", "--detector", "hidden_sigma=5", "--frames", "2"], "expected KEY=VALUE with KEY one of"),
    (["eval", "--detector", "hidden_confidence=0.3", "--frames", "2"], "expected 2 numbers >= 0 as A:B:..."),
    (["fit-detector", "--seeds", "1", "--ticks", "0", "--out", "/tmp/maopose-fit.json"], "expected at least 1 each"),
    (["fit-detector", "--seeds", "1", "--ticks", "1", "--out", "/tmp/maopose-fit.json"], "are too few to fit"),
    (["fit-detector", "--backend", "sim", "--out", "/tmp/maopose-fit.json"], "fit-detector --backend sim"),
    (["eval", "--detector", "outlier_prob=-1", "--frames", "2"], "expected one number >= 0"),
    (["up", "--policy", "greedy", "--onboard-backbone"], "--onboard-backbone: policy greedy plans in the coordinator"),
    (["report", "--models", "/nonexistent/models"], "--models /nonexistent/models: not a directory"),
    (["bench", "consensus", "--repeats", "0"], "--repeats 0: expected at least 1"),
    (["eval", "--frames", "2", "--json", "/nonexistent/eval.json"], "--json /nonexistent/eval.json: /nonexistent is "
                                                                   "not a writable directory"),
    (["up", "--frames", "2", "--summary-json", "/nonexistent/up.json"], "--summary-json /nonexistent/up.json"),
    (["train", "--resume", "--out", "/nonexistent/m.pt"], "--resume: /nonexistent/m.pt.last not found"),
])
def test_bad_input_is_one_line_and_exit_2(args, needle):
    r = _maopose(*args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr


def test_the_best_static_rig_is_searched_on_other_seeds_and_never_moves(short_world):
    from maopose.baselines import BestStaticPlanner, FixedPlanner, best_static_rig

    rig = best_static_rig(short_world, 4, seeds=(1000,), frames=12, every=4)
    assert len(set(rig.tolist())) == 4
    # on the seed it was searched on, it does at least as well as the usual rig
    searched = make_world(EvalSettings(scene="mafia", frames=12), seed=1000, dome=short_world.dome)
    fixed = run_episode(searched, FixedPlanner(), 4, seed=0).mpjpe_mm[::4].mean()
    planner = BestStaticPlanner()
    planner.rig = rig
    planner.reset = lambda world, n, rng: None   # the rig found above, not a search of its own
    best = run_episode(searched, planner, 4, seed=0)
    assert (best.viewpoints == rig).all() and best.camdist_cm.max() == 0
    assert best.mpjpe_mm[::4].mean() <= 1.02 * fixed
    from maopose.world.simulation import World
    nameless = World(short_world.people, short_world.dome, 0)
    with pytest.raises(InputError, match="best-static"):
        BestStaticPlanner().reset(nameless, 4, np.random.default_rng(0))


def test_the_frame_late_oracle_plans_on_the_last_frame(short_world):
    from maopose.baselines import ExpectedGreedyPlanner, LaggedGreedyPlanner
    from maopose.fusion.reconstruct import FusionConfig, Reconstructor

    lagged, expected = LaggedGreedyPlanner(draws=2), ExpectedGreedyPlanner(draws=2)
    for planner in (lagged, expected):
        planner.reset(short_world, 4, np.random.default_rng(0))
    recon = Reconstructor(FusionConfig(), short_world.people.fps)
    np.testing.assert_array_equal(lagged.select(6, None, recon), expected.select(5, None, recon))
    np.testing.assert_array_equal(lagged.select(0, None, recon), expected.select(0, None, recon))  # no frame before


def test_the_shared_reward_ranks_view_sets_as_their_error_does():
    """bench reward on a few frames: Q rises as MPJPE falls, and Greedy's set mostly beats the
    median random one."""
    from types import SimpleNamespace

    from maopose.bench import bench_reward

    result = bench_reward(SimpleNamespace(frames=11))
    assert result["frames"] == 12
    for q in ("q_min", "q_mean"):
        assert result["spearman_with_minus_mpjpe"][q] > 0.3
        assert result["greedy_above_median_random"][q] > 0.7
