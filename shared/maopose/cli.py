"""The `maopose` command.

Each command imports what it runs inside its own function: `maopose --help` and `maopose up` would
otherwise load PyTorch, scipy, OpenCV and MuJoCo (several seconds of CPU) for commands they do not
run."""

import argparse
import contextlib
import json
import os
import sys
from dataclasses import MISSING, fields
from pathlib import Path

from .errors import InputError, ServiceFailed, check_writable
from .fusion import TRIANGULATION_METHODS
from .plumbing.settings import add_scene_flags, env
from .world.scenes import SCENE_HELP


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse would print the usage too)
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        sys.exit(2)


def _cmd_eval(args):
    from tqdm import tqdm

    from .evaluate import EvalSettings, evaluate, markdown, plot, table, write_json
    from .fusion.reconstruct import FusionConfig
    from .world.detector import DetectorConfig

    from .world.drones import DroneConfig
    from .world.video import calibration_for

    drones = args.world == "drones"
    args.scene = args.scene or ("street" if drones else "mafia")   # the drones' own crowd, unless asked
    default_policies = ("fixed", "fixed-dome", "follow", "anglespread", "random") if drones else (
        "random", "anglespread", "greedy", "fixed")
    settings = EvalSettings(scene=args.scene, cameras=tuple(args.cameras), frames=args.frames, seeds=args.seeds,
                            seed_base=args.seed_base, fps=args.fps, people=args.people, dome=args.dome,
                            calibration=calibration_for(args.scene, args.calibration),
                            policies=tuple(args.policy or default_policies),
                            detector=DetectorConfig.from_overrides(args.detector),
                            fusion=FusionConfig(method=args.triangulation), backend=args.backend,
                            world=args.world, drones=DroneConfig.from_overrides(args.drones))
    from .backbones import check_backend
    check_backend(args.backend)
    if args.frames < 1 or args.seeds < 1:
        raise InputError("--frames and --seeds must be at least 1")
    for flag in ("json", "markdown", "plot"):
        check_writable(f"--{flag}", getattr(args, flag))
    total = len(settings.policies) * len(settings.cameras) * settings.seeds
    with tqdm(total=total, desc="episodes", disable=args.quiet or None, file=sys.stderr) as bar:
        episodes, rows = evaluate(settings, jobs=args.jobs, progress=bar)
    for metric in (("target_mpjpe_mm", "success_rate") if drones else ()) + ("mpjpe_mm", "camdist_cm"):
        print(table(rows, metric, settings.cameras))
        print()
    if drones:
        print("collisions per 1,000 drone-ticks: " + ", ".join(
            f"{r['policy']} {r['collisions_per_1000_drone_ticks']:.2f}" for r in rows))
        print(f"fastest drone (cm/s; limit {settings.drones.max_speed_cm_s:g}): " + ", ".join(
            f"{r['policy']} {r['max_speed_cm_s']:.0f}" for r in rows))
    if args.json:
        write_json(args.json, settings, rows)
    if args.markdown:
        with open(args.markdown, "w") as f:
            f.write(markdown(rows, settings))
    if args.plot:
        plot(args.plot, episodes, settings)
    return 0


def _cmd_train(args):
    from .train import actor, reinforce
    from .train.args import Args, command_line

    values = {f.name: getattr(args, f.name) for f in fields(Args)}
    if args.out is None:
        values["out"] = f"models/{args.variant}-{args.cameras}cam.pt"
    if args.variant == "actor":
        best = actor.train(Args(**values), command=command_line())
        print(f"best validation return {best:.3f}; checkpoint {values['out']}")
        return 0
    best = reinforce.train(Args(**values), command=command_line())
    print(f"best validation MPJPE {best:.2f} mm; checkpoint {values['out']}")
    return 0


def _add_dataclass_args(p, cls, out_help=None):
    """A flag per field of an arguments dataclass, its docstring the help (as `train` and
    `train-backbone` take them)."""
    from .train.args import field_help

    helps = field_help(cls)
    for f in fields(cls):
        flag = "--" + f.name.replace("_", "-")
        if f.type is bool or f.type == "bool":
            p.add_argument(flag, action="store_true", help=helps.get(f.name))
        elif f.name == "out" and out_help:
            p.add_argument(flag, default=None, help=out_help)
        else:
            p.add_argument(flag, type=type(f.default), default=f.default, help=helps.get(f.name))


