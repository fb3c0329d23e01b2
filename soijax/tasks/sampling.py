"""The paper's sampling table: GPS against LPS in CD, EMD and GD, over rendered frames of an object.

Frames (:func:`make_frames`): episodes of random feasible actions (the data-collection policy,
:func:`soijax.data.policy.random_action`) from the rest pose in C MuJoCo, one frame after each
action; each rendered by the four-camera rig at 640×480 with D435-like depth noise (seeded per
frame, :func:`run_object`).

Ground truth (the paper's 3D-scanner scan): the simulator's loop surface, i.e. the capsule tube
of the rim (centre line :meth:`HostLoop.loop_vertices`, radius ``capsule_radius``), sampled with
``N`` points evenly along the loop on a golden-angle spiral around the tube
(:func:`surface_samples`: deterministic, uniform over the surface). The centre-line particles
that the datasets and the dynamics model use (:meth:`HostLoop.particles`) are a second
reference, reported apart.

Metrics (:func:`metrics`), in cm, per frame and then mean ± std over the frames:

* CD: the per-point mean Euclidean Chamfer distance (:func:`soijax.costs.chamfer_mean` with
  ``squared=False``), a length as the paper's "CD (cm)"; the paper's summed-squared
  :func:`soijax.costs.chamfer` is given too (cm²);
* EMD: :func:`soijax.costs.exact_emd` (per point);
* GD: :func:`soijax.costs.geodesic_distance`.

:func:`report` writes the tables as markdown, :func:`record` the per-frame values as JSON and
:func:`figure` a few frames (``experiments/sampling_table.py`` is the command).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
import time

import jax
import numpy as np

from soijax import costs
from soijax.data import PolicyConfig, random_action
from soijax.perception import PerceptionConfig, PerceptionError, perceive
from soijax.sim import HostLoop
from soijax.sim import cameras as C  # noqa: I001  (picks the GL backend before mujoco renders)
from soijax.sim.objects import preset

GOLDEN = np.pi * (3.0 - np.sqrt(5.0))
METHODS = ("gps", "lps")


def surface_samples(vertices: np.ndarray, radius: float, n: int) -> np.ndarray:
    """``n`` points on the tube of ``radius`` around the closed polyline ``vertices``:
    evenly spaced in arc length, each turned by the golden angle from the previous one."""
    nxt = np.roll(vertices, -1, axis=0)
    seg = np.linalg.norm(nxt - vertices, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = (np.arange(n) + 0.5) * cum[-1] / n
    i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(vertices) - 1)
    t = (s - cum[i]) / seg[i]
    c = vertices[i] + t[:, None] * (nxt[i] - vertices[i])
    tan = (nxt[i] - vertices[i]) / seg[i, None]
    e1 = np.cross(tan, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(tan, e1)
    th = GOLDEN * np.arange(n)
    return c + radius * (np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2)


def make_frames(obj, n_frames: int, episodes: int, seed: int):
    """States (and grippers, handles) after each of ``n_frames`` random feasible actions."""
    host = HostLoop(obj.loop, obj.sim)
    policy = jax.jit(lambda k, g: random_action(k, obj.bounds, g, policy=PolicyConfig()))
    per = -(-n_frames // episodes)
    key = jax.random.PRNGKey(seed)
    out = []
    for _ in range(episodes):
        host.reset()
        for _ in range(per):
            if len(out) == n_frames:
                break
            key, sub = jax.random.split(key)
            host.step(np.asarray(policy(sub, host.gripper_pose()), np.float64))
            out.append(dict(state=host.state(), grippers=host.gripper_pose(), handles=host.handle_positions()))
    return host, out


def metrics(p: np.ndarray, gt: np.ndarray) -> dict:
    return {
        "cd": 100 * float(costs.chamfer_mean(p, gt, squared=False)),
        "cd_sq_sum": 1e4 * float(costs.chamfer(p, gt)),
        "emd": 100 * costs.exact_emd(p, gt),
        "gd": 100 * costs.geodesic_distance(p, gt),
    }


def run_object(name: str, config: PerceptionConfig, frames: int, episodes: int, seed: int, show=()) -> dict:
    """Both methods on ``frames`` frames of object ``name``: per-frame rows, failures, the frames of ``show`` drawn."""
    obj = preset(name)
    cam = C.CameraConfig(seed=seed)
    rig = C.camera_rig(cam)
    host, states = make_frames(obj, frames, episodes, seed)
    rows = {m: [] for m in METHODS}
    failures = {m: [] for m in METHODS}
    shown = []
    for j, fr in enumerate(states):
        views = C.render_state(host, fr["state"], rig, noise=cam, key_or_seed=seed * 100003 + j)
        verts = host.loop_vertices()
        gt_surface = surface_samples(verts, obj.loop.capsule_radius, config.n_particles)
        gt_centre = host.particles(config.n_particles)
        keep = {}
        for m in METHODS:
            t0 = time.perf_counter()
            try:
                r = perceive(views, config, m, grippers=fr["grippers"])
            except PerceptionError as e:
                failures[m].append((j, str(e)))
                continue
            ms = (time.perf_counter() - t0) * 1e3
            row = {
                "frame": j,
                "ms": ms,
                "notes": list(r.notes),
                "handle_err": 100 * float(np.mean(np.linalg.norm(r.handles - fr["handles"], axis=1))),
                "handle_particles": int(r.handle_mask.sum()),
            }
            row.update({k: v for k, v in metrics(r.particles, gt_surface).items()})
            row.update({f"{k}_centre": v for k, v in metrics(r.particles, gt_centre).items()})
            rows[m].append(row)
            keep[m] = r
        if j in show and len(keep) == 2:
            shown.append((j, verts, gt_surface, keep))
    return {"object": name, "rows": rows, "failures": failures, "shown": shown, "loop": dataclasses.asdict(obj.loop)}


def _rounded(x, digits: int = 5):
    """``x`` with every float rounded (a smaller JSON)."""
    if isinstance(x, float):
        return round(x, digits)
    if isinstance(x, dict):
        return {k: _rounded(v, digits) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_rounded(v, digits) for v in x]
    return x


def stats(rows, key):
    v = np.array([r[key] for r in rows])
    return (float(v.mean()), float(v.std())) if len(v) else (float("nan"), float("nan"))


def table(results, suffix: str, title: str) -> str:
    lines = [
        title,
        "",
        "| object | method | frames | CD (cm) ↓ | EMD (cm) ↓ | GD (cm) ↓ | paper CD, Σ sq. (cm²) |",
        "|---|---|---|---|---|---|---|",
    ]
    for res in results:
        for m in METHODS:
            rows = res["rows"][m]
            cells = [
                f"{a:.2f} ± {b:.2f}" for a, b in (stats(rows, k + suffix) for k in ("cd", "emd", "gd", "cd_sq_sum"))
            ]
            lines.append(f"| {res['object']} | {m.upper()} | {len(rows)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def report(results, config: PerceptionConfig, command: str, frames: int, episodes: int, seed: int, wall: float) -> str:
    """The markdown of ``sampling_table.md``: both tables, times and handles, the configuration, failures."""
    surface = table(
        results, "", f"### Against the ground-truth surface (N = {config.n_particles} points on the capsule tube)"
    )
    centre = table(results, "_centre", "### Against the centre-line particles (the datasets' ground truth)")
    extra = [
        "| object | method | median ms (one call) | handle error (cm) | handle particles | failures |",
        "|---|---|---|---|---|---|",
    ]
    for res in results:
        for m in METHODS:
            rows = res["rows"][m]
            ms = float(np.median([r["ms"] for r in rows])) if rows else float("nan")
            he, hp = stats(rows, "handle_err"), stats(rows, "handle_particles")
            extra.append(
                f"| {res['object']} | {m.upper()} | {ms:.1f} | {he[0]:.2f} ± {he[1]:.2f} | "
                f"{hp[0]:.1f} | {len(res['failures'][m])} |"
            )
    header = (
        f"## SOI particle sampling, GPS vs LPS, averaged over {frames} frames\n\n"
        f"`{command}`\n\n"
        f"{datetime.date.today().isoformat()}, {len(os.sched_getaffinity(0))}-core CPU, Python "
        f"{platform.python_version()}, seed {seed}, {episodes} episodes of random feasible actions, "
        f"640×480 views with depth noise; run time {wall:.0f} s. Mean ± std over frames.\n\n"
        "Paper (its Table, 90 real frames): GPS 1.68 ± 0.21 / 1.27 ± 0.35 / 2.14 ± 0.32 cm, "
        "LPS 1.46 ± 0.11 / 1.08 ± 0.22 / 1.97 ± 0.23 cm (CD / EMD / GD; the table bolds LPS while "
        "the text says GPS is better).\n\n"
    )
    cfg_txt = "Configuration: `" + json.dumps(dataclasses.asdict(config), default=list) + "`\n"
    md = header + surface + "\n" + centre + "\n### Time and handles\n\n" + "\n".join(extra) + "\n\n" + cfg_txt
    for res in results:
        for m in METHODS:
            for j, e in res["failures"][m][:5]:
                md += f"\n- {res['object']} {m.upper()} frame {j} failed: {e}"
    return md


def record(results, config: PerceptionConfig, frames: int, episodes: int, seed: int, wall: float) -> dict:
    """The JSON of ``sampling_table.json``: the configuration and every frame's values, rounded."""
    return _rounded(
        {
            "config": dataclasses.asdict(config),
            "seed": seed,
            "frames": frames,
            "episodes": episodes,
            "wall_s": wall,
            "results": [{k: v for k, v in r.items() if k != "shown"} for r in results],
        }
    )


