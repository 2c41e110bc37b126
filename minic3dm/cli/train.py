"""``python -m minic3dm.train``: fit the teacher, train C3DM into a run folder, resume it.

    python -m minic3dm.train --category car --steps 20000 --out runs/car
    python -m minic3dm.train --data DIR --recipe car --minutes 60 --out runs/mine --device cuda
    python -m minic3dm.train --mesh chair.obj --steps 1500 --out runs/chair
    python -m minic3dm.train --out runs/car --resume --steps 40000
    torchrun --nproc_per_node 4 -m minic3dm.train --category car --steps 20000 --batch-size 40 --device cuda --out runs/car

What one command does (the files: ``minic3dm.cli.runs``):

1. Settings. A new run records its settings in ``RUN/run.json``. Running the same command again
   continues the run; a command with other settings for a folder that holds a run is refused
   (naming what differs); ``--resume`` continues the run with its recorded settings (and its
   last limits unless ``--steps`` / ``--minutes`` are given).
2. The recipe (``runs.run_recipe``): the loss weights, features, networks and lifting steps of
   ``--recipe`` (default: the category's; ``mesh``, ``recipes.MESH``, for a mesh file; ``default``,
   the library defaults ``recipes.OWN_DATA``, for your own data), with the data's settings: the
   teacher's D, the training-set size, the image size and the fresh pools (each from the
   category's recipe unless an option gives it).
   The demo trains through the same ``Recipe`` methods, so that one command and the demo at the
   same options train alike.
3. Data: ``--category`` renders ``--n-train`` images at ``--image-size``, and so does ``--mesh FILE``
   (your own object as a rigid category: ``Category.from_mesh`` with its default keypoints and
   camera, ``data_synth.meshes``); ``--data DIR`` loads your
   folder (``minic3dm.userdata``) and holds out ``evaluate.protocol.PROTOCOL.test_fraction`` of its instances for
   ``python -m minic3dm.evaluate``. Synthetic categories also train on fresh samples
   (``recipe.fresh_source``), rendered every ``--fresh-every`` steps (``--fresh-pool 0``: the fixed set).
4. Teacher: C3DPO on the training keypoints (``recipe.fit_teacher``), saved in
   ``RUN/teacher.pt``, or loaded from there.
5. C3DM: ``fit_c3dm`` (the loop of ``train_c3dm``) with ``recipe.train_config`` (``train_config``), checkpointing to
   ``RUN/checkpoint.pt`` every ``--checkpoint-every`` steps and at the end; ``--steps`` counts
   all steps of the run, ``--minutes`` this command's training time. Ctrl-C (or SIGTERM) stops
   after the current step and writes the checkpoint (exit status 130); a second Ctrl-C aborts.
   At the end ``RUN/history.csv`` holds every step's loss terms.

Under ``torchrun`` each of the N processes computes ``--batch-size`` / N images of every batch
(``minic3dm.distributed``); rank 0 fits the teacher while the others wait, and alone writes
files. ``RUN`` must then be on a file system that every machine sees.
"""
from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

from minic3dm import recipes
from minic3dm.checkpoint import CheckpointError, load_checkpoint
from minic3dm.cli import runs
from minic3dm.cli.options import min_k_batch_problem, output_problem, positive, teacher_config
from minic3dm.distributed import Parallel
from minic3dm.train import TrainConfig, fit_c3dm
from minic3dm.userdata import UserDataError
from minic3dm.validation import check_device

RECIPES = ("default", recipes.MESH.name, *recipes.RECIPES)
DEFAULTS = {"seed": 0, "batch_size": TrainConfig.batch_size, "n_basis": None, "teacher_steps": None}
"""Settings of a new run that no option gave, besides those of the data's recipe (``runs.data_recipe``:
the training-set size, the image size, the fresh pools) and the recipe's name."""
STOPPED = 130  # exit status of a run stopped by Ctrl-C or SIGTERM (128 + SIGINT, the shell's convention)


