"""What an evaluation writes: results.json, results.md and one trajectory plot per task.

* ``results.json``: ``{"scene": str, "runs": [{"instruction", "mode", "trial",
  "step", "start_error_m", "final_error_m", "success", "collided", "time_s",
  "path_m"}, ...]}``, one entry per instruction step (docs/eval.md).
* ``results.md``: per instruction and mode, final error mean ± std, success
  rate, time and path length (mean ± std) and collisions.
* ``<scene>-<task>.png``: the paper's figure style: the room, its objects and
  regions, the start, the target with its success circle, and every trial's
  path, one colour per mode (matplotlib, drawn off-screen).
"""

from __future__ import annotations

import json
import re
from collections import defaultdict
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from services.sim.experiment import MODES, StepResult
from services.sim.scene import Scene

MODE_COLORS = {"all": "#d62728", "clip": "#1f77b4", "detic": "#2ca02c"}


def slug(text: str, limit: int = 40) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:limit].strip("-") or "task"


def plot_name(scene: Scene, task: int) -> str:
    """``<scene>-<task>.png``: the task's number (from 1) and its instruction, e.g. ``basic-1-go-to-the-kitchen.png``."""
    return f"{scene.name}-{task + 1}-{slug(scene.tasks[task].instruction)}.png"


def results_json(scene: Scene, results: Sequence[StepResult]) -> dict:
    return {"scene": scene.name, "runs": [r.to_json() for r in results]}


def _mean_std(values: Sequence[float]) -> str:
    if not values:
        return "–"
    a = np.asarray(values, dtype=np.float64)
    return f"{a.mean():.2f} ± {a.std():.2f}"


def summary(results: Sequence[StepResult]) -> dict[tuple[int, str], dict[str, float]]:
    """Per (step index in its run, mode): n, success rate, mean final error, collisions."""
    groups: dict[tuple[int, str], list[StepResult]] = defaultdict(list)
    for r in results:
        groups[(r.task, r.mode)].append(r)
    out = {}
    for key, rs in groups.items():
        out[key] = {
            "n": len(rs),
            "success_rate": sum(r.success for r in rs) / len(rs),
            "final_error_m": float(np.mean([r.final_error_m for r in rs])),
            "collisions": sum(r.collided for r in rs),
        }
    return out