def _cmd_train_backbone(args):
    from .train import backbone
    from .train.args import BackboneArgs, command_line

    values = {f.name: getattr(args, f.name) for f in fields(BackboneArgs)}
    check_writable("--out", values["out"] or f"models/backbone-{values['name']}.pt")
    result = backbone.train(BackboneArgs(**values), command=command_line())
    print(f"best validation: {json.dumps(result)}; checkpoint {values['out'] or f'models/backbone-{args.name}.pt'}")
    return 0


def _cmd_export_backbone(args):
    from .backbones.export import export_onnx

    check_writable("--onnx", args.onnx)
    size = export_onnx(args.checkpoint, args.onnx)
    print(f"wrote {args.onnx}: input images (B, 3, {size[1]}, {size[0]}), outputs heatmaps and pafs")
    return 0


def _cmd_certs(args):
    from .plumbing.security import write_certs, write_router_config

    out = Path(args.dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"certs {out}: expected a new or empty folder (certificates are not overwritten)")
    if args.cameras < 1:
        raise InputError(f"--cameras {args.cameras}: expected at least 1")
    check_writable("DIR", str(out / "ca.pem") if out.exists() else str(out))
    names = write_certs(out, args.cameras, hosts=["localhost", "127.0.0.1", *args.host])
    write_router_config(out, args.cameras)
    print(f"wrote a CA and {len(names)} certificates to {out} ({', '.join(names)}) and compose's router config "
          f"router-secure.json5; keep ca.key off the rig's machines; run maopose up --secure {out}")
    return 0


def _cmd_fit_detector(args):
    from tqdm import tqdm

    from .backbones import fit_detector, make_backend
    from .dome import from_spec
    from .train.args import command_line
    from .world.detector import DetectorConfig

    check_writable("--out", args.out)
    if args.backend.partition("=")[0] == "sim":
        raise InputError("fit-detector --backend sim: the detector model is what is fitted; expected a backbone "
                         "that reads pixels, cnn[=PATH] or onnx=FILE")
    backend = make_backend(args.backend)
    dome = from_spec("hd", None)
    with tqdm(total=len(fit_detector.FIT_SCENES) * args.seeds * args.ticks * 2 * dome.size, desc="views",
              file=sys.stderr, disable=args.quiet or None) as bar:
        config, report = fit_detector.run(backend, dome, seeds=args.seeds, ticks=args.ticks,
                                          progress=lambda done, total: bar.update(done - bar.n))
    fit_detector.write(args.out, config, report, {"backend": args.backend, "command": command_line()})
    DetectorConfig.fitted(args.out)  # what was written loads
    if args.json:
        print(json.dumps({"config": config.as_dict(), **{k: report[k] for k in ("views", "people", "seconds",
                                                                                "persistence")}}))
    else:
        print(f"fitted to {report['views']} views ({report['people']} people) in {report['seconds']:.0f} s: visible "
              f"joints {config.visible_sigma_px} px sigma, {config.outlier_prob:.1%} confident mistakes, mistakes held "
              f"{config.error_hold_px:g} px; wrote {args.out} and its .csv and .png")
    return 0


def _cmd_render_panoptic(args):
    from tqdm import tqdm

    from .dome import DEFAULT_CALIBRATION, load_panoptic
    from .world.people import PANOPTIC_FPS
    from .world.scenes import make_people
    from .world.video import write_panoptic

    if not args.seconds > 0:
        raise InputError(f"--seconds {args.seconds}: expected a duration above 0")
    out = Path(args.out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"--out {out}: expected a new or empty folder")
    check_writable("--out", str(out / "x") if out.exists() else str(out))
    calibration = args.calibration or DEFAULT_CALIBRATION
    dome = load_panoptic(calibration, "hd")
    people = make_people(args.scene, int(round(args.seconds * PANOPTIC_FPS)), PANOPTIC_FPS, args.people, args.seed)
    size = tuple(int(x) for x in args.image_size.lower().split("x"))
    with tqdm(total=dome.size, desc="cameras", file=sys.stderr, disable=args.quiet or None) as bar:
        write_panoptic(out, calibration, dome, people, args.seed, size, bar)
    print(f"wrote {out}: {dome.size} HD videos of {people.frames} frames ({args.seconds:g} s at 29.97 fps), "
          f"{people.joints_cm.shape[1]} people's 3D poses; run it with --scene panoptic-video:{out}")
    return 0


