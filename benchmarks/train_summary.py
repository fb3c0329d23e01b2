"""Summarise a training run for benchmarks/RESULTS.md: epochs done, seconds, best epoch.

Reads the checkpoint and the history of every epoch: ``<ckpt>.history.json`` (written by
``soijax train`` at the end) or, for a run cut short, its resumable state (the checkpoint
itself holds the history up to its best epoch only).

    python benchmarks/train_summary.py CKPT.msgpack [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import sys

import jax


def summary(ckpt: str) -> dict:
    from flax import serialization

    from soijax.dynamics import load_checkpoint
    from soijax.dynamics.training import resume_path

    from pathlib import Path

    extra = load_checkpoint(ckpt).extra
    history, complete = extra["history"], False
    resume, full = resume_path(ckpt), Path(ckpt).with_suffix(".history.json")
    if full.exists():
        history, complete = json.loads(full.read_text()), True
    elif resume.exists():  # cut short: the resumable state has every epoch done
        history = json.loads(serialization.msgpack_restore(resume.read_bytes())["history"])
    seconds = [h["seconds"] for h in history]
    epochs = extra["train_config"]["epochs"]
    return {
        "epochs_done": len(history), "epochs": epochs, "complete": complete and len(history) == epochs,
        "best_epoch": extra["epoch"], "best_val": extra["val_loss"], "seconds": sum(seconds),
        # the first epoch holds the compile; the others give the steady rate
        "first_epoch_s": seconds[0] if seconds else None,
        "epoch_s_median": sorted(seconds[1:])[len(seconds[1:]) // 2] if len(seconds) > 1 else None,
        "device": jax.devices()[0].device_kind, "jax": jax.__version__,
        "train_config": extra["train_config"], "dataset_fingerprint": extra["dataset_fingerprint"],
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    out = summary(args.checkpoint)
    json.dump(out, sys.stdout, indent=1)
    print()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