def results_markdown(scene: Scene, results: Sequence[StepResult], *, title: str = "", notes: Iterable[str] = ()) -> str:
    lines = [f"# {title or scene.name}", ""]
    lines += [f"{n}" for n in notes]
    if notes:
        lines.append("")
    sequence = any(r.step > 0 for r in results)
    lines += [
        "| step | instruction | mode | n | final error (m) | success | time (s) | path (m) | collisions | start error (m) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    by_task: dict[int, dict[str, list[StepResult]]] = defaultdict(lambda: defaultdict(list))
    for r in results:
        by_task[r.task][r.mode].append(r)
    for task in sorted(by_task):
        for mode in [m for m in MODES if m in by_task[task]] + [m for m in by_task[task] if m not in MODES]:
            rs = by_task[task][mode]
            ran = [r for r in rs if r.end != "not-run"]
            lines.append(
                f"| {task + 1 if sequence else '–'} | {rs[0].instruction} | {mode} | {len(rs)} | "
                f"{_mean_std([r.final_error_m for r in rs])} | {sum(r.success for r in rs)}/{len(rs)} | "
                f"{_mean_std([r.time_s for r in ran])} | {_mean_std([r.path_m for r in ran])} | "
                f"{sum(r.collided for r in rs)} | {_mean_std([r.start_error_m for r in rs])} |"
            )
    ends: dict[str, int] = defaultdict(int)
    for r in results:
        ends[r.end] += 1
    lines += ["", "How steps ended: " + ", ".join(f"{k} {v}" for k, v in sorted(ends.items())) + "."]
    return "\n".join(lines) + "\n"


def plot_task(scene: Scene, task: int, results: Sequence[StepResult], path: Path, *, title: str = "") -> Path:
    """Draw one task's trials (every mode) over the scene's floor plan; returns the file written."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt
    from matplotlib.patches import Circle

    fig, ax = plt.subplots(figsize=(7.0, 7.0 * _aspect(scene)), dpi=110)
    draw_scene(ax, scene)
    target = scene.tasks[task].target
    radius = scene.tasks[task].success_radius
    ax.add_patch(Circle(target, radius, fill=False, ls="--", lw=1.2, ec="#444444", zorder=4))
    ax.plot(*target, marker="*", ms=16, mfc="gold", mec="black", zorder=6, ls="none", label="target")
    seen_modes = set()
    for r in results:
        if r.task != task or not r.trajectory:
            continue
        xy = np.asarray([(p[1], p[2]) for p in r.trajectory])
        color = MODE_COLORS.get(r.mode, "#7f7f7f")
        label = r.mode if r.mode not in seen_modes else None
        seen_modes.add(r.mode)
        ax.plot(xy[:, 0], xy[:, 1], color=color, lw=1.6, alpha=0.8, label=label, zorder=5)
        ax.plot(*xy[0], marker="o", ms=6, color=color, mec="black", zorder=6, ls="none")
        ax.plot(*xy[-1], marker="x" if r.collided else "s", ms=7, color=color, mec="black", zorder=6, ls="none")
    if not any(r.step > 0 for r in results if r.task == task):
        ax.plot(
            scene.robot.x, scene.robot.y, marker="o", ms=9, mfc="white", mec="black", zorder=7, ls="none", label="start"
        )
    ax.legend(loc="upper left", fontsize=8, framealpha=0.9)
    ax.set_title(title or f"{scene.name}: {scene.tasks[task].instruction}", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def _aspect(scene: Scene) -> float:
    span = scene.room.max(axis=0) - scene.room.min(axis=0)
    return float(min(1.4, max(0.5, span[1] / span[0])))


def draw_scene(ax, scene: Scene) -> None:  # noqa: ANN001 (a matplotlib Axes)
    """The floor plan: regions, objects (labelled), the walls."""
    from matplotlib.patches import Polygon

    for region in scene.regions:
        ax.add_patch(
            Polygon(region.polygon, closed=True, fc=np.asarray(region.color) / 255, ec="none", alpha=0.45, zorder=1)
        )
        c = region.polygon.mean(axis=0)
        ax.text(
            c[0], c[1], region.name, ha="center", va="center", fontsize=9, style="italic", color="#5a4a2a", zorder=2
        )
    for o in scene.objects:
        ax.add_patch(
            Polygon(o.footprint, closed=True, fc=np.asarray(o.color) / 255, ec="black", lw=0.8, alpha=0.9, zorder=3)
        )
        name = o.vocab_name.split("(")[0].strip()
        lum = float(np.dot(o.color, (0.299, 0.587, 0.114)))
        ax.text(o.center[0], o.center[1], name, ha="center", va="center", fontsize=6.5,
                color="white" if lum < 110 else "black", zorder=4)  # fmt: skip
    room = np.vstack([scene.room, scene.room[:1]])
    ax.plot(room[:, 0], room[:, 1], color="black", lw=2.5, zorder=4)
    lo, hi = scene.room.min(axis=0), scene.room.max(axis=0)
    pad = 0.15
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.25, lw=0.5)


def write_results(
    out: Path, scene: Scene, results: Sequence[StepResult], *, title: str = "", notes: Iterable[str] = ()
) -> list[Path]:
    """results.json, results.md and every task's plot under ``out``; returns the files written."""
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "results.json", out / "results.md"]
    written[0].write_text(json.dumps(results_json(scene, results), indent=1) + "\n")
    written[1].write_text(results_markdown(scene, results, title=title, notes=notes))
    for task in sorted({r.task for r in results}):
        written.append(
            plot_task(
                scene,
                task,
                results,
                out / plot_name(scene, task),
                title=f"{title or scene.name}: {scene.tasks[task].instruction}",
            )
        )
    return written