def _cmd_report(args):
    from tqdm import tqdm

    from . import report
    from .train.args import command_line

    check_writable("--out", args.out)  # after half an hour of evaluation, not to be lost
    with tqdm(desc="episodes", file=sys.stderr, disable=args.quiet or None) as bar:
        if args.drones:
            report.update_drones(args.out, args.models, args.frames, args.seeds, args.jobs, bar)
        else:
            report.build(args.models, args.out, args.plots, args.cameras, args.frames, args.seeds,
                         args.jobs, bar, command_line(), args.sweep)
    print(open(args.out).read())
    return 0


def stack_options(args):
    """The StackOptions of `maopose up`'s (and `maopose bench`'s) flags."""
    from .stack import StackOptions
    from .world.detector import DetectorConfig

    DetectorConfig.from_overrides(args.detector)  # a bad --detector fails here, not in every service
    hand_laid = args.cameras_per_backbone != 1 or args.agents_per_process != 1 or args.onboard_backbone
    if args.layout and hand_laid:
        raise InputError(f"--layout {args.layout}: leave out --cameras-per-backbone, --agents-per-process and "
                         "--onboard-backbone, which lay the processes out by hand")
    args.scene = args.scene or ("street" if args.world == "drones" else "mafia")  # and for the benchmarks
    values = {f.name: getattr(args, f.name) for f in fields(StackOptions) if hasattr(args, f.name)}
    values["layout"] = args.layout or ("custom" if hand_laid else "auto")
    return StackOptions(**values)


def summary_line(summary):
    """The line `maopose up` ends with."""
    lat = summary["latency_ms"]["capture_to_commit"]
    mpjpe = summary["mpjpe_mm"] if summary["mpjpe_mm"] is None else round(summary["mpjpe_mm"], 2)
    # said only when it happened: the MPJPE of fewer ticks than ran, views that fusion went without,
    # a stage that went quiet, a service restarted
    scored = f" over {summary['mpjpe_ticks']} of {summary['ticks']} ticks" \
        if summary["mpjpe_ticks"] < summary["ticks"] else ""
    late = f"; late views {summary['late_messages']:.0f}" if summary["late_messages"] else ""
    down = "".join(f"; {name} down {o['count']}x, {o['total_s']:.1f} s" + (" (still)" if o["open"] else "")
                   for name, o in summary.get("outages", {}).items())
    restarts = "".join(f"; {name} restarted {n}x" for name, n in summary.get("restarts", {}).items())
    drones = ""
    if summary.get("target_mpjpe_mm") is not None:
        drones = (f"; target MPJPE {summary['target_mpjpe_mm']:.2f} mm over {summary['target_mpjpe_ticks']} ticks, "
                  f"success {summary['success_rate']:.2f}; collisions {summary['collisions_per_1000_drone_ticks']:.2f} "
                  "per 1,000 drone-ticks")
    return (f"{summary['ticks']} ticks at {summary['rate_hz']:.2f} Hz; capture->commit p50 {lat['p50']:.2f} ms "
            f"p99 {lat['p99']:.2f} ms; deadline misses {summary['deadline_misses']}; fallbacks {summary['fallbacks']}; "
            f"MPJPE {mpjpe} mm{scored}{drones}; CamDist {summary['camdist_cm']:.1f} cm; "
            f"bad messages {summary['bad_messages']:.0f}{late}{down}{restarts}")


