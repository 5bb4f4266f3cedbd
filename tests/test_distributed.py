"""Two gloo processes on CPU (one spawn for the whole module): DDP training ends with the
weights one process gets from the same global batch; the metric's confusion matrices are summed
across ranks."""

import os
import socket
import sys

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from gausstr.config import load_config
from gausstr.engine import train
from gausstr.engine.train_state import load_train_state
from gausstr.metrics import OccupancyMetric
from tests import test_engine as E
from tests.test_engine import Toy, ToyData, tiny_overrides, toy_cfg, toy_collate, toy_losses

plane_world = E.plane_world  # fixtures shared with test_engine
pytestmark = pytest.mark.usefixtures("single_thread")

REAL = ("data.batch_size=1", "train.max_iters=2")

OVERRIDES = ("train.accumulate=2", "train.max_iters=4", "train.checkpoint_interval=2")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank, world, port, out, world_dir):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world), LOCAL_RANK=str(rank), GLOO_SOCKET_IFNAME="lo")
    torch.set_num_threads(1)
    import torch.distributed as dist

    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        # 1. DDP training of the stand-in model, 1 frame per process and forward
        torch.manual_seed(123)
        model = Toy()
        train(toy_cfg("data.batch_size=1", *OVERRIDES), os.path.join(out, "ddp"), device="cpu",
              model=model, criterion=toy_losses, dataset=ToyData(), collate_fn=toy_collate,
              progress=False,
              final_checkpoint=False)
        torch.save(model.state_dict(), os.path.join(out, f"rank{rank}.pt"))
        # 2. metric merged across ranks
        rng = np.random.default_rng(rank)
        m = OccupancyMetric("none")
        m.update(rng.integers(0, 18, (2, 6, 6, 3)), rng.integers(0, 18, (2, 6, 6, 3)))
        np.save(os.path.join(out, f"local{rank}.npy"), m.confusion.numpy())
        m.all_reduce()
        np.save(os.path.join(out, f"global{rank}.npy"), m.confusion.numpy())
        # 3. the real (tiny demo) model under DDP, then an evaluation gathered across ranks
        cfg = load_config("demo", tiny_overrides(world_dir) + list(REAL))
        train(cfg, os.path.join(out, "real"), device="cpu", progress=False)
        from gausstr.engine import evaluate

        res = evaluate(cfg, baseline="unproject", device="cpu", progress=False)
        if rank == 0:
            import json

            with open(os.path.join(out, "eval.json"), "w") as f:
                json.dump({k: res[k] for k in ("iou", "miou", "num_voxels", "num_samples")}, f)
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def ddp_run(tmp_path_factory, plane_world):
    """Rank 1 in a spawned process, rank 0 in this one (one fresh interpreter instead of two:
    starting torch is the slowest part on the shared machine)."""
    out = tmp_path_factory.mktemp("ddp")
    args = (2, _free_port(), str(out), str(plane_world))
    ctx = mp.start_processes(_child, args=args, nprocs=1, start_method="spawn", join=False)
    keys = ("MASTER_ADDR", "MASTER_PORT", "RANK", "WORLD_SIZE", "LOCAL_RANK",
            "GLOO_SOCKET_IFNAME")
    saved_env = {k: os.environ.get(k) for k in keys}
    threads = torch.get_num_threads()
    try:
        _worker(0, *args)
    except BaseException:
        for p in ctx.processes:
            p.kill()
        raise
    finally:
        torch.set_num_threads(threads)
        for k, v in saved_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    if not ctx.join(timeout=300):
        for p in ctx.processes:
            p.kill()
        pytest.fail("rank 1 did not finish within 300 s")
    return out


def _child(_index, world, port, out, world_dir):
    _worker(1, world, port, out, world_dir)
    # every output is written and the process group destroyed: leave without the interpreter's
    # finalisation, where gloo's worker threads can still abort the process ("terminate called
    # without an active exception", SIGABRT; seen once in CI after a good run, a known
    # teardown problem of gloo, pytorch/pytorch#179291). An error above still propagates.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def test_two_gloo_processes_match_one_process(ddp_run, tmp_path):
    w0 = torch.load(ddp_run / "rank0.pt", weights_only=True)
    w1 = torch.load(ddp_run / "rank1.pt", weights_only=True)
    assert all(torch.equal(w0[k], w1[k]) for k in w0)
    # one process, the same global batch of 4 frames per step (2 per loader batch x 2)
    torch.manual_seed(123)
    single = Toy()
    init = {k: v.clone() for k, v in single.state_dict().items()}
    train(toy_cfg("data.batch_size=2", *OVERRIDES), tmp_path, device="cpu", model=single,
          criterion=toy_losses, dataset=ToyData(), collate_fn=toy_collate, progress=False,
          final_checkpoint=False)
    ws = single.state_dict()
    assert not all(torch.equal(ws[k], init[k]) for k in ws)  # it did train
    assert all(torch.allclose(w0[k], ws[k], atol=1e-6, rtol=0) for k in w0)
    # rank 0 alone wrote the checkpoints and the log
    st = load_train_state(ddp_run / "ddp" / "checkpoints" / "step_00000004.pt")
    assert st["world_size"] == 2 and st["global_batch"] == 4
    assert len((ddp_run / "ddp" / "log.jsonl").read_text().splitlines()) == 4


def test_metric_all_reduce_sums_over_ranks(ddp_run):
    local = [np.load(ddp_run / f"local{r}.npy") for r in range(2)]
    assert local[0].sum() == 2 * 6 * 6 * 3
    for r in range(2):
        np.testing.assert_array_equal(np.load(ddp_run / f"global{r}.npy"), local[0] + local[1])


def test_real_model_ddp_matches_one_process(ddp_run, plane_world, tmp_path):
    from gausstr.model.checkpoint import read_checkpoint

    cfg = load_config("demo", tiny_overrides(plane_world) + list(REAL))
    cfg.data.batch_size = 2  # one process, the same global batch of 2 frames
    train(cfg, tmp_path, device="cpu", progress=False)
    a = read_checkpoint(ddp_run / "real" / "model.pt")["state_dict"]
    b = read_checkpoint(tmp_path / "model.pt")["state_dict"]
    assert all(torch.allclose(a[k], b[k], atol=1e-5, rtol=0) for k in a)


def test_evaluation_is_gathered_across_ranks(ddp_run, plane_world):
    import json

    from gausstr.engine import evaluate

    cfg = load_config("demo", tiny_overrides(plane_world))
    one = evaluate(cfg, baseline="unproject", device="cpu", progress=False)
    two = json.loads((ddp_run / "eval.json").read_text())
    assert two["num_samples"] == one["num_samples"] == 2
    assert two["num_voxels"] == one["num_voxels"]
    assert two["iou"] == pytest.approx(one["iou"]) and two["miou"] == pytest.approx(one["miou"])
