"""Running the manipulation tables: each case's trials into its resumable log, and a table's files.

:class:`Runner` runs a case with :func:`~soijax.tasks.evaluation.evaluate` (one controller per
(method, object, planner, cost), so each compiles once) or reads it back from its log alone
(``from_logs``); :func:`write_table` writes ``<out>/<table>.md``, ``.csv``, ``.json`` and ``.png``
from the cases, through :mod:`soijax.tasks.tables`. ``args`` is the options of
``experiments/manipulation_tables.py`` (its ``--cost.FIELD`` options override the model's cost).
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import io
import json
import time
from pathlib import Path
from typing import Dict, List

import jax
import numpy as np

from soijax.config import from_options
from soijax.costs import CostConfig
from soijax.tasks.evaluation import (
    EvaluateConfig,
    build_controller,
    default_model,
    evaluate,
    format_summary,
    read_log,
    summarize,
)
from soijax.tasks.experiment import clean, device_kind, model_path, parse_models
from soijax.tasks.tables import (
    CSV_COLUMNS,
    METHODS,
    PAPER,
    TABLES,
    TITLES,
    build_tables,
    describe_planner,
    representative,
)


def model_cost(args, ckpt) -> CostConfig:
    """The model's own cost (``ckpt``: a model file; None: the default cost) with the ``--cost.FIELD`` options set."""
    return from_options(args, "cost", (ckpt.cost if ckpt is not None else None) or CostConfig())


def log_path(logs: Path, method: str, obj: str, task: str, perception: str) -> Path:
    tail = "" if perception == "none" else f"_{perception}"
    return logs / method / f"{obj}_{task.replace(':', '_')}{tail}.jsonl"


def _calls_path(log: Path) -> Path:
    return log.with_suffix(".calls.json")


def _read_calls(log: Path) -> List[dict]:
    p = _calls_path(log)
    return json.loads(p.read_text()) if p.exists() else []


class Runner:
    """Runs the cases of the tables, one controller per (method, object), each case once a process.

    ``args``: the script's options (trials, steps, logs, ``from_logs``, models, ``--cost.FIELD``
    ...); ``planner``: the :class:`~soijax.planning.PlannerConfig` every model-based case plans with.
    """

    def __init__(self, args, planner):
        self.args, self.planner = args, planner
        self.explicit = parse_models(args.model)
        self.controllers: Dict[tuple, object] = {}
        self.done: Dict[Path, dict] = {}

    def case(self, method: str, obj: str, task: str) -> dict:
        from soijax.models import load_model

        a = self.args
        log = log_path(Path(a.logs), method, obj, task, a.perception)
        if log in self.done:
            return self.done[log]
        if a.from_logs:
            return self._from_log(method, obj, task, log)
        m = METHODS[method]
        if m.controller == "vs":
            path, cost = "", model_cost(a, None)
        else:
            path = (
                model_path(obj, self.explicit, a.models, a.model_size)
                if m.model == "gnn"
                else default_model(obj, kind=m.model)
            )
            cost = model_cost(a, load_model(path))
        planner = self.planner
        cfg = EvaluateConfig(
            task=task,
            object=obj,
            trials=a.trials,
            steps=a.steps,
            threshold=a.threshold,
            seed=a.seed,
            model=str(path),
            out=str(log),
            batch=a.batch,
            backend=a.backend,
            solver=a.solver,
            perception=a.perception,
            planner=planner,
            cost=cost,
            controller=m.controller,
        )
        key = (method, obj, str(path), planner, cost)
        if key not in self.controllers:
            self.controllers[key] = build_controller(cfg)[0]
        if a.fresh and _calls_path(log).exists():
            _calls_path(log).unlink()
        t0 = time.time()
        res = evaluate(cfg, progress=not a.quiet, fresh=a.fresh, echo=print, controller=self.controllers[key])
        wall = time.time() - t0
        full = read_log(log)
        header = full["header"]
        # the wall time of every call that ran trials into this log (a log made anew drops the old ones)
        calls = [c for c in _read_calls(log) if c.get("log_created") == header["created"]]
        if res.ran:
            calls.append(
                {
                    "wall_s": round(wall, 2),
                    "ran": res.ran,
                    "device": device_kind(),
                    "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                    "log_created": header["created"],
                }
            )
            _calls_path(log).write_text(json.dumps(calls, indent=1))
        print(f"[{METHODS[method].label}] {format_summary(res.summary)}")
        out = _case(method, obj, task, log, res.records, res.summary, dataclasses.asdict(cfg), full, calls)
        out.update(
            ran_this_call=res.ran,
            wall_s_this_call=round(wall, 2),
            device=full["runs"][-1]["device"] if full["runs"] else device_kind(),
        )
        self.done[log] = out
        return out

    def _from_log(self, method: str, obj: str, task: str, log: Path) -> dict:
        """A case read from its log alone (``--from-logs``): e.g. a GPU host's logs tabled here."""
        full = read_log(log)
        header = full["header"]
        if header is None:
            raise SystemExit(f"--from-logs: {log} is missing or has no header")
        records = [full["trials"][i] for i in sorted(full["trials"]) if i < self.args.trials]
        if len(records) < self.args.trials:
            raise SystemExit(
                f"--from-logs: {log} holds {len(records)} of the {self.args.trials} trials; "
                f"run the table without --from-logs (where the log was made) to finish it"
            )
        calls = [c for c in _read_calls(log) if c.get("log_created") == header["created"]]
        out = _case(method, obj, task, log, records, summarize(records), header["config"], full, calls)
        out.update(ran_this_call=0, wall_s_this_call=0.0, device=full["runs"][-1]["device"] if full["runs"] else "?")
        self.done[log] = out
        return out