def _cmd_up(args):
    from . import stack
    from .plumbing.bus import stop_event

    options = stack_options(args)
    check_writable("--summary-json", args.summary_json)
    studio = None
    if args.view:  # the live view, in Foxglove Studio served from here
        from .record.studio import StudioServer
        options.live = True
        studio = StudioServer(port=args.view_port, live_url=f"ws://127.0.0.1:{options.live_port}")
    if args.parity:
        if not args.frames:
            raise InputError("--parity needs --frames N (the in-process run plays the same frames)")
        # every agent must plan every tick for the paths to match: deadlines far past any delay
        options.ready_deadline_ms = options.plan_deadline_ms = options.fusion_deadline_ms = 5000.0
    stop = stop_event()
    tty = sys.stderr.isatty()

    def status(line):
        if not args.quiet:
            sys.stderr.write(("\r" + line + "  ") if tty else line + "\n")
            sys.stderr.flush()

    def notice(line):  # a line of its own, whatever the status line shows
        sys.stderr.write(("\r" + line + " " * 40 + "\n") if tty else line + "\n")
        sys.stderr.flush()

    def started(running, monitor):
        if not args.quiet:
            if running.policy.startswith("maopose="):
                sys.stderr.write(stack.layout_line(options) + "\n")
            sys.stderr.write(f"policy {running.policy}; bus {running.endpoint}; logs {running.log_dir}\n")
            sys.stderr.write("metrics: " + "  ".join(f"{n} :{p}" for n, p in running.metrics.items()) + "\n")
            if options.record:
                sys.stderr.write(f"recording to {options.record} (then: maopose inspect {options.record}, "
                                 f"maopose view {options.record})\n")
            if options.live:
                sys.stderr.write(f"live Foxglove view: ws://127.0.0.1:{options.live_port} (Foxglove: Open connection "
                                 f"-> Foxglove WebSocket; or maopose view --live ws://127.0.0.1:{options.live_port})\n")
            if studio:
                sys.stderr.write(f"Foxglove Studio on the live view: {studio.url()}\n")

    with studio or contextlib.nullcontext():
        summary, _ = stack.run(options, status, stop, started, notice)
    if tty and not args.quiet:
        sys.stderr.write("\n")
    if args.parity:
        summary["parity"] = stack.check_parity(options, summary)
    print(summary_line(summary))
    if args.summary_json:
        stack.write_json(args.summary_json, summary)
    if args.parity:
        p = summary["parity"]
        ok = p["paths_equal"] and p["max_abs_mpjpe_diff_mm"] <= 1e-6
        print(f"parity with maopose eval over {p['frames']} frames: camera paths "
              f"{'identical' if p['paths_equal'] else 'DIFFER'}, max |MPJPE difference| "
              f"{p['max_abs_mpjpe_diff_mm']:.3g} mm -> {'OK' if ok else 'FAILED'}")
        return 0 if ok else 1
    return 0


def _add_stack_args(p):
    """`maopose up`'s and `maopose bench`'s flags: the scene's, then one per StackOptions field, its
    docstring the help."""
    from .stack import CHOICES, StackOptions
    from .train.args import field_help

    add_scene_flags(p)
    p.set_defaults(scene=env("SCENE"))   # mafia, or street for --world drones (stack_options)
    helps = field_help(StackOptions)
    for f in fields(StackOptions):
        if f.name not in helps:  # the scene's flags, and the prefix (no flag)
            continue
        flag, default = "--" + f.name.replace("_", "-"), None if f.default is MISSING else f.default
        kwargs = {"help": " ".join(helps[f.name].split())}
        if f.name == "layout":
            default = None  # auto, unless the processes are laid out by hand (stack_options)
        if f.name == "metrics_host":
            default = env("METRICS_HOST", default)
        if f.type is bool:
            p.add_argument(flag, action="store_true", **kwargs)
            continue
        p.add_argument(flag, type=f.type, default=default, choices=CHOICES.get(f.name), **kwargs)


def _cmd_bench(args):
    from . import bench

    if args.repeats < 1:
        raise InputError(f"--repeats {args.repeats}: expected at least 1")
    if args.minutes is not None and not args.minutes > 0:
        raise InputError(f"--minutes {args.minutes}: expected a duration above 0")
    check_writable("--out", args.out)
    args.stack_options = stack_options(args)  # the pipeline and faults benchmarks run `maopose up`'s stack
    result = bench.run(args.what, args)
    text = json.dumps(result, indent=2)
    if args.json:
        print(text)
    else:
        print(bench.describe(args.what, result))
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0


