"""``python -m minic3dm.evaluate RUN``: the held-out metrics of a trained run, as the demo scores them.

    python -m minic3dm.evaluate runs/car
    python -m minic3dm.evaluate runs/mine --data TEST_DIR

The model is the run's last checkpoint (``RUN/checkpoint.pt``). The held-out images are the
run's (``minic3dm.cli.runs``: ``--n-test`` rendered images of new instances for a synthetic
category, the held-out instances of a ``--data`` folder), or every image of ``--data DIR``
(a folder in the layout of ``minic3dm.userdata``). The metrics and baselines are the demo's
(``evaluate.protocol``): d_depth, canonical-map error (after the alignment fitted on the run's training
images), d_pcl of the 360 deg shape, where the data's ground truth allows them. Prints the
table and writes it to ``RUN/evaluation.json`` (or ``--json``).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from minic3dm import demo
from minic3dm.evaluate import protocol
from minic3dm.checkpoint import CheckpointError
from minic3dm.cli import runs
from minic3dm.cli.options import positive
from minic3dm.io import write_text
from minic3dm.userdata import UserDataError, load_user_dataset
from minic3dm.validation import check_device


def _evaluate(model, teacher, category, train: list[dict], test: list[dict]) -> list[dict]:
    """Rows of the results table: the library's held-out protocol (``evaluate.protocol``), as
    the demo scores; ``category`` None leaves out the baselines that need the synthetic category."""
    rows, _ = protocol.evaluate(model, protocol.HeldOut(train, test, teacher, category))
    return rows


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m minic3dm.evaluate", description=__doc__.split("\n")[0])
    parser.add_argument("run", type=Path, help="a run folder of python -m minic3dm.train")
    parser.add_argument("--data", type=Path, help="score every image of this dataset folder instead")
    parser.add_argument("--n-test", type=positive(int), default=40,
                        help="rendered held-out images of a synthetic run (default 40, the demo's)")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--json", type=Path, help="where the table goes (default RUN/evaluation.json)")
    args = parser.parse_args(argv)
    try:
        check_device(args.device, "argument --device")
        args.settings = runs.require_run(args.run)["settings"]
    except (ValueError, runs.RunError) as error:
        parser.error(str(error))
    args.parser = parser
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    parser, settings = args.parser, args.settings
    try:
        test = None if args.data is None else load_user_dataset(args.data).samples
        model, step = runs.load_model(args.run, args.device)
        teacher = runs.run_recipe(settings).lifting(runs.load_teacher(args.run / runs.TEACHER))  # lifts as the demo's
        train, category = runs.training_data(settings)
        if test is None:
            test, source = runs.held_out_data(settings, args.n_test), f"{args.run}'s held-out images"
        else:
            category, source = None, str(args.data)  # the category's baselines need rendered samples
    except (CheckpointError, UserDataError) as error:
        parser.error(str(error))
    size, camera = model.config.image_size, model.config.camera_model
    if test[0]["image"].shape[-1] != size or test[0]["camera"] != camera:
        parser.error(f"argument --data: {args.data} holds {test[0]['camera']} images of "
                     f"{test[0]['image'].shape[-1]} x {test[0]['image'].shape[-1]}, the run's model takes {camera} "
                     f"images of {size} x {size}")
    rows = _evaluate(model, teacher, category, train, test)
    text = demo.table(rows, camera, len(test))
    note = f"{args.run} at step {step}, {len(test)} images: {source}"
    if "depth" not in test[0]:
        note += "; no ground truth (ground_truth.npz), so no metrics"
    print(text + "\n\n" + note)
    path = args.json or args.run / runs.EVALUATION
    write_text(path, json.dumps({"run": str(args.run), "step": step, "images": len(test), "source": source,
                                 "rows": rows}, indent=2) + "\n")
    print(f"wrote {path}")
    return 0
