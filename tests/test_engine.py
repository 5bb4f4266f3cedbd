"""Training loop, checkpointing and resume (a tiny stand-in model), then the real pipeline
(`demo` model at tiny size on a tiny synthetic dataset): train -> eval / predict / baselines."""

import functools
import json
import math
import warnings

import pytest
import torch
from torch import nn

from gausstr.config import load_config
from gausstr.engine import lr_factor, train
from gausstr.engine.train import EpochSampler
from gausstr.engine.train_state import list_checkpoints, load_train_state
from gausstr.errors import GausstrError
from tests.helpers import torch_threads

one_thread = functools.partial(torch_threads, 1)
pytestmark = pytest.mark.usefixtures("single_thread")


# ---------------------------------------------------------------------------------------------
# a stand-in model with the interface of GaussTR: model(batch) -> dict of scalar losses, with a
# random draw in every forward (like the reference points) and dropout


def toy_losses(out, batch):
    """The toy models' criterion: their forward already returns the named losses."""
    return out


class Toy(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(4, 3)
        self.drop = nn.Dropout(0.3)

    def forward(self, batch):
        x = batch["x"] + 0.1 * torch.rand(batch["x"].shape)  # random "reference points"
        h = self.drop(self.lin(x))
        return {"loss_a": ((h - batch["y"]) ** 2).mean(), "loss_b": 0.1 * h.abs().mean()}


class ToyData(torch.utils.data.Dataset):
    """Items with a random augmentation drawn at load time (like a random crop)."""

    def __init__(self, n=13):
        g = torch.Generator().manual_seed(0)
        self.x = torch.randn(n, 4, generator=g)
        self.y = torch.randn(n, 3, generator=g)

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return {"x": self.x[i] + 0.05 * torch.randn(4), "y": self.y[i]}


def toy_collate(items):
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def toy_cfg(*extra):
    return load_config("demo", ["train.epochs=3", "train.checkpoint_interval=2",
                                "train.log_interval=1", "train.lr_steps=[2]",
                                "train.warmup_iters=3", "train.lr=0.05", "data.batch_size=2",
                                "train.accumulate=2", "train.keep_checkpoints=0",
                                "data.num_workers=0", *extra])


def run_toy(cfg, out, resume=False):
    torch.manual_seed(123)  # must not matter: train() seeds everything itself
    model = Toy()
    train(cfg, out, resume=resume, device="cpu", model=model, criterion=toy_losses,
          dataset=ToyData(), collate_fn=toy_collate, progress=False, final_checkpoint=False)
    return model.state_dict()


def same(a, b, atol=1e-7):
    return all(torch.allclose(a[k], b[k], atol=atol, rtol=0) for k in a)


def test_lr_schedule():
    tc = load_config("demo", ["train.warmup_iters=10", "train.warmup_ratio=0.001",
                              "train.lr_steps=[2, 3]"]).train
    assert lr_factor(0, tc, 100) == pytest.approx(0.001)
    assert lr_factor(5, tc, 100) == pytest.approx(0.001 + 0.999 * 0.5)
    assert lr_factor(10, tc, 100) == 1.0
    assert lr_factor(199, tc, 100) == 1.0
    assert lr_factor(200, tc, 100) == pytest.approx(0.1)
    assert lr_factor(300, tc, 100) == pytest.approx(0.01)


def test_epoch_sampler_splits_the_global_batch_across_ranks():
    one = list(EpochSampler(13, 1, 0, 0, 1, 4, 1, 0, 3))
    two = [list(EpochSampler(13, 1, 0, r, 2, 2, 1, 0, 3)) for r in range(2)]
    assert [k for b in one for k in b] == [k for s in range(3) for r in range(2)
                                           for k in two[r][s]]
    idx = [i for b in one for i, _ in b]
    assert len(set(idx)) == 12 and all(0 <= i < 13 for i in idx)
    assert one != list(EpochSampler(13, 2, 0, 0, 1, 4, 1, 0, 3))  # new order each epoch
    # resuming at step 1 gives the tail of the same epoch
    assert list(EpochSampler(13, 1, 0, 0, 1, 4, 1, 1, 3)) == one[1:]


def test_training_is_seeded_and_writes_logs_and_checkpoints(tmp_path):
    cfg = toy_cfg()
    a = run_toy(cfg, tmp_path / "a")
    b = run_toy(cfg, tmp_path / "b")
    assert same(a, b, atol=0)
    steps = [s for s, _ in list_checkpoints(tmp_path / "a")]
    # 13 frames, global batch 4 -> 3 steps per epoch, 9 steps: every 2 steps + epoch ends
    assert sorted(steps) == [2, 3, 4, 6, 8, 9]
    st = load_train_state(list_checkpoints(tmp_path / "a")[0][1])
    assert st["step"] == 9 and st["epoch"] == 3 and st["steps_per_epoch"] == 3
    assert {"torch", "numpy", "python"} <= set(st["rng"])
    assert st["config"]["train"]["epochs"] == 3
    recs = [json.loads(x) for x in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs] == list(range(1, 10))
    assert all(math.isfinite(r["loss"]) and r["loss"] == pytest.approx(r["loss_a"] + r["loss_b"])
               for r in recs)
    # warm-up then x0.1 at epoch 2
    assert recs[0]["lr"] == pytest.approx(0.05 * 1e-3)
    assert recs[3]["lr"] == pytest.approx(0.05) and recs[6]["lr"] == pytest.approx(0.005)
    assert (tmp_path / "a" / "config.yaml").exists()
    assert not [p for p in (tmp_path / "a").rglob("*") if ".tmp" in p.name]


def test_resume_after_kill_matches_uninterrupted(tmp_path):
    cfg = toy_cfg()
    ref = run_toy(cfg, tmp_path / "ref")
    run = tmp_path / "run"
    run_toy(cfg, run)
    # simulate a kill during step 6: later checkpoints never written, a half-written log line
    for s, p in list_checkpoints(run):
        if s > 4:
            p.unlink()
    with open(run / "log.jsonl", "a") as f:
        f.write('{"step": 5, "lo')
    (run / "checkpoints" / ".step_00000006.pt.tmp999").write_bytes(b"partial")
    resumed = run_toy(cfg, run, resume=True)
    assert same(resumed, ref)
    recs = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs] == list(range(1, 10))


