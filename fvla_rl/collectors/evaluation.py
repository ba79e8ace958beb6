"""Closed-loop evaluation of a saved policy directory on fixed seeds: the one code path of the `evaluate`
stage and of `align`'s periodic evaluation (``eval_every``).

    PolicyEvaluator(seeds={task: [seed, ...]}, resolution, workers, execute_steps, max_steps,
                    **store_render(store))
    evaluator(policy_dir) -> {"tasks": {task: {success_rate, ci95, episodes, successes, mean_length, runs}},
                              "overall": {...}, "seconds": s}

The worker pool starts on the first call and stays up until ``close()``: a training stage that evaluates
every N steps pays Ray's and the envs' start-up once (workers keep their envs and reload a policy
directory whose weights changed, :meth:`EpisodeWorker.evaluate`). A call leaves the caller's torch / numpy /
python RNG states and torch thread count as they were, so evaluating inside a training loop does not change
its losses (with ``workers=0`` the episodes run in the caller's process, single-threaded like a Ray worker).

Seed ranges: the training store's seeds (collect's, from 0), evaluate's test seeds from :data:`TEST_SEED`,
align's validation seeds (model selection) from :data:`VALIDATION_SEED`.

Render settings: the envs are built as the training store was rendered (:func:`store_render`: its lite wrist
camera and renderer), so the policy sees the scenes through the pixels it was trained on. A store rendered on a
GPU cannot be reproduced without CUDA: refused before any worker starts unless the caller's override allows it.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

from fvla_rl.envs.privileged import format_progress, summarize_progress
from fvla_rl.machine import machine_info

log = logging.getLogger(__name__)

TEST_SEED = 100_000  # evaluate's default first seed: the scenes success is reported on
VALIDATION_SEED = 200_000  # align's default first eval_seed: the scenes model_best is chosen on, never reported


DEMONSTRATOR = "demonstrator"  # evaluate's policy=demonstrator: the motion planner on the same seeds and limit


def demo_run(res, limit: int) -> dict:
    """One demonstrator episode as an evaluation run: success within ``limit`` env steps."""
    info = res.info
    success = bool(info.get("converted_success")) and 0 < info["length"] <= limit
    return {"seed": res.seed, "success": success, "length": info["length"] if success else limit, "ret": None}


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate (sensible at 0/n and n/n, unlike the normal approximation)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def fisher_exact(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided Fisher's exact p of two success counts (k1 of n1 against k2 of n2): the probability, with the
    margins fixed, of a table at most as likely as the observed one (the hypergeometric's, summed)."""
    k, n = k1 + k2, n1 + n2
    if not (0 <= k1 <= n1 and 0 <= k2 <= n2):
        raise ValueError(f"success counts must lie in [0, n]: got {k1}/{n1} and {k2}/{n2}")
    total = math.comb(n, k)
    probs = [math.comb(n1, a) * math.comb(n2, k - a) / total for a in range(max(0, k - n2), min(k, n1) + 1)]
    observed = math.comb(n1, k1) * math.comb(n2, k2) / total
    return min(1.0, sum(p for p in probs if p <= observed * (1 + 1e-7)))


def difference(before: dict, after: dict) -> dict:
    """``after`` against ``before``, two success cells (``successes``, ``episodes``): the change in points and
    Fisher's exact p."""
    (k1, n1), (k2, n2) = ((c["successes"], c["episodes"]) for c in (before, after))
    return {"points": 100 * (k2 / n2 - k1 / n1), "fisher_p": fisher_exact(k1, n1, k2, n2)}


def compare_results(before: dict, after: dict) -> dict:
    """Two evaluations of the same seeds (RL's before and after): per task and overall the success counts, the
    change in points and Fisher's exact p of the difference."""
    out = {}
    for name in [*after["tasks"], "overall"]:
        b = before["overall"] if name == "overall" else before["tasks"].get(name)
        a = after["overall"] if name == "overall" else after["tasks"][name]
        if b is None:
            continue
        out[name] = {
            "before": [b["successes"], b["episodes"]],
            "after": [a["successes"], a["episodes"]],
            **difference(b, a),
        }
    return out


