"""One owner per run directory (issue 29): a second run into a live run's directory stops with
one line and touches nothing; a lock its owner left behind is taken over; the lock goes on
every way out; a run directory that cannot be written ends in one line with nothing left."""

import errno
import json
import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from gausstr.engine import train
from gausstr.engine.train_state import list_checkpoints, load_train_state
from gausstr.errors import GausstrError
from tests.test_engine import Toy, ToyData, toy_cfg, toy_collate, toy_losses

pytestmark = pytest.mark.usefixtures("single_thread")

LOCK = "train.lock"
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run(out, *extra, model=Toy, data=None, **kw):
    torch.manual_seed(123)
    return train(toy_cfg("train.max_iters=2", *extra), out, device="cpu", model=model(),
                 criterion=toy_losses, dataset=data or ToyData(), collate_fn=toy_collate,
                 progress=False, final_checkpoint=False, **kw)


def write_lock(run_dir, pid, host=None):
    (run_dir / LOCK).write_text(json.dumps({"pid": pid, "host": host or socket.gethostname(),
                                            "started": "2026-01-01 00:00:00"}))


def snapshot(d):
    """Every file under ``d``: its bytes and modification time."""
    return {str(p.relative_to(d)): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(d.rglob("*")) if p.is_file()}


def dead_pid():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def one_line(e):
    msg = str(e.value)
    assert "\n" not in msg, msg
    return msg


@pytest.fixture()
def sleeper():
    p = subprocess.Popen(["sleep", "120"])
    yield p.pid
    p.kill()
    p.wait()


# ---------------------------------------------------------------------------------------------
# a live owner


LAUNCHES = {  # a second run beside the owner: the same one, a --resume, another seed
    "identical": ({}, ()),
    "resume": ({"resume": True}, ()),
    "resume --restart": ({"resume": True, "restart": True}, ()),
    "another seed": ({}, ("seed=7",)),
}


@pytest.mark.parametrize("owner", ["sleep process", "this process", "another host"])
def test_a_second_run_into_a_locked_dir_stops_and_touches_nothing(tmp_path, sleeper, owner,
                                                                  capsys):
    r = tmp_path / "run"
    run(r)
    live = sleeper if owner == "sleep process" else os.getpid()
    # the owner is before its first checkpoint, writing it (a run into its directory would not
    # find a run there to refuse) and its config (no other run may clean its temporaries)
    for _, p in list_checkpoints(r):
        p.unlink()
    (r / "checkpoints" / f".step_00000002.pt.tmp{live}").write_bytes(b"partial")
    (r / "config.yaml.tmp").write_bytes(b"partial")
    held = None
    if owner == "this process":  # another train() of this process holds it
        from gausstr.engine.run_lock import RunLock

        held = RunLock(r).acquire()
    else:
        write_lock(r, live, host="elsewhere" if owner == "another host" else None)
    before = snapshot(r)
    try:
        for name, (kw, extra) in LAUNCHES.items():
            with pytest.raises(GausstrError) as e:
                run(r, *extra, **kw)
            msg = one_line(e)
            assert str(r) in msg and f"pid {live}" in msg and "--out" in msg, (name, msg)
            if owner == "another host":
                assert "elsewhere" in msg and f"delete {r / LOCK}" in msg, msg
            assert snapshot(r) == before, name
        assert "taking over" not in capsys.readouterr().err
    finally:
        if held is not None:
            held.release()
    if held is not None:
        assert not (r / LOCK).exists()


def test_a_lock_left_by_a_gone_run_is_taken_over_with_a_note(tmp_path, capsys, monkeypatch):
    pytest.importorskip("gausstr.engine.run_lock")
    monkeypatch.setattr("gausstr.engine.run_lock._READ_WAIT_S", 0.1)
    host = socket.gethostname()
    cases = {  # the lock file's owner -> words of the note
        "dead": ({"pid": dead_pid(), "host": host}, "pid {pid}"),
        "same-pid": ({"pid": os.getpid(), "host": host}, "pid {pid}"),  # an earlier process's
        "empty": (None, "empty or unreadable"),  # killed between making and writing it
    }
    for name, (owner, words) in cases.items():
        r = tmp_path / name
        r.mkdir()
        (r / LOCK).write_text("" if owner is None else json.dumps(owner))
        capsys.readouterr()
        run(r)
        err = capsys.readouterr().err
        notes = [x for x in err.splitlines() if "taking over" in x]
        words = words.format(**(owner or {}))
        assert len(notes) == 1 and str(r) in notes[0] and words in notes[0], (name, err)
        assert not (r / LOCK).exists() and list_checkpoints(r), name


