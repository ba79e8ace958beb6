"""`fvla analyze views POLICY_DIR [POLICY_DIR ...]`: does a policy act on what it sees, or on its proprio alone?

A policy can fit its demonstrations from the proprioception (joint positions and velocities say where the arm is
in a smooth planned motion) and never learn to look; held-out L1 then looks fine while the closed loop drifts past
the object. This command measures it offline, on the held-out episodes of the policy's store (its run's
``split.json``): at window starts every ``--stride`` frames with ``--execute`` actions left, the L1 in env units
between the first ``--execute`` predicted actions and the stored ones, through the env-facing
:class:`~fvla_rl.models.policy.FutureVLAPolicy` (normaliser included), three times:

* ``own``: the window's own views and proprio;
* ``swapped_views``: the views of the same frame index of another held-out episode of the same task (clamped to
  its length), its own proprio: a policy that looks gets worse;
* ``swapped_proprio``: its own views with the other episode's proprio.
* ``swapped_goal``: its own views and proprio but the other episode's goal (the proprio's ``goal_pos`` slot, where the
  store records one: PickCube's goal no camera shows), over the windows whose two goals differ (``goal_windows``);
  near 1 means the policy does not read where to take the object.

The ratios ``swapped / own`` are the reading: near 1 for views means the views are ignored. A flow head samples
with a fixed seed. Writes ``views.json`` under ``--out`` (default: beside nothing, only printed) and prints a table.

Run::

    fvla analyze views runs/pipeline/reference/cnn/model runs/pipeline/align/jvpm/model --labels reference,w/JVPM
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import torch

from fvla_rl import keys
from fvla_rl.analysis.loading import AnalysisError, held_out_episodes, read_json, run_dir_of
from fvla_rl.atomic import atomic_write_json
from fvla_rl.data.store import EpisodeStore, StoreError
from fvla_rl.models.checkpoint import CheckpointError

VARIANTS = ("own", "swapped_views", "swapped_proprio")


def view_reliance(policy, store: EpisodeStore, episodes: list[int], stride: int, execute: int) -> dict:
    """Mean L1 (env units) of the first ``execute`` actions per variant (module docstring) and the windows used."""
    from tensordict import TensorDict

    eps = {e: store.episode(e) for e in episodes}
    task_of = {e: int(ep[keys.TASK_ID][0]) for e, ep in eps.items()}
    errors = {v: [] for v in VARIANTS}
    goal = (store.meta.proprio_fields or {}).get("goal_pos")  # [start, end) in the proprio; None: no goal recorded
    goal_errors = {"own": [], "swapped_goal": []}  # the windows whose two goals differ
    for e, ep in eps.items():
        others = [o for o in episodes if o != e and task_of[o] == task_of[e]]
        if not others:
            continue
        other = eps[others[0]]
        instruction = store.meta.instructions.get(store.meta.tasks[task_of[e]], store.meta.tasks[task_of[e]])
        length, other_len = int(ep.batch_size[0]), int(other.batch_size[0])
        for t in range(0, length - execute + 1, stride):
            u = min(t, other_len - 1)
            target = ep[keys.ACTION][t : t + execute]
            inputs = {
                "own": (ep[keys.PIXELS][t], ep[keys.PROPRIO][t]),
                "swapped_views": (other[keys.PIXELS][u], ep[keys.PROPRIO][t]),
                "swapped_proprio": (ep[keys.PIXELS][t], other[keys.PROPRIO][u]),
            }
            if goal is not None and not torch.equal(
                ep[keys.PROPRIO][t, goal[0] : goal[1]], other[keys.PROPRIO][u, goal[0] : goal[1]]
            ):
                swapped = ep[keys.PROPRIO][t].clone()
                swapped[goal[0] : goal[1]] = other[keys.PROPRIO][u, goal[0] : goal[1]]
                inputs["swapped_goal"] = (ep[keys.PIXELS][t], swapped)
            window = {}
            for variant, (pixels, proprio) in inputs.items():
                td = TensorDict({keys.PIXELS: pixels, keys.PROPRIO: proprio}, [])
                td.set_non_tensor(keys.INSTRUCTION, instruction)
                chunk = policy(td)["vla_action", "chunk"]  # the env-facing output: the first `execute` steps
                window[variant] = float((chunk - target).abs().mean())
            for variant in VARIANTS:
                errors[variant].append(window[variant])
            if "swapped_goal" in window:
                goal_errors["own"].append(window["own"])
                goal_errors["swapped_goal"].append(window["swapped_goal"])
    if not errors["own"]:
        raise AnalysisError(
            f"no held-out episode of {store.path} has another of its task to swap with: views cannot be "
            "compared (train with a larger holdout_fraction, or pass more episodes)"
        )
    out = {v: sum(x) / len(x) for v, x in errors.items()}
    out["windows"] = len(errors["own"])
    out["views_ratio"] = out["swapped_views"] / out["own"]
    out["proprio_ratio"] = out["swapped_proprio"] / out["own"]
    out["goal_windows"] = len(goal_errors["own"])
    out["goal_ratio"] = (
        sum(goal_errors["swapped_goal"]) / sum(goal_errors["own"]) if goal_errors["own"] else None
    )  # None: no window with two different goals (no goal recorded, or a task without one)
    return out


def parse_args(argv):
    p = argparse.ArgumentParser(prog="fvla analyze views", description=__doc__.splitlines()[0])
    p.add_argument("policies", nargs="+", help="policy directories (a student's or a reference's model/)")
    p.add_argument("--store", help="the episode store (default: the one each policy's run trained on)")
    p.add_argument("--labels", help="comma-separated names, one per policy (default: the directories)")
    p.add_argument("--stride", type=int, default=4, help="window starts every N frames (default 4)")
    p.add_argument(
        "--execute",
        type=int,
        default=8,
        help="predicted actions compared per window, evaluate's execute_steps (default 8)",
    )
    p.add_argument("--seed", type=int, default=0, help="the flow head's sampling seed")
    p.add_argument(
        "--holdout-fraction", type=float, help="held-out episodes by split_episodes instead of the run's split.json"
    )
    p.add_argument("--out", help="directory for views.json")
    args = p.parse_args(argv)
    if args.stride < 1 or args.execute < 1:
        p.error("--stride and --execute must be >= 1")
    labels = args.labels.split(",") if args.labels else list(args.policies)
    if len(labels) != len(args.policies):
        p.error(f"--labels gives {len(labels)} names for {len(args.policies)} policies")
    return args, labels


def main(argv=None) -> int:
    from fvla_rl.models.policy import FutureVLAPolicy

    args, labels = parse_args(sys.argv[1:] if argv is None else argv)
    rows = {}
    try:
        for directory, label in zip(args.policies, labels):
            d = Path(directory)
            run = run_dir_of(d)
            store_path = args.store or (read_json(run / "config.json").get("store") if run else None)
            if not store_path:
                raise AnalysisError(f"{d} is not inside a training run that records its store: pass --store STORE")
            store = EpisodeStore.open(store_path)
            episodes, source = held_out_episodes(store, run, args.holdout_fraction)
            policy = FutureVLAPolicy.from_pretrained(
                d, execute_steps=args.execute, generator=torch.Generator().manual_seed(args.seed)
            )
            rows[label] = {
                "policy": str(d),
                "store": str(store_path),
                "split": source,
                **view_reliance(policy, store, episodes, args.stride, args.execute),
            }
            r = rows[label]
            print(
                f"{label}: L1 own {r['own']:.4f}, swapped views {r['swapped_views']:.4f} (x{r['views_ratio']:.2f}), "
                f"swapped proprio {r['swapped_proprio']:.4f} (x{r['proprio_ratio']:.2f}); {r['windows']} windows"
                + (f"; swapped goal x{r['goal_ratio']:.2f} on {r['goal_windows']}" if r["goal_ratio"] else ""),
                flush=True,
            )
    except (AnalysisError, CheckpointError, StoreError, FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(
            out / "views.json",
            {
                "command": "fvla analyze views " + " ".join(map(shlex.quote, argv or sys.argv[1:])),
                "stride": args.stride,
                "execute": args.execute,
                "policies": rows,
            },
        )
        print(f"wrote {out / 'views.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