def format_comparison(comparison: dict) -> str:
    return "\n".join(
        f"{name:<22}{c['before'][0]}/{c['before'][1]} -> {c['after'][0]}/{c['after'][1]}"
        f"  ({c['points']:+.0f} points, Fisher p = {c['fisher_p']:.3g})"
        for name, c in comparison.items()
    )


def summarize(episodes: list[dict]) -> dict:
    n, s = len(episodes), sum(e["success"] for e in episodes)
    lo, hi = wilson_interval(s, n)
    return {
        "episodes": n,
        "successes": s,
        "success_rate": s / n if n else 0.0,
        "ci95": [lo, hi],
        "mean_length": sum(e["length"] for e in episodes) / n if n else 0.0,
    }


def format_results(results: dict) -> str:
    lines = [f"{'task':<22}{'success':>9}{'95% CI':>16}{'episodes':>10}{'mean len':>10}{'limit':>7}"]
    for task, r in list(results["tasks"].items()) + [("overall", results["overall"])]:
        lo, hi = r["ci95"]
        limit = r.get("max_steps", "")
        lines.append(
            f"{task:<22}{r['success_rate']:>9.0%}{f'[{lo:.0%}, {hi:.0%}]':>16}"
            f"{r['episodes']:>10}{r['mean_length']:>10.1f}"
            f"{limit:>7}"
        )
    lines += [format_progress(task, r["progress"]) for task, r in results["tasks"].items() if r.get("progress")]
    return "\n".join(lines)


def format_table(rows: dict[str, dict]) -> str:
    """Several evaluations on the same seeds side by side: one row per policy (``{name: results}``), per task and
    overall the success rate with its 95% interval and the episode count, then the episode limit(s) it was measured
    at."""
    tasks = list(dict.fromkeys(t for r in rows.values() for t in r["tasks"]))

    def cell(r):
        if r is None:
            return "-"
        lo, hi = r["ci95"]
        return f"{r['success_rate']:.0%} [{lo:.0%}, {hi:.0%}] n={r['episodes']}"

    head = [f"{'policy':<24}" + "".join(f"{t:>26}" for t in tasks) + f"{'overall':>26}  limit"]
    lines = []
    for name, r in rows.items():
        limits = sorted({v for v in (r.get("max_steps") or {}).values()})
        lines.append(
            f"{name:<24}"
            + "".join(f"{cell(r['tasks'].get(t)):>26}" for t in tasks)
            + f"{cell(r['overall']):>26}  "
            + ("/".join(map(str, limits)) or "?")
        )
    return "\n".join(head + lines)


def seed_range(tasks: list[str], first: int, episodes_per_task: int) -> dict[str, list[int]]:
    """The seeds ``first .. first + episodes_per_task - 1`` of every task."""
    return {t: list(range(first, first + episodes_per_task)) for t in tasks}


def check_seeds_unused(store, seeds: dict[str, list[int]], fix: str) -> None:
    """Refuse evaluation seeds that the training ``store`` holds an episode of, for the same task: success on
    a scene the policy was trained on says little about held-out scenes. ``fix`` says how to choose others."""
    used = store.seeds_done()
    clash = {t: sorted(s for s in task_seeds if (t, s) in used) for t, task_seeds in seeds.items()}
    clash = {t: s for t, s in clash.items() if s}
    if clash:
        raise ValueError(f"evaluation seeds overlap the training store's ({clash}): {fix}")


class RenderMismatchError(ValueError):
    """The training store's frames were rendered in a way this machine cannot reproduce."""