# ---------------------------------------------------------------------------------------------
# the lock is given back on every way out


class BadData(ToyData):
    def __getitem__(self, i):
        raise GausstrError("sample 3 is corrupt")


class Raising(Toy):
    error = RuntimeError("boom")

    def forward(self, batch):
        raise self.error


class Interrupted(Raising):
    error = KeyboardInterrupt()


@pytest.mark.parametrize("model, data, raised", [
    (Toy, None, None), (Toy, BadData(), GausstrError), (Raising, None, RuntimeError),
    (Interrupted, None, KeyboardInterrupt)], ids=["done", "GausstrError", "exception", "Ctrl-C"])
def test_the_lock_is_gone_after_every_way_out(tmp_path, model, data, raised):
    r = tmp_path / "run"
    if raised is None:
        run(r, model=model, data=data)
    else:
        with pytest.raises(raised):
            run(r, model=model, data=data)
    assert not (r / LOCK).exists()
    run(tmp_path / "next")  # and this process can train again
    if raised is not None:
        r.mkdir(exist_ok=True)
        run(r)  # into the same directory too


# ---------------------------------------------------------------------------------------------
# a run directory that cannot be written


def _in_run_dir(path):
    return LOCK in str(path)


def _lock_on_full_disk(monkeypatch, r):
    real = os.open

    def fake(path, flags, *a, **kw):
        fd = real(path, flags, *a, **kw)
        if not _in_run_dir(path):
            return fd
        os.close(fd)  # the lock file is made, writing it fails: /dev/full
        return real("/dev/full", os.O_WRONLY)

    monkeypatch.setattr(os, "open", fake)


def _read_only(monkeypatch, r):
    if os.geteuid() != 0:
        r.parent.chmod(0o555)
        return
    real = os.open  # root writes anywhere: a read-only file system instead

    def fake(path, flags, *a, **kw):
        if _in_run_dir(path):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
        return real(path, flags, *a, **kw)

    monkeypatch.setattr(os, "open", fake)


def _config_on_full_disk(monkeypatch, r):
    from gausstr import atomic

    def fake(path, text):  # a little written, then the disk is full
        with atomic.atomic_write(path, "w") as f:
            f.write(text[:10])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(atomic, "atomic_write_text", fake)


def _checkpoint_on_full_disk(monkeypatch, r):
    def fake(obj, f, *a, **kw):
        f.write(b"PK partial")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(torch, "save", fake)


def _log_on_full_disk(monkeypatch, r):
    from gausstr.engine import run_log

    def fake(self, rec):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(run_log._JsonlLog, "write", fake)


def test_out_that_is_a_file_is_refused_in_one_line(tmp_path):
    f = tmp_path / "run"
    f.write_text("notes")
    for out in (f, f / "sub"):
        with pytest.raises(GausstrError) as e:
            run(out)
        msg = one_line(e)
        assert f"{f} is a file" in msg and "--out" in msg, msg
    assert f.read_text() == "notes" and sorted(tmp_path.iterdir()) == [f]


@pytest.mark.parametrize("make, words, left", [
    (_read_only, ["cannot write into run directory", "make it writable or choose another --out"],
     False),
    (_lock_on_full_disk, ["no space left", "free some space", "--resume"], False),
    (_config_on_full_disk, ["no space left", "--resume"], False),
    (_checkpoint_on_full_disk, ["no space left", "--resume"], True),
    (_log_on_full_disk, ["no space left", "--resume"], True),
], ids=["read-only", "full: lock", "full: config.yaml", "full: checkpoint", "full: log"])
def test_a_run_directory_that_cannot_be_written_ends_in_one_line(tmp_path, monkeypatch, make,
                                                                 words, left):
    parent = tmp_path / "runs"
    parent.mkdir()
    r = parent / "run"
    make(monkeypatch, r)
    try:
        with pytest.raises(GausstrError) as e:
            run(r)
    finally:
        parent.chmod(0o755)
        monkeypatch.undo()
    msg = one_line(e)
    assert str(r) in msg and all(w in msg for w in words), msg
    assert not [p for p in tmp_path.rglob("*") if ".tmp" in p.name or p.name == LOCK]
    if left:  # what the run wrote before is whole: config.yaml, complete checkpoints
        assert (r / "config.yaml").exists()
        for _, p in list_checkpoints(r):
            load_train_state(p)
    else:  # nothing was written: the directory made for the run is gone again
        assert not r.exists()