def _new_run_defaults(category: str | None, mesh: str | None) -> dict:
    """The settings of a new run that no option gave: ``DEFAULTS``, the data's recipe's sizes and
    fresh pools, and the recipe (the category's, ``"mesh"`` for a mesh file, else ``"default"``)."""
    data = runs.data_recipe(category, mesh)
    recipe = recipes.MESH.name if mesh is not None else category if category in recipes.RECIPES else "default"
    return {**DEFAULTS, "n_train": data.n_train, "image_size": data.image_size, "fresh_pool": data.fresh_pool,
            "fresh_every": data.fresh_every, "recipe": recipe}


# ----------------------------------------------------------------------------- options


def _parser() -> argparse.ArgumentParser:
    from data_synth import CATEGORIES

    parser = argparse.ArgumentParser(prog="python -m minic3dm.train", description=__doc__.split("\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n".join(__doc__.split("\n")[2:7]))
    data = parser.add_mutually_exclusive_group()
    data.add_argument("--category", choices=CATEGORIES, help="a synthetic category to render")
    data.add_argument("--data", type=Path, help="your own dataset folder (see minic3dm.userdata)")
    data.add_argument("--mesh", type=Path, help="your own object: a mesh file (.ply .obj .stl .off .glb) to render")
    parser.add_argument("--recipe", choices=RECIPES,
                        help="training settings by name (default: the category's; 'mesh' for --mesh, "
                             "'default' for --data)")
    limits = parser.add_mutually_exclusive_group()
    limits.add_argument("--steps", type=positive(int), help="train until the run has this many steps")
    limits.add_argument("--minutes", type=positive(float), help="train for this many minutes of wall clock")
    parser.add_argument("--out", type=Path, required=True, help="the run folder")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out with its own settings")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (under torchrun: cpu or cuda)")
    parser.add_argument("--seed", type=int, help=f"seed of the data, teacher and training (default {DEFAULTS['seed']})")
    parser.add_argument("--batch-size", type=positive(int),
                        help=f"images per batch, of all processes together (default {DEFAULTS['batch_size']})")
    parser.add_argument("--n-train", type=positive(int), help=f"rendered training images (default: the recipe's, {recipes.Recipe.n_train})")
    parser.add_argument("--image-size", type=positive(int),
                        help=f"rendered image side, a multiple of 16 (default: the recipe's, {recipes.Recipe.image_size})")
    parser.add_argument("--n-basis", type=positive(int), help="teacher basis size D (default: the category's)")
    parser.add_argument("--teacher-steps", type=positive(int),
                        help="C3DPO steps of each stage (default: C3DPOConfig's)")
    parser.add_argument("--fresh-pool", type=int,
                        help=f"samples rendered per fresh pool (default: the recipe's, {recipes.Recipe.fresh_pool} for a --category; "
                             f"0: the fixed set)")
    parser.add_argument("--fresh-every", type=positive(int), help=f"steps between fresh pools (default: the recipe's, {recipes.Recipe.fresh_every})")
    parser.add_argument("--checkpoint-every", type=positive(int), default=100, help="steps between checkpoints")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    return parser


def _settings(args, parser) -> tuple[dict, dict]:
    """(the run's settings, this command's limits) from the options and ``--out``'s run."""
    given = {key: getattr(args, key) for key in runs.SETTINGS}
    try:
        recorded = runs.read_run(args.out) if args.out.is_dir() else None
    except runs.RunError as error:
        parser.error(f"argument --out: {error}")
    for key in ("data", "mesh"):
        if given[key] is not None:
            given[key] = str(given[key].resolve())
    if args.resume:
        if recorded is None:
            parser.error(f"argument --resume: {args.out} holds no run to continue (no {runs.RUN_JSON})")
        settings = recorded["settings"]
        clashes = [f"{key}: {settings[key]!r} in the run, {value!r} given" for key, value in given.items()
                   if value is not None and value != settings[key]]
        if clashes:
            parser.error(f"argument --resume: the options contradict the run in {args.out}: " + "; ".join(clashes))
        limits = recorded["limits"] if args.steps is None and args.minutes is None else {
            "steps": args.steps, "minutes": args.minutes}
        return settings, limits
    if given["category"] is None and given["data"] is None and given["mesh"] is None:
        parser.error("one of the arguments --category --data --mesh is required (or --resume)")
    if args.steps is None and args.minutes is None:
        parser.error("one of the arguments --steps --minutes is required (or --resume)")
    settings = _new_run_defaults(given["category"], given["mesh"])
    settings.update({key: value for key, value in given.items() if value is not None})
    settings = {key: settings.get(key) for key in runs.SETTINGS}
    if recorded is not None and runs.setting_differences(recorded["settings"], settings):
        parser.error(f"argument --out: {args.out} holds a run with other settings ("
                     + "; ".join(runs.setting_differences(recorded["settings"], settings))
                     + "); run the same command to continue it, --out DIR --resume to continue it with its "
                       "settings, or choose another --out")
    return settings, {"steps": args.steps, "minutes": args.minutes}


