"""Tests of minic3dm.distributed on the CPU (gloo): two processes train as one, stop together,
resume, and a 2-process ``torchrun`` of ``python -m minic3dm.train`` killed with SIGKILL continues
from its checkpoint.

Tolerance. A batch of B = 4 on one process against B / 2 on each of two: the loss terms that are
means over the images of a batch (all of Eq. 19 but the min-k perceptual loss and a partial
L_tex, which see only a process's images and are set aside here: ``w_percep = 0``,
``tex_images = None``) then have the same gradient up to rounding. The comparison trains in
float64 (``TrainConfig.dtype``): in float32 the rounding of gloo's all-reduce against one
process's batch sum, amplified by Adam in the directions of near-zero gradient, moved the weights
by 2e-4 and the terms by 1.2e-5 relative over 20 steps, and a one-process run on 1 thread against
2 threads differed by as much, so a float32 tolerance is a property of one CPU. In float64 we
require every logged term to agree to a relative 1e-9 and every weight to 1e-9 (measured on
1 and 2 threads for the one-process run: 2.7e-15 and 1.3e-14); a run without the gradient average
(rank 0 learning from its half of each batch only) moves the weights by 4.6e-3, six orders of
magnitude above that tolerance, which the test checks too. The two checkpoints' depth maps (float64
models) must agree to 1e-9 of their range.
"""
import dataclasses
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from data_synth import get_category, make_dataset
from minic3dm import train as train_module
from minic3dm.checkpoint import load_checkpoint
from minic3dm.cli import runs
from minic3dm.distributed import Parallel
from minic3dm.model import C3DM
from minic3dm import recipes
from minic3dm.train import TrainConfig, default_model_config, train_c3dm

pytestmark = pytest.mark.slow  # every test trains, two of them in several processes
STEPS, BATCH, STOP_AT = 20, 4, 7
TERMS_RTOL, WEIGHTS_ATOL = 1e-9, 1e-9  # float64; the module docstring's tolerances
ENV = {**os.environ, "OMP_NUM_THREADS": "1",
       "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")])}


def tiny_car():
    """16 car images at 32 x 32 (8 instances) and the ground-truth teacher (as tests/test_train.py)."""
    category = get_category("car")
    data = make_dataset(category, 16, seed=3, image_size=32, n_instances=8)
    X0, fields = category.template_mesh()[0], category.deformation_fields
    mean = category.keypoints_on(X0)
    basis = torch.stack([mean] + [category.keypoints_on(X0 + fields[:, d]) - mean for d in range(fields.shape[1])])
    alpha, R = torch.from_numpy(data.arrays["alpha"]), torch.from_numpy(data.arrays["R"])
    return data, SimpleNamespace(basis=basis, alpha=alpha, R=R)


def config(data, path: Path) -> TrainConfig:
    """The car recipe with the terms that see only a process's images set aside, in float64 (module docstring)."""
    weights = dataclasses.replace(recipes.get("car").weights, w_percep=0.0, tex_images=None, w_mask=1.0,
                                  mask_samples=200)
    return TrainConfig(batch_size=BATCH, max_steps=STEPS, seed=0, weights=weights, features="photometric",
                       model=default_model_config(data[0], 5, phi_context=True), progress=False,
                       checkpoint_path=str(path), checkpoint_every=5, dtype="float64")


