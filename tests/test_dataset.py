"""OccDataset / collate / build_dataloader on the session's tiny synthetic dataset."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from gausstr.config import load_config
from gausstr.data import Batch, OccDataset, build_dataloader, collate, load_index
from gausstr.data.dataset import augmentation_matrix
from gausstr.errors import GausstrError
from gausstr.geometry import project, unproject

pytestmark = pytest.mark.usefixtures("single_thread")


def _cfg(root, *over):
    return load_config("demo", [f"data.index={root}", "model.patch_size=5", *over])


def test_batch_shapes_and_exact_crop(tiny):
    cfg = _cfg(tiny, "data.image_size=[40, 80]", "data.resize=1.0")
    ds = OccDataset(cfg, "train", train=False)
    b = collate([ds[0], ds[1]])
    assert isinstance(b, Batch) and b.batch_size == 2 and b.num_views == 6
    assert b.images.shape == (2, 6, 3, 40, 80) and b.images.dtype == torch.float32
    assert 0 <= float(b.images.min()) and float(b.images.max()) <= 1
    assert b.depth.shape == (2, 6, 40, 80) and b.features.shape == (2, 6, 384, 8, 16)
    assert b.cam2img.shape == b.cam2ego.shape == b.img_aug_mat.shape == (2, 6, 4, 4)
    assert b.occ.shape == (2, 200, 200, 16) and b.occ.dtype == torch.uint8
    assert b.mask_camera.dtype == torch.bool and b.mask_lidar.shape == (2, 200, 200, 16)
    assert b.image_size == (40, 80) and len(b.tokens) == 2 and b.seg is None
    s = load_index(tiny, "train")[0]
    c = s["cams"][2]
    np.testing.assert_allclose(b.cam2img[0, 2, :3, :3].numpy(), c["cam2img"], rtol=1e-6)
    assert float(b.cam2img[0, 2, 3, 3]) == 1 and b.tokens[0] == s["token"]
    # bottom-aligned crop of 5 rows: depth rows 5.., features: stored grid rows 1.. exactly
    depth = np.load(tiny / c["depth_path"]).astype(np.float32)
    np.testing.assert_array_equal(b.depth[0, 2].numpy(), depth[5:])
    feat = np.load(tiny / c["feature_path"]).astype(np.float32)
    np.testing.assert_array_equal(b.features[0, 2].numpy(), feat[:, 1:])
    img = np.asarray(Image.open(tiny / c["image_path"]), dtype=np.float32) / 255
    np.testing.assert_allclose(b.images[0, 2].numpy().transpose(1, 2, 0), img[5:], atol=1e-6)
    A = b.img_aug_mat[0, 2].numpy()
    np.testing.assert_allclose(A, [[1, 0, 0, 0], [0, 1, 0, -5], [0, 0, 1, 0], [0, 0, 0, 1]])
    with np.load(tiny / s["occ_path"]) as z:
        assert np.array_equal(b.occ[0].numpy(), z["semantics"])
    assert b.meta[0]["scene_name"] == s["scene_name"] and b.meta[0]["ego2global"].shape == (4, 4)


def _bilinear_ref(img, A, out_hw):
    """Independent float64 resample of ``img [H0, W0, 3]`` through ``A`` (pixel centres)."""
    H, W = out_hw
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    src = np.linalg.solve(A[:2, :2], np.stack([u.ravel() - A[0, 3], v.ravel() - A[1, 3]]))
    x, y = src[0] - 0.5, src[1] - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    H0, W0 = img.shape[:2]

    def at(yy, xx):
        return img[np.clip(yy, 0, H0 - 1), np.clip(xx, 0, W0 - 1)]
    out = (at(y0, x0) * ((1 - fx) * (1 - fy))[:, None] + at(y0, x0 + 1) * (fx * (1 - fy))[:, None]
           + at(y0 + 1, x0) * ((1 - fx) * fy)[:, None] + at(y0 + 1, x0 + 1) * (fx * fy)[:, None])
    return out.reshape(H, W, 3)


@pytest.mark.parametrize("train", [True, False])
def test_augmentation_matrix_maps_content(tiny, train):
    """A 3D point projected into the original and the augmented image lands on the same
    content, in train (random crop + flip) and test mode."""
    torch.manual_seed(0)
    cfg = _cfg(tiny, "data.image_size=[32, 56]", "data.resize=0.8", "data.random_crop=true",
               "data.flip=true", f"data.seg_dir={tiny / 'semantic'}")
    ds = OccDataset(cfg, "val", train=train)
    flips = crops = 0
    agree = total = 0
    for i in range(len(ds)):
        item = ds[i]
        s = ds.samples[i]
        for v, c in enumerate(s["cams"]):
            A = item["img_aug_mat"][v].double()
            flips += int(A[0, 0] < 0)
            crops += int(abs(float(A[0, 3]) - (-(64 - 56) // 2)) > 1e-6)
            gt = np.load(tiny / c["depth_gt_path"]).astype(np.float64)
            sem = np.asarray(Image.open(tiny / c["semantic_path"]))
            vv, uu = np.nonzero(gt > 0)
            uvd = torch.tensor(np.stack([uu + 0.5, vv + 0.5, gt[vv, uu]], 1))
            pts = unproject(uvd, torch.tensor(c["cam2img"]), torch.tensor(c["cam2ego"]))
            uv, z = project(pts, item["cam2img"][v].double(), item["cam2ego"][v].double(), A)
            ui, vi = np.floor(uv.numpy()).astype(int).T
            ok = (ui >= 0) & (ui < 56) & (vi >= 0) & (vi < 32)
            np.testing.assert_allclose(z.numpy(), gt[vv, uu], rtol=1e-5)
            seg_aug = item["seg"][v].numpy()
            agree += (seg_aug[vi[ok], ui[ok]] == sem[vv[ok], uu[ok]]).sum()
            total += ok.sum()
            # the picture goes through the same map (PIL resize + crop + flip)
            img = np.asarray(Image.open(tiny / c["image_path"]), dtype=np.float64) / 255
            ref = _bilinear_ref(img, A.numpy(), (32, 56))
            got = item["images"][v].numpy().transpose(1, 2, 0)
            assert np.abs(got - ref)[1:-1, 1:-1].mean() < 0.03
            # depth goes through the map with nearest neighbour
            est = np.load(tiny / c["depth_path"]).astype(np.float32)
            d_aug = item["depth"][v].numpy()
            same = d_aug[vi[ok], ui[ok]] == est[vv[ok], uu[ok]]
            assert same.mean() > 0.5
    assert agree / total > 0.9, agree / total
    if train:
        assert flips > 0 and crops > 0
    else:
        assert flips == 0 and crops == 0


def test_resampled_features_follow_the_map(tiny):
    """Non-exact case (resize 0.8): each output cell holds the bilinear sample at its centre."""
    cfg = _cfg(tiny, "data.image_size=[30, 60]", "data.resize=0.8")
    ds = OccDataset(cfg, "val", train=False)
    item = ds[0]
    c = ds.samples[0]["cams"][0]
    feat = np.load(tiny / c["feature_path"]).astype(np.float64)  # [C, 9, 16], stride 5
    A = item["img_aug_mat"][0].double().numpy()
    f = item["features"][0].numpy()
    assert f.shape == (384, 6, 12)
    i, j = 3, 7
    u, v = np.linalg.solve(A[:2, :2], [(j + 0.5) * 5 - A[0, 3], (i + 0.5) * 5 - A[1, 3]])
    gx, gy = u / 5 - 0.5, v / 5 - 0.5
    x0, y0 = int(np.floor(gx)), int(np.floor(gy))
    fx, fy = gx - x0, gy - y0
    ref = (feat[:, y0, x0] * (1 - fx) * (1 - fy) + feat[:, y0, x0 + 1] * fx * (1 - fy)
           + feat[:, y0 + 1, x0] * (1 - fx) * fy + feat[:, y0 + 1, x0 + 1] * fx * fy)
    np.testing.assert_allclose(f[:, i, j], ref, atol=1e-3)


def test_augmentation_matrix_function():
    A, (nw, nh), (x0, y0) = augmentation_matrix((900, 1600), 0.56, (504, 896))
    assert (nw, nh) == (896, 504) and (x0, y0) == (0, 0)
    A, _, (x0, y0) = augmentation_matrix((900, 1600), 0.48, (432, 768), crop_x=None, flip=True)
    uv = np.array([100.0, 200.0])
    out = A[:2, :2] @ uv + A[:2, 3]
    np.testing.assert_allclose(out, [768 - 48.0, 96.0])


def test_missing_files_name_the_file(tiny, tmp_path):
    cfg = _cfg(tiny, f"data.feature_dir={tmp_path}", "data.image_size=[40, 80]")
    with pytest.raises(GausstrError, match=r"feature file .*\.npy"):
        OccDataset(cfg, "train")[0]
    cfg = _cfg(tiny, f"data.depth_dir={tmp_path}", "data.image_size=[40, 80]")
    with pytest.raises(GausstrError, match=r"depth file .*\.npy"):
        OccDataset(cfg, "train")[0]
    with pytest.raises(GausstrError, match="gausstr synth --out"):
        OccDataset(_cfg(tmp_path / "none"), "train")


def test_dataloader(tiny, tmp_path):
    cfg = _cfg(tiny, "data.image_size=[40, 80]", "data.batch_size=2")
    batches = list(build_dataloader(cfg, "train", train=True))
    assert len(batches) == 1 and batches[0].batch_size == 2
    val = list(build_dataloader(cfg, "val", train=False))
    assert [b.tokens[0] for b in val] == [s["token"] for s in load_index(tiny, "val")]
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'pg'}", rank=0,
                            world_size=1)
    try:
        dl = build_dataloader(cfg, "train", train=True, distributed=True)
        assert isinstance(dl.sampler, torch.utils.data.DistributedSampler)
        dl.sampler.set_epoch(1)
        assert next(iter(dl)).batch_size == 2
    finally:
        dist.destroy_process_group()
