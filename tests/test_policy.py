import math
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

from maopose.errors import InputError
from maopose.policy import checkpoint
from maopose.policy.agents import Agents
from maopose.policy.consensus import consensus_round
from maopose.train import rewards
from maopose.train.args import Args
from maopose.train.reinforce import kappa_at, train
from maopose.world import features


def test_consensus_tells_later_agents_the_earlier_plans(hd_dome):
    B, N = 2, 4
    local_bins = hd_dome.local_bins()[0]
    current = np.array([[0, 5, 10, 15], [1, 6, 11, 16]])
    c1 = np.zeros((B, N, hd_dome.grid_h, hd_dome.grid_w), np.float32)
    seen = {}

    def plan(i, c1_i):
        seen[i] = c1_i.copy()
        return np.array([20 + i, 25 + i])

    targets, _ = consensus_round(plan, c1, current, lambda a, b: local_bins[a, b])
    np.testing.assert_array_equal(targets, [[20, 21, 22, 23], [25, 26, 27, 28]])
    assert seen[0].sum() == 0
    for i in range(1, N):  # agent i has seen the i earlier plans, each in its own local frame
        assert seen[i].sum((1, 2)).tolist() == [i, i]
        for b in range(B):
            for k in range(i):
                assert seen[i][b].ravel()[local_bins[current[b, i], targets[b, k]]] >= 1
    assert c1.sum() == 0  # the caller's grids are not modified
    seen.clear()
    consensus_round(plan, c1, current, lambda a, b: local_bins[a, b], communicate=False)
    assert all(v.sum() == 0 for v in seen.values())


def test_rewards():
    spacing = 125.0   # the HD dome's: a move to a neighbour costs little, across two half, three nearly all
    assert rewards.tau_dis(0.0, spacing) == 0 and rewards.tau_dis(4.9, spacing) == 0
    d = np.array([10.0, 125, 250, 375, 600])
    t = rewards.tau_dis(d, spacing)
    assert np.all(np.diff(t) > 0) and t[1] < 0.05 and t[2] == pytest.approx(0.5) and t[3] > 0.95
    assert rewards.movement_penalty(900.0, spacing) == pytest.approx(-0.2, abs=1e-6)
    assert rewards.shared_reward("supervised", 0.3, np.array(100.0)) == pytest.approx(0.5)
    assert rewards.shared_reward("visibility", 0.3, 100.0) == 0.3


def test_concentrations_anneal_linearly_then_stop():
    args = Args(kappa_az=2, kappa_el=2, kappa_az_rate=0.5, kappa_el_rate=1.0, kappa_max=5)
    assert kappa_at(args, 0) == (2, 2)
    assert kappa_at(args, 2) == (3, 4)
    assert kappa_at(args, 100) == (5, 5)


def _agents(hd_dome, n=3, prophet=False, fused=False):
    return Agents(n, features.feature_shape().as_tuple(), (hd_dome.grid_h, hd_dome.grid_w),
                  float(np.ptp(hd_dome.elevation_range)), prophet=prophet, fused=fused)


def test_agents_act_on_valid_viewpoints_and_the_mode_is_deterministic(hd_dome):
    from maopose.evaluate import EvalSettings, make_world
    from maopose.train.env import BatchedEnv

    env = BatchedEnv([make_world(EvalSettings(frames=4), seed=s, dome=hd_dome) for s in (0, 1)], 3)
    obs = env.reset()
    agents = _agents(hd_dome, prophet=True)
    a, logp, states = agents.act(obs, env.viewpoints, hd_dome, env.local_bin, (5.0, 5.0), sample=False)
    b, _, _ = agents.act(obs, env.viewpoints, hd_dome, env.local_bin, (5.0, 5.0), sample=False)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (2, 3) and a.min() >= 0 and a.max() < hd_dome.size
    assert logp.shape == (2, 3) and torch.isfinite(logp).all()
    assert states.shape[:2] == (2, 3)