def test_resume_mid_epoch_and_corrupt_newest_checkpoint_is_skipped(tmp_path):
    cfg = toy_cfg()
    ref = run_toy(cfg, tmp_path / "ref")
    run = tmp_path / "run"
    run_toy(cfg, run)
    for s, p in list_checkpoints(run):
        if s > 8:
            p.unlink()
        if s == 8:  # newest one truncated (disk full, copied badly, ...)
            p.write_bytes(p.read_bytes()[:200])
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        resumed = run_toy(cfg, run, resume=True)  # from step 6 (mid-epoch 2)
    assert any("corrupt" in str(x.message) for x in w)
    assert same(resumed, ref)


def test_fresh_run_into_used_dir_is_refused(tmp_path):
    cfg = toy_cfg("train.max_iters=2")
    run_toy(cfg, tmp_path)
    with pytest.raises(GausstrError, match="--resume"):
        run_toy(cfg, tmp_path)


def test_resume_with_another_model_config_is_refused(tmp_path):
    run_toy(toy_cfg("train.max_iters=2"), tmp_path)
    with pytest.raises(GausstrError, match="model.embed_dim"):
        run_toy(toy_cfg("train.max_iters=4", "model.embed_dim=32"), tmp_path, resume=True)


def test_too_little_data_for_one_batch(tmp_path):
    with pytest.raises(GausstrError, match="global batch"):
        run_toy(toy_cfg("data.batch_size=8"), tmp_path)


