"""Evaluate a trained model on a dataset's test split: CD, exact EMD and GD over the horizon.

The metrics, windows and table are :mod:`soijax.models.evaluation`'s, as in
``dynamics_ablation.py`` (same split, same definitions), for a checkpoint trained
elsewhere, e.g. on a GPU machine at the paper's scale:

    python experiments/evaluate_checkpoint.py CKPT.msgpack DATASET_DIR --out experiments/results/dynamics/paper_bag

writes ``<out>.md`` (mean ± std, cm, with the no-motion reference), ``<out>.json`` and
``<out>_horizon.png``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path

import jax
import numpy as np

from soijax.config import add_options, from_options
from soijax.data import load_dataset
from soijax.models import ModelConfig, load_model
from soijax.models import evaluation as ev


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("dataset")
    ap.add_argument("--out", required=True, help="path prefix of the .md, .json and _horizon.png written")
    add_options(ap, "test", ev.WindowOptions())
    ap.add_argument("--label", default="model")
    args = ap.parse_args(argv)
    test = from_options(args, "test", ev.WindowOptions())
    ck = load_model(args.checkpoint)
    ds = load_dataset(args.dataset)
    particles, grippers, actions = (np.asarray(a) for a in ds.action_frames())
    split = tuple(ck.extra.get("train_config", {}).get("split", (0.7, 0.15, 0.15)))
    seed = ck.extra.get("train_config", {}).get("seed", test.seed)
    pairs = ev.sample_test_windows(
        particles.shape[0],
        particles.shape[1],
        test.horizon,
        split,
        seed,
        test.windows,
        np.random.default_rng(test.seed),
    )
    results = {}
    m = ev.evaluate_model(ck.model.config, ck.params, particles, grippers, actions, pairs, test.horizon)
    results[args.label] = {
        "metrics": m.tolist(),
        "best_epoch": ck.extra.get("epoch", "-"),
        "val_loss": ck.extra.get("val_loss"),
    }
    ref = ev.evaluate_model(ModelConfig(), None, particles, grippers, actions, pairs, test.horizon)
    results["no motion (reference)"] = {"metrics": ref.tolist(), "best_epoch": "-", "val_loss": None}
    c = ck.model.config
    md = (
        f"# {args.label}\n\nCheckpoint `{args.checkpoint}` (hidden {c.hidden}, {c.propagation_steps} "
        f"message-passing steps, h={c.history}; trained on `{ck.extra.get('dataset', '?')}`), evaluated on the "
        f"test split of `{args.dataset}` ({particles.shape[0]} episodes, {particles.shape[2]} particles); "
        f"horizon {test.horizon}; device {jax.devices()[0].device_kind}, jax {jax.__version__}, "
        f"{datetime.date.today().isoformat()}.\n\n" + ev.metrics_table("model", results, len(pairs))
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".md").write_text(md)
    out.with_suffix(".json").write_text(json.dumps({"args": vars(args), "windows": pairs.tolist(), "results": results}))
    ev.horizon_png(results, out.with_name(out.name + "_horizon.png"))
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