def store_render(store, allow_mismatch: bool = False, override: str = "allow_render_mismatch=true") -> dict:
    """The env settings (``lite_wrist_camera``, ``render_backend``) that render as ``store`` was rendered; ``{}`` (this
    machine's defaults, as before stores recorded them) for a store without a record, or no store.

    ``sapien_cpu`` can be asked for on any machine; a store rendered with ``sapien_cuda`` on a machine without CUDA
    is a :class:`RenderMismatchError` naming both, unless ``allow_mismatch`` (then this machine's renderer, with a
    warning). ``override`` is the caller's config setting that allows it, named in the message."""
    from fvla_rl.envs.maniskill import default_render_backend, software_rendering

    recorded = getattr(getattr(store, "meta", None), "render", None)
    if not recorded:
        return {}
    lite, backend = recorded["lite_wrist_camera"], recorded["render_backend"]
    if backend == "sapien_cuda" and software_rendering():
        here = default_render_backend()
        if not allow_mismatch:
            raise RenderMismatchError(
                f"the store at {store.path} was rendered with render_backend={backend} (on a GPU) but this machine has "
                f"no CUDA and renders with {here}: the policy would see other pixels than it was trained on. Evaluate "
                f"on a machine with CUDA, collect a store here (`fvla collect`), or pass {override} to evaluate "
                f"with {here} anyway."
            )
        log.warning(
            "rendering with %s although the store at %s was rendered with %s (%s)", here, store.path, backend, override
        )
        backend = here
    return {"lite_wrist_camera": lite, "render_backend": backend}


def eval_metrics(results: dict, prefix: str = "eval") -> dict[str, float]:
    """The flat logged metrics of one evaluation: overall and per task success rate (with its interval) and
    mean episode length, ``eval/success_rate``, ``eval/<task>/success_rate``, ..."""
    out = {}
    for name, r in [(None, results["overall"]), *results["tasks"].items()]:
        base = prefix if name is None else f"{prefix}/{name}"
        out[f"{base}/success_rate"] = r["success_rate"]
        out[f"{base}/mean_length"] = r["mean_length"]
        if name is None:
            out[f"{base}/ci95_low"], out[f"{base}/ci95_high"] = r["ci95"]
        else:
            out[f"{base}/max_steps"] = r["max_steps"]
    out[f"time/{prefix}_seconds"] = results["seconds"]
    return out