def test_cli_out_a_file_is_one_line_exit_2(tmp_path, capsys):
    from gausstr.cli import main

    f = tmp_path / "run"
    f.write_text("notes")
    rc = main(["train", "--config", "demo", "--out", str(f), "--device", "cpu"])
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.startswith("gausstr train: error: ")]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert str(f) in lines[0] and "file" in lines[0] and f.read_text() == "notes", err


# ---------------------------------------------------------------------------------------------
# two real `gausstr train` processes at once


RACER = textwrap.dedent("""
    import os, sys, time
    import gausstr.engine.train
    from gausstr.cli import main
    from tests.test_engine import Toy, ToyData, toy_collate, toy_losses

    class Slow(ToyData):  # a run long enough for the other one to find it running
        def __getitem__(self, i):
            time.sleep(0.1)
            return super().__getitem__(i)

    T = sys.modules["gausstr.engine.train"]  # (gausstr.engine.train is also the function)
    real = T.train
    T.train = lambda cfg, **kw: real(cfg, model=Toy(), criterion=toy_losses, dataset=Slow(),
                                     collate_fn=toy_collate, progress=False,
                                     final_checkpoint=False, **kw)
    ready, go = sys.argv[1:3]
    open(ready, "w").close()
    while not os.path.exists(go):
        time.sleep(0.01)
    sys.exit(main(sys.argv[3:]))
""")


def test_two_train_processes_into_one_dir_one_wins(tmp_path):
    r, go = tmp_path / "run", tmp_path / "go"
    env = {**os.environ, "PYTHONPATH": ROOT, "OMP_NUM_THREADS": "1"}
    args = ["train", "--config", "demo", "--out", str(r), "--device", "cpu", "--set",
            "train.max_iters=4", "--set", "data.batch_size=2", "--set", "train.accumulate=2",
            "--set", "data.num_workers=0", "--set", "train.log_interval=1"]
    procs = [subprocess.Popen([sys.executable, "-c", RACER, str(tmp_path / f"ready{i}"), str(go),
                               *args, "--set", f"seed={i}"], cwd=tmp_path, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    deadline = time.monotonic() + 120
    while not all((tmp_path / f"ready{i}").exists() for i in range(2)):
        if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
            for p in procs:
                p.kill()
            pytest.fail(f"a racer did not start: {[p.communicate() for p in procs]}")
        time.sleep(0.05)
    go.touch()
    outs = [p.communicate(timeout=240) for p in procs]
    rcs = sorted(p.returncode for p in procs)
    assert rcs == [0, 2], outs
    win = 0 if procs[0].returncode == 0 else 1
    err = outs[1 - win][1]
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"gausstr train: error: run directory {r} is in use"), err
    assert f"pid {procs[win].pid} " in err, err
    assert "final checkpoint" in outs[win][0]
    # the directory holds the winner's run, whole
    assert f"seed: {win}" in (r / "config.yaml").read_text()
    steps = [json.loads(x)["step"] for x in (r / "log.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4] and load_train_state(list_checkpoints(r)[0][1])["step"] == 4
    assert not (r / LOCK).exists()


# ---------------------------------------------------------------------------------------------
# under torchrun: rank 0 holds the lock, and the other ranks stop with it


def _ddp_worker(rank, world, port, tmp):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world), LOCAL_RANK=str(rank), GLOO_SOCKET_IFNAME="lo")
    torch.set_num_threads(1)
    import torch.distributed as dist

    dist.init_process_group("gloo", rank=rank, world_size=world)
    for name in ("locked", "free"):  # a locked directory, then (the group still up) a free one
        try:
            run(Path(tmp, name), "data.batch_size=1")
            msg = "ok"
        except GausstrError as e:
            msg = f"GausstrError: {e}"
        Path(tmp, f"{name}.rank{rank}").write_text(msg)
    dist.destroy_process_group()


def test_ddp_ranks_stop_together_on_a_locked_dir(tmp_path, sleeper):
    import torch.multiprocessing as mp

    from tests.test_distributed import _free_port

    (tmp_path / "locked").mkdir()
    write_lock(tmp_path / "locked", sleeper)
    mp.start_processes(_ddp_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True,
                       start_method="spawn")
    locked = [(tmp_path / f"locked.rank{k}").read_text() for k in range(2)]
    assert f"in use by another training run, pid {sleeper}" in locked[0], locked
    assert "rank 0 could not take the run directory" in locked[1], locked
    assert [(tmp_path / f"free.rank{k}").read_text() for k in range(2)] == ["ok", "ok"]
    assert list_checkpoints(tmp_path / "free") and not (tmp_path / "free" / LOCK).exists()