def test_gradient_accumulation_equals_a_bigger_batch(tmp_path):
    a = run_toy(toy_cfg("data.batch_size=2", "train.accumulate=2"), tmp_path / "a")
    b = run_toy(toy_cfg("data.batch_size=4", "train.accumulate=1"), tmp_path / "b")
    assert same(a, b, atol=1e-6)


# ---------------------------------------------------------------------------------------------
# the real pipeline on a tiny "plane world" written in the sample-index format of
# gausstr.data.index (a flat ground seen by the nuScenes rig: a road along x, terrain beside it,
# sky above; features = the text prototype of each pixel's prompt, averaged per patch, + noise).
# Written directly (about a second) because `gausstr synth` takes seconds per frame on the
# shared test machine; `gausstr demo` runs the same engine on real synthetic-world data.

H_IMG, W_IMG, PATCH, FEAT_DIM = 32, 64, 8, 32
ROAD, TERRAIN = 11, 14


def write_plane_world(root, scenes=(("scene-a", 2), ("scene-b", 2), ("scene-v", 2)),
                      val=("scene-v",)):
    import numpy as np
    from PIL import Image

    from gausstr.classes import DEFAULT_PROMPTS, FREE
    from gausstr.data.synth import rig

    rng = np.random.default_rng(0)
    protos = rng.standard_normal((len(DEFAULT_PROMPTS), FEAT_DIM))
    protos /= np.linalg.norm(protos, axis=1, keepdims=True)
    torch.save({"prototypes": torch.tensor(protos, dtype=torch.float32),
                "prompts": list(DEFAULT_PROMPTS), "model": "test-random"},
               root / "prototypes.pt")
    p_road, p_terrain, p_sky = (DEFAULT_PROMPTS.index(p) for p in ("road", "terrain", "sky"))
    K3 = rig.scaled_intrinsics((H_IMG, W_IMG))
    c2e = rig.cam2ego_matrices()
    origins, dirs = rig.camera_rays(K3, c2e, (H_IMG, W_IMG))
    # ground truth: z-layer 2 (z in [-0.2, 0.2) m) is road for |y| < 4 m, else terrain
    xs = (np.arange(200) + 0.5) * 0.4 - 40.0
    ys = xs.copy()
    sem = np.full((200, 200, 16), FREE, np.uint8)
    sem[:, :, 2] = np.where(np.abs(ys)[None, :] < 4.0, ROAD, TERRAIN)
    eye = np.eye(4).tolist()
    splits = {"train": [], "val": []}
    for scene, frames in scenes:
        for f in range(frames):
            token = f"{scene}-{f}"
            cams = []
            for v, name in enumerate(rig.CAMERA_NAMES):
                dz = dirs[v, ..., 2]
                ground = dz < -1e-6
                t = np.where(ground, -origins[v, 2] / np.where(ground, dz, -1.0), 100.0)
                pts = origins[v] + dirs[v] * t[..., None]
                ground &= (np.abs(pts[..., 0]) < 40) & (np.abs(pts[..., 1]) < 40)
                depth = np.where(ground, t, 100.0)
                prompt = np.where(~ground, p_sky, np.where(np.abs(pts[..., 1]) < 4.0, p_road,
                                                             p_terrain))
                pix = protos[prompt] + 0.3 * rng.standard_normal((H_IMG, W_IMG, FEAT_DIM))
                feat = pix.reshape(H_IMG // PATCH, PATCH, W_IMG // PATCH, PATCH, FEAT_DIM)
                feat = feat.mean((1, 3)).transpose(2, 0, 1)
                stem = f"{token}__{name}"
                for sub in ("samples", "depth", "features"):
                    (root / sub).mkdir(exist_ok=True)
                np.save(root / "depth" / f"{stem}.npy", depth.astype(np.float16))
                np.save(root / "features" / f"{stem}.npy", feat.astype(np.float16))
                img = (np.where(ground[..., None], 90, 200) + 0 * pix[..., :3]).astype(np.uint8)
                Image.fromarray(img).save(root / "samples" / f"{stem}.png")
                cams.append({"name": name, "image_path": f"samples/{stem}.png",
                             "depth_path": f"depth/{stem}.npy",
                             "feature_path": f"features/{stem}.npy", "image_size": [H_IMG, W_IMG],
                             "cam2img": K3[v].tolist(), "cam2ego": c2e[v].tolist(),
                             "ego2global": eye, "feature_stride": [PATCH, PATCH],
                             "feature_origin": [0, 0]})
            occ = root / "gts" / scene / token
            occ.mkdir(parents=True)
            np.savez_compressed(occ / "labels.npz", semantics=sem,
                                mask_camera=np.ones(sem.shape, bool),
                                mask_lidar=np.ones(sem.shape, bool))
            splits["val" if scene in val else "train"].append({
                "token": token, "scene_token": scene, "scene_name": scene,
                "timestamp": 1000 * f, "frame": f, "occ_path": f"gts/{scene}/{token}/labels.npz",
                "ego2global": eye, "lidar2ego": eye, "lidar_ego2global": eye, "cams": cams})
    (root / "index.json").write_text(json.dumps({
        "format": "gausstr-index", "version": 1, "dataset": "test-plane-world",
        "camera_names": rig.CAMERA_NAMES, "image_size": [H_IMG, W_IMG],
        "prototypes": "prototypes.pt", "splits": splits}))
    return root


def tiny_overrides(index):
    return [f"data.index={index}", f"data.image_size=[{H_IMG},{W_IMG}]", "data.resize=1.0",
            f"model.patch_size={PATCH}", f"model.feature_dim={FEAT_DIM}", "model.pca_dim=8",
            "model.num_queries=8", "model.num_layers=1", "model.embed_dim=32",
            "model.neck_channels=32", "model.ffn_dim=64", "model.scale_factor=0.5",
            "train.max_iters=3",
            "train.log_interval=1", "train.checkpoint_interval=2", "train.warmup_iters=1"]


@pytest.fixture(scope="session")
def plane_world(tmp_path_factory):
    return write_plane_world(tmp_path_factory.mktemp("plane_world"))


@pytest.fixture(scope="session")
def trained(plane_world, tmp_path_factory):
    """A tiny demo-architecture model trained for 3 steps via the CLI."""
    from gausstr.cli import main

    run = tmp_path_factory.mktemp("run") / "r"
    args = ["train", "--config", "demo", "--out", str(run), "--device", "cpu"]
    for o in tiny_overrides(plane_world):
        args += ["--set", o]
    with one_thread():
        assert main(args) == 0
    return run


def test_train_cli_writes_checkpoints_log_and_final_model(trained):
    from gausstr.model.checkpoint import read_checkpoint

    assert [s for s, _ in list_checkpoints(trained)] == [3, 2]
    recs = [json.loads(x) for x in (trained / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs] == [1, 2, 3]
    assert all(math.isfinite(r["loss"]) and "feat_0" in r and "depth_0" in r for r in recs)
    ck = read_checkpoint(trained / "model.pt")
    assert ck["prompts"] is not None and tuple(ck["prototypes"].shape) == (21, FEAT_DIM)
    assert ck["config"]["model"]["num_queries"] == 8
    st = load_train_state(trained / "checkpoints" / "step_00000003.pt")
    assert set(st["model"]) == set(ck["state_dict"])
    assert all(torch.equal(st["model"][k], ck["state_dict"][k]) for k in st["model"])


def test_eval_predict_and_scoring_agree(trained, plane_world, tmp_path, capsys):
    import numpy as np

    from gausstr.cli import main
    from gausstr.engine import evaluate

    ck = trained / "model.pt"
    rc = main(["eval", "--checkpoint", str(ck), "--index", str(plane_world),
               "--save-pred", str(tmp_path / "pred"), "--device", "cpu"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "mIoU17" in out and "GaussTR" in out
    res = json.loads((trained / "eval_val.json").read_text())  # default: next to the checkpoint
    assert res["num_samples"] == 2 and 0 <= res["iou"] <= 100
    files = sorted((tmp_path / "pred").glob("*.npz"))
    assert [f.stem for f in files] == ["scene-v-0", "scene-v-1"]
    with np.load(files[0]) as z:
        assert z["semantics"].dtype == np.uint8 and z["semantics"].shape == (200, 200, 16)
    # scoring the saved predictions gives the same numbers (also via the index)
    again = evaluate(pred_dir=tmp_path / "pred", gt_root=plane_world / "gts", progress=False)
    via_index = evaluate(pred_dir=tmp_path / "pred", index=str(plane_world), split="val",
                         progress=False)
    for r in (again, via_index):
        assert r["iou"] == pytest.approx(res["iou"]) and r["num_voxels"] == res["num_voxels"]
        assert r["miou"] == pytest.approx(res["miou"], nan_ok=True)
    # predict writes the same predictions (per-frame seeds), ground truth not needed
    rc = main(["predict", "--checkpoint", str(ck), "--index", str(plane_world), "--split", "val",
               "--out", str(tmp_path / "p2"), "--device", "cpu"])
    assert rc == 0
    for f in files:
        with np.load(f) as a, np.load(tmp_path / "p2" / f.name) as b:
            assert np.array_equal(a["semantics"], b["semantics"])
    assert json.loads((tmp_path / "p2" / "predictions.json").read_text())["tokens"] == [
        "scene-v-0", "scene-v-1"]
    # a training-state checkpoint is accepted too (same weights, the dataset's prototypes)
    from gausstr.engine import load_model

    m1, _, p1, n1 = load_model(ck)
    m2, _, p2, n2 = load_model(trained / "checkpoints" / "step_00000003.pt")
    assert torch.equal(p1, p2) and n1 == n2
    assert all(torch.equal(a, b) for a, b in zip(m1.state_dict().values(),
                                                 m2.state_dict().values()))


def test_baselines(plane_world):
    from gausstr.engine import evaluate

    cfg = load_config("demo", tiny_overrides(plane_world))
    free = evaluate(cfg, baseline="free", device="cpu", progress=False)
    unp = evaluate(cfg, baseline="unproject", device="cpu", progress=False)
    assert free["iou"] == 0 and free["miou"] == 0
    # the ground is seen: road and terrain voxels are hit, and what is hit is mostly right
    assert unp["iou"] > 3 and unp["per_class"]["driveable_surface"] > 5
    assert unp["per_class"]["terrain"] > 2 and unp["miou"] > free["miou"]


def test_unproject_baseline_against_a_brute_force_lift(plane_world):
    import numpy as np

    from gausstr.baselines import unproject_baseline, vocab_prototypes
    from gausstr.data import collate, open_dataset
    from gausstr.vocab import resolve_prototypes

    cfg = load_config("demo", tiny_overrides(plane_world))
    b = collate([open_dataset(cfg, "val", False)[0]])
    P, prompts, _ = resolve_prototypes(cfg)
    P, labels = vocab_prototypes(P, prompts, cfg)
    got = unproject_baseline(b, P, labels)[0].numpy()
    # reference: float64, per view: nearest prompt of the bilinearly upsampled cosine scores,
    # every pixel lifted on its own ray, then a vote per voxel in plain python
    votes = {}
    Pn = torch.nn.functional.normalize(P.double(), dim=1)
    vv, uu = np.meshgrid(np.arange(H_IMG) + 0.5, np.arange(W_IMG) + 0.5, indexing="ij")
    for v in range(6):
        f = torch.nn.functional.normalize(b.features[0, v].double(), dim=0)
        up = torch.nn.functional.interpolate((Pn @ f.flatten(1)).reshape(1, -1, *f.shape[1:]),
                                             size=(H_IMG, W_IMG), mode="bilinear")[0]
        lab = labels[up.argmax(0)].numpy()
        d = b.depth[0, v].double().numpy()
        K = b.cam2img[0, v, :3, :3].double().numpy()
        A = b.img_aug_mat[0, v].double().numpy()
        T = b.cam2ego[0, v].double().numpy()
        Kaug = np.eye(3)
        Kaug[:2] = A[:2, :2] @ K[:2] + np.outer(A[:2, 3], K[2])  # augmented intrinsics
        rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(Kaug).T
        pts = (rays * d[..., None]) @ T[:3, :3].T + T[:3, 3]
        ijk = np.floor((pts - np.array([-40, -40, -1.0])) / 0.4).astype(int)
        for y in range(H_IMG):
            for x in range(W_IMG):
                if not (0 < d[y, x] < 51.2) or lab[y, x] == 17:
                    continue
                key = tuple(ijk[y, x])
                if all(0 <= i < n for i, n in zip(key, (200, 200, 16))):
                    votes.setdefault(key, {}).setdefault(int(lab[y, x]), 0)
                    votes[key][int(lab[y, x])] += 1
    ref = np.full((200, 200, 16), 17, np.uint8)
    for ijk, c in votes.items():
        ref[ijk] = max(sorted(c), key=lambda k: c[k])
    assert len(votes) > 100
    assert np.array_equal(got, ref)


def test_bad_inputs_end_in_one_clear_message(trained, plane_world, tmp_path, capsys):
    from gausstr.cli import main

    def err_of(args):
        rc = main(args)
        lines = [x for x in capsys.readouterr().err.splitlines() if ": error: " in x]
        assert rc == 2 and len(lines) == 1, lines
        return lines[0]

    # a config pointing at a missing dataset: named, with the fix; no run directory made
    msg = err_of(["train", "--config", "demo", "--set", "data.index=/nonexistent/ds",
                  "--out", str(tmp_path / "run")])
    assert "/nonexistent/ds" in msg and "gausstr synth" in msg and "data.index" in msg
    assert not (tmp_path / "run").exists()
    # a checkpoint from another preset
    msg = err_of(["eval", "--config", "demo", "--checkpoint", str(trained / "model.pt"),
                  "--index", str(plane_world)])
    assert "different network" in msg and "model.embed_dim: 32 vs 64" in msg
    # a corrupt checkpoint
    bad = tmp_path / "bad.pt"
    bad.write_bytes((trained / "model.pt").read_bytes()[:1000])
    msg = err_of(["eval", "--checkpoint", str(bad), "--index", str(plane_world)])
    assert "bad.pt" in msg and "corrupt" in msg
    msg = err_of(["eval", "--checkpoint", str(tmp_path / "nope.pt")])
    assert "not found" in msg
    # an interrupted prediction run: scoring its incomplete output names what is missing
    (tmp_path / "pred").mkdir()
    from gausstr.engine import save_prediction

    save_prediction(tmp_path / "pred", "scene-v-0", torch.zeros(200, 200, 16, dtype=torch.uint8))
    msg = err_of(["eval", "--pred-dir", str(tmp_path / "pred"), "--index", str(plane_world)])
    assert "1 of 2" in msg and "scene-v-1" in msg and "interrupted" in msg


def test_interrupted_evaluation_writes_no_metric(plane_world, tmp_path, monkeypatch, capsys):
    import gausstr.baselines as B
    from gausstr.cli import main

    calls = []

    def stop_on_second(batch, shape=(200, 200, 16)):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return torch.full((batch.batch_size, *shape), 17, dtype=torch.uint8)

    monkeypatch.setattr(B, "free_baseline", stop_on_second)
    args = ["eval", "--baseline", "free", "--config", "demo", "--out", str(tmp_path / "m.json"),
            "--save-pred", str(tmp_path / "pred")]
    for o in tiny_overrides(plane_world):
        args += ["--set", o]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "interrupted after 1 of 2 frames" in err and "no metric" in err
    assert not (tmp_path / "m.json").exists()
    assert [p.name for p in (tmp_path / "pred").iterdir()] == ["scene-v-0.npz"]  # complete only


def test_real_model_resume_after_kill_matches_uninterrupted(trained, plane_world, tmp_path):
    """The demo architecture (random reference points, the renderer) resumed from step 2
    reaches the uninterrupted run's step-3 weights."""
    import shutil

    from gausstr.cli import main
    from gausstr.model.checkpoint import read_checkpoint

    run = tmp_path / "r"
    shutil.copytree(trained, run)
    (run / "checkpoints" / "step_00000003.pt").unlink()
    (run / "model.pt").unlink()
    args = ["train", "--config", "demo", "--out", str(run), "--device", "cpu", "--resume"]
    for o in tiny_overrides(plane_world):
        args += ["--set", o]
    assert main(args) == 0
    a = read_checkpoint(trained / "model.pt")["state_dict"]
    b = read_checkpoint(run / "model.pt")["state_dict"]
    assert all(torch.allclose(a[k], b[k], atol=1e-6, rtol=0) for k in a)
    assert [json.loads(x)["step"] for x in (run / "log.jsonl").read_text().splitlines()] == [
        1, 2, 3]


def test_tensorboard_events_when_available(tmp_path, monkeypatch):
    import importlib

    T = importlib.import_module("gausstr.engine.run_log")  # (where the run makes its writer)
    seen = []

    class Writer:
        def add_scalar(self, tag, value, step):
            seen.append((tag, step))

        def close(self):
            seen.append(("closed", None))

    monkeypatch.setattr(T, "_tensorboard", lambda run_dir, start: Writer())
    run_toy(toy_cfg("train.max_iters=2"), tmp_path)
    assert ("train/loss", 1) in seen and ("train/lr", 2) in seen and seen[-1][0] == "closed"


@pytest.mark.cuda
def test_cuda_mixed_precision_training_and_eval(plane_world, tmp_path):
    from gausstr.engine import evaluate

    cfg = load_config("demo", tiny_overrides(plane_world) + ["train.amp=true",
                                                             "model.render.backend=auto"])
    ck = train(cfg, tmp_path, device="cuda", progress=False)
    recs = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert all(math.isfinite(r["loss"]) for r in recs)
    res = evaluate(cfg, ck, device="cuda", progress=False)
    assert 0 <= res["iou"] <= 100


class ToyWithBackbone(Toy):
    def __init__(self):
        super().__init__()
        self.backbone = nn.Linear(4, 4)
        self.backbone.requires_grad_(False)

    def forward(self, batch):
        return super().forward({"x": self.backbone(batch["x"]), "y": batch["y"]})


def test_training_states_leave_out_the_frozen_backbone(tmp_path):
    cfg = toy_cfg("train.max_iters=4")

    def run(out, resume=False):
        torch.manual_seed(7)  # the "pretrained" backbone: the same weights in every run
        model = ToyWithBackbone()
        train(cfg, out, resume=resume, device="cpu", model=model, criterion=toy_losses,
              dataset=ToyData(), collate_fn=toy_collate, progress=False, final_checkpoint=False)
        return model.state_dict()

    ref = run(tmp_path / "ref")
    st = load_train_state(list_checkpoints(tmp_path / "ref")[0][1])
    assert "lin.weight" in st["model"] and not any(k.startswith("backbone.") for k in st["model"])
    run(tmp_path / "run")
    for s, p in list_checkpoints(tmp_path / "run"):
        if s > 2:
            p.unlink()
    assert same(run(tmp_path / "run", resume=True), ref)