@pytest.mark.parametrize("prophet, fused", [(False, False), (True, False), (False, True), (True, True)])
def test_a_camera_agent_plans_what_the_network_plans(hd_dome, prophet, fused):
    """CameraAgent (the agent service's numpy path) against PolicyNet in torch: the same mode and
    viewpoints through a Consensus round, for random weights that move the cameras (and read C3)."""
    from maopose.evaluate import EvalSettings, make_world
    from maopose.policy.camera_agent import CameraAgent
    from maopose.train.env import BatchedEnv

    torch.manual_seed(1)
    env = BatchedEnv([make_world(EvalSettings(frames=4), seed=2, dome=hd_dome)], 3, fused=fused)
    obs = env.reset()
    assert (obs.c3 is not None) == fused
    agents = _agents(hd_dome, prophet=prophet, fused=fused)
    for p in agents.parameters():
        p.data.normal_(0, 0.3)
    with torch.no_grad():
        expected, _, _ = agents.act(obs, env.viewpoints, hd_dome, env.local_bin, (5.0, 5.0), sample=False)
    cams = [CameraAgent(agents.weights(i), i, hd_dome, (5.0, 5.0)) for i in range(3)]
    for i, cam in enumerate(cams):
        cam.ingest(0, obs.feature[0, i], obs.n1[0, i], env.viewpoints[0, i], first=bool(obs.n2[0, i]))
        with torch.no_grad():
            z = agents.net(i).encode(torch.from_numpy(obs.feature[:1, i].astype(np.float32))).numpy()
        assert np.abs(z).max() > 0.1
        np.testing.assert_allclose(cam.z, z, rtol=1e-5, atol=1e-5)  # float32 sums in another order
    planned = []
    for i, cam in enumerate(cams):
        sight = env._sight[0] if fused else None
        if fused:
            np.testing.assert_array_equal(cam.c3(sight), obs.c3[0, i])
            assert cam.c3(sight).max() > 0.2
        plan = cam.plan(cam.heard(planned), sight)
        with torch.no_grad():
            net = agents.net(i)
            state = [torch.from_numpy(a[:1, i]) for a in (obs.c2, obs.n1, obs.n2)]
            loc_az, loc_el, _ = net.plan(net.encode(torch.from_numpy(obs.feature[:1, i])),
                                         torch.from_numpy(cam.heard(planned)), *state,
                                         torch.from_numpy(obs.c3[:1, i]) if fused else None)
        az, el = hd_dome.to_global(loc_az.numpy(), loc_el.numpy(), env.viewpoints[:1, i])
        # float32 sums in another order (numpy's BLAS against torch's kernels, which differ by CPU)
        # move the mode by ~1e-5 rad; a viewpoint is ~0.2 rad from the next
        assert plan.azimuth == pytest.approx(float(az[0]), abs=1e-4)
        assert plan.elevation == pytest.approx(float(el[0]), abs=1e-4)
        planned.append(plan.viewpoint)
    assert planned == expected[0].tolist() and len(set(planned) | set(env.viewpoints[0])) > 3


@pytest.mark.parametrize("shape, activation", [((21, 14, 24), "relu"), ((5, 9, 11), "relu"),
                                               ((21, 14, 24), "elu"), ((21, 14, 24), "leaky_relu")])