def _check_settings(settings: dict, parser, world_size: int) -> None:
    """The checks of the settings that need no data (argparse errors)."""
    from data_synth.dataset import MAX_IMAGE_SIZE

    if settings["seed"] < 0:
        parser.error(f"argument --seed: must be >= 0, got {settings['seed']}")
    rendered = settings["category"] is not None or settings["mesh"] is not None
    if rendered and (settings["image_size"] % 16 or settings["image_size"] > MAX_IMAGE_SIZE):
        parser.error(f"argument --image-size: must be a multiple of 16 up to {MAX_IMAGE_SIZE}, "
                     f"got {settings['image_size']}")
    if settings["fresh_pool"] < 0 or (settings["fresh_pool"] and not rendered):
        parser.error(f"argument --fresh-pool: must be >= 0, and 0 with --data (fresh samples are rendered), "
                     f"got {settings['fresh_pool']}")
    B = settings["batch_size"]
    if B % world_size:
        parser.error(f"argument --batch-size: {B} images do not split evenly over the {world_size} processes; "
                     f"give a multiple of {world_size}")
    if settings["fresh_pool"] and settings["fresh_pool"] < B:
        parser.error(f"argument --fresh-pool: must hold at least a batch (--batch-size {B}), got "
                     f"{settings['fresh_pool']}")


def _check_data(settings: dict, train: list[dict], recipe: recipes.Recipe, parser, world_size: int) -> None:
    """The checks that need the training data and the run's recipe."""
    B = settings["batch_size"]
    if recipe.weights.w_percep and min_k_batch_problem(B, world_size):
        parser.error(min_k_batch_problem(B, world_size))
    pool = settings["fresh_pool"] or len(train)
    if B > pool:
        parser.error(f"argument --batch-size: {B} is more than the {pool} training images it is drawn from")


def parse_args(argv=None) -> argparse.Namespace:
    """The options, with ``settings``, ``limits`` and the ``parser`` (for later argparse errors)."""
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        check_device(args.device, "argument --device")
    except ValueError as error:
        parser.error(str(error))
    problem = output_problem(args.out)
    if problem:
        parser.error(f"argument --out: {problem}")
    args.settings, args.limits = _settings(args, parser)
    _check_settings(args.settings, parser, int(os.environ.get("WORLD_SIZE", "1")))
    args.parser = parser
    return args


# ----------------------------------------------------------------------------- training


@contextmanager
def _stop_on_signals(parallel: Parallel):
    """Ctrl-C (SIGINT) and SIGTERM ask the loop to stop after the current step (a checkpoint
    follows); a second one acts as before (Ctrl-C: KeyboardInterrupt)."""
    if threading.current_thread() is not threading.main_thread():  # signals reach the main thread only
        yield
        return
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def stop(signum, frame):
        parallel.request_stop()
        for s, handler in previous.items():
            signal.signal(s, handler)
        if parallel.writer:
            print(f"\n{signal.Signals(signum).name}: stopping after this step to write a checkpoint "
                  f"(Ctrl-C again to abort)", file=sys.stderr, flush=True)

    for s in previous:
        signal.signal(s, stop)
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _teacher(args, parallel: Parallel, train: list[dict], recipe: recipes.Recipe):
    """The run's teacher (``recipe.fit_teacher``): loaded from ``RUN/teacher.pt``, or fitted by
    rank 0 and saved there; set to lift fresh pools as the recipe says (``recipe.lifting``)."""
    path, settings = args.out / runs.TEACHER, args.settings
    if parallel.writer and not path.exists():
        print(f"teacher: C3DPO on {len(train)} images (D = {recipe.n_basis})", flush=True)
        runs.save_teacher(path, recipe.fit_teacher(train, settings["seed"], config=teacher_config(settings["teacher_steps"]),
                                                   progress=True))
    parallel.wait_for_rank_0()
    if not path.exists():
        raise runs.RunError(f"{path}: rank 0 wrote the teacher there, but this process does not see it; the run "
                            f"folder must be on a file system that every machine sees")
    teacher = runs.load_teacher(path)
    fitted_on = (len(teacher.alpha), teacher.basis.shape[1])
    if fitted_on != (len(train), train[0]["keypoints"].shape[0]):
        raise runs.RunError(f"{path} was fitted on {fitted_on[0]} images of {fitted_on[1]} keypoints, the run trains "
                            f"on {len(train)} of {train[0]['keypoints'].shape[0]}: delete it to fit the teacher anew")
    return recipe.lifting(teacher)


