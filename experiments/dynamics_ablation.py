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

The test windows, the metrics (CD, exact EMD, GD in cm), the table and the figure are
:mod:`soijax.models.evaluation`'s, which ``evaluate_checkpoint.py`` uses too.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import sys
from pathlib import Path

import jax
import numpy as np

from soijax.config import add_options, from_options
from soijax.data import GenerateConfig, generate, load_dataset
from soijax.models import GNN, ModelConfig, TrainConfig, load_model, train
from soijax.models import evaluation as ev
from soijax.models.training import resume_path
from soijax.sim.objects import preset

STUDIES = {
    # name -> (label, CostConfig overrides of the training loss, ModelConfig overrides)
    "loss": [
        ("CD", {"alpha": 1.0, "beta": 0.0}, {}),
        ("EMD", {"alpha": 0.0, "beta": 1.0}, {}),
        ("0.2 CD + 0.8 EMD", {"alpha": 0.2, "beta": 0.8}, {}),
        ("0.1 CD + 0.9 EMD", {"alpha": 0.1, "beta": 0.9}, {}),
        ("0.15 CD + 0.85 EMD", {"alpha": 0.15, "beta": 0.85}, {}),
    ],
    "history": [(f"h = {h}", {}, {"history": h}) for h in (1, 2, 3)],
}


def variant_configs(base_t: TrainConfig, hidden: int, cost_over: dict, model_over: dict):
    """``(ModelConfig, TrainConfig)`` of one variant: the base with its overrides."""
    mcfg = dataclasses.replace(ModelConfig(hidden=hidden), **model_over)
    return mcfg, dataclasses.replace(base_t, cost=dataclasses.replace(base_t.cost, **cost_over))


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
    add_options(ap, "test", ev.WindowOptions())
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    test = from_options(args, "test", ev.WindowOptions())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.data is None:
        obj = preset(args.object)
        data_dir = out / f"data_{args.object}_{args.episodes}x{args.actions}"
        gcfg = GenerateConfig(
            n_episodes=args.episodes,
            actions_per_episode=args.actions,
            n_particles=args.particles,
            seed=test.seed,
            loop=obj.loop,
            sim=obj.sim,
            bounds=obj.bounds,
            object=obj.name,
        )
        generate(gcfg, str(data_dir), progress=not args.quiet)  # resumes / reuses a finished directory
    else:
        data_dir = Path(args.data)
    ds = load_dataset(str(data_dir))
    particles, grippers, actions = (np.asarray(a) for a in ds.action_frames())
    rng = np.random.default_rng(test.seed)
    base_t = TrainConfig(epochs=args.epochs, seed=test.seed)
    pairs = ev.sample_test_windows(
        particles.shape[0], particles.shape[1], test.horizon, base_t.split, test.seed, test.windows, rng
    )
    results = {}
    for label, cost_over, m_over in STUDIES[args.study]:
        mcfg, tcfg = variant_configs(base_t, args.hidden, cost_over, m_over)
        name = "".join(c if c.isalnum() else "_" for c in label).strip("_")
        ckpt = out / f"{args.study}_{name}.msgpack"
        done = ckpt.exists() and not resume_path(ckpt).exists()
        if done:  # a finished run of the same settings is reused, not retrained
            ck = load_model(ckpt)
            same = (
                ck.extra.get("train_config") == json.loads(json.dumps(dataclasses.asdict(tcfg)))
                and ck.model.config == mcfg
            )
            done = same and ck.extra.get("dataset") == str(data_dir)
        if not done:
            print(f"[{args.study}] training {label}", file=sys.stderr)
            # the dataset's scene goes into the checkpoint, so that a variant can run the demo
            train(
                GNN(mcfg, particles.shape[2]),
                particles,
                grippers,
                actions,
                tcfg,
                checkpoint=ckpt,
                progress=not args.quiet,
                extra={"dataset": str(data_dir)},
                scene=ds.scene,
            )
        ck = load_model(ckpt)
        m = ev.evaluate_model(mcfg, ck.params, particles, grippers, actions, pairs, test.horizon)
        results[label] = {
            "metrics": m.tolist(),
            "best_epoch": ck.extra["epoch"],
            "val_loss": ck.extra["val_loss"],
            "train_config": dataclasses.asdict(tcfg),
            "model_config": dataclasses.asdict(mcfg),
        }
        print(
            f"[{args.study}] {label}: one-step CD {m[:, 0, 0].mean():.3f} EMD {m[:, 0, 1].mean():.3f} "
            f"GD {m[:, 0, 2].mean():.3f} cm",
            file=sys.stderr,
        )
    m = ev.evaluate_model(ModelConfig(), None, particles, grippers, actions, pairs, test.horizon)
    results["no motion (reference)"] = {"metrics": m.tolist(), "best_epoch": "-", "val_loss": None}
    md = (
        f"# Dynamics study: {args.study}\n\n{args.episodes} episodes × {args.actions} actions ({args.object}), "
        f"{args.particles} particles, hidden {args.hidden}, {args.epochs} epochs, seed {test.seed}, "
        f"device {jax.devices()[0].device_kind}, jax {jax.__version__}, {datetime.date.today().isoformat()}; "
        f"horizon {test.horizon}.\n\n" + ev.metrics_table(args.study, results, len(pairs))
    )
    (out / f"{args.study}.md").write_text(md)
    (out / f"{args.study}.json").write_text(
        json.dumps({"args": vars(args), "dataset": str(data_dir), "windows": pairs.tolist(), "results": results})
    )
    ev.horizon_png(results, out / f"{args.study}_horizon.png")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