def _cmd_inspect(args):
    from .record.inspect import format_summary, inspect_session

    check_writable("--render", args.render)
    summary = inspect_session(args.file)
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    if args.render:
        from .record.render import render_session
        tick = render_session(args.file, args.render, args.tick)
        sys.stderr.write(f"drew tick {tick} to {args.render}\n")
    return 0


def _cmd_replay(args):
    from .record import replay

    if args.fusion_only:
        result = replay.fusion_only(args.file)
        if args.json:
            print(json.dumps(result))
        else:
            print(f"fusion on the recorded 2D poses of {result['ticks']} ticks: max |difference| from the "
                  f"recorded 3D poses {result['max_abs_diff_mm']:.3g} mm")
        return 0
    from .plumbing.bus import Bus, stop_event

    _, meta = replay.read_whole(args.file, lambda m: False)  # a bad file fails before the bus opens
    stop = stop_event()
    bus = Bus("replay", 0, args, tx_queue=16, block=True)  # a replay loses nothing
    try:
        result = replay.publish(args.file, meta, bus, args.speed, args.as_fast_as_possible, stop,
                                prefix=args.prefix)
    finally:
        bus.close()
    print(json.dumps(result) if args.json else
          f"replayed {result['messages']} messages ({result['recorded_s']:.1f} s recorded) in {result['wall_s']:.1f} s")
    return 0


def _cmd_view(args):
    from .plumbing.bus import stop_event
    from .record.inspect import inspect_session
    from .record.studio import StudioServer, disagreements, open_in_studio

    if (args.file is None) == (args.live is None):
        raise InputError("view: expected a session file or --live ws://HOST:PORT, one of the two")
    check_writable("--png", args.png)
    summary, time_ns = None, None
    if args.live:
        if not args.live.startswith(("ws://", "wss://")) or args.at is not None:
            raise InputError(f"--live {args.live}: expected a Foxglove WebSocket URL, ws://HOST:PORT, and no --at")
        server = StudioServer(port=args.port, host=args.host, live_url=args.live)
    else:
        summary = inspect_session(args.file, truncated_ok=True)  # a bad file fails before anything is served
        if "truncated" in summary:  # a killed recorder's file: the app reads its complete chunks
            sys.stderr.write(f"maopose: warning: {summary['truncated']}; Foxglove Studio shows those\n")
        if args.at is not None and not 0.0 <= args.at <= summary["duration_s"]:
            raise InputError(f"--at {args.at}: expected seconds into the session, 0 to {summary['duration_s']:.1f}")
        time_ns = None if args.at is None else summary["start_ns"] + int(args.at * 1e9)
        server = StudioServer(args.file, args.port, args.host)
    with server:
        if not args.png:
            print(f"Foxglove Studio on {server.source}: {server.url()}\n(Ctrl-C to stop)", flush=True)
            stop_event().wait()
            return 0
        shown = open_in_studio(server, args.png, time_ns, wait_for="/pose3d" if args.live else None)
    found = disagreements(summary, shown)
    if args.json:
        print(json.dumps({**shown, "png": args.png, "disagreements": found}))
    else:
        print(f"Foxglove Studio drew {server.source} to {args.png}: {len(shown['topics'])} topics listed, "
              f"{len(shown['problems'])} problems, {100 * shown['drawn_fraction']:.1f}% of the 3D panel drawn")
        for line in found:
            print(f"  disagrees: {line}")
    return 1 if found else 0


def _cmd_refine(args):
    from .dynamics.run import refine
    result = refine(args.session, args.eval, args.seed, args.policy, args.cameras, args.person, args.seconds,
                    args.out, args.steps, args.contacts, args.quiet, args.unseen, not args.no_objects, args.seat)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        ratios = ", ".join(f"{k} {result[k]:.3g}" for k in ("foot_skate_ratio", "jerk_ratio", "mpjpe_ratio",
                                                             "gap_mpjpe_ratio_vs_interpolation", "contact_f1")
                           if result.get(k) is not None)
        print(f"refined person {result['person']}: {result['windows']} windows, {result['converged_windows']} "
              f"converged, no fall in {result['no_fall_fraction']:.0%}; {ratios}; penetration "
              f"{result['penetration_cm']:.2f} cm; {result['seconds']:.0f} s" + (f"; wrote {args.out}" if args.out else ""))
    return 0