class PolicyEvaluator:
    """Episodes of a policy directory on the fixed ``seeds`` (``{task: [seed, ...]}``), one worker pool for
    every call (``workers=0``: one worker in this process). Use as a context manager or call ``close()``."""

    def __init__(
        self,
        seeds: dict[str, list[int]],
        resolution: int,
        workers: int,
        execute_steps: int,
        max_steps: int | None = None,
        ray_address: str | None = None,
        normalizer_store: str | None = None,
        lite_wrist_camera: bool | None = None,
        render_backend: str | None = None,
        temporal_ensemble: float | None = None,
    ):
        """``normalizer_store``: for a policy trained on a mixture, act with this store's statistics on every task
        (default: the store that holds the task). ``lite_wrist_camera``, ``render_backend``: the training store's
        render settings (:func:`store_render`); None: this machine's defaults. ``temporal_ensemble``: ACT's temporal
        ensembling with that m (:class:`~fvla_rl.models.policy.FutureVLAPolicy`; needs ``execute_steps=1``)."""
        if not seeds or not all(seeds.values()):
            raise ValueError(f"nothing to evaluate: seeds must give at least one seed per task, got {seeds}")
        if max_steps is not None and max_steps < 1:
            raise ValueError(f"max_steps must be >= 1 (or null for the imitation limit), got {max_steps}")
        from fvla_rl.envs.maniskill import imitation_limit, render_settings
        from fvla_rl.models.policy import check_temporal_ensemble

        check_temporal_ensemble(execute_steps, temporal_ensemble)
        self.seeds, self.execute_steps, self.normalizer_store = seeds, execute_steps, normalizer_store
        self.temporal_ensemble = temporal_ensemble
        # the episode limit of each task: max_steps, else the imitation limit (100 for PushCube / PickCube)
        self.limits = {t: int(max_steps or imitation_limit(t)) for t in seeds}
        # resolved here and sent to every worker, so workers on other machines (ray_address) render alike
        self.render = render_settings(lite_wrist_camera, render_backend)
        self._pool_args = (workers, dict(resolution=resolution, **self.render), ray_address)
        self._pool = None

    def __call__(
        self,
        policy_dir: str | Path,
        videos_per_task: int = 0,
        on_video=None,
        progress: bool = False,
        desc: str = "evaluate",
    ) -> dict:
        """Evaluate ``policy_dir``; ``on_video(task, seed, frames)`` receives the frames of the first
        ``videos_per_task`` episodes of each task. ``policy_dir = "demonstrator"`` scores the motion planner instead
        (the ceiling row of a table): a seed succeeds when its demonstration, re-executed in the policies' control mode,
        reaches success within the episode limit (``length``: its steps, or the limit when it fails)."""
        import torch
        from tqdm.auto import tqdm

        from fvla_rl.models.checkpoint import read_config
        from fvla_rl.models.policy import POLICY_KINDS
        from fvla_rl.rng import rng_state, set_rng_state

        demonstrator = str(policy_dir) == DEMONSTRATOR
        if not demonstrator:
            read_config(policy_dir, POLICY_KINDS)  # a clear error before any worker starts
        policy = DEMONSTRATOR if demonstrator else str(Path(policy_dir).resolve())
        n = max(len(s) for s in self.seeds.values())
        order = [(t, s[k], k) for k in range(n) for t, s in self.seeds.items() if k < len(s)]
        if demonstrator:
            jobs, method = [(t, seed, False) for t, seed, _ in order], "demo"  # no frames: rendering changes no physics
        else:
            jobs, method = (
                [
                    (
                        t,
                        seed,
                        policy,
                        self.execute_steps,
                        self.limits[t],
                        k < videos_per_task,
                        self.normalizer_store,
                        self.temporal_ensemble,
                    )
                    for t, seed, k in order
                ],
                "evaluate",
            )
        per_task: dict[str, list[dict]] = {t: [] for t in self.seeds}
        rng, threads = rng_state(), torch.get_num_threads()
        t0 = time.perf_counter()
        try:
            torch.set_num_threads(
                1
            )  # what every Ray worker runs with (EpisodeWorker), so workers=0 gives the same episodes
            if self._pool is None:
                from fvla_rl.collectors.pool import WorkerPool

                self._pool = WorkerPool(*self._pool_args)
            with tqdm(
                total=len(jobs), desc=desc, unit="ep", disable=not progress, dynamic_ncols=True, leave=False
            ) as bar:
                for res in self._pool.run(jobs, method):
                    per_task[res.task].append(
                        demo_run(res, self.limits[res.task])
                        if demonstrator
                        else {
                            "seed": res.seed,
                            **{k: res.info.get(k) for k in ("success", "length", "ret", "progress")},
                        }
                    )
                    if not demonstrator and res.episode is not None and on_video is not None:
                        on_video(res.task, res.seed, res.episode)
                    bar.update(1)
                    done = [e for eps in per_task.values() for e in eps]
                    bar.set_postfix(success=f"{sum(e['success'] for e in done)}/{len(done)}")
        finally:
            set_rng_state(rng)
            torch.set_num_threads(threads)
        for eps in per_task.values():
            eps.sort(key=lambda e: e["seed"])
        return {
            "seconds": round(time.perf_counter() - t0, 1),
            "max_steps": dict(self.limits),  # every result says the limit it was measured at
            "render": dict(self.render),  # and the rendering it saw
            "machine": machine_info(),  # and where: another CPU type can give another student (fvla_rl.machine)
            "tasks": {
                t: {**summarize(eps), "max_steps": self.limits[t], "progress": summarize_progress(eps), "runs": eps}
                for t, eps in per_task.items()
            },
            "overall": summarize([e for eps in per_task.values() for e in eps]),
        }

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __enter__(self) -> "PolicyEvaluator":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