class Recording(Parallel):
    """A ``Parallel`` that keeps the indices of the share of each batch it computes."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.shares = []

    def shard(self, indices):
        share = super().shard(indices)
        self.shares.append(share.tolist())
        return share


class HalfOnly(Parallel):
    """Rank 0 of a run that never averages its gradients: it learns from its half of each batch only."""

    def shard(self, indices):
        return indices[: len(indices) // 2]


class StopDuring(Parallel):
    """A rank 1 that asks to stop during step ``at``, as the Ctrl-C handler of the command line does."""

    def __init__(self, rank: int, world_size: int, device: str, at: int):
        super().__init__(rank, world_size, device)
        self.at, self.steps = at, 0

    def after_step(self, logged):
        self.steps += 1
        if self.rank == 1 and self.steps == self.at:
            self.request_stop()
        return super().after_step(logged)


def _worker(rank: int, port: int, folder: Path) -> None:
    """One of two ranks: a straight run, a run that rank 1 stops, its resumption; results to a file."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE="2",
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    writes, save = [], train_module.save_checkpoint
    train_module.save_checkpoint = lambda path, state: (writes.append(Path(path).name), save(path, state))[-1]
    data, teacher = tiny_car()
    parallel = Recording.from_environment("cpu")
    try:
        straight = train_c3dm(data, teacher, config(data, folder / "ddp.pt"), parallel=parallel)
        stopping = StopDuring(rank, 2, "cpu", at=STOP_AT)
        stopped = train_c3dm(data, teacher, config(data, folder / "stopped.pt"), parallel=stopping)
        resumed = train_c3dm(data, teacher, config(data, folder / "stopped.pt"), parallel=parallel)
        torch.save({"straight": straight.history, "weights": straight.state_dict(), "shares": parallel.shares[:STEPS],
                    "stopped": stopped.history,
                    "stopped_flag": stopping.stopped, "resumed": resumed.history,
                    "resumed_weights": resumed.state_dict(), "writes": writes}, folder / f"rank{rank}.pt")
    finally:
        parallel.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def relative_difference(a: float, b: float) -> float:
    return abs(a - b) / max(abs(a), abs(b), 1e-12)


def test_two_gloo_processes_reproduce_one_stop_together_and_resume(tmp_path):
    torch.set_num_threads(1)
    mp.spawn(_worker, args=(free_port(), tmp_path), nprocs=2)
    rank0, rank1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    data, teacher = tiny_car()
    one_process = Recording()  # world size 1: computes the whole batch, as without parallel
    single = train_c3dm(data, teacher, config(data, tmp_path / "single.pt"), parallel=one_process)

    # each rank computes its half of the batch the one process draws
    for step, batch in enumerate(one_process.shares):
        assert rank0["shares"][step] + rank1["shares"][step] == batch and len(batch) == BATCH, step

    # the history is the whole batch's on both ranks, and that of the one-process run
    assert rank0["straight"] == rank1["straight"] and len(rank0["straight"]) == STEPS
    for step, (one, two) in enumerate(zip(single.history, rank0["straight"])):
        assert one.keys() == two.keys() == {"pr", "repro", "emb_align", "mask", "tex", "total"}
        assert max(relative_difference(one[k], two[k]) for k in one) < TERMS_RTOL, step
    for name, value in single.state_dict().items():
        assert torch.allclose(value, rank0["weights"][name], rtol=0, atol=WEIGHTS_ATOL), name
    # the tolerances tell a missing gradient average apart
    half = train_c3dm(data, teacher, config(data, tmp_path / "half.pt"), parallel=HalfOnly())
    assert max((value - half.state_dict()[name]).abs().max() for name, value in single.state_dict().items()) \
        > 1e6 * WEIGHTS_ATOL
    assert rank1["writes"] == [] and rank0["writes"].count("ddp.pt") == STEPS // 5 + 1  # rank 0 alone writes

    # a stop asked for by rank 1 ends both ranks after the same step; the resumed run is the straight one
    assert rank0["stopped_flag"] and rank1["stopped_flag"]
    assert len(rank0["stopped"]) == len(rank1["stopped"]) == STOP_AT
    assert load_checkpoint(tmp_path / "stopped.pt")["step"] == STEPS
    assert rank0["resumed"] == rank0["straight"]
    for name, value in rank0["weights"].items():
        assert torch.equal(value, rank0["resumed_weights"][name]), name

    # both checkpoints load into the same model, which reconstructs the same depth
    models = [C3DM.from_blob(load_checkpoint(tmp_path / f)["model"]).double() for f in ("single.pt", "ddp.pt")]
    assert models[0].config == models[1].config
    assert models[0].state_dict().keys() == models[1].state_dict().keys()
    images, masks = torch.from_numpy(data.arrays["image"][:4]).double(), torch.from_numpy(data.arrays["mask"][:4])
    depths = [m.reconstruct(images, masks).depth for m in models]
    assert (depths[0] - depths[1]).abs().max() < 1e-9 * (depths[0].max() - depths[0].min())


