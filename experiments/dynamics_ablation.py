"""The dynamics model's studies: the loss ablation, the history length, error over horizon.

One command per study; each trains its variants with the library's own ``train`` (a
killed run resumes), evaluates them on the test split of the same dataset and writes
``<out>/<study>.md`` (mean ± std of CD, exact EMD and GD, in cm, one-step and over
the horizon), ``<out>/<study>.json`` (every number, the seed and configurations) and
``<out>/<study>_horizon.png`` (error against prediction horizon).

    python experiments/dynamics_ablation.py --study loss       # CD, EMD, 0.2/0.8, 0.1/0.9, 0.15/0.85
    python experiments/dynamics_ablation.py --study history    # h = 1, 2, 3
    # the paper's scale (one GPU): a 600-episode dataset and the paper's training
    python experiments/dynamics_ablation.py --study loss --episodes 600 --epochs 120 --hidden 300

Metrics (host side, per frame, then mean ± std over test windows): CD is the mean
nearest-neighbour distance, ½(mean_x min_y |x−y| + mean_y min_x |x−y|)
(``soijax.costs.chamfer_mean(squared=False)``); EMD the
exact assignment's mean distance (``soijax.costs.exact_emd``); GD the geodesic
distance of ``soijax.costs.geodesic_distance``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from soijax import costs
from soijax.data.dataset import GenerateConfig, generate, load_dataset, split_episodes
from soijax.dynamics import DynState, ModelConfig, TrainConfig, load_checkpoint, train
from soijax.dynamics import model as model_lib
from soijax.dynamics.training import resume_path

STUDIES = {
    # name -> (label, TrainConfig overrides, ModelConfig overrides)
    "loss": [("CD", {"alpha": 1.0, "beta": 0.0}, {}), ("EMD", {"alpha": 0.0, "beta": 1.0}, {}),
             ("0.2 CD + 0.8 EMD", {"alpha": 0.2, "beta": 0.8}, {}),
             ("0.1 CD + 0.9 EMD", {"alpha": 0.1, "beta": 0.9}, {}),
             ("0.15 CD + 0.85 EMD", {"alpha": 0.15, "beta": 0.85}, {})],
    "history": [(f"h = {h}", {}, {"history": h}) for h in (1, 2, 3)],
}


def metrics_cm(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """CD (per-point mean, as ``experiments/sampling_table.py``), exact EMD and GD, in cm."""
    cd = float(costs.chamfer_mean(x, y, squared=False))
    return 100.0 * cd, 100.0 * costs.exact_emd(x, y), 100.0 * costs.geodesic_distance(x, y)


def test_windows(n_ep: int, n_frames: int, horizon: int, split, seed: int, count: int, rng) -> np.ndarray:
    """(count, 2) (episode, start frame) of test episodes with ``horizon`` frames after the start."""
    _, _, test = split_episodes(n_ep, split, seed)
    starts = np.arange(0, n_frames - horizon)
    pairs = np.array([(e, t) for e in test for t in starts])
    if len(pairs) == 0:
        raise ValueError(f"no test window of {horizon} steps: more episodes or a shorter --horizon")
    return pairs[rng.choice(len(pairs), min(count, len(pairs)), replace=False)]


def evaluate(mcfg: ModelConfig, params, particles, grippers, actions, pairs, horizon: int) -> np.ndarray:
    """(windows, horizon, 3) CD / EMD / GD in cm of the open-loop rollout from each window."""
    h = mcfg.history

    def window(e, t):
        frames = jnp.clip(t - h + 1 + jnp.arange(h), 0)
        state = DynState(jnp.asarray(particles)[e, frames], jnp.asarray(grippers)[e, t])
        acts = jax.lax.dynamic_slice_in_dim(jnp.asarray(actions)[e], t, horizon)
        return model_lib.rollout(mcfg, params, state, acts)[1]

    if params is None:  # the reference: nothing moves
        pred = np.repeat(particles[pairs[:, 0], pairs[:, 1]][:, None], horizon, axis=1)
    else:
        pred = np.asarray(jax.jit(jax.vmap(window))(jnp.asarray(pairs[:, 0]), jnp.asarray(pairs[:, 1])))
    out = np.zeros((len(pairs), horizon, 3))
    for i, (e, t) in enumerate(pairs):
        for k in range(horizon):
            out[i, k] = metrics_cm(pred[i, k], particles[e, t + 1 + k])
    return out


def table(study: str, results: dict, n_windows: int) -> str:
    rows = [f"| {study} variant | CD (cm) one step | EMD (cm) one step | GD (cm) one step | "
            f"CD (cm) horizon mean | EMD (cm) horizon mean | GD (cm) horizon mean | best epoch |",
            "|---|---|---|---|---|---|---|---|"]
    for label, r in results.items():
        m = np.asarray(r["metrics"])
        one, over = m[:, 0], m.mean(axis=1)
        cells = [f"{one[:, j].mean():.3f} ± {one[:, j].std():.3f}" for j in range(3)]
        cells += [f"{over[:, j].mean():.3f} ± {over[:, j].std():.3f}" for j in range(3)]
        rows.append(f"| {label} | " + " | ".join(cells) + f" | {r['best_epoch']} |")
    return "\n".join(rows) + f"\n\nmean ± std over {n_windows} test windows.\n"


def horizon_png(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(11, 3.2))
    for label, r in results.items():
        m = np.asarray(r["metrics"])
        steps = np.arange(1, m.shape[1] + 1)
        for j, ax in enumerate(axes):
            ax.plot(steps, m[:, :, j].mean(axis=0), marker="o", ms=3, label=label)
    for ax, name in zip(axes, ("CD", "EMD", "GD")):
        ax.set_xlabel("prediction horizon (steps)")
        ax.set_ylabel(f"{name} (cm)")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def add_evaluation_args(ap) -> None:
    """``--horizon``, ``--windows``, ``--seed``: which test windows are evaluated, and how far
    (``evaluate_checkpoint.py`` takes the same, so that its numbers compare with these)."""
    ap.add_argument("--horizon", type=int, default=10)
    ap.add_argument("--windows", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", choices=sorted(STUDIES), required=True)
    ap.add_argument("--out", default="experiments/results/dynamics")
    ap.add_argument("--data", default=None, help="an existing dataset directory (else one is generated in OUT/data)")
    ap.add_argument("--episodes", type=int, default=80)
    ap.add_argument("--actions", type=int, default=20)
    ap.add_argument("--particles", type=int, default=64)
    ap.add_argument("--object", default="bag")
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--hidden", type=int, default=64)
    add_evaluation_args(ap)
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.data is None:
        from soijax.sim.objects import preset

        obj = preset(args.object)
        data_dir = out / f"data_{args.object}_{args.episodes}x{args.actions}"
        gcfg = GenerateConfig(n_episodes=args.episodes, actions_per_episode=args.actions, n_particles=args.particles,
                              seed=args.seed, loop=obj.loop, sim=obj.sim, bounds=obj.bounds, object=obj.name)
        generate(gcfg, str(data_dir), progress=not args.quiet)  # resumes / reuses a finished directory
    else:
        data_dir = Path(args.data)
    ds = load_dataset(str(data_dir))
    particles, grippers, actions = (np.asarray(a) for a in ds.action_frames())
    rng = np.random.default_rng(args.seed)
    base_t = TrainConfig(epochs=args.epochs, seed=args.seed)
    pairs = test_windows(particles.shape[0], particles.shape[1], args.horizon, base_t.split, args.seed,
                         args.windows, rng)
    results = {}
    for label, t_over, m_over in STUDIES[args.study]:
        mcfg = dataclasses.replace(ModelConfig(hidden=args.hidden), **m_over)
        tcfg = dataclasses.replace(base_t, **t_over)
        name = "".join(c if c.isalnum() else "_" for c in label).strip("_")
        ckpt = out / f"{args.study}_{name}.msgpack"
        done = ckpt.exists() and not resume_path(ckpt).exists()
        if done:  # a finished run of the same settings is reused, not retrained
            ck = load_checkpoint(ckpt)
            same = ck.extra.get("train_config") == json.loads(json.dumps(dataclasses.asdict(tcfg))) \
                and ck.model_config == mcfg
            done = same and ck.extra.get("dataset") == str(data_dir)
        if not done:
            print(f"[{args.study}] training {label}", file=sys.stderr)
            train(particles, grippers, actions, mcfg, tcfg, checkpoint=ckpt, progress=not args.quiet,
                  extra={"dataset": str(data_dir)})
        ck = load_checkpoint(ckpt)
        m = evaluate(mcfg, ck.params, particles, grippers, actions, pairs, args.horizon)
        results[label] = {"metrics": m.tolist(), "best_epoch": ck.extra["epoch"], "val_loss": ck.extra["val_loss"],
                          "train_config": dataclasses.asdict(tcfg), "model_config": dataclasses.asdict(mcfg)}
        print(f"[{args.study}] {label}: one-step CD {m[:, 0, 0].mean():.3f} EMD {m[:, 0, 1].mean():.3f} "
              f"GD {m[:, 0, 2].mean():.3f} cm", file=sys.stderr)
    m = evaluate(ModelConfig(), None, particles, grippers, actions, pairs, args.horizon)
    results["no motion (reference)"] = {"metrics": m.tolist(), "best_epoch": "-", "val_loss": None}
    md = (f"# Dynamics study: {args.study}\n\n{args.episodes} episodes × {args.actions} actions ({args.object}), "
          f"{args.particles} particles, hidden {args.hidden}, {args.epochs} epochs, seed {args.seed}, "
          f"device {jax.devices()[0].device_kind}, jax {jax.__version__}, {datetime.date.today().isoformat()}; "
          f"horizon {args.horizon}.\n\n" + table(args.study, results, len(pairs)))
    (out / f"{args.study}.md").write_text(md)
    (out / f"{args.study}.json").write_text(json.dumps({"args": vars(args), "dataset": str(data_dir),
                                                        "windows": pairs.tolist(), "results": results}))
    horizon_png(results, out / f"{args.study}_horizon.png")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
