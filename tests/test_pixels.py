"""Pixels: the renderer against the world's sight, Lightweight OpenPose's published layout, its
targets and grouping, the CNN and ONNX backends on rendered frames, and the frames' images."""

import json
from pathlib import Path

import numpy as np
import pytest

from maopose.plumbing import schema
from maopose.backbones import keypoints as kp
from maopose.backbones.openpose import PUBLISHED, LightweightOpenPose, NetConfig
from maopose.errors import InputError
from maopose.world.render import Camera, Renderer, decode_jpeg, encode_jpeg, visible_in_image
from maopose.world.scenes import make_people
from maopose.world.simulation import World

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "models" / "backbone-small.pt"


@pytest.fixture(scope="module")
def scene(hd_dome):
    people = make_people("mafia", 3, 10.0, None, 0)
    return World(people, hd_dome, seed=0)


def test_the_image_hides_what_sight_hides(scene, hd_dome):
    renderer = Renderer(seed=0)
    joints, valid = scene.truth(0)
    uv, _, inside, seen = scene.capture(0, np.arange(hd_dome.size))
    agree = total = 0
    for vp in range(0, hd_dome.size, 3):
        camera = Camera.of(hd_dome, vp)
        image, label = renderer.render(joints, valid, camera, vp, labels=True)
        assert image.shape == (256, 456, 3) and image.dtype == np.uint8
        shown = visible_in_image(label, uv[vp] * np.array(camera.size_px) / hd_dome.resolution[vp], joints, valid,
                                 inside[vp], hd_dome.positions[vp])
        agree += int((shown == seen[vp])[inside[vp] & valid].sum())
        total += int((inside[vp] & valid).sum())
        assert (label > 0).sum() > 500  # people are drawn, and take up room
    assert agree / total > 0.93, agree / total  # `maopose bench render` measures it over more views


def test_the_chairs_are_painted_behind_the_people_and_hide_nothing(scene, hd_dome):
    joints, valid = scene.truth(0)
    camera = Camera.of(hd_dome, 13)       # from high up: every chair in sight
    bare, bare_label = Renderer(seed=0).render(joints, valid, camera, 13, labels=True)
    seated, label = Renderer(seed=0, chairs=scene.people.chairs).render(joints, valid, camera, 13, labels=True)
    assert np.array_equal(label, bare_label)                      # every body pixel as it was
    changed = (seated != bare).any(-1)
    # the chairs show, and behind the bodies: only their anti-aliased edges blend with a chair
    assert changed.sum() > 500 and changed[label > 0].mean() < 0.05


def test_a_person_keeps_their_clothes_in_every_camera_and_the_image_round_trips_through_jpeg(scene, hd_dome):
    renderer = Renderer(seed=0)
    joints, valid = scene.truth(0)
    a = renderer.render(joints, valid, Camera.of(hd_dome, 2), 2)
    b = renderer.render(joints, valid, Camera.of(hd_dome, 2), 2)
    assert np.array_equal(a, b)                                  # seeded: the same image twice
    back = decode_jpeg(encode_jpeg(a))
    assert back.shape == a.shape and np.abs(back.astype(int) - a).mean() < 6
    assert decode_jpeg(b"not a jpeg") is None


def test_the_network_has_the_published_checkpoints_keys_and_shapes():
    table = [line.split("\t") for line in (ROOT / "tests/data/lightweight_openpose_state.tsv").read_text().splitlines()
             if not line.startswith("#")]
    ours = [(k, ",".join(map(str, v.shape))) for k, v in LightweightOpenPose(PUBLISHED).state_dict().items()]
    assert ours == [(k, s) for k, s in table]
    assert sum(p.numel() for p in LightweightOpenPose(PUBLISHED).parameters()) == 4_091_698  # the paper's 4.1 M


def test_a_checkpoint_that_does_not_fit_is_refused_in_one_line(tmp_path):
    import torch

    from maopose.backbones.cnn import TorchNet
    small = LightweightOpenPose(NetConfig(width=0.25, channels=32, refinement_stages=0))
    torch.save({"state_dict": small.state_dict()}, tmp_path / "small-as-published.pth")
    with pytest.raises(InputError, match=r"do not fit the network .* keys .*missing"):
        TorchNet(tmp_path / "small-as-published.pth")
    (tmp_path / "junk.pth").write_bytes(b"junk")
    with pytest.raises(InputError, match="not a PyTorch checkpoint"):
        TorchNet(tmp_path / "junk.pth")