def _case(method: str, obj: str, task: str, log: Path, records, summary, config, full: dict, calls: list) -> dict:
    """A table case's record: its trials, the log's header and runs, and the calls that ran them."""
    header = full["header"]
    return {
        "method": method,
        "object": obj,
        "task": task,
        "log": str(log),
        "records": records,
        "summary": summary,
        "config": config,
        "run_config": header["config"],
        "model": {k: header["model"][k] for k in ("path", "sha256", "config")},
        "log_runs": full["runs"],
        "calls": calls,
        "wall_s": round(sum(c["wall_s"] for c in calls), 2),
    }


def figure(path: Path, cases: List[dict], title: str) -> List[dict]:
    """Start, target and achieved loops (top and side views) of each case's representative trial."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = [c for c in cases if c["records"]]
    chosen = []
    ncol = max(1, len(cases))
    fig, axes = plt.subplots(2, ncol, figsize=(3.3 * ncol, 6.6), squeeze=False)
    styles = [
        ("start", "start_grippers", "o", "tab:gray"),
        ("target", "target_grippers", "s", "tab:green"),
        ("final", "final_grippers", "^", "tab:red"),
    ]
    for k, c in enumerate(cases):
        rec, why = representative(c["records"])
        chosen.append(
            {
                "object": c["object"],
                "task": c["task"],
                "index": rec["index"],
                "why": why,
                "initial_cm": rec["initial_cm"],
                "final_cm": rec["final_cm"],
                "error_cm": rec["error_cm"],
            }
        )
        for row, (i, j), view in ((0, (0, 1), "top"), (1, (0, 2), "side")):
            ax = axes[row, k]
            for name, gname, marker, color in styles:
                p, g = np.asarray(rec[name]), np.asarray(rec[gname])
                label = {"final": "achieved"}.get(name, name)
                ax.plot(np.append(p[:, i], p[0, i]), np.append(p[:, j], p[0, j]), "-", lw=0.8, color=color, alpha=0.6)
                ax.plot(p[:, i], p[:, j], marker, ms=3, color=color, label=label, alpha=0.85)
                ax.plot(g[:, i], g[:, j], "x", ms=8, mew=2, color=color)
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(alpha=0.3)
            ax.set_xlabel("x [m]")
            ax.set_ylabel("y [m]" if view == "top" else "z [m]")
            ax.tick_params(labelsize=7)
            ax.xaxis.set_major_locator(plt.MaxNLocator(5))
            if row == 0:
                err = "" if c["task"].startswith("servo") else f", shape error {rec['error_cm']:.2f} cm"
                ax.set_title(
                    f"{c['object']} {c['task']}\ntrial {rec['index']} ({why})\n"
                    f"{rec['initial_cm']:.2f} → {rec['final_cm']:.2f} cm{err}",
                    fontsize=8,
                )
            else:
                ax.set_title("side view", fontsize=8)
    axes[0, 0].legend(loc="upper left", fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(left=0.7 / (3.3 * ncol), right=0.99, top=0.84, bottom=0.07, wspace=0.35, hspace=0.3)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return chosen


def _shown(path: str) -> str:
    """A path as the tables print it: relative to the working directory when inside it."""
    p = Path(path).resolve()
    try:
        return str(p.relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def write_table(table: str, runner: Runner, methods: List[str]) -> dict:
    a = runner.args
    t0 = time.time()
    results = {m: [runner.case(m, obj, task) for obj, task in TABLES[table]] for m in methods}
    suffix = "" if a.perception == "none" else f"_{a.perception}"
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    body, rows, groups = build_tables(table, results, a.perception)
    first = results[methods[0]]
    models = {}
    for m in methods:
        for c in results[m]:
            models.setdefault(f"{m}/{c['object']}", c["model"])
    date = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    cfg0 = first[0]["run_config"]  # as the log's header resolved it (backend, solver, batch)
    model_line = "; ".join(
        f"{k}: `{_shown(v['path'])}` (sha256 {v['sha256'][:12]}…)" if v.get("path") else f"{k}: none (model-free)"
        for k, v in models.items()
    )
    png = out / f"{table}{suffix}.png"
    device = first[0]["device"]  # where the trials ran (the log's), not where the table is written
    title = (
        f"{TITLES[table]} ({METHODS[methods[0]].label}, perception {a.perception}, {a.trials} trials a case, {device})"
    )
    chosen = figure(png, first, title)
    md = (
        f"# {TITLES[table]}{'' if a.perception == 'none' else f' (perception: {a.perception})'}\n\n"
        f"Simulation: {a.trials} trials a case, {a.steps} control step{'' if a.steps == 1 else 's'}, "
        f"success threshold {100 * a.threshold:.1f} cm, seed {a.seed}, perception {a.perception}, simulator "
        f"{cfg0['backend']}, {cfg0['batch']} trials at once, solver {cfg0.get('solver', 'batch')}; planner "
        f"{describe_planner(cfg0['planner'])}, Sinkhorn iterations {cfg0['cost']['sinkhorn_iterations']}; "
        f"models {model_line}; device {device}, jax "
        f"{first[0]['log_runs'][-1]['jax'] if first[0]['log_runs'] else jax.__version__}, {date}. "
        f"Made by `python experiments/manipulation_tables.py "
        f"{' '.join(a.argv)}`; the per-case logs are in `{a.logs}`.\n\n"
        + body
        + f"\nThe figure `{png.name}`: for each case, the "
        + "median-error successful trial (else the "
        "median-final-distance one): start (grey), target (green) and achieved (red) loops, grippers as "
        "crosses, from above and from the side.\n"
    )
    (out / f"{table}{suffix}.md").write_text(md)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    (out / f"{table}{suffix}.csv").write_text(buf.getvalue())
    info = {
        "table": table,
        "argv": a.argv,
        "args": {k: v for k, v in vars(a).items() if k != "argv"},
        "seed": a.seed,
        "perception": a.perception,
        "device": device,
        "written_on": device_kind(),
        "jax": jax.__version__,
        "date": date,
        "wall_s": round(time.time() - t0, 2),
        "models": models,
        "methods": {
            m: {
                "label": METHODS[m].label,
                "cases": [{k: v for k, v in c.items() if k != "records"} for c in results[m]],
                "groups": groups.get(m, {}),
            }
            for m in methods
        },
        "figure": {"path": png.name, "method": methods[0], "trials": chosen},
        "paper": PAPER[table],
    }
    (out / f"{table}{suffix}.json").write_text(json.dumps(clean(info), indent=1))
    print(md)
    return info