def train_config(args, recipe: recipes.Recipe, sample: dict, teacher, device: str) -> TrainConfig:
    """The run's ``TrainConfig``: ``recipe.train_config`` with this command's limits, the run's
    seed and batch size, the device, checkpointing into ``RUN`` and the progress bar."""
    settings = args.settings
    return recipe.train_config(sample, teacher, max_steps=args.limits["steps"], max_minutes=args.limits["minutes"],
                               seed=settings["seed"], batch_size=settings["batch_size"], device=device,
                               checkpoint_path=str(args.out / runs.CHECKPOINT), checkpoint_every=args.checkpoint_every,
                               progress=not args.no_progress)


def _train(args, parallel: Parallel) -> int:
    from data_synth.meshes import MeshError

    settings, out, say = args.settings, args.out, (print if parallel.writer else lambda *a, **k: None)
    try:
        train, category = runs.training_data(settings, progress=parallel.writer and not args.no_progress)
    except UserDataError as error:
        args.parser.error(f"argument --data: {error}")
    except MeshError as error:
        args.parser.error(f"argument --mesh: {error}")
    recipe = runs.run_recipe(settings)
    _check_data(settings, train, recipe, args.parser, parallel.world_size)
    if parallel.writer:
        out.mkdir(parents=True, exist_ok=True)
        runs.write_run(out, settings, args.limits)
    teacher = _teacher(args, parallel, train, recipe)
    config = train_config(args, recipe, train[0], teacher, str(parallel.device))
    start = load_checkpoint(out / runs.CHECKPOINT)["step"] if (out / runs.CHECKPOINT).exists() else 0
    processes = f" on {parallel.world_size} processes" if parallel.world_size > 1 else ""
    say(f"C3DM: recipe {settings['recipe']!r}, {'resuming from step ' + str(start) if start else 'from scratch'}"
        f"{processes}, device {parallel.device}", flush=True)
    if config.max_steps is not None and start >= config.max_steps:
        say(f"the run already has {start} steps (--steps {config.max_steps}): nothing to train")
        return 0
    begin = time.monotonic()
    with _stop_on_signals(parallel):
        result = fit_c3dm(train, teacher, config, fresh_source=recipe.fresh_source(category=category), parallel=parallel)
    seconds, steps = time.monotonic() - begin, result.steps - start
    if parallel.writer:
        runs.write_history(out / runs.HISTORY, result.history)
    say(f"trained steps {start + 1}-{result.steps} in {seconds:.1f} s ({seconds / max(steps, 1):.3f} s/step "
        f"with start-up); wrote {out / runs.CHECKPOINT} and {out / runs.HISTORY}", flush=True)
    if result.stopped and (config.max_steps is None or result.steps < config.max_steps):
        say(f"stopped at step {result.steps}: run the same command, or --out {out} --resume, to continue",
            flush=True)
        return STOPPED
    return 0


def main(argv=None) -> int:
    """Runs the command; returns its exit status (argparse errors exit with 2)."""
    args = parse_args(argv)
    try:
        parallel = Parallel.from_environment(args.device)
    except ValueError as error:
        args.parser.error(str(error))
    try:
        return _train(args, parallel)
    except (CheckpointError, runs.RunError, UserDataError) as error:
        args.parser.error(str(error))
    except KeyboardInterrupt:
        print("interrupted before training could stop cleanly; what was written is intact", file=sys.stderr)
        return STOPPED
    finally:
        parallel.close()