def test_the_numpy_encoder_is_the_network_s(shape, activation):
    from maopose.policy.camera_agent import Encoder

    torch.manual_seed(0)
    agents = Agents(3, shape, (9, 5), 1.0, activation=activation)  # three agents' own weights
    features = torch.rand((3, *shape)).half()
    with torch.no_grad():
        expected = np.stack([agents.net(i).encode(f[None].float()).numpy() for i, f in enumerate(features)])
    assert expected.shape == (3, 1, 4 * (shape[1] // 2) * (shape[2] // 2)) and expected.max() > 0
    assert (expected < 0).any() == (activation != "relu")  # the negative side is what differs
    weights = [agents.weights(i) for i in range(3)]
    together = Encoder(weights)(features.numpy())
    np.testing.assert_allclose(together, expected, rtol=1e-5, atol=1e-6)
    for w, f, z in zip(weights, features, together):  # each agent alone: the same values, bit for bit
        np.testing.assert_array_equal(Encoder([w])(f[None].numpy())[0], z)


def test_checkpoints_round_trip_and_refuse_what_does_not_fit(hd_dome, tmp_path):
    agents = _agents(hd_dome)
    meta = {"variant": "maopose", "cameras": 3, "feature_shape": list(features.feature_shape().as_tuple()),
            "grid_hw": [hd_dome.grid_h, hd_dome.grid_w], "elevation_span_rad": float(np.ptp(hd_dome.elevation_range)),
            "shared": False, "hidden": 256, "kappa": [4.0, 4.0]}
    path = tmp_path / "m.pt"
    checkpoint.save(path, agents, meta)
    loaded, doc = checkpoint.load(path, features.feature_shape().as_tuple(), 3)
    for a, b in zip(agents.parameters(), loaded.parameters()):
        assert torch.equal(a, b)
    with pytest.raises(InputError, match="trained for 3 cameras"):
        checkpoint.load(path, cameras=5)
    with pytest.raises(InputError, match="features of shape"):
        checkpoint.load(path, feature_shape=(12, 18, 32))
    (tmp_path / "bad.pt").write_bytes(b"\x00garbage")
    with pytest.raises(InputError, match="bad.pt"):
        checkpoint.load(tmp_path / "bad.pt")
    with pytest.raises(InputError, match="not found"):
        checkpoint.load(tmp_path / "none.pt")
    checkpoint.save(tmp_path / "new.pt", agents, dict(meta, encoder_activation="gelu"))
    with pytest.raises(InputError, match="new.pt: encoder activation 'gelu': expected one of relu"):
        checkpoint.load(tmp_path / "new.pt")


@pytest.mark.slow
def test_checkpoints_read_without_torch_as_torch_reads_them(hd_dome, tmp_path):
    """checkpoint.read (numpy, what the agent and coordinator processes use) against torch.load: every
    shipped checkpoint and one with an optimizer's state; then the planner refuses weights that do not
    fit, as torch's loading does."""
    from pathlib import Path

    from maopose.policy.planner import load_planner

    shipped = sorted(p for p in Path("models").glob("*.pt") if not p.name.startswith(("backbone-", "contacts")))  # agents
    agents = _agents(hd_dome)
    optimizer = torch.optim.Adam(agents.parameters())
    agents.net(0).head(torch.ones(1, agents.net(0).state_size)).sum().backward()
    optimizer.step()
    meta = {"variant": "maopose", "cameras": 3, "feature_shape": list(features.feature_shape().as_tuple()),
            "grid_hw": [hd_dome.grid_h, hd_dome.grid_w], "elevation_span_rad": 1.0, "shared": False,
            "hidden": 256, "kappa": [4.0, 4.0]}
    checkpoint.save(tmp_path / "m.pt", agents, meta, optimizer, 7)
    assert len(shipped) >= 20
    for path in shipped + [tmp_path / "m.pt"]:
        ours, theirs = checkpoint.read(path), torch.load(path, weights_only=False)
        assert ours["meta"] == theirs["meta"] and list(ours["state_dict"]) == list(theirs["state_dict"])
        for key, tensor in theirs["state_dict"].items():
            assert ours["state_dict"][key].dtype == np.float32
            np.testing.assert_array_equal(ours["state_dict"][key], tensor.numpy())
    state, expected = ours["optimizer"]["state"], theirs["optimizer"]["state"]
    assert ours["iteration"] == 7 and sorted(state) == sorted(expected) and len(expected) == 6  # the head's
    for k in expected:
        for name, tensor in expected[k].items():
            np.testing.assert_array_equal(state[k][name], tensor.numpy())

    checkpoint.save(tmp_path / "wrong.pt", agents, dict(meta, feature_shape=[5, 9, 11]))
    with pytest.raises(InputError, match="wrong.pt: weights do not fit the network"):
        load_planner(tmp_path / "wrong.pt")
    with pytest.raises(InputError, match="wrong.pt: weights do not fit the network"):
        checkpoint.load(tmp_path / "wrong.pt")


@pytest.mark.slow
def test_the_stack_and_eval_of_the_agents_run_without_torch_and_training_says_it_needs_it(tmp_path):
    """With `import torch` failing as it does where PyTorch is not installed, in this process's
    children and the services they start: `maopose up` runs the shipped agents and `maopose eval`
    evaluates them (Prophet's too); training and ACTOR say in one line what they need."""
    import json
    import os

    (tmp_path / "torch").mkdir()
    (tmp_path / "torch" / "__init__.py").write_text("raise ModuleNotFoundError(\"No module named 'torch'\", name='torch')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    run = lambda *a: subprocess.run([sys.executable, "-m", "maopose.cli", *a], capture_output=True, text=True,  # noqa: E731
                                    env=env, timeout=300)
    up = run("up", "--frames", "3", "--rate", "0", "--summary-json", str(tmp_path / "up.json"))
    assert up.returncode == 0, up.stderr[-2000:]
    summary = json.loads((tmp_path / "up.json").read_text())
    assert summary["ticks"] == 3 and summary["fallbacks"] == 0 and summary["policy"].startswith("maopose=")
    evaluated = run("eval", "--frames", "6", "--seeds", "1", "--quiet", "--policy", "maopose=models/maopose-5cam.pt",
                    "--policy", "maopose=models/maopose-prophet-5cam.pt", "--json", str(tmp_path / "eval.json"))
    assert evaluated.returncode == 0, evaluated.stderr[-2000:]
    assert len(json.loads((tmp_path / "eval.json").read_text())["settings"]["policies"]) == 2
    for args, command in ((["train", "--out", str(tmp_path / "m.pt")], "train"),
                          (["eval", "--frames", "6", "--seeds", "1", "--policy", "actor=models/actor-5cam.pt"], "eval")):
        refused = run(*args)
        assert refused.returncode == 2 and refused.stderr.count("\n") == 1, refused.stderr[-2000:]
        assert refused.stderr.startswith(f"maopose: error: maopose {command} needs PyTorch, which is not installed")


def _tiny(tmp_path, **kw):
    base = dict(train_scenes=2, val_scenes=1, frames=16, episode_steps=6, iterations=3, validate_every=2,
                out=str(tmp_path / "m.pt"), cameras=3)
    base.update(kw)
    return Args(**base)


@pytest.mark.slow
def test_training_writes_a_checkpoint_and_a_log_and_resumes(tmp_path):
    with pytest.raises(InputError, match=r"--resume: .*m\.pt\.last not found, so there is nothing to continue"):
        train(_tiny(tmp_path, resume=True))
    from maopose.train import actor
    with pytest.raises(InputError, match="--resume: ACTOR's training keeps no state"):
        actor.train(_tiny(tmp_path, variant="actor", resume=True, out=str(tmp_path / "a.pt")))
    best = train(_tiny(tmp_path), command="maopose train")
    assert math.isfinite(best)
    doc = torch.load(tmp_path / "m.pt", weights_only=False)
    assert doc["meta"]["variant"] == "maopose" and doc["meta"]["cameras"] == 3
    assert doc["meta"]["training"]["args"]["iterations"] == 3
    log = (tmp_path / "m.csv").read_text().splitlines()
    assert log[0].startswith("update,env_steps,loss,mean_reward,reward_agent0") and len(log) == 4
    train(_tiny(tmp_path, iterations=5, resume=True), command="maopose train --resume")
    log = (tmp_path / "m.csv").read_text().splitlines()
    assert len(log) == 6 and log[-1].startswith("4,")
    last = torch.load(tmp_path / "m.pt.last", weights_only=False)["meta"]["training"]
    assert last["command"] == "maopose train; maopose train --resume" and last["args"]["iterations"] == 5
    commit = checkpoint.git_commit()
    assert last["commit"] == (f"{commit}; {commit}" if commit else None)
    from maopose.report import _runs_line, write_model_card
    write_model_card(tmp_path / "m.pt.last", {}, "RESULTS.md")
    assert (f"`maopose train` at commit `{commit}`, then `maopose train --resume` at commit `{commit}`"
            in (tmp_path / "m.pt.md").read_text())
    # Resumed before each run's commit was recorded (models/maopose-8cam.pt): shown as recorded, unpaired.
    assert _runs_line({"command": "a; b", "commit": "c"}) == "`a; b` at commit `c`"


@pytest.mark.slow
def test_training_can_start_from_another_checkpoint_and_its_concentrations(tmp_path):
    train(_tiny(tmp_path, kappa_az=7.0, kappa_el=9.0))
    first = torch.load(tmp_path / "m.pt", weights_only=False)
    # With a zero learning rate nothing moves: the new checkpoint is the initial one, as cons.
    train(_tiny(tmp_path, variant="cons", iterations=1, learning_rate=0.0, init=str(tmp_path / "m.pt"),
                out=str(tmp_path / "c.pt")))
    tuned = torch.load(tmp_path / "c.pt", weights_only=False)
    assert tuned["meta"]["variant"] == "cons" and tuned["meta"]["kappa"] == first["meta"]["kappa"]
    for name, w in first["state_dict"].items():
        assert torch.equal(w, tuned["state_dict"][name]), name
    with pytest.raises(InputError, match="--shared"):
        train(_tiny(tmp_path, shared=True, init=str(tmp_path / "m.pt"), out=str(tmp_path / "s.pt")))
    with pytest.raises(InputError, match="trained for 3 cameras"):
        train(_tiny(tmp_path, cameras=4, init=str(tmp_path / "m.pt"), out=str(tmp_path / "s.pt")))
    # One shared network fits any camera count, so it may start another count's training.
    train(_tiny(tmp_path, shared=True, iterations=1, out=str(tmp_path / "s3.pt")))
    train(_tiny(tmp_path, shared=True, cameras=4, iterations=1, learning_rate=0.0, init=str(tmp_path / "s3.pt"),
                out=str(tmp_path / "s4.pt")))
    s3, s4 = (torch.load(tmp_path / f, weights_only=False) for f in ("s3.pt", "s4.pt"))
    assert s4["meta"]["cameras"] == 4 and all(torch.equal(w, s4["state_dict"][k]) for k, w in s3["state_dict"].items())


def test_c3_sees_a_lone_person_wherever_it_is_in_the_image_and_not_through_another(hd_dome):
    """fused_view: one estimated person is seen wherever its key points are in a viewpoint's image
    (nothing of it hidden by itself); a second person put between it and one camera hides it from
    that camera; nobody estimated, nothing seen; C3 is that sight averaged over each local bin."""
    from maopose.evaluate import EvalSettings, make_world
    from maopose.policy.fused_view import KEY_JOINTS, local_c3, viewpoint_sight
    from maopose.world.detector import in_image, project

    joints, valid = make_world(EvalSettings(scene="ultimatum", frames=2), seed=0).truth(0)
    person = np.where(valid[0][..., None], joints[0], np.nan)
    person = person + (hd_dome.center - np.nanmean(person, 0)) * np.array([1, 0, 1])   # mid-dome
    uv, z, rn = project(person[KEY_JOINTS], hd_dome.K, hd_dome.dist, hd_dome.R, hd_dome.t)
    in_view = in_image(uv, z, rn, hd_dome.K, hd_dome.resolution).mean(1)
    alone = viewpoint_sight(hd_dome, person[None])
    np.testing.assert_allclose(alone, in_view, atol=1e-6)
    v = int(np.argmin(np.where(alone == 1.0, hd_dome.elevation, np.inf)))  # the lowest that sees it all
    towards = (hd_dome.positions[v] - np.nanmean(person, 0)) * np.array([1, 0, 1])
    blocker = person + towards / np.linalg.norm(towards) * 80.0              # standing 80 cm nearer camera v
    both = viewpoint_sight(hd_dome, np.stack([person, blocker]))
    k = len(KEY_JOINTS)
    first_seen = 2 * k * both - k * viewpoint_sight(hd_dome, blocker[None])   # the first person's points seen
    assert alone[v] == 1.0 and first_seen[v] <= k - 4 + 0.5                   # the body hidden, the head over it
    assert (first_seen > k * alone - 0.5).mean() > 0.5                         # most cameras not behind the blocker
    assert (viewpoint_sight(hd_dome, np.full((3, person.shape[0], 3), np.nan)) == 0).all()
    np.testing.assert_array_equal(viewpoint_sight(hd_dome, np.stack([person[None], person[None]]))[1], alone)
    c3 = local_c3(hd_dome, both, [v, 0])
    bins, _ = hd_dome.local_bins()
    assert c3.shape == (2, hd_dome.grid_h, hd_dome.grid_w)
    assert c3[0].flat[bins[v, v]] == pytest.approx(both[bins[v] == bins[v, v]].mean())


def test_c3_s_culled_occlusion_test_finds_what_testing_every_ray_against_every_person_finds(hd_dome):
    """fused_view._hidden tests in 3D only the rays whose floor shadow turns towards another person:
    the same answer as the segment distance of every ray to every other person's capsule, in crowds
    drawn close together and far apart, people missing among them."""
    from maopose.policy.fused_view import PERSON_RADIUS_CM, _hidden
    from maopose.world.sight import segment_distance

    rng = np.random.default_rng(0)
    B, P, k = 6, 5, 7
    for spread_cm in (40.0, 150.0, 400.0):
        centres = hd_dome.center + rng.normal(0, spread_cm, (B, P, 3)) * np.array([1, 0, 1])
        points = centres[:, :, None] + rng.normal(0, 25, (B, P, k, 3)) + np.array([0, -90, 0])
        low, high = centres.copy(), centres.copy()
        low[..., 1], high[..., 1] = points[..., 1].min(-1), points[..., 1].max(-1)
        low[0, 1] = high[0, 1] = np.nan                                       # a person not estimated
        points = points.reshape(B, P * k, 3)
        f32 = lambda a: np.moveaxis(a, -1, 0).astype(np.float32)  # noqa: E731
        d = segment_distance(f32(hd_dome.positions)[:, :, None, None, None], f32(points)[:, None, :, :, None],
                             f32(low)[:, None, :, None, :], f32(high)[:, None, :, None, :])  # (V, B, P k, P)
        own = np.repeat(np.arange(P), k)[:, None] == np.arange(P)
        every = ((d < PERSON_RADIUS_CM) & ~own).any(-1)
        assert every.any() and not every.all()
        np.testing.assert_array_equal(_hidden(hd_dome.positions, points, low, high, k), every)


def test_the_fused_state_starts_as_the_paper_policy_it_is_initialised_from_and_is_refused_off_the_dome(tmp_path):
    """--state fused --init a paper's-state checkpoint: C3's weights start at zero, so the first
    fused checkpoint plans every tick as the paper's did; its meta says the state, and a drones
    world or an imitation warm start are refused in one line."""
    from maopose.evaluate import EvalSettings, make_world, run_episode
    from maopose.policy.planner import load_planner

    train(_tiny(tmp_path, shared=True, cameras=5))
    train(_tiny(tmp_path, shared=True, cameras=5, state="fused", iterations=1, learning_rate=0.0,
                init=str(tmp_path / "m.pt"), out=str(tmp_path / "f.pt")))
    fused = load_planner(tmp_path / "f.pt")
    assert fused.meta["state"] == "fused" and fused.camera_agents_fused
    world = make_world(EvalSettings(scene="ultimatum", frames=20), seed=0)
    paths = [run_episode(world, load_planner(tmp_path / f), 5, 0).viewpoints for f in ("m.pt", "f.pt")]
    np.testing.assert_array_equal(*paths)
    with pytest.raises(InputError, match="--state fused with --imitate-rounds|--imitate-rounds with --state fused"):
        train(_tiny(tmp_path, state="fused", imitate_rounds=1, out=str(tmp_path / "g.pt")))
    with pytest.raises(InputError, match="expected one of paper, fused"):
        train(_tiny(tmp_path, state="own", out=str(tmp_path / "g.pt")))
    drones = make_world(EvalSettings(world="drones", scene="street", frames=5, cameras=(5,)), seed=0)
    with pytest.raises(InputError, match="fused state plan on the studio's fixed dome"):
        fused.reset(drones, 5, np.random.default_rng(0))


@pytest.mark.slow
def test_imitating_greedy_fits_its_views_and_warm_starts_training(tmp_path, capsys):
    from maopose import dome as dome_mod
    from maopose.train.imitate import IMITATION_KAPPA, collect, imitate, imitation_loss
    from maopose.train.reinforce import make_env, validate

    args = _tiny(tmp_path, imitate_rounds=2, scene="ultimatum")   # people who move: new states each round
    env = make_env(args, [1000, 1001], dome_mod.from_spec("hd"), 6)
    torch.manual_seed(0)
    agents = Agents(3, env.feature_shape.as_tuple(), (env.dome.grid_h, env.dome.grid_w), 1.0, shared=True)
    data = collect(agents, env, 1.0, IMITATION_KAPPA, True, np.random.default_rng(1))
    assert math.isfinite(float(imitation_loss(agents, env.dome, env.local_bin, data, IMITATION_KAPPA, True).detach()))
    saved = []
    best, _ = imitate(agents, env, lambda a: validate(a, env, args, (2.0, 2.0), True), 3, True,
                      lambda best, seconds: saved.append(best))
    # it fits the views it is shown: the loss falls from round to round as the states accumulate
    # (the agents are then left at their best validation, which may be the first round)
    losses = [float(x) for x in re.findall(r"states, loss ([0-9.]+)", capsys.readouterr().err)]
    assert len(losses) == 3 and losses[-1] < losses[0]
    # Saved only on improvement, and the agents are left as they were at their best round.
    assert saved == sorted(saved, reverse=True) and saved[-1] == best
    assert validate(agents, env, args, (2.0, 2.0), True)[0] == pytest.approx(best)
    assert math.isfinite(train(args))  # imitation, then REINFORCE from its best
    doc = torch.load(tmp_path / "m.pt", weights_only=False)
    assert doc["meta"]["training"]["args"]["imitate_rounds"] == 2
    from maopose.report import write_model_card
    write_model_card(tmp_path / "m.pt", {}, "RESULTS.md")
    assert "the minutes include 2 rounds of imitation of Greedy" in (tmp_path / "m.md").read_text()
    with pytest.raises(InputError, match="--imitate-rounds -1: expected 0 or more"):
        train(_tiny(tmp_path, imitate_rounds=-1))
    from maopose.train import actor
    with pytest.raises(InputError, match="--imitate-rounds"):
        actor.train(_tiny(tmp_path, variant="actor", imitate_rounds=1, out=str(tmp_path / "a.pt")))


@pytest.mark.slow
def test_difference_credit_trains_and_is_refused_where_it_has_no_meaning(tmp_path):
    assert math.isfinite(train(_tiny(tmp_path, credit="difference", iterations=2)))
    doc = torch.load(tmp_path / "m.pt", weights_only=False)
    assert doc["meta"]["training"]["args"]["credit"] == "difference"
    with pytest.raises(InputError, match="--credit difference with the supervised reward"):
        train(_tiny(tmp_path, variant="supervised", credit="difference"))
    from maopose.train import actor
    with pytest.raises(InputError, match="--credit difference: ACTOR"):
        actor.train(_tiny(tmp_path, variant="actor", credit="difference", out=str(tmp_path / "a.pt")))


def test_returns_are_discounted_and_several_rollouts_of_a_scene_lose_what_the_scene_gives():
    from maopose.train.reinforce import normalised_returns

    rng = np.random.default_rng(0)
    actions_effect = rng.normal(size=(4, 4, 3)).astype(np.float32)  # 4 steps, 2 scenes x 2 rollouts, 3 agents
    one = normalised_returns(np.ones((2, 1, 1), np.float32), 0.9)
    assert one.shape == (2, 1, 1)  # a single env: normalised to 0
    raw = np.zeros((3, 1, 3), np.float32)
    raw[2, 0, 0] = raw[0, 0, 1] = 1.0  # agent 0 is rewarded at the last step, agent 1 at the first
    discounted = np.array([[0.81, 1.0, 0.0], [0.9, 0.0, 0.0], [1.0, 0.0, 0.0]])[:, None]
    expected = (discounted - discounted.mean(2, keepdims=True)) / discounted.std(2, keepdims=True)
    np.testing.assert_allclose(normalised_returns(raw, 0.9), expected, atol=1e-5)
    easy_scene = actions_effect + np.array([0, 0, 10, 10], np.float32)[None, :, None]  # scene 1 gives +10
    np.testing.assert_allclose(normalised_returns(easy_scene, 0.9, 2), normalised_returns(actions_effect, 0.9, 2),
                               atol=1e-5)
    assert not np.allclose(normalised_returns(easy_scene, 0.9), normalised_returns(actions_effect, 0.9), atol=1e-2)


@pytest.mark.slow
def test_training_with_several_rollouts_per_scene_starts_them_alike(tmp_path):
    from maopose.train.reinforce import make_env
    args = _tiny(tmp_path, rollouts_per_scene=2)
    from maopose import dome as dome_mod
    env = make_env(args, [1000, 1001], dome_mod.from_spec("hd"), 6, rollouts_per_scene=2)
    env.reset()
    assert env.B == 4 and env.caches[0] is env.caches[1] and env.caches[1] is not env.caches[2]
    np.testing.assert_array_equal(env.viewpoints[0], env.viewpoints[1])
    assert math.isfinite(train(args))


@pytest.mark.slow
def test_training_on_a_list_of_scenes_alternates_them_with_one_people_count(tmp_path):
    from maopose import dome as dome_mod
    from maopose.train.reinforce import make_env
    from maopose.world.scenes import make_people

    hd = dome_mod.from_spec("hd")
    with pytest.raises(InputError, match="needs --people"):
        make_env(_tiny(tmp_path, scene="mafia,walk"), [1000, 1001], hd, 6)
    env = make_env(_tiny(tmp_path, scene="mafia,walk", people=4), [1000, 1001, 1002], hd, 6)
    for cache, scene, seed in zip(env.caches, ["mafia", "walk", "mafia"], [1000, 1001, 1002]):
        np.testing.assert_array_equal(cache.truth, make_people(scene, 16, people=4, seed=seed).joints_cm)


@pytest.mark.slow
def test_training_sees_and_records_the_detector_it_is_given(tmp_path):
    from maopose import dome as dome_mod
    from maopose.report import write_model_card
    from maopose.train.reinforce import make_env
    from maopose.world.detector import DetectorConfig

    args = _tiny(tmp_path, detector="error_hold_px=40", iterations=1)
    env = make_env(args, [1000], dome_mod.from_spec("hd"), 6)
    assert env.worlds[0].detector == DetectorConfig.from_overrides("error_hold_px=40")
    train(args)
    assert torch.load(tmp_path / "m.pt", weights_only=False)["meta"]["detector"]["error_hold_px"] == 40
    write_model_card(tmp_path / "m.pt", {}, "RESULTS.md")
    assert "mistakes held until a joint moves 40 px" in (tmp_path / "m.md").read_text()


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["maopose", "actor"])
def test_training_records_the_encoder_activation_and_the_agent_service_runs_it(tmp_path, hd_dome, monkeypatch,
                                                                                 variant):
    import maopose.train.actor as actor_mod
    import maopose.train.reinforce as reinforce_mod
    from maopose.policy.camera_agent import CameraAgent
    from maopose.policy.planner import load_planner
    from maopose.report import write_model_card

    trainer = actor_mod if variant == "actor" else reinforce_mod
    built = []  # the networks the trainer really trains, against what its checkpoint says
    monkeypatch.setattr(trainer, "Agents", lambda *a, **kw: built.append(Agents(*a, **kw)) or built[-1])
    trainer.train(_tiny(tmp_path, variant=variant, encoder_activation="elu", iterations=1))
    agents, doc = checkpoint.load(tmp_path / "m.pt")
    assert doc["meta"]["encoder_activation"] == "elu"
    assert all(isinstance(a.net(0).encoder[1], torch.nn.ELU) for a in built + [agents])
    feature = np.random.default_rng(0).random(doc["meta"]["feature_shape"], np.float32)
    with torch.no_grad():
        z = agents.net(0).encode(torch.from_numpy(feature[None])).numpy()
    cam = CameraAgent(load_planner(tmp_path / "m.pt").weights(0), 0, hd_dome, doc["meta"]["kappa"])  # read without torch
    cam.ingest(0, feature, 7, 0, first=True)
    np.testing.assert_allclose(cam.z, z, rtol=1e-5, atol=1e-5)
    write_model_card(tmp_path / "m.pt", {}, "RESULTS.md")
    assert "encoder activation elu" in (tmp_path / "m.md").read_text()
    with pytest.raises(InputError, match="encoder activation 'tanh': expected one of relu, elu, leaky_relu"):
        trainer.train(_tiny(tmp_path, variant=variant, encoder_activation="tanh"))


@pytest.mark.slow
def test_training_that_goes_nan_stops_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    train(_tiny(tmp_path, iterations=2))
    good = (tmp_path / "m.pt").read_bytes()
    import maopose.train.env as env_mod
    monkeypatch.setattr(env_mod, "shared_reward", lambda kind, q, mpjpe: np.full_like(q, np.nan))
    with pytest.raises(InputError, match="non-finite loss at update 0"):
        train(_tiny(tmp_path, iterations=4, validate_every=100))
    assert (tmp_path / "m.pt").read_bytes() == good


@pytest.mark.slow
def test_trained_agents_and_actor_evaluate_from_the_command_line(tmp_path):
    train(_tiny(tmp_path, prophet=True))
    from maopose.train import actor
    actor.train(_tiny(tmp_path, out=str(tmp_path / "actor-3cam.pt"), variant="actor"))
    run = lambda *a: subprocess.run([sys.executable, "-m", "maopose.cli", *a], capture_output=True, text=True)  # noqa: E731
    r = run("eval", "--cameras", "3", "--frames", "5", "--seeds", "1", "--policy", f"maopose={tmp_path / 'm.pt'}",
            "--policy", f"actor={tmp_path / 'actor-3cam.pt'}", "--quiet", "--jobs", "1")
    assert r.returncode == 0, r.stderr
    assert "m " in r.stdout and "actor-3cam" in r.stdout
    r = run("eval", "--cameras", "5", "--frames", "5", "--policy", f"maopose={tmp_path / 'm.pt'}")
    assert r.returncode == 2 and "trained for 3 cameras" in r.stderr and len(r.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_report_writes_results_and_model_cards(tmp_path, monkeypatch):
    import maopose.baselines
    monkeypatch.setattr(maopose.baselines, "SEARCH_SEEDS", (1000,))   # a short search for the best static rig
    monkeypatch.setattr(maopose.baselines, "SEARCH_FRAMES", 12)
    models = tmp_path / "models"
    train(_tiny(tmp_path, out=str(models / "maopose-5cam.pt"), cameras=5))
    train(_tiny(tmp_path, out=str(models / "maopose-3cam.pt"), cameras=3))
    from maopose.train import actor
    actor.train(_tiny(tmp_path, out=str(models / "actor-3cam.pt"), cameras=3, variant="actor"))
    from maopose.report import build
    build(models, tmp_path / "RESULTS.md", tmp_path / "plots", cameras=5, frames=4, seeds=1, jobs=1)
    text = (tmp_path / "RESULTS.md").read_text()
    assert "Table 3 analogue" in text and "| maopose |" in text and "| greedy |" in text
    by_count = text.split("by camera count")[1].split("##")[0]
    assert "| 3 cameras | 5 cameras |" in by_count
    rows = {line.split("|")[1].strip(): line.split("|")[2:-1] for line in by_count.splitlines() if line.startswith("| ")}
    assert all(float(c) > 0 for c in rows["maopose"] + rows["greedy"] + rows["maopose / random"])
    assert float(rows["actor"][0]) > 0 and rows["actor"][1].strip() == ""  # no 5-camera ACTOR here
    assert "| mafia |" in (models / "maopose-3cam.md").read_text()
    assert "| mafia |" in (models / "actor-3cam.md").read_text()
    camdist = text.split("CamDist (cm), mean over")[1].split("##")[0]
    assert "| actor |" in camdist and "| random |" in camdist
    card = (models / "maopose-5cam.md").read_text()
    assert "training on this project" in card and "the run stopped after" in card and "| mafia |" in card
    from maopose.world.detector import DetectorConfig
    recorded = torch.load(models / "maopose-5cam.pt", map_location="cpu", weights_only=False)["meta"]["detector"]
    assert recorded == DetectorConfig.from_overrides("").as_dict()   # the fitted default
    assert f"the rest {recorded['hidden_sigma_px']:g} px σ off" in card
    assert (tmp_path / "plots" / "haggling-5cam.png").exists()
