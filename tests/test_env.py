import numpy as np
import pytest

from maopose.baselines import make_baseline
from maopose.evaluate import EvalSettings, make_world, run_episode
from maopose.train.env import COLLISION_PENALTY, BatchedEnv
from maopose.world import features


@pytest.fixture(scope="module")
def env(hd_dome):
    worlds = [make_world(EvalSettings(scene="mafia", frames=8), seed=s, dome=hd_dome) for s in (0, 1, 2)]
    return BatchedEnv(worlds, 5, seed=0)


def test_observation_shapes(env):
    obs = env.reset()
    c, h, w = features.feature_shape().as_tuple()
    assert obs.feature.shape == (3, 5, c, h, w)
    assert obs.c1.shape == obs.c2.shape == (3, 5, 5, 9)
    assert np.all(obs.c1.sum((-1, -2)) == 1) and np.all(obs.c1[..., 4].sum(-1) == 1)  # own bin, middle column
    assert np.all(obs.c2.sum((-1, -2)) == 31)
    assert np.all(obs.n2 == 1) and np.all(obs.n1 <= 7)


def test_rewards_are_q_plus_the_collision_penalty(env):
    env.reset()
    vps = np.tile([0, 0, 5, 10, 20], (3, 1))  # agents 0 and 1 share a viewpoint
    obs, reward, done, info = env.step(vps)
    np.testing.assert_allclose(reward[:, 0], info["q"] + COLLISION_PENALTY, atol=1e-6)
    np.testing.assert_allclose(reward[:, 2], info["q"], atol=1e-6)
    assert np.all(obs.n2 == 0) and not done
    assert info["mpjpe_mm"].shape == (3,) and np.all(info["mpjpe_mm"] > 0)


def test_environment_and_evaluation_agree(env, hd_dome):
    """The same library code: the env's MPJPE equals run_episode's for the same camera paths."""
    world = env.worlds[1]
    ep = run_episode(world, make_baseline("anglespread"), 5, seed=0)
    env.reset(np.stack([ep.viewpoints[0]] * 3))
    for t in range(1, world.frames):
        _, _, done, info = env.step(np.stack([ep.viewpoints[t]] * 3))
        assert info["mpjpe_mm"][1] == pytest.approx(ep.mpjpe_mm[t], abs=1e-6)
    assert done


def test_the_imitation_teacher_is_greedy(env, hd_dome):
    """DAgger's labels are Greedy's own choices: on Greedy's camera path they are its next views."""
    from maopose.train.imitate import teacher_targets

    world = env.worlds[1]
    ep = run_episode(world, make_baseline("greedy"), 5, seed=0)
    env.reset(np.stack([ep.viewpoints[0]] * 3))
    rng = np.random.default_rng(0)
    for t in range(1, world.frames):
        np.testing.assert_array_equal(teacher_targets(env, rng)[1], ep.viewpoints[t])
        env.step(np.stack([ep.viewpoints[t]] * 3))
