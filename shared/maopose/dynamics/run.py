"""`maopose refine` and `maopose train-contacts` as library calls: the command line parses, these run."""

import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .. import dome as dome_mod
from ..errors import InputError
from ..stack.options import default_policy
from .clips import eval_clip, eval_clips, seconds_span, session_clip
from .contacts import (DEFAULT_MODEL, LOW_PERCENTILE, WINDOW, learned_contacts, load_classifier, rule_contacts,
                       save_classifier, scores, train_classifier)
from .output import write_refined
from .ppo import PPOArgs
from .reference import control_times, fill_gaps
from .refine import figures, refine_clip, windows_of

CONTACT_SCENES = ("mafia", "ultimatum", "walk", "mingle", "haggling")


def refine(source=None, scene=None, seed=2000, policy=None, cameras=5, person=None, seconds=None, out=None,
           steps=PPOArgs.steps, contact_model="learned", quiet=False, unseen=None, objects=True, seat="fitted"):
    """Refine one person of a session file (`source`) or of an in-process run of `scene`; write
    `out` if given; `unseen` ("A:B" seconds into the clip) takes the person out of sight there, as
    fusion would have carried them, to measure gap filling. Returns the figures, with the
    per-window report under "window_report"."""
    if (source is None) == (scene is None):
        raise InputError("maopose refine: give a SESSION.mcap or --eval SCENE (one of them)")
    if steps < 0:
        raise InputError(f"--steps {steps}: expected a PPO budget of 0 or more control steps per window")
    if unseen is not None:
        seconds_span(unseen, "--unseen", "1.5:2.1")     # checked before the work, used once the clip is in
    classifier = None   # the height/speed rule
    if contact_model == "learned":   # said before any work: missing, or one of other inputs
        if not DEFAULT_MODEL.is_file():
            raise InputError(f"{DEFAULT_MODEL}: no contact classifier; run maopose train-contacts, or --contacts rule")
        try:
            classifier = load_classifier()
        except ValueError as exc:
            raise InputError(str(exc)) from None
    if source is not None:
        clip = session_clip(source, person, seconds)
    else:
        policy = policy or default_policy(cameras, dome_mod.from_spec("hd"))
        clip = eval_clip(scene, seed, seconds or "0:4", person or 0, cameras, policy)
    if unseen is not None:
        hide(clip, unseen)
    args = PPOArgs(steps=steps)
    n_windows = len(windows_of(len(control_times(len(clip.raw_cm), clip.fps))))
    updates = max(1, steps // (args.rollout * args.envs)) * args.rollout * args.envs
    with tqdm(total=n_windows * updates, unit="step", desc=f"refine person {clip.person}", disable=quiet) as bar:
        try:
            refined = refine_clip(clip, args, classifier, bar.update, objects, seat)
        except ValueError as exc:     # a joint never seen, a clip shorter than a window
            raise InputError(f"person {clip.person} of {clip.about.get('source')}: {exc}; nothing to refine "
                             "from") from None
    result = figures(clip, refined)
    result.update({"person": clip.person, "source": clip.about, "steps_per_window": steps,
                   "contact_model": contact_model, "scene_objects": objects, "window_report": refined.windows})
    if out:
        from ..record.session import session_dome
        meta = {"scene": clip.about.get("scene") or "", "seed": clip.about.get("seed", ""), "fps": clip.fps,
                "dome": "hd", "world": "dome", "drones": ""}
        write_refined(out, clip, refined, result, meta, session_dome(meta))
    return result


def hide(clip, unseen):
    """The person of `clip` unseen for "A:B" seconds of it: no joint triangulated there, the last
    estimate carried through, as fusion's memory does."""
    a, b = (int(round(v * clip.fps)) for v in seconds_span(unseen, "--unseen", "1.5:2.1"))
    if not 0 < a < b < len(clip.raw_cm):
        raise InputError(f"--unseen {unseen}: expected a span inside the clip's 0:{clip.seconds:g} s, after its "
                         "first frame and before its last")
    clip.fresh[a:b] = False
    clip.raw_cm[a:b] = clip.raw_cm[a - 1]
    clip.about["unseen"] = unseen


def contact_examples(scenes, seeds, frames, cameras=5, policy="fixed"):
    """[(filled estimate (T, J, 3), fps, true contacts (T, 4))] of every person of each run."""
    out = []
    for scene in scenes:
        for seed in seeds:
            for clip in eval_clips(scene, seed, f"0:{frames / 10.0:g}", cameras, policy):
                seen = np.where(clip.fresh[..., None], clip.raw_cm, np.nan)
                try:
                    filled, _ = fill_gaps(seen)
                except ValueError:
                    continue      # a person some joint of whom was never seen
                out.append((filled, clip.fps, clip.contacts))
    return out


def train_contacts(out, seeds=range(0, 6), held_out=range(2000, 2003), frames=200, epochs=20):
    """Train the contact classifier on runs of CONTACT_SCENES at `seeds`, each under the fixed rig and
    under the shipped MAO-Pose agents (their estimates err differently: trained on the rig's alone,
    F1 0.930 on the rig's held-out estimates but 0.905 on the agents'), score it and the rule on
    `held_out` seeds, save it to `out` with a card beside it. Returns the scores."""
    policies = ("fixed", default_policy(5, dome_mod.from_spec("hd")))
    train = [e for policy in policies for e in contact_examples(CONTACT_SCENES, list(seeds), frames, policy=policy)]
    test = [e for policy in policies for e in contact_examples(CONTACT_SCENES, list(held_out), frames, policy=policy)]
    net = train_classifier(train, epochs)
    truth = np.concatenate([c for _, _, c in test])
    learned = np.concatenate([learned_contacts(j, fps, net) for j, fps, _ in test])
    rule = np.concatenate([rule_contacts(j, fps) for j, fps, _ in test])
    result = {"learned": scores(learned, truth), "rule": scores(rule, truth),
              "train_frames": int(sum(len(c) for _, _, c in train)), "test_frames": int(len(truth)),
              "scenes": list(CONTACT_SCENES), "seeds": list(seeds), "held_out": list(held_out),
              "policies": [p.split("=")[0] + (f" ({Path(p.split('=', 1)[1]).name})" if "=" in p else "") for p in policies]}
    save_classifier(net, out, json.dumps(result))
    Path(out).with_suffix(".md").write_text(_card(result))
    return result


def _card(r):
    rows = "\n".join(f"| {name} | {r[name]['precision']:.3f} | {r[name]['recall']:.3f} | {r[name]['f1']:.3f} |"
                     for name in ("learned", "rule"))
    return (f"# contacts.pt: end-effector contact from 3D poses\n\n"
            f"A two-layer MLP (64 tanh units) over each end effector's height, floor speed and vertical speed, "
            f"the other foot's (or hand's), its height above that one and above its own low in the sequence "
            f"(its {LOW_PERCENTILE}th percentile), and the pelvis's floor speed and height, "
            f"in a window of ±{WINDOW} frames at 10 Hz, trained on the fused estimates of runs of "
            f"{', '.join(r['scenes'])} (5 cameras, each run under {' and under '.join(r['policies'])}, seeds "
            f"{r['seeds'][0]}–{r['seeds'][-1]}, "
            f"{r['train_frames']} person-frames) against the world's true contacts. Held-out seeds "
            f"{r['held_out'][0]}–{r['held_out'][-1]} ({r['test_frames']} person-frames), all four end effectors:\n\n"
            f"| model | precision | recall | F1 |\n|---|---|---|---|\n{rows}\n\n"
            f"`rule`: height under 6 cm above a contact's and floor speed under 30 cm/s. Made by "
            f"`maopose train-contacts`.\n")