def _cmd_train_contacts(args):
    from .dynamics.run import train_contacts
    result = train_contacts(args.out, seeds=range(args.seeds), epochs=args.epochs)
    print(json.dumps(result, indent=2))
    return 0


def build_parser():
    parser = _Parser(prog="maopose", description="Active multi-camera 3D human pose estimation (MAO-Pose).")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("eval", help="policies x camera counts x seeds on a scene -> MPJPE / CamDist tables")
    add_scene_flags(p)
    p.add_argument("--cameras", type=int, nargs="+", default=[5])
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--seed-base", type=int, default=0, help="seeds used are N, N+1, ...")
    p.add_argument("--policy", action="append",
                   help="random | anglespread | greedy | greedy-expected | greedy-lagged | fixed | best-static | "
                        "fixed=V,V,... (a given rig's viewpoints) | maopose=PATH | actor=PATH (repeatable)")
    p.add_argument("--triangulation", choices=TRIANGULATION_METHODS, default="dlt")
    p.add_argument("--backend", default="sim", help="the 2D backbone: sim (the detector model) | cnn[=PATH] | "
                   "onnx=FILE (on rendered images, or a panoptic-video scene's recorded ones)")
    p.set_defaults(scene=env("SCENE"))   # mafia, or street for --world drones
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes")
    p.add_argument("--json"), p.add_argument("--markdown"), p.add_argument("--plot")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_eval)

    from .train.args import Args, BackboneArgs

    p = sub.add_parser("train", help="train MAO-Pose camera agents (REINFORCE) -> checkpoint")
    _add_dataclass_args(p, Args, out_help="checkpoint path (default: models/<variant>-<N>cam.pt)")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("train-backbone", help="train a small Lightweight OpenPose on rendered photographs -> "
                       "models/backbone-<name>.pt")
    _add_dataclass_args(p, BackboneArgs)
    p.set_defaults(func=_cmd_train_backbone)

    p = sub.add_parser("export-backbone", help="a CNN backbone checkpoint as an ONNX graph (--backend onnx=FILE)")
    p.add_argument("--onnx", required=True, metavar="FILE", help="the ONNX file to write")
    p.add_argument("--checkpoint", default=None, help="a maopose train-backbone checkpoint or the published "
                   "checkpoint_iter_370000.pth (default: the shipped models/backbone-small.pt)")
    p.set_defaults(func=_cmd_export_backbone)

    p = sub.add_parser("certs", help="a CA and a TLS certificate for every service, the router and a read-only "
                       "dashboard (for maopose up --secure DIR)")
    p.add_argument("dir", metavar="DIR", help="the folder to write (new or empty)")
    p.add_argument("--cameras", type=int, default=5, help="the rig's cameras: one backbone, agent and camera "
                   "certificate each")
    p.add_argument("--host", action="append", default=[], help="another name or address the router is reached "
                   "at (repeatable; localhost and 127.0.0.1 always)")
    p.set_defaults(func=_cmd_certs)

    p = sub.add_parser("fit-detector", help="fit the sim detector to a 2D backbone's errors on rendered views -> "
                       "models/detector-fitted.json (the default detector) and its table and plot")
    p.add_argument("--backend", default="cnn", help="the backbone fitted to: cnn[=PATH] | onnx=FILE")
    p.add_argument("--seeds", type=int, default=2, help="scene seeds per scene (the backbone's training seeds)")
    p.add_argument("--ticks", type=int, default=4, help="pairs of consecutive ticks per scene and seed")
    p.add_argument("--out", default="models/detector-fitted.json")
    p.add_argument("--json", action="store_true", help="print the fitted config and figures as JSON")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_fit_detector)

    p = sub.add_parser("render-panoptic", help="a Panoptic sequence folder of rendered HD video and its 3D poses "
                       "(for --scene panoptic-video:DIR)")
    p.add_argument("--calibration", default=None, help="Panoptic calibration_<seq>.json (default: the shipped one)")
    p.add_argument("--scene", default="mafia", help=SCENE_HELP)
    p.add_argument("--people", type=int, default=None, help="override the scene's number of people")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--image-size", default="456x256", help="the videos' WxH in px")
    p.add_argument("--out", required=True, help="the folder to write (new or empty)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_render_panoptic)

    p = sub.add_parser("report", help="RESULTS.md: Tables 3, 4, 5 analogues for baselines and shipped checkpoints")
    p.add_argument("--models", default="models")
    p.add_argument("--out", default="RESULTS.md")
    p.add_argument("--plots", default="docs/results")
    p.add_argument("--cameras", type=int, default=5)
    p.add_argument("--sweep", type=int, nargs="*", default=None,
                   help="camera counts for the by-count table (default: every count with a maopose-<N>cam.pt)")
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    p.add_argument("--drones", action="store_true",
                   help="only the drones' table (every maopose-drones-<N>cam.pt and the drone baselines), rewritten in "
                        "place in --out, the rest of it kept")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_report)

    p = sub.add_parser("up", help="the whole stack as local processes on loopback zenoh, with a live status line")
    _add_stack_args(p)
    p.add_argument("--summary-json", help="write the run's summary here")
    p.add_argument("--parity", action="store_true",
                   help="after the run, play the same frames in process and compare paths and MPJPE")
    p.add_argument("--view", action="store_true", help="--live, and Foxglove Studio on it served from here "
                   "(open the URL it prints in a browser; needs `make studio`)")
    p.add_argument("--view-port", type=int, default=8123, help="the port --view serves Foxglove Studio on")
    p.add_argument("--quiet", action="store_true", help="no status line")
    p.set_defaults(func=_cmd_up)

    p = sub.add_parser("inspect", help="an MCAP session: channels, message counts, duration, whole ticks, MPJPE")
    p.add_argument("file")
    p.add_argument("--json", action="store_true")
    p.add_argument("--render", metavar="PNG", help="also draw one tick (3D) and MPJPE over the session")
    p.add_argument("--tick", type=int, default=None, help="the tick --render draws (default: the middle one)")
    p.set_defaults(func=_cmd_inspect)

    p = sub.add_parser("view", help="an MCAP session, or a live run, in Foxglove Studio served on this machine")
    p.add_argument("file", nargs="?", help="the session (.mcap)")
    p.add_argument("--live", metavar="URL", help="a live run's Foxglove WebSocket instead (maopose up --live: "
                   "ws://127.0.0.1:8765)")
    p.add_argument("--port", type=int, default=8123, help="serve on this port (0: any free one)")
    p.add_argument("--host", default="127.0.0.1", help="serve on this address (0.0.0.0: every interface, for a "
                   "browser on another machine; the live URL must then be one that browser reaches too)")
    p.add_argument("--png", metavar="PNG", help="open it in headless Chromium, save what the app shows, and check "
                   "it against the file (exit 1 where they disagree, or where the app reports a problem)")
    p.add_argument("--at", type=float, default=None, metavar="S", help="seconds into the session to show")
    p.add_argument("--json", action="store_true", help="with --png: what the app listed, as JSON")
    p.set_defaults(func=_cmd_view)

    p = sub.add_parser("replay", help="publish an MCAP session back onto zenoh, or re-run fusion on it")
    p.add_argument("file")
    p.add_argument("--speed", type=float, default=1.0, help="play this many times faster than recorded")
    p.add_argument("--as-fast-as-possible", action="store_true", help="no waiting between messages")
    p.add_argument("--fusion-only", action="store_true",
                   help="no bus: fuse the recorded 2D poses again and compare with the recorded 3D poses")
    p.add_argument("--json", action="store_true")
    from .plumbing.bus import add_bus_args
    add_bus_args(p)  # --prefix: the prefix published under (the recorded one is replaced)
    p.set_defaults(func=_cmd_replay)

    p = sub.add_parser("refine", help="physically plausible motion of one person from captured 3D poses: contacts, "
                       "a MuJoCo character, PPO tracking policies over short windows -> REFINED.mcap")
    p.add_argument("session", nargs="?", help="SESSION.mcap (a recorded session with 3D poses)")
    p.add_argument("--eval", metavar="SCENE", help="refine a run of the pipeline in this process instead, as "
                   "maopose eval runs it (procedural scenes: scored against the world's truth)")
    p.add_argument("--seed", type=int, default=2000, help="--eval: the scene's seed (2000 on: held out)")
    p.add_argument("--policy", help="--eval: the camera policy (default: the shipped maopose-<N>cam.pt)")
    p.add_argument("--cameras", type=int, default=5, help="--eval: how many cameras")
    p.add_argument("--person", type=int, help="the person's 3D pose id (default: the first)")
    p.add_argument("--seconds", metavar="A:B", help="the part of the session to refine (default: all; --eval 0:4)")
    p.add_argument("--unseen", metavar="A:B", help="take the person out of sight for A:B seconds of the clip (the "
                   "estimate carried, as fusion does), to measure how the gap is filled")
    p.add_argument("--out", metavar="REFINED.mcap", help="write the refined skeleton beside the raw one")
    p.add_argument("--steps", type=int, default=40_000, help="PPO control steps per window (0: one update)")
    p.add_argument("--contacts", choices=("learned", "rule"), default="learned",
                   help="contact estimation: models/contacts.pt, or the height/speed rule")
    p.add_argument("--no-objects", action="store_true",
                   help="no scene objects: a person who sits is held up by the root assist alone, not by a fitted "
                        "seat")
    p.add_argument("--seat", choices=("fitted", "estimate"), default="fitted",
                   help="the seat a sitter's motion is played on: the one scene fitting chose by the windows' "
                        "values, or the first estimate under the pelvis (both are in the figures)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_refine)

    p = sub.add_parser("train-contacts", help="train the end-effector contact classifier on simulated runs -> "
                       "models/contacts.pt and its card")
    p.add_argument("--out", default=str(Path(__file__).resolve().parents[2] / "models" / "contacts.pt"))
    p.add_argument("--seeds", type=int, default=6, help="training seeds 0..N-1 of each scene")
    p.add_argument("--epochs", type=int, default=20, help="passes over the examples (minibatches of 4,096)")
    p.set_defaults(func=_cmd_train_contacts)

    p = sub.add_parser("bench", help="benchmarks: fusion | env | reward | consensus | bus | pipeline | host | "
                       "faults | fuzz | soak | render | backbone")
    p.add_argument("what", choices=("fusion", "env", "reward", "consensus", "bus", "pipeline", "host", "faults",
                                    "fuzz", "soak", "render", "backbone"))
    p.add_argument("--minutes", type=float, default=None, help="soak: how long the stack runs (30 by default)")
    p.add_argument("--n", type=int, default=10000, help="fuzz: bad messages per message kind")
    p.add_argument("--seed-base", type=int, default=0, help="backbone: the held-out scenes' seed")
    p.add_argument("--json", action="store_true", help="print the JSON result")
    p.add_argument("--out", help="also write the JSON here")
    p.add_argument("--repeats", type=int, default=300)
    _add_stack_args(p)
    p.set_defaults(func=_cmd_bench, seconds=None)
    return parser


def main(argv=None):
    args = None
    try:  # the parser too: a flag's default may come from a bad MAOPOSE_* variable
        args = build_parser().parse_args(argv)
        return args.func(args)
    except InputError as exc:
        sys.stderr.write(f"maopose: error: {exc}\n")
        return 2
    except ServiceFailed as exc:  # the run stopped: a service could not be kept up
        sys.stderr.write(f"maopose: error: {exc}\n")
        return 1
    except ModuleNotFoundError as exc:
        if exc.name == "mujoco":   # the physics of maopose refine
            sys.stderr.write("maopose: error: maopose refine needs MuJoCo, which is not installed: "
                             "pip install 'maopose[dynamics]' (mujoco==4.0.0)\n")
            return 2
        if exc.name != "torch":
            raise
        # the stack and evaluation run without it; training, ACTOR and the torch benchmarks do not
        command = f"maopose {args.command}" if args else "maopose"
        sys.stderr.write(f"maopose: error: {command} needs PyTorch, which is not installed: "
                         "pip install 'maopose[train]' (torch==2.13.0)\n")
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
