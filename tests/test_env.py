import numpy as np
import pytest

from maopose.baselines import make_baseline
from maopose.errors import InputError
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


def test_difference_credit_is_each_cameras_own_contribution(hd_dome):
    """With credit=difference agent i gets Q less the Q had camera i alone stayed: 0 for a camera that
    stays, and the others' rewards do not move when one camera does."""
    from maopose.metrics import visibility_reward

    worlds = [make_world(EvalSettings(scene="mafia", frames=4), seed=s, dome=hd_dome) for s in (0, 1)]
    env = BatchedEnv(worlds, 5, seed=0, credit="difference")
    env.reset(np.tile([0, 5, 10, 20, 25], (2, 1)))
    moved = np.tile([2, 5, 10, 20, 25], (2, 1))  # camera 0 leaves 0 for 2
    _, reward, _, info = env.step(moved)
    assert np.all(reward[:, 1:] == 0)
    stayed = np.stack([visibility_reward(c.detections[env.t, [0, 5, 10, 20, 25]]) for c in env.caches])
    np.testing.assert_allclose(reward[:, 0], info["q"] - stayed, atol=1e-6)
    assert np.any(reward[:, 0] != 0)   # the move changed what the rig sees
    both = BatchedEnv(worlds, 5, seed=0, credit="both")
    both.reset(np.tile([0, 5, 10, 20, 25], (2, 1)))
    _, reward_both, _, _ = both.step(moved)
    np.testing.assert_allclose(reward_both, reward + info["q"][:, None], atol=1e-6)
    with pytest.raises(InputError, match="--credit difference with the supervised reward"):
        BatchedEnv(worlds, 5, reward="supervised", credit="difference")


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