def test_targets_decode_back_into_the_people(hd_dome):
    # standing people: a seated body's folded joints lie within a Gaussian of one another, and their
    # peaks pull each other off by a few px
    scene = World(make_people("ultimatum", 3, 10.0, None, 0), hd_dome, seed=0)
    vp = 2
    camera = Camera.of(hd_dome, vp)
    uv, _, inside, _ = scene.capture(0, np.array([vp]))
    truth = kp.to_coco(uv[0] * np.array(camera.size_px) / hd_dome.resolution[vp])
    heat, paf = kp.targets(truth, kp.to_coco(inside[0][..., None])[..., 0], camera.size_px)
    people = kp.group(heat, paf)
    assert len(people) == int((inside[0].sum(1) >= 4).sum())
    for person in people:
        found = person[:, 2] > 0
        errors = np.linalg.norm(truth[:, found] - person[None, found, :2], axis=-1).mean(1)
        assert errors.min() < 1.5  # px: sub-cell refinement of stride-8 maps


def test_a_detection_that_is_nobody_counts_as_a_false_person_and_the_truth_scores_no_error(hd_dome):
    from maopose.backbones.scoring import score
    from maopose.backbones.views import dome_views

    view = next(iter(dome_views(hd_dome, "mafia", 0, ticks=(0,))))[2]
    truth = np.concatenate([view.uv_px, np.where(view.in_image, 1.0, 0.0)[..., None]], -1)
    truth[~view.in_image] = np.nan
    junk = np.full((1,) + truth.shape[1:], np.nan)
    junk[0, :3] = [[5.0, 5.0, 0.9], [6.0, 9.0, 0.9], [8.0, 12.0, 0.9]]   # three keypoints in a corner
    result = score([view], [np.concatenate([truth, junk])])
    assert result["people_found"] == 1.0 and result["visible_joint_error_px"] == 0.0
    to_find = int((view.in_image.sum(1) >= 4).sum())
    assert result["false_people_per_view"] == len(truth) + 1 - to_find


@pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped backbone")
def test_onnx_gives_the_torch_detections(tmp_path, scene, hd_dome):
    from maopose.backbones import make_backend
    from maopose.backbones.export import export_onnx

    export_onnx(None, tmp_path / "backbone.onnx")
    joints, valid = scene.truth(0)
    frames = [{"image": encode_jpeg(Renderer(0).render(joints, valid, Camera.of(hd_dome, vp), vp)),
               "image_encoding": "jpeg", "resolution_px": [1920, 1080], "camera": i} for i, vp in enumerate((2, 4, 6))]
    torch_out = make_backend("cnn").infer_batch(frames)
    onnx_out = make_backend(f"onnx={tmp_path / 'backbone.onnx'}").infer_batch(frames)
    for a, b in zip(torch_out, onnx_out):
        assert a.people.shape == b.people.shape and len(a.people) > 0
        to_image = 456 / 1920  # the people come in the calibration's pixels; the test image is 456 wide
        diff_px = np.abs(a.people[..., :2] - b.people[..., :2]) * to_image
        # float32 rounding of the two runtimes (heat maps 1e-6 apart) moves a sub-cell peak by less
        # than a thousandth of a pixel, all but the odd joint (a few thousandths)
        assert np.nanpercentile(diff_px, 99) < 1e-3 and np.nanmax(diff_px) < 1e-2
        assert a.feature.shape == (21, 14, 24) and np.abs(a.feature.astype(float) - b.feature).max() < 1e-2


def test_a_frame_carries_its_image_and_a_bad_image_is_refused():
    from maopose.backbones.cnn import image_of

    fields = dict(tick=0, capture_ns=1, camera=0, viewpoint=2, seed=0, resolution_px=[1920, 1080], stage_s=0.0,
                  uv_px=np.zeros((1, 19, 2)), depth_cm=np.ones((1, 19)), in_view=np.ones((1, 19), bool),
                  seen=np.ones((1, 19), bool), valid=np.ones((1, 19), bool))
    image = np.full((256, 456, 3), 90, np.uint8)
    frame = schema.decode("frame", schema.encode("frame", **fields, image=encode_jpeg(image), image_encoding="jpeg",
                                                 image_size_px=[456, 256]))
    assert image_of(frame, (304, 176)).shape == (176, 304, 3)
    plain = schema.decode("frame", schema.encode("frame", **fields))  # the sim backbone's frame: no image
    assert plain["image"] is None
    with pytest.raises(ValueError, match="carries no image"):
        image_of(plain, (304, 176))
    broken = dict(frame, image=b"\xff\xd8 not really")
    with pytest.raises(ValueError, match="does not decode"):
        image_of(broken, (304, 176))
    with pytest.raises(schema.BadMessage, match="expected bytes"):
        schema.encode("frame", **fields, image="text", image_encoding="jpeg", image_size_px=[456, 256])