def figure(results, path: str) -> None:
    """Top views (x-y) of a few frames: the GPS cloud and mesh, the GPS particles, the
    LPS particles; the true centre line in black, handle particles green, handles ×."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [(res["object"], s) for res in results for s in res["shown"]]
    if not shown:
        return
    fig, axes = plt.subplots(len(shown), 3, figsize=(12, 4 * len(shown)), squeeze=False)
    for i, (name, (j, verts, gt, keep)) in enumerate(shown):
        loop = np.concatenate([verts, verts[:1]])
        g = keep["gps"]
        ax = axes[i, 0]
        ax.triplot(g.vertices[:, 0], g.vertices[:, 1], g.triangles, lw=0.3, c="tab:orange")
        ax.scatter(*g.cloud[:, :2].T, s=1, c="0.5")
        ax.set_title(f"{name}, frame {j}: SOI cloud after SOR ({len(g.cloud)} pts) + BPA mesh", fontsize=8)
        for ax, m, colour in ((axes[i, 1], "gps", "tab:red"), (axes[i, 2], "lps", "tab:blue")):
            r = keep[m]
            if m == "lps":
                ax.scatter(*r.cloud[::5, :2].T, s=0.5, c="0.8")
            ax.scatter(*r.particles[~r.handle_mask, :2].T, s=10, c=colour, label=f"{m.upper()} particles")
            ax.scatter(*r.particles[r.handle_mask, :2].T, s=14, c="tab:green", label="handle particles")
            ax.scatter(*r.handles[:, :2].T, s=60, marker="x", c="k", label="perceived handles")
            ax.set_title(f"{name}, frame {j}: {m.upper()}", fontsize=8)
        for ax in axes[i]:
            ax.plot(*loop[:, :2].T, c="k", lw=0.7, label="true centre line")
            ax.set_aspect("equal")
            ax.tick_params(labelsize=6)
    axes[0, 1].legend(fontsize=6, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


__all__ = [
    "METHODS",
    "figure",
    "make_frames",
    "metrics",
    "record",
    "report",
    "run_object",
    "stats",
    "surface_samples",
    "table",
]
