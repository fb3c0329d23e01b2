"""Summarise a training run for benchmarks/RESULTS.md: epochs done, seconds, best epoch.

Reads the checkpoint and the history of every epoch: ``<ckpt>.history.json`` (written by
``soijax train`` at the end) or, for a run cut short, its resumable state (the checkpoint
itself holds the history up to its best epoch only).

    python benchmarks/train_summary.py CKPT.msgpack [--json OUT.json] [--no-write]
    python benchmarks/train_summary.py --from-json OUT.json   # record a GPU machine's summary
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path

import jax
from _common import record_json

from soijax.tasks.results import write_training_row


def summary(ckpt: str) -> dict:
    from soijax.models import load_model
    from soijax.models.resume import read_resume, resume_path

    extra = load_model(ckpt).extra
    history, complete = extra["history"], False
    resume, full = resume_path(ckpt), Path(ckpt).with_suffix(".history.json")
    if full.exists():
        history, complete = json.loads(full.read_text()), True
    elif resume.exists():  # cut short: the resumable state has every epoch done
        history = json.loads(read_resume(resume)["history"])
    seconds = [h["seconds"] for h in history]
    epochs = extra["train_config"]["epochs"]
    return {
        "epochs_done": len(history),
        "epochs": epochs,
        "complete": complete and len(history) == epochs,
        "best_epoch": extra["epoch"],
        "best_val": extra["val_loss"],
        "seconds": sum(seconds),
        # the first epoch holds the compile; the others give the steady rate
        "first_epoch_s": seconds[0] if seconds else None,
        "epoch_s_median": sorted(seconds[1:])[len(seconds[1:]) // 2] if len(seconds) > 1 else None,
        "device": jax.devices()[0].device_kind,
        "jax": jax.__version__,
        "date": datetime.date.today().isoformat(),
        "train_config": extra["train_config"],
        "dataset_fingerprint": extra["dataset_fingerprint"],
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", nargs="?")
    ap.add_argument("--json", default=None)
    ap.add_argument("--no-write", action="store_true", help="do not touch benchmarks/RESULTS.md")
    ap.add_argument("--from-json", nargs="+", default=None, help="record summaries written elsewhere")
    ap.add_argument("--dataset-note", default=None, help="how the dataset was made, for the table")
    args = ap.parse_args(argv)
    if args.from_json:
        record_json(args.from_json, write_training_row)
        return
    if not args.checkpoint:
        ap.error("give a checkpoint or --from-json")
    out = summary(args.checkpoint)
    if args.dataset_note:
        out["dataset_note"] = args.dataset_note
    json.dump(out, sys.stdout, indent=1)
    print()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    if not args.no_write:
        write_training_row(out)


if __name__ == "__main__":
    main()