def test_bad_backend_specs_are_refused_in_one_line():
    from maopose.backbones import check_backend
    for spec, message in [("resnet", "expected sim | cnn"), ("onnx", "expected sim | cnn"),
                          ("cnn=/nonexistent.pt", "no such file")]:
        with pytest.raises(InputError, match=message):
            check_backend(spec)


@pytest.mark.slow
def test_a_session_shows_what_each_camera_saw(tmp_path):
    """The world renders, the frames carry JPEG, the recorder writes each as a CompressedImage with
    the camera's 2D skeletons drawn in the image's own pixels."""
    from maopose.record.session import Session
    from maopose.stack import StackOptions, run
    from tests.test_record import foxglove_decoder

    path = tmp_path / "session.mcap"
    summary, _ = run(StackOptions(policy="random", frames=8, rate=0, images=True, record=str(path),
                                  fusion_deadline_ms=5000.0))
    session = Session(path)
    messages, error = session.read_all()
    assert error is None and summary["ticks"] == 8
    images = [m for m in messages if m.topic == "/camera_0/image"]
    assert len(images) == 8 and images[0].schema == "foxglove.CompressedImage"
    decode = {name: foxglove_decoder(s) for name, s in session.schemas.items() if s.encoding == "protobuf"}
    image = decode_jpeg(decode["foxglove.CompressedImage"].FromString(images[-1].data).data)
    assert image.shape == (256, 456, 3)
    points = [p for m in messages if m.topic == "/camera_0/keypoints"
              for a in decode["foxglove.ImageAnnotations"].FromString(m.data).points for p in a.points]
    inside = [0 <= p.x < 456 and 0 <= p.y < 256 for p in points]  # unscaled, most would fall past 456x256
    assert points and np.mean(inside) > 0.8


@pytest.mark.slow
@pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped backbone")
def test_the_stack_runs_on_pixels_with_the_cnn_backbone():
    """World renders, one backbone process runs the CNN on every camera's image, the learned agents
    read its features, fusion associates its people (no identities) and is scored against the truth."""
    from maopose.stack import StackOptions, run

    summary, _ = run(StackOptions(policy="maopose=models/maopose-5cam.pt", frames=12, rate=0, backend="cnn",
                                  cameras_per_backbone=5, ready_deadline_ms=5000.0, plan_deadline_ms=5000.0,
                                  fusion_deadline_ms=5000.0))
    assert summary["ticks"] == 12 and summary["mpjpe_ticks"] >= 11 and summary["bad_messages"] == 0
    assert np.isfinite(summary["mpjpe_mm"]) and summary["fallbacks"] == 0
    assert summary["latency_ms"]["backbone"]["p50"] > 0