def children(pid: int) -> list[int]:
    """The child processes of ``pid`` (Linux /proc)."""
    return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def gone(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


@pytest.mark.skipif(not Path(f"/proc/{os.getpid()}/task/{os.getpid()}/children").exists(),
                    reason="finding torchrun's workers needs Linux's /proc/PID/task/PID/children")
def test_torchrun_run_killed_with_sigkill_continues_from_its_checkpoint(tmp_path):
    """Rank 0 fits the teacher while rank 1 waits; SIGKILL to every process once a checkpoint
    exists; the same command then continues from that checkpoint to the end."""
    out = tmp_path / "run"
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
               "-m", "minic3dm.train", "--category", "car", "--n-train", "16", "--image-size", "32",
               "--teacher-steps", "10", "--batch-size", "4", "--fresh-pool", "0", "--steps", "30",
               "--checkpoint-every", "3", "--no-progress", "--out", str(out)]
    launcher = subprocess.Popen(command, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while not (out / runs.CHECKPOINT).exists():
            assert launcher.poll() is None, launcher.stdout.read().decode()[-3000:]
            assert time.monotonic() < deadline, "no checkpoint within 300 s"
            time.sleep(0.01)
        workers = children(launcher.pid)
        for pid in workers + [launcher.pid]:
            os.kill(pid, signal.SIGKILL)
        launcher.wait(timeout=60)
        while not all(gone(pid) for pid in workers):
            time.sleep(0.05)
    finally:
        if launcher.poll() is None:
            os.killpg(launcher.pid, signal.SIGKILL)
    assert launcher.stdout.read().decode().count("teacher: C3DPO on 16 images") == 1  # rank 0 fitted it, once
    killed = load_checkpoint(out / runs.CHECKPOINT)
    assert 3 <= killed["step"] < 30 and killed["step"] % 3 == 0
    assert not (out / runs.HISTORY).exists()  # the run never reached its end

    result = subprocess.run(command, env=ENV, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert f"resuming from step {killed['step']} on 2 processes" in result.stdout and "teacher:" not in result.stdout
    assert f"trained steps {killed['step'] + 1}-30" in result.stdout
    resumed = load_checkpoint(out / runs.CHECKPOINT)
    assert resumed["step"] == 30 and resumed["history"][:killed["step"]] == killed["history"]
    rows = (out / runs.HISTORY).read_text().splitlines()
    assert len(rows) == 31 and rows[0].startswith("step,pr,")
    assert all(np.isfinite(float(v)) for row in rows[1:] for v in row.split(",")[1:])


def test_a_one_process_parallel_changes_no_number(tmp_path):
    """``Parallel()`` (what ``python -m minic3dm.train`` passes without torchrun) trains exactly as
    no ``parallel`` at all."""
    torch.set_num_threads(1)
    data, teacher = tiny_car()
    settings = dict(max_steps=3, checkpoint_every=100)
    plain = train_c3dm(data, teacher, dataclasses.replace(config(data, tmp_path / "a.pt"), **settings))
    one = train_c3dm(data, teacher, dataclasses.replace(config(data, tmp_path / "b.pt"), **settings),
                     parallel=Parallel())
    assert plain.history == one.history
    for name, value in plain.state_dict().items():
        assert torch.equal(value, one.state_dict()[name]), name
