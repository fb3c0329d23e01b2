"""The paper's MPC study: mean hybrid distance error and solve time over horizon × L-BFGS steps.

For every cell of a grid of horizons and L-BFGS steps (the rest of the planner fixed),
:func:`run` evaluates one case (:func:`~soijax.tasks.evaluation.evaluate`, each cell its own
resumable log) and times one solve of that planner (:meth:`soijax.control.Controller.solve`,
one scene: the median of ``repeats`` calls after a separate compiling one, timed apart). The
cells gather in ``<out>/mpc_heatmap.json`` across commands (split the grid by rows: each cell is
a compile of its own); the settings every cell shares are recorded, and a json made with other
ones is refused. :func:`write_outputs` writes ``.md``, ``.csv`` and ``.png`` (the two heat maps,
the cells under the paper's 20 ms budget outlined, as in the paper's figure). ``args`` is the
options of ``experiments/mpc_heatmap.py``.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from soijax.tasks import trials as trials_lib
from soijax.tasks.evaluation import EvaluateConfig, check_scene, evaluate, file_digest, read_log
from soijax.tasks.experiment import clean, device_kind, model_path
from soijax.tasks.table_runs import model_cost

BUDGET_MS = 20.0
PAPER_CHOICE = (6, 11)  # the paper's horizon and gradient steps


def cell_key(h: int, s: int) -> str:
    return f"h{h}_l{s}"


def settings_of(args, path: Path, planner, cost) -> dict:
    """What every cell shares; a json made with other settings is not resumed (the model by its
    sha256 alone: its path differs between machines)."""
    base = {k: v for k, v in dataclasses.asdict(planner).items() if k not in ("horizon", "lbfgs_steps")}
    return {
        "object": args.object,
        "task": args.task,
        "trials": args.trials,
        "steps": args.steps,
        "threshold": args.threshold,
        "seed": args.seed,
        "perception": args.perception,
        "model_sha256": file_digest(path),
        "planner": base,
        "cost": cost.to_dict(),
    }


def error_cell(records) -> dict:
    final = np.array([r["final_cm"] for r in records])
    ok = np.array([r["success"] for r in records], bool)
    return {
        "trials": len(records),
        "successes": int(ok.sum()),
        "success_rate": 100.0 * ok.mean(),
        "mean_final_cm": float(final.mean()),
        "std_final_cm": float(final.std()),
        "mean_final_success_cm": float(final[ok].mean()) if ok.any() else float("nan"),
        "std_final_success_cm": float(final[ok].std()) if ok.any() else float("nan"),
        "median_final_cm": float(np.median(final)),
        "mean_error_success_cm": float(np.mean([r["error_cm"] for r in records if r["success"]]))
        if ok.any()
        else float("nan"),
    }


def time_solve(controller, trial, history: int, repeats: int) -> dict:
    """Compile one ``Controller.solve`` on ``trial``'s start, then time ``repeats`` calls."""
    from soijax.models.gnn import DynState

    p = jnp.asarray(trial.start_particles, jnp.float32)
    state = DynState(jnp.repeat(p[None], history, axis=0), jnp.asarray(trial.start_grippers, jnp.float32))
    target = jnp.asarray(trial.target_particles, jnp.float32)
    t0 = time.perf_counter()
    jax.block_until_ready(controller.solve(state, target, jax.random.PRNGKey(0)).actions)
    compile_s = time.perf_counter() - t0
    times = []
    for k in range(repeats):
        key = jax.random.PRNGKey(k + 1)
        t0 = time.perf_counter()
        jax.block_until_ready(controller.solve(state, target, key).actions)
        times.append(1e3 * (time.perf_counter() - t0))
    return {
        "median_ms": statistics.median(times),
        "min_ms": min(times),
        "times_ms": [round(t, 3) for t in times],
        "repeats": repeats,
        "compile_s": round(compile_s, 2),
        "device": device_kind(),
        "jax": jax.__version__,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def grid(cells: dict, horizons, steps, part: str, field: str) -> np.ndarray:
    out = np.full((len(horizons), len(steps)), np.nan)
    for i, h in enumerate(horizons):
        for j, s in enumerate(steps):
            v = (cells.get(cell_key(h, s)) or {}).get(part, {}).get(field)
            if v is not None:
                out[i, j] = v
    return out


def outline(ax, inside: np.ndarray, color="white") -> None:
    """Draw the boundary of the cells where ``inside`` holds (imshow coordinates): a white
    line edged in black, visible on the colours and on the page."""
    from matplotlib import patheffects

    edge = [patheffects.Stroke(linewidth=4, foreground="black"), patheffects.Normal()]
    n, m = inside.shape
    for i in range(n):
        for j in range(m):
            if not inside[i, j]:
                continue
            sides = (
                (-1, 0, ([j - 0.5, j + 0.5], [i - 0.5, i - 0.5])),
                (1, 0, ([j - 0.5, j + 0.5], [i + 0.5, i + 0.5])),
                (0, -1, ([j - 0.5, j - 0.5], [i - 0.5, i + 0.5])),
                (0, 1, ([j + 0.5, j + 0.5], [i - 0.5, i + 0.5])),
            )
            for di, dj, seg in sides:
                a, b = i + di, j + dj
                if not (0 <= a < n and 0 <= b < m) or not inside[a, b]:
                    ax.plot(*seg, color=color, lw=2.5, solid_capstyle="round", path_effects=edge)


def figure(path: Path, cells: dict, horizons, steps, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    err = grid(cells, horizons, steps, "error", "mean_final_cm")
    rate = grid(cells, horizons, steps, "error", "success_rate")
    ms = grid(cells, horizons, steps, "timing", "median_ms")
    fast = np.nan_to_num(ms, nan=np.inf) < BUDGET_MS
    fig, axes = plt.subplots(1, 2, figsize=(5.2 + 0.8 * len(steps), 1.0 + 0.55 * len(horizons) + 1.2))
    panels = (
        (axes[0], err, "mean final hybrid distance, all trials [cm]", "viridis"),
        (axes[1], ms, "solve time, one scene [ms]", "magma"),
    )
    for ax, data, label, cmap in panels:
        masked = np.ma.masked_invalid(data)
        im = ax.imshow(masked, origin="lower", cmap=plt.get_cmap(cmap).with_extremes(bad="lightgrey"), aspect="auto")
        bar = fig.colorbar(im, ax=ax, shrink=0.9)
        bar.set_label(label, fontsize=8)
        ax.set_xticks(range(len(steps)), [str(s) for s in steps])
        ax.set_yticks(range(len(horizons)), [str(h) for h in horizons])
        ax.set_xlabel("L-BFGS steps")
        ax.set_ylabel("MPC horizon")
        for i in range(len(horizons)):
            for j in range(len(steps)):
                if np.isnan(data[i, j]):
                    ax.text(j, i, "—", ha="center", va="center", fontsize=7)
                    continue
                text = f"{data[i, j]:.2f}" if data is err else f"{data[i, j]:.1f}"
                if data is err and not np.isnan(rate[i, j]):
                    text += f"\n{rate[i, j]:.0f}%"
                finite = masked.compressed()
                mid = 0.5 * (finite.min() + finite.max()) if finite.size else 0
                ax.text(
                    j, i, text, ha="center", va="center", fontsize=7, color="black" if data[i, j] > mid else "white"
                )
        outline(ax, fast)
        if PAPER_CHOICE[0] in horizons and PAPER_CHOICE[1] in steps:  # the paper's setting, dashed
            i, j = horizons.index(PAPER_CHOICE[0]), steps.index(PAPER_CHOICE[1])
            ax.add_patch(plt.Rectangle((j - 0.45, i - 0.45), 0.9, 0.9, fill=False, ls="--", lw=1.2, ec="tab:cyan"))
    axes[0].set_title("error (cell: mean final distance, success rate)", fontsize=9)
    axes[1].set_title(
        f"solve time (white outline: under {BUDGET_MS:.0f} ms; dashed: the paper's "
        f"{PAPER_CHOICE[0]}, {PAPER_CHOICE[1]})",
        fontsize=9,
    )
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def md_grid(cells, horizons, steps, part, field, digits, extra=None, bold=None) -> str:
    head = "| horizon \\ L-BFGS steps | " + " | ".join(str(s) for s in steps) + " |\n"
    head += "|---|" + "|".join("---" for _ in steps) + "|\n"
    rows = []
    for h in horizons:
        vals = []
        for s in steps:
            c = (cells.get(cell_key(h, s)) or {}).get(part)
            if not c or c.get(field) is None or (isinstance(c.get(field), float) and math.isnan(c[field])):
                vals.append("—")
                continue
            v = f"{c[field]:.{digits}f}"
            if extra:
                v += extra(c)
            vals.append(f"**{v}**" if bold and bold(c) else v)
        rows.append(f"| {h} | " + " | ".join(vals) + " |")
    return head + "\n".join(rows) + "\n"


def run(args, planner0, argv) -> dict:
    """Every cell of ``args.horizons`` × ``args.lbfgs`` not in the json yet (``planner0``: the rest of
    the planner), the json saved after each part of a cell, then :func:`write_outputs` of all its
    cells; returns the json's state. ``argv`` is recorded with the call."""
    from soijax.control import Controller
    from soijax.models import load_model
    from soijax.sim.objects import preset

    trials_lib.parse(args.task)
    out = Path(args.out)
    logs = Path(args.logs or out / "logs" / "heatmap")
    json_path = out / "mpc_heatmap.json"
    path = model_path(args.object, {args.object: args.model} if args.model else {}, None, args.model_size)
    ckpt = load_model(path)
    check_scene(ckpt, args.object, path)
    cost = model_cost(args, ckpt)
    settings = settings_of(args, path, planner0, cost)
    state = {"settings": settings, "cells": {}, "calls": []}
    if json_path.exists() and not args.fresh:
        old = json.loads(json_path.read_text())
        if old.get("settings") != json.loads(json.dumps(clean(settings))):
            raise SystemExit(
                f"{json_path} was made with other settings (model, case, planner or cost); pass "
                f"--fresh to start it over, or another --out"
            )
        state = old
    bounds = preset(args.object).bounds
    n = ckpt.scene.n_particles if ckpt.scene else 64
    do_error, do_time = not args.time_only, not args.error_only
    t_all = time.time()

    def save():
        out.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(clean(state), indent=1))

    for h in args.horizons:
        for s in args.lbfgs:
            key = cell_key(h, s)
            cell = state["cells"].setdefault(key, {"horizon": h, "lbfgs_steps": s})
            planner = dataclasses.replace(planner0, horizon=h, lbfgs_steps=s)
            cell["planner"] = dataclasses.asdict(planner)
            need_err, need_time = do_error and "error" not in cell, do_time and "timing" not in cell
            if not (need_err or need_time):
                continue
            # a fresh controller a cell; the solve is timed first, so that its compile is measured,
            # and the trials then reuse it where they solve scene by scene (solver "each", a CPU)
            controller = Controller(ckpt.model, ckpt.params, planner, bounds, cost)
            if need_time:
                trial = trials_lib.draw_trial(cfg_task(args), args.object, 0, args.seed, n)
                cell["timing"] = time_solve(controller, trial, controller.history, args.repeats)
                t = cell["timing"]
                print(
                    f"[h {h}, L-BFGS {s}] solve {t['median_ms']:.1f} ms (median of {t['repeats']}), "
                    f"compile {t['compile_s']:.1f} s on {t['device']}"
                )
                save()
            if need_err:
                log = logs / f"{args.object}_{args.task.replace(':', '_')}_h{h}_l{s}.jsonl"
                cfg = EvaluateConfig(
                    task=args.task,
                    object=args.object,
                    trials=args.trials,
                    steps=args.steps,
                    threshold=args.threshold,
                    seed=args.seed,
                    model=str(path),
                    out=str(log),
                    batch=args.batch,
                    backend=args.backend,
                    solver=args.solver,
                    perception=args.perception,
                    planner=planner,
                    cost=cost,
                )
                t0 = time.time()
                res = evaluate(cfg, progress=not args.quiet, fresh=args.fresh, echo=print, controller=controller)
                cell["error"] = {
                    **error_cell(res.records),
                    "log": str(log),
                    "device": device_kind(),
                    "wall_s": round(time.time() - t0, 2),
                    "summary": res.summary,
                    "log_runs": read_log(log)["runs"],
                }
                e = cell["error"]
                print(
                    f"[h {h}, L-BFGS {s}] final distance {e['mean_final_cm']:.2f} cm (all), "
                    f"{e['mean_final_success_cm']:.2f} cm (successful), success {e['success_rate']:.0f} %"
                )
                save()
    state["calls"].append(
        {
            "argv": argv,
            "model": str(path),
            "device": device_kind(),
            "jax": jax.__version__,
            "wall_s": round(time.time() - t_all, 2),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        }
    )
    save()
    # every cell of the json, this call's and earlier ones'
    horizons = sorted({c["horizon"] for c in state["cells"].values()})
    steps = sorted({c["lbfgs_steps"] for c in state["cells"].values()})
    write_outputs(state, out, horizons, steps)
    return state


def cfg_task(args) -> trials_lib.Task:
    return trials_lib.Task(args.task, steps=args.steps, threshold=args.threshold)


def write_outputs(state: dict, out: Path, horizons, steps) -> None:
    st, cells = state["settings"], state["cells"]
    timing_devices = sorted({c["timing"]["device"] for c in cells.values() if "timing" in c})
    error_devices = sorted({c["error"]["device"] for c in cells.values() if "error" in c})
    tdev = " / ".join(timing_devices) or "not timed"
    title = (
        f"MPC horizon × L-BFGS steps: {st['object']} {st['task']}, {st['trials']} trials a cell; solve times on {tdev}"
    )
    figure(out / "mpc_heatmap.png", cells, horizons, steps, title)
    p = st["planner"]
    md = (
        f"# MPC horizon × L-BFGS steps ({st['object']} {st['task']})\n\n"
        f"{st['trials']} trials a cell, {st['steps']} control step{'' if st['steps'] == 1 else 's'}, "
        f"seed {st['seed']}, threshold "
        f"{100 * st['threshold']:.1f} cm, perception {st['perception']}; planner: {p['samples']} samples, "
        f"{p['refine']} refined, {p['linesearch']} line search; Sinkhorn iterations "
        f"{st['cost']['sinkhorn_iterations']}; model `{state['calls'][-1]['model']}` (sha256 "
        f"{st['model_sha256'][:12]}…). "
        f"Trials run on {' / '.join(error_devices) or '—'}; solves timed on {tdev} (one scene, "
        f"`Controller.solve`, median after a separate compiling call). The grid is coarser than the "
        f"paper's 1–10 × 1–20: each cell is a compile of its own.\n\n"
        f"Mean final hybrid distance over all trials, cm (success rate):\n\n"
        + md_grid(cells, horizons, steps, "error", "mean_final_cm", 2, lambda c: f" ({c['success_rate']:.0f} %)")
        + "\nMean final hybrid distance over the successful trials, cm:\n\n"
        + md_grid(cells, horizons, steps, "error", "mean_final_success_cm", 2)
        + f"\nSolve time, ms (median; **bold**: under the paper's {BUDGET_MS:.0f} ms budget):\n\n"
        + md_grid(cells, horizons, steps, "timing", "median_ms", 1, bold=lambda c: c["median_ms"] < BUDGET_MS)
        + "\nCompile time of the solve, s:\n\n"
        + md_grid(cells, horizons, steps, "timing", "compile_s", 1)
        + "\nThe paper (its figure, real robot): horizon 6 with 11 gradient steps, inside the 20 ms boundary, "
        "was the setting it chose.\n"
    )
    (out / "mpc_heatmap.md").write_text(md)
    cols = [
        "horizon",
        "lbfgs_steps",
        "trials",
        "successes",
        "success_rate",
        "mean_final_cm",
        "std_final_cm",
        "mean_final_success_cm",
        "std_final_success_cm",
        "median_final_cm",
        "error_device",
        "solve_median_ms",
        "solve_min_ms",
        "repeats",
        "compile_s",
        "timing_device",
    ]
    lines = [",".join(cols)]
    for h in horizons:
        for s in steps:
            c = cells.get(cell_key(h, s))
            if not c:
                continue
            e, t = c.get("error", {}), c.get("timing", {})
            row = {
                "horizon": h,
                "lbfgs_steps": s,
                **{k: e.get(k) for k in cols[2:10]},
                "error_device": e.get("device"),
                "solve_median_ms": t.get("median_ms"),
                "solve_min_ms": t.get("min_ms"),
                "repeats": t.get("repeats"),
                "compile_s": t.get("compile_s"),
                "timing_device": t.get("device"),
            }
            lines.append(
                ",".join(
                    "" if row[k] is None or (isinstance(row[k], float) and math.isnan(row[k])) else str(row[k])
                    for k in cols
                )
            )
    (out / "mpc_heatmap.csv").write_text("\n".join(lines) + "\n")
    print(md)