@pytest.mark.slow
def test_render_panoptic_writes_the_official_layout_that_the_stack_then_runs_on(tmp_path, capsys):
    import cv2

    from maopose.cli import main
    from maopose.stack import StackOptions, run
    from maopose.world.people import load_panoptic_poses
    from maopose.world.scenes import make_people

    out = tmp_path / "seq"
    assert main(["render-panoptic", "--scene", "haggling", "--seconds", "0.4", "--out", str(out), "--quiet"]) == 0
    assert (out / "calibration_160906_band1.json").is_file()
    videos = sorted((out / "hdVideos").glob("hd_00_*.mp4"))
    assert len(videos) == 31
    capture = cv2.VideoCapture(str(videos[2]))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 12 and capture.read()[1].shape == (256, 456, 3)
    poses = load_panoptic_poses(out / "hdPose3d_stage1_coco19", fps=29.97)
    truth = make_people("haggling", 12, 29.97, None, 0)
    assert np.allclose(poses.joints_cm, truth.joints_cm, atol=1e-3)  # the official coco19 format, read back

    summary, _ = run(StackOptions(scene=f"panoptic-video:{out}", policy="fixed=2,4,6,13,19", frames=4, rate=0,
                                  backend="cnn" if SHIPPED.is_file() else "sim", images=True,
                                  cameras_per_backbone=5, ready_deadline_ms=5000.0, fusion_deadline_ms=5000.0))
    assert summary["ticks"] == 4 and summary["mpjpe_ticks"] >= 3 and summary["bad_messages"] == 0

    if SHIPPED.is_file():  # maopose eval on the recorded cameras, the CNN reading them, beside the detector model
        for backend in ("cnn", "sim"):
            assert main(["eval", "--scene", f"panoptic-video:{out}", "--backend", backend, "--frames", "4", "--seeds",
                         "1", "--cameras", "5", "--policy", "fixed=2,4,6,13,19", "--jobs", "1", "--quiet",
                         "--json", str(tmp_path / f"{backend}.json")]) == 0
            result = json.loads((tmp_path / f"{backend}.json").read_text())
            assert result["settings"]["backend"] == backend and np.isfinite(result["results"][0]["mpjpe_mm"]["mean"])

    videos[3].unlink()  # a camera without its video: refused in one line before anything starts
    assert main(["up", "--quiet", "--scene", f"panoptic-video:{out}", "--frames", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "camera 00_03 has no video" in err[0], err


@pytest.mark.slow
def test_a_camera_service_puts_its_video_on_the_bus_at_each_commit(tmp_path):
    """services.camera: a real video in, one frame per commit, the image the video's own frame."""
    import os
    import subprocess
    import sys
    import time

    import cv2
    import zenoh

    from maopose.plumbing.bus import zenoh_config
    from maopose.plumbing.keys import Keys
    from maopose.stack import free_port

    video = tmp_path / "camera.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (456, 256))
    for k in range(5):
        writer.write(np.full((256, 456, 3), 40 * k, np.uint8))
    writer.release()
    port = free_port()
    session = zenoh.open(zenoh_config("router", listen=f"tcp/127.0.0.1:{port}"))
    got = []
    subscriber = session.declare_subscriber(Keys().frame(3),
                                            lambda s: got.append(schema.decode("frame", s.payload.to_bytes())))
    camera = subprocess.Popen([sys.executable, "-m", "services.camera", "--source", str(video), "--camera", "3",
                               "--viewpoint", "2", "--connect", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0"],
                              cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not list(session.liveliness().get(Keys().alive("camera", 3),
                                                                               timeout=0.5)):
            time.sleep(0.2)
        for tick in range(3):
            commit = dict(tick=tick - 1, capture_ns=0, targets=[0] * 4, fallbacks=[], next_capture_ns=0, commit_ns=0,
                          consensus_s=0.0, plan_s=np.zeros(4), encode_s=np.zeros(4), deadline_missed=False, last=False)
            session.put(Keys().commit, schema.encode("commit", **commit))
            time.sleep(0.5)
        assert [m["tick"] for m in got] == [0, 1, 2] and all(m["viewpoint"] == 2 for m in got)
        image = decode_jpeg(got[1]["image"])
        assert image.shape == (256, 456, 3) and abs(float(image.mean()) - 40) < 3  # the video's second frame
        assert got[1]["resolution_px"] == [1920, 1080] and got[1]["valid"].shape == (0, 19)
    finally:
        camera.terminate()
        camera.wait(10)
        subscriber.undeclare()
        session.close()
    bad = subprocess.run([sys.executable, "-m", "services.camera", "--source", str(tmp_path / "none.mp4")],
                         capture_output=True, text=True, timeout=60, cwd=ROOT, env=dict(os.environ))
    assert bad.returncode == 2 and bad.stderr.strip().splitlines() == [
        f"camera: error: --source {tmp_path / 'none.mp4'}: the video does not open (expected a video file, a "
        "stream URL or a capture device number)"]


def test_rotated_keypoints_turn_back_and_each_person_is_kept_once():
    from maopose.backbones.cnn import choose_people, unrotate

    rng = np.random.default_rng(0)
    w, h = 304, 176
    people = np.concatenate([rng.uniform(0, [w - 1, h - 1], (3, 19, 2)), rng.uniform(0.2, 1, (3, 19, 1))], -1)
    image = np.zeros((h, w))
    for k in (1, 2, 3):
        turned = np.rot90(image, k)
        # where np.rot90 puts a pixel (x, y), by turning a one-hot image
        x, y = 100, 40
        one = np.zeros((h, w))
        one[y, x] = 1
        ty, tx = np.argwhere(np.rot90(one, k))[0]
        back = unrotate(np.array([[[tx, ty, 1.0]]]), k, (w, h))
        assert turned.shape == ((w, h) if k % 2 else (h, w)) and np.allclose(back[0, 0, :2], (x, y))
    # the same three people found in two turns, less confidently in the second: each kept once, the better
    noisy = people.copy()
    noisy[..., :2] += 2.0
    noisy[..., 2] *= 0.5
    kept = choose_people([people, noisy], None, scale_px=h)
    assert len(kept) == 3 and np.allclose(np.sort(kept[:, 0, 0]), np.sort(people[:, 0, 0]))


@pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped backbone")
@pytest.mark.parametrize("spec", ["cnn", f"onnx={SHIPPED.with_suffix('.onnx')}"])   # the graph takes turned images
def test_rotation_tta_runs_the_turns_and_finds_people(scene, hd_dome, spec):
    from maopose.backbones import make_backend

    joints, valid = scene.truth(0)
    frames = [{"image": encode_jpeg(Renderer(0).render(joints, valid, Camera.of(hd_dome, vp), vp)),
               "image_encoding": "jpeg", "resolution_px": [1920, 1080], "camera": i} for i, vp in enumerate((2, 4))]
    backend = make_backend(spec, tta="rotate")
    first = backend.infer_batch(frames)
    again = backend.infer_batch(frames)  # now with the previous frame to be coherent with
    assert all(len(o.people) > 0 for o in first + again)
    with pytest.raises(InputError, match="--tta 'mirror'"):
        make_backend("cnn", tta="mirror")


@pytest.mark.slow
def test_bench_render_and_bench_backbone_report_what_they_measured(capsys):
    from maopose.cli import main

    assert main(["bench", "render", "--frames", "1", "--json"]) == 0
    render = json.loads(capsys.readouterr().out)
    assert render["views"] == 31 and render["views_per_s"] > 0 and 0.9 < render["sight_agreement"] <= 1.0
    assert main(["bench", "backbone", "--backend", "sim", "--frames", "1", "--repeats", "3", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["views"] == 3 * 31 and 0 < result["people_found"] <= 1
    assert 0 < result["visible_joint_error_px"] < result["hidden_joint_error_px"]  # the detector model's
    assert [b["elevation_deg"] for b in result["by_elevation"]][0] == [-90, 15] and result["by_height_px"]
    assert result["batch5_ms"]["p50"] > 0 and result["full_size_batch5_ms"]["p50"] > 0


def test_train_backbone_logs_validates_and_fine_tunes_from_its_checkpoint(tmp_path, capsys):
    from maopose.cli import main
    from maopose.train.backbone import cosine

    assert (cosine(1e-4, 1e-5, 0.0), cosine(1e-4, 1e-5, 0.5), cosine(1e-4, 1e-5, 2.0)) == pytest.approx((1e-4, 5.5e-5, 1e-5))
    out = tmp_path / "backbone-tiny.pt"
    tiny = ["--name", "tiny", "--channels", "8", "--input-width", "96", "--input-height", "64", "--scenes", "mafia",
            "--train-seeds", "1", "--val-views", "2", "--batch", "1", "--validate-every", "2", "--threads", "1",
            "--out", str(out)]
    assert main(["train-backbone", *tiny, "--steps", "2"]) == 0
    assert out.is_file() and out.with_suffix(".md").is_file()
    tuned = tmp_path / "backbone-tuned.pt"
    rest = tiny[:-1] + [str(tuned)]
    assert main(["train-backbone", *rest, "--steps", "4", "--init", str(out), "--learning-rate", "1e-4",
                 "--final-learning-rate", "1e-5"]) == 0
    steps = [line.split(",")[0] for line in tuned.with_suffix(".csv").read_text().splitlines()[1:]]
    assert steps == ["4"]                                        # the step count goes on from the checkpoint's
    card = tuned.with_suffix(".md").read_text()
    commands = next(line for line in card.splitlines() if line.startswith("Commands:"))
    assert commands.count("; ") == 1                             # both runs' commands
    capsys.readouterr()
    wider = [a if a != "8" else "16" for a in rest]
    assert main(["train-backbone", *wider, "--steps", "4", "--init", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--init" in err[0] and "not the one asked" in err[0]
