"""Two gloo processes on CPU (one spawn for the whole module): DDP training ends with the
weights one process gets from the same global batch; the metric's confusion matrices are summed
across ranks."""

import os
import socket

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from gausstr.checkpointing import load_train_state
from gausstr.engine import train
from gausstr.metrics import OccupancyMetric
from tests.test_engine import Toy, ToyData, toy_cfg, toy_collate

OVERRIDES = ("train.accumulate=2", "train.max_iters=4", "train.checkpoint_interval=2")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank, world, port, out):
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
              model=model, dataset=ToyData(), collate_fn=toy_collate, progress=False,
              final_checkpoint=False)
        torch.save(model.state_dict(), os.path.join(out, f"rank{rank}.pt"))
        # 2. metric merged across ranks
        rng = np.random.default_rng(rank)
        m = OccupancyMetric("none")
        m.update(rng.integers(0, 18, (2, 6, 6, 3)), rng.integers(0, 18, (2, 6, 6, 3)))
        np.save(os.path.join(out, f"local{rank}.npy"), m.confusion.numpy())
        m.all_reduce()
        np.save(os.path.join(out, f"global{rank}.npy"), m.confusion.numpy())
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def ddp_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ddp")
    mp.start_processes(_worker, args=(2, _free_port(), str(out)), nprocs=2,
                       start_method="spawn")
    return out


def test_two_gloo_processes_match_one_process(ddp_run, tmp_path):
    w0 = torch.load(ddp_run / "rank0.pt", weights_only=True)
    w1 = torch.load(ddp_run / "rank1.pt", weights_only=True)
    assert all(torch.equal(w0[k], w1[k]) for k in w0)
    # one process, the same global batch of 4 frames per step (2 per loader batch x 2)
    torch.manual_seed(123)
    single = Toy()
    init = {k: v.clone() for k, v in single.state_dict().items()}
    train(toy_cfg("data.batch_size=2", *OVERRIDES), tmp_path, device="cpu", model=single,
          dataset=ToyData(), collate_fn=toy_collate, progress=False, final_checkpoint=False)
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
