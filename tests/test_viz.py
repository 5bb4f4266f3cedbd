"""Visualisation: the drawing functions on hand-made arrays, and `gausstr viz` / `query` end to end."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from gausstr.classes import FREE, OCC3D_COLORS
from gausstr.errors import GausstrError
from gausstr.viz import (
    NUSCENES_CAMERAS,
    UNOBSERVED_COLOR,
    UNOBSERVED_FADE,
    bev_image,
    bev_labels,
    pca_colors,
    plot_activation,
    plot_bev,
    plot_gaussians,
    plot_images,
    plot_renders,
    plot_voxels_3d,
    view_layout,
)
from gausstr.viz.scene_views import _surface

V, H, W = 6, 24, 40


def _rng(seed=0):
    return np.random.default_rng(seed)


def _scene(shape=(200, 200, 16)):
    """Road everywhere at z=1, a few boxes on it."""
    sem = np.full(shape, FREE, np.uint8)
    sem[:, :, 1] = 11
    sem[120:140, 90:100, 1:5] = 4
    sem[10:30, 10:30, 1:12] = 16
    return sem


def _no_leftovers(folder, keep=()):
    names = sorted(p.name for p in folder.iterdir())
    assert names == sorted(keep), names


CASES = {
    "images": lambda p, **kw: plot_images(torch.rand(V, 3, H, W), p, **kw),
    "images_uint8_hwc": lambda p, **kw: plot_images(
        _rng().integers(0, 255, (V, H, W, 3), dtype=np.uint8), p, **kw),
    "images_4views": lambda p, **kw: plot_images(torch.rand(4, 3, H, W), p, **kw),
    "renders": lambda p, **kw: plot_renders(
        torch.rand(V, H, W) * 30, torch.rand(V, H, W) * 30, torch.randn(V, 8, H, W),
        torch.randn(V, 8, H // 8, W // 8), p, **kw),
    "bev": lambda p, **kw: plot_bev(_scene(), _scene(), p, **kw),
    "bev_pred_only_masked": lambda p, **kw: plot_bev(
        torch.from_numpy(_scene()), None, p, mask=np.ones((200, 200, 16), bool), **kw),
    "voxels_3d": lambda p, **kw: plot_voxels_3d(_scene(), _scene(), p, **kw),
    "voxels_3d_empty": lambda p, **kw: plot_voxels_3d(
        np.full((20, 20, 4), FREE, np.uint8), None, p, **kw),
    "gaussians_labels": lambda p, **kw: plot_gaussians(
        torch.rand(500, 3) * 80 - 40, torch.randint(0, 18, (500,)), p,
        opacities=torch.rand(500), **kw),
    "gaussians_colors": lambda p, **kw: plot_gaussians(
        _rng().uniform(-40, 40, (300, 3)), _rng().uniform(0, 1, (300, 3)), p, **kw),
    "activation": lambda p, **kw: plot_activation(
        torch.rand(V, 3, H, W), torch.rand(V, H, W), torch.rand(200, 200), "car", p, **kw),
    "activation_no_images": lambda p, **kw: plot_activation(
        None, torch.rand(V, 6, 10), torch.rand(50, 50), "traffic light", p, **kw),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_writes_png_of_requested_size(name, tmp_path):
    path = tmp_path / "sub" / f"{name}.png"
    out = CASES[name](path, figsize=(6.0, 4.0), dpi=50)
    assert out == path
    with Image.open(path) as im:
        assert im.format == "PNG"
        assert im.size == (300, 200)
        a = np.asarray(im.convert("RGB"))
    assert a.std() > 1.0  # something was drawn
    _no_leftovers(path.parent, [path.name])


def test_default_sizes_are_reasonable(tmp_path):
    import os

    p = plot_bev(_scene(), _scene(), tmp_path / "b.png")
    with Image.open(p) as im:
        w, h = im.size
    assert 600 <= w <= 2000 and 300 <= h <= 1200
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(p).st_mode & 0o777 == 0o666 & ~umask  # not private like a mkstemp file


def _bev_reference(sem, mask=None):
    """Brute force: scan every column from the top."""
    X, Y, Z = sem.shape
    out = np.full((X, Y), FREE, np.int64)
    for x in range(X):
        for y in range(Y):
            for z in range(Z - 1, -1, -1):
                if sem[x, y, z] < FREE and (mask is None or mask[x, y, z]):
                    out[x, y] = sem[x, y, z]
                    break
    return out


def test_bev_labels_match_brute_force():
    rng = _rng(1)
    sem = rng.integers(0, 18, (13, 11, 7)).astype(np.uint8)
    sem[rng.uniform(size=sem.shape) < 0.7] = FREE
    sem[0, 0] = FREE  # an empty column
    sem[1, 1, 3] = 255  # "ignore" counts as free
    mask = rng.uniform(size=sem.shape) < 0.6
    np.testing.assert_array_equal(bev_labels(sem), _bev_reference(np.minimum(sem, FREE)))
    np.testing.assert_array_equal(bev_labels(sem, mask),
                                  _bev_reference(np.minimum(sem, FREE), mask))
    # oriented picture: row 0 = front (largest x), column 0 = left (largest y)
    rgb = bev_image(sem)
    lab = _bev_reference(np.minimum(sem, FREE))
    cols = np.asarray(OCC3D_COLORS, np.uint8)
    assert rgb.shape == (13, 11, 3)
    np.testing.assert_array_equal(rgb[0, 0], cols[lab[-1, -1]])
    np.testing.assert_array_equal(rgb[-1, 0], cols[lab[0, -1]])
    np.testing.assert_array_equal(rgb, cols[lab][::-1, ::-1])


def test_bev_mask_fades_unobserved_occupied_columns_and_greys_unobserved_free_ones():
    sem = _scene((10, 10, 4))
    sem[:, 0] = FREE  # an all-free column line at y index 0
    mask = np.ones(sem.shape, bool)
    mask[:, :3] = False  # y index 0..2 = the right-hand side
    mask[5, 5, :] = False  # one occupied column, unobserved, among observed ones
    rgb = bev_image(sem, mask)
    col = np.asarray(OCC3D_COLORS[11], np.float64)
    faded = np.round(255 - UNOBSERVED_FADE * (255 - col)).astype(np.uint8)
    assert (rgb[:, -1] == UNOBSERVED_COLOR).all()  # free and unobserved: grey
    assert (rgb[:, -3:-1] == faded).all()  # occupied, unobserved: faded class colour
    assert (rgb[9 - 5, 9 - 5] == faded).all()
    observed = np.ones((10, 10), bool)
    observed[:, -3:] = False
    observed[4, 4] = False
    assert (rgb[observed] == OCC3D_COLORS[11]).all()
    # a column whose top voxel is unobserved but a lower one observed: the observed class
    sem2 = _scene((4, 4, 4))
    sem2[0, 0, 3] = 16
    m2 = np.ones(sem2.shape, bool)
    m2[0, 0, 3] = False
    assert bev_labels(sem2, m2)[0, 0] == 11
    assert (bev_image(sem2, m2)[3, 3] == OCC3D_COLORS[11]).all()


def _color_pixels(a, rgb):
    ys, xs = np.nonzero((a == np.asarray(rgb, np.uint8)).all(axis=2))
    return ys, xs


def test_bev_png_shows_topmost_class_in_the_right_place(tmp_path):
    """Quadrants with different classes stacked: the PNG must show the top ones, front up,
    left left, and none of the covered classes."""
    sem = np.full((200, 200, 16), FREE, np.uint8)
    sem[:, :, 0] = 11  # road under everything: covered
    sem[:, :, 2] = 13  # sidewalk: covered too
    front, left = slice(100, 200), slice(100, 200)
    back, right = slice(0, 100), slice(0, 100)
    top = {"front_left": 4, "front_right": 15, "back_left": 16, "back_right": 10}
    sem[front, left, 5] = top["front_left"]
    sem[front, right, 9] = top["front_right"]
    sem[back, left, 3] = top["back_left"]
    sem[back, right, 12] = top["back_right"]
    sem[front, left, 4] = 7  # below the car: covered
    path = plot_bev(sem, None, tmp_path / "bev.png", figsize=(6, 4), dpi=100)
    a = np.asarray(Image.open(path).convert("RGB"))
    med = {}
    for k, c in top.items():
        ys, xs = _color_pixels(a, OCC3D_COLORS[c])
        assert len(ys) > 1500, (k, len(ys))  # a quadrant, not just a legend patch
        med[k] = (np.median(ys), np.median(xs))
    for c in (11, 13, 7):  # covered classes: neither drawn nor in the legend
        assert len(_color_pixels(a, OCC3D_COLORS[c])[0]) == 0, c
    assert med["front_left"][0] < med["back_left"][0]  # front is up
    assert med["front_right"][0] < med["back_right"][0]
    assert med["front_left"][1] < med["front_right"][1]  # left is left
    assert med["back_left"][1] < med["back_right"][1]


def test_view_layout_nuscenes():
    rows, cols, pos = view_layout(6)
    assert (rows, cols) == (2, 3)
    placed = {NUSCENES_CAMERAS[i]: pos[i] for i in range(6)}
    assert placed == {"CAM_FRONT_LEFT": (0, 0), "CAM_FRONT": (0, 1), "CAM_FRONT_RIGHT": (0, 2),
                      "CAM_BACK_LEFT": (1, 0), "CAM_BACK": (1, 1), "CAM_BACK_RIGHT": (1, 2)}
    names = ["back_right", "CAM_FRONT", "front_left", "BACK", "back_left", "CAM_FRONT_RIGHT"]
    _, _, pos = view_layout(6, names)
    assert pos == [(1, 2), (0, 1), (0, 0), (1, 1), (1, 0), (0, 2)]
    assert view_layout(4)[:2] == (2, 3)
    assert view_layout(2)[:2] == (1, 2)
    with pytest.raises(GausstrError, match="names"):
        view_layout(6, ["a"])


def test_pca_colors_are_shared_between_target_and_render():
    rng = _rng(2)
    tf = rng.normal(size=(2, 16, 3, 5))
    # rendered = the target upsampled x4 and scaled per pixel: same directions -> same colours
    up = np.repeat(np.repeat(tf, 4, axis=2), 4, axis=3)
    scale = rng.uniform(0.1, 3.0, size=(2, 1, 12, 20))
    t_rgb, r_rgb = pca_colors(tf, [up * scale])
    assert t_rgb.shape == (2, 3, 5, 3) and r_rgb.shape == (2, 12, 20, 3)
    np.testing.assert_allclose(r_rgb, np.repeat(np.repeat(t_rgb, 4, axis=1), 4, axis=2),
                               atol=1e-5)
    assert 0.0 <= r_rgb.min() and r_rgb.max() <= 1.0
    # zero vectors (nothing rendered) are black
    z = up.copy()
    z[:, :, :2] = 0
    assert (pca_colors(tf, [z])[1][:, :2] == 0).all()
    with pytest.raises(GausstrError, match="channels"):
        pca_colors(tf, [rng.normal(size=(2, 15, 4, 4))])


def test_pca_colors_first_component_follows_the_main_variation():
    """Features varying along one direction: the red channel must order pixels by it."""
    rng = _rng(3)
    t = np.linspace(-1, 1, 30)
    d = rng.normal(size=8)
    d /= np.linalg.norm(d)
    base = np.zeros(8)
    base[0] = 3.0
    feats = base[None] + t[:, None] * d[None] * 2 + 1e-3 * rng.normal(size=(30, 8))
    tf = feats.T.reshape(1, 8, 5, 6)
    rgb = pca_colors(tf, normalize=False, q=0.0)[0].reshape(-1, 3)
    r = rgb[:, 0]
    corr = np.corrcoef(r, t)[0, 1]
    assert abs(corr) > 0.99


def test_surface_voxels_match_brute_force():
    rng = _rng(4)
    sem = np.where(rng.uniform(size=(9, 8, 5)) < 0.6, 4, FREE).astype(np.int64)
    idx, lab = _surface(sem)
    occ = sem != FREE
    ref = []
    for x, y, z in np.argwhere(occ):
        nb = [(x + 1, y, z), (x - 1, y, z), (x, y + 1, z), (x, y - 1, z), (x, y, z + 1)]
        if any(not (0 <= a < 9 and 0 <= b < 8 and 0 <= c < 5) or not occ[a, b, c]
               for a, b, c in nb):
            ref.append((x, y, z))
    assert sorted(map(tuple, idx.tolist())) == sorted(ref)
    assert (lab == 4).all()


def test_bad_shapes_raise_clear_errors_and_write_nothing(tmp_path):
    p = tmp_path / "x.png"
    with pytest.raises(GausstrError, match="pred"):
        plot_bev(np.zeros((200, 200)), None, p)
    with pytest.raises(GausstrError, match="gt"):
        plot_bev(_scene(), _scene((10, 10, 4)), p)
    with pytest.raises(GausstrError, match="means"):
        plot_gaussians(np.zeros((5, 2)), np.zeros(5), p)
    with pytest.raises(GausstrError, match="labels"):
        plot_gaussians(np.zeros((5, 3)), np.zeros(4), p)
    with pytest.raises(GausstrError, match="view counts"):
        plot_renders(np.zeros((6, 4, 4)), np.zeros((5, 4, 4)), np.zeros((6, 3, 4, 4)),
                     np.zeros((6, 3, 2, 2)), p)
    with pytest.raises(GausstrError, match="images"):
        plot_images(np.zeros((6, 4, 4)), p)
    with pytest.raises(GausstrError, match="act_maps"):
        plot_activation(None, np.zeros((6, 4)), np.zeros((4, 4)), "car", p)
    _no_leftovers(tmp_path)


def test_failed_write_leaves_no_partial_file(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    p = tmp_path / "bev.png"
    plot_bev(_scene((20, 20, 4)), None, p, figsize=(3, 2), dpi=40)
    good = p.read_bytes()

    def broken(self, f, **kw):
        f.write(b"\x89PNG half")
        raise OSError("disk full")

    monkeypatch.setattr(Figure, "savefig", broken)
    with pytest.raises(OSError, match="disk full"):
        plot_bev(_scene((20, 20, 4)), None, p)
    with pytest.raises(OSError, match="disk full"):
        plot_images(np.zeros((6, 3, 4, 4)), tmp_path / "new.png")
    assert p.read_bytes() == good  # the old picture is intact
    _no_leftovers(tmp_path, ["bev.png"])


def test_voxels_3d_full_grid(tmp_path):
    """A realistic full-size scene (the demo's grid) goes through; speed is in the benchmark.

    The picture has the default size, both panels (prediction, ground truth: the same grid
    here) show every class of the scene in its height-shaded colour, and the legend lists
    exactly those classes in their plain colours."""
    sem = _scene()
    sem[60:70, :, 1:6] = 15
    p = plot_voxels_3d(sem, sem, tmp_path / "v.png", mask=np.ones(sem.shape, bool))
    a = np.asarray(Image.open(p).convert("RGB")).astype(np.int64)
    assert a.shape == (500, 1230, 3)  # default figsize (5.2 * 2 + 1.9, 5.0) inches at 100 dpi
    legend_x = round(a.shape[1] * (1 - 1.9 / 12.3))  # the legend's column is 1.9 inches wide
    panels = [a[:, : legend_x // 2], a[:, legend_x // 2: legend_x]]
    cols = np.asarray(OCC3D_COLORS, np.int64)
    # class -> its voxels' heights (z indices) in the scene
    heights = {11: [1], 4: range(1, 5), 16: range(1, 12), 15: range(1, 6)}
    least = {11: 20000, 15: 2000, 16: 500, 4: 100}  # road covers the ground, the car is small
    for c, zs in heights.items():
        # the shading of plot_voxels_3d: darker the lower the voxel
        shaded = [cols[c] * (0.55 + 0.45 * (z + 1) / sem.shape[2]) for z in zs]
        n = [sum(int((np.abs(pan - s) <= 1).all(-1).sum()) for s in shaded) for pan in panels]
        assert min(n) > least[c], (c, n)
        assert abs(n[0] - n[1]) <= 0.05 * max(n), (c, n)  # the same grid in both panels
    for c in range(FREE):
        ys, xs = _color_pixels(a.astype(np.uint8), cols[c])
        if c in heights:  # a legend swatch, and the plain colour nowhere in the panels
            assert (xs >= legend_x).sum() > 20 and (xs < legend_x).sum() == 0, c
        elif c != 0:  # classes not in the scene: nowhere (0, black, is also text and ticks)
            assert len(xs) == 0, c


# --------------------------------------------------------------------------------- CLI helpers


def test_resolve_sample():
    from gausstr.viz.pictures import resolve_sample

    toks = ["a1", "b2", "7"]
    assert resolve_sample(toks, "b2") == 1
    assert resolve_sample(toks, "7") == 2  # a token wins over a position
    assert resolve_sample(toks, "0") == 0
    assert resolve_sample(toks, -1) == 2
    with pytest.raises(GausstrError, match="3 samples"):
        resolve_sample(toks, "5")
    with pytest.raises(GausstrError, match="neither a sample token"):
        resolve_sample(toks, "zz")


def test_text_prototypes_known_new_and_unknown():
    from gausstr.data.synth.text import FALLBACK_MODEL, fallback_embedding
    from gausstr.viz.pictures import text_prototypes

    protos = torch.randn(3, 384)
    prompts = ["car", "road", "Traffic Light"]
    got = text_prototypes(["traffic light", "car"], protos, prompts, None)
    torch.testing.assert_close(got, protos[[2, 0]])
    # an unknown prompt with the synthetic world's (fallback) encoder: embedded
    got = text_prototypes(["car", "fire hydrant"], protos, prompts, FALLBACK_MODEL)
    torch.testing.assert_close(got[0], protos[0])
    torch.testing.assert_close(got[1], torch.from_numpy(fallback_embedding("fire hydrant")))
    # an unknown prompt and prototypes of some other model: a clear message naming the fix
    with pytest.raises(GausstrError, match=r"'zebra crossing' not in the vocabulary.*--prototypes"):
        text_prototypes(["zebra crossing"], protos, prompts, "openai/clip-vit-base-patch16")
    with pytest.raises(GausstrError, match="--prototypes"):
        text_prototypes(["zebra crossing"], protos, prompts, None)
    with pytest.raises(GausstrError, match="384-d"):
        text_prototypes(["zebra"], torch.randn(3, 16), prompts, FALLBACK_MODEL)


def test_gaussian_classes_follow_groups():
    from gausstr.viz.pictures import gaussian_classes
    from gausstr.vocab import Vocabulary

    vocab = Vocabulary([["car"], ["building", "pole"], ["sky"]], [4, 15, FREE])
    prompts = ["pole", "car", "sky", "building"]  # rows named, in another order
    protos = torch.eye(4) * 10
    feats = torch.stack([protos[1], protos[0], protos[3], protos[2]])  # car, pole, building, sky
    got = gaussian_classes(feats, protos, vocab, prompts)
    assert got.tolist() == [4, 15, 15, FREE]
    with pytest.raises(GausstrError, match="tree"):
        gaussian_classes(feats, protos, Vocabulary([["tree"]], [16]), prompts)


def test_query_maps_light_up_where_the_prompt_is():
    """Two Gaussians ahead, one left with prompt 0's feature, one right with prompt 1's: each
    prompt's image map is bright on its side and its bird's-eye map at its Gaussian."""
    from gausstr.config import load_config
    from gausstr.data import Batch
    from gausstr.data.synth.rig import cam2ego_matrices, scaled_intrinsics
    from gausstr.geometry import covariance
    from gausstr.model.gaussians import Gaussians
    from gausstr.viz.pictures import query_maps

    H, W = 24, 48
    K = torch.eye(4)[None, None].clone()
    K[0, 0, :3, :3] = torch.from_numpy(scaled_intrinsics((H, W))[0]).float()
    T = torch.from_numpy(cam2ego_matrices()[0]).float()[None, None]  # CAM_FRONT
    batch = Batch(cam2img=K, cam2ego=T, img_aug_mat=torch.eye(4)[None, None],
                  depth=torch.zeros(1, 1, H, W))
    protos = torch.nn.functional.normalize(torch.randn(5, 16, generator=torch.Generator()
                                                       .manual_seed(0)), dim=-1)
    means = torch.tensor([[[12.0, 3.0, 1.0], [12.0, -3.0, 1.0]]])
    scales = torch.full((1, 2, 3), 0.6)
    quats = torch.tensor([[[1.0, 0, 0, 0]] * 2])
    g = Gaussians(means=means, quats=quats, scales=scales, covariances=covariance(scales, quats),
                  opacities=torch.full((1, 2), 0.95), features=protos[[0, 1]][None] * 3.0)
    cfg = load_config("demo")  # its renderer: the pure-PyTorch one
    img, bev = query_maps(batch, g, protos, [0, 1], cfg)
    assert img.shape == (2, 1, H, W) and bev.shape == (2, 200, 200)
    assert 0.0 <= float(img.min()) and float(img.max()) <= 1.0
    left, right = img[..., : W // 2].mean((1, 2, 3)), img[..., W // 2:].mean((1, 2, 3))
    assert left[0] > 5 * right[0] and right[1] > 5 * left[1]
    assert img[0].max() > 0.9  # the winning prompt dominates at the Gaussian's centre
    assert float(img[:, :, 0, :].max()) < 0.05  # the sky row: nothing rendered, no activation
    ix, iy0, iy1 = int((12 + 40) / 0.4), int((3 + 40) / 0.4), int((-3 + 40) / 0.4)
    assert bev[0, ix, iy0] > 0.9 and bev[0, ix, iy1] < 0.1
    assert bev[1, ix, iy1] > 0.9 and bev[1, ix, iy0] < 0.1
    assert float(bev[:, :50].max()) == 0.0  # behind the car: free, no activation
    # the bird's-eye map is the softmax of gausstr.vocab.prompt_activations (cosine), free
    # voxels zeroed, max over z
    from gausstr.viz.pictures import QUERY_TEMPERATURE
    from gausstr.vocab import prompt_activations
    from gausstr.voxelize import voxelize

    act = prompt_activations(g, protos, cfg.vocab, mode="cosine")[0].double()
    dens = voxelize(g.means, g.covariances, g.opacities)[0][0]
    ref = torch.softmax(QUERY_TEMPERATURE * act, -1)[..., [0, 1]]
    ref = (ref * (dens > cfg.vocab.density_threshold)[..., None]).amax(2).permute(2, 0, 1)
    torch.testing.assert_close(bev.double(), ref, atol=1e-5, rtol=0)


# --------------------------------------------------------------------------------- end to end


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """A 2-scene synthetic index at 32 x 64 (hashed text encoder, so no model download) and a
    random-init demo-architecture checkpoint (small Gaussians: cheap voxelisation)."""
    from gausstr.config import load_config
    from gausstr.data.synth import generate_dataset
    from gausstr.model import build_model
    from gausstr.model.checkpoint import save_checkpoint
    from gausstr.vocab import load_prototypes

    root = tmp_path_factory.mktemp("viz_e2e")
    idx = root / "index"
    generate_dataset(idx, scenes=2, frames=1, image_size=(32, 64), patch=8, val_scenes=1,
                     progress=False, text_backend="fallback", log=lambda *a, **k: None)
    cfg = load_config("demo", [f"data.index={idx}", "data.image_size=[32, 64]",
                               "model.num_queries=10", "model.num_layers=1",
                               "model.scale_factor=0.1"])
    torch.manual_seed(0)
    model = build_model(cfg)
    protos, prompts = load_prototypes(idx / "prototypes.pt")
    ck = save_checkpoint(root / "model.pt", model, cfg, protos, prompts)
    return idx, ck


def _pngs(folder):
    out = {}
    for p in sorted(folder.iterdir()):
        assert p.suffix == ".png" and not p.name.startswith("."), p.name
        with Image.open(p) as im:
            assert im.format == "PNG" and im.size[0] > 200 and im.size[1] > 100
        out[p.name] = p
    return out


def test_cli_viz_with_checkpoint(tiny_run, tmp_path, capsys):
    from gausstr.cli import main

    idx, ck = tiny_run
    out = tmp_path / "viz"
    assert main(["viz", "--checkpoint", str(ck), "--sample", "0", "--split", "val",
                 "--out", str(out), "--device", "cpu"]) == 0
    files = _pngs(out)
    assert set(files) == {"images.png", "renders.png", "bev.png", "voxels_3d.png",
                          "gaussians.png"}
    printed = capsys.readouterr().out.split()
    assert sorted(printed) == sorted(str(p) for p in files.values())


def test_cli_viz_inputs_and_ground_truth_only(tiny_run, tmp_path):
    from gausstr.cli import main
    from gausstr.data import load_index

    idx, _ = tiny_run
    token = load_index(idx, "train")[0]["token"]
    out = tmp_path / "gt"
    assert main(["viz", "--config", "demo", "--set", f"data.index={idx}",
                 "--set", "data.image_size=[32, 64]", "--split", "train", "--sample", token,
                 "--out", str(out)]) == 0
    assert set(_pngs(out)) == {"images.png", "bev.png", "voxels_3d.png"}


def test_cli_viz_bad_sample(tiny_run, tmp_path, capsys):
    from gausstr.cli import main

    idx, ck = tiny_run
    assert main(["viz", "--checkpoint", str(ck), "--sample", "7", "--split", "val",
                 "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "--sample 7" in err and "1 samples" in err
    assert not (tmp_path / "x").exists()


def test_cli_query(tiny_run, tmp_path, capsys):
    from gausstr.cli import main

    idx, ck = tiny_run
    out = tmp_path / "q"
    # "traffic light": the index's extra prototypes; "zebra crossing": embedded on the fly by
    # the synthetic world's (hashed) text encoder; a repeat in other case is drawn once.
    # (Prompts of the vocabulary itself: test_text_prototypes_known_new_and_unknown.)
    assert main(["query", "--checkpoint", str(ck), "--sample", "0", "--split", "val",
                 "--prompt", "traffic light", "--prompt", "zebra crossing",
                 "--prompt", "Zebra Crossing", "--out", str(out), "--device", "cpu"]) == 0
    files = _pngs(out)
    assert set(files) == {"query_traffic_light.png", "query_zebra_crossing.png"}
    assert len(capsys.readouterr().out.split()) == 2


def test_cli_query_unknown_prompt_without_encoder(tiny_run, tmp_path, capsys):
    from gausstr.cli import main
    from gausstr.vocab import load_prototypes, save_prototypes

    idx, ck = tiny_run
    protos, prompts = load_prototypes(idx / "prototypes.pt")
    other = tmp_path / "clip_prototypes.pt"
    save_prototypes(other, protos, prompts, "openai/clip-vit-base-patch16")
    args = ["query", "--checkpoint", str(ck), "--sample", "0", "--split", "val",
            "--prototypes", str(other), "--out", str(tmp_path / "q")]
    assert main(args + ["--prompt", "zebra crossing"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "zebra crossing" in err and "--prototypes" in err and "clip-vit" in err
    assert not (tmp_path / "q").exists()
    assert main(["query", "--checkpoint", str(ck), "--prototypes", str(tmp_path / "none.pt"),
                 "--prompt", "car", "--sample", "0"]) == 2
    assert "none.pt" in capsys.readouterr().err


# --------------------------------------------------------------------------------- Python API


def test_python_api_writes_what_the_cli_writes(tiny_run, tmp_path):
    """draw_sample / query are what `gausstr viz` / `gausstr query` run: same files, same bytes."""
    from gausstr.cli import main
    from gausstr.viz import draw_sample, query

    idx, ck = tiny_run
    assert main(["viz", "--checkpoint", str(ck), "--split", "val", "--out",
                 str(tmp_path / "cli"), "--device", "cpu"]) == 0
    got = draw_sample(tmp_path / "api", checkpoint=ck, split="val", device="cpu")
    assert [p.name for p in got] == ["images.png", "renders.png", "gaussians.png", "bev.png",
                                     "voxels_3d.png"]
    for p in got:
        assert p.parent == tmp_path / "api"
        assert p.read_bytes() == (tmp_path / "cli" / p.name).read_bytes(), p.name
    assert main(["query", "--checkpoint", str(ck), "--sample", "0", "--split", "val",
                 "--prompt", "traffic light", "--out", str(tmp_path / "qcli"),
                 "--device", "cpu"]) == 0
    got = query("traffic light", tmp_path / "qapi", checkpoint=ck, split="val", device="cpu")
    assert [p.name for p in got] == ["query_traffic_light.png"]
    assert got[0].read_bytes() == (tmp_path / "qcli" / got[0].name).read_bytes()


def test_draw_and_query_batch_in_memory(tiny_run, tmp_path):
    from gausstr.engine.evaluate import load_model
    from gausstr.viz import camera_names, draw_batch, load_sample, query_batch

    idx, ck = tiny_run
    model, cfg, protos, prompts = load_model(ck)
    batch, entry = load_sample(cfg, "val", 0)
    names = camera_names(entry, batch.num_views)
    assert names is None or len(names) == batch.num_views
    # inputs and ground truth only
    got = draw_batch(batch, tmp_path / "gt", cfg, names=names)
    assert [p.name for p in got] == ["images.png", "bev.png", "voxels_3d.png"]
    with pytest.raises(GausstrError, match="prototypes"):
        draw_batch(batch, tmp_path / "x", cfg, model=model)
    # prototypes named in another order than the vocabulary's: selected by name
    perm = torch.arange(len(prompts)).flip(0)
    got = draw_batch(batch, tmp_path / "pred", cfg, model=model, prototypes=protos[perm],
                     prompts=[prompts[i] for i in perm], names=names, token="t")
    assert {p.name for p in got} == {"images.png", "renders.png", "gaussians.png", "bev.png",
                                     "voxels_3d.png"}
    got = query_batch(model, batch, ["Car", prompts[0]], tmp_path / "q", cfg,
                      prototypes=protos, prompts=prompts, names=names)
    assert [p.name for p in got] == ["query_car.png", f"query_{prompts[0].replace(' ', '_')}.png"]
    assert all(p.stat().st_size > 1000 for p in got)
    with pytest.raises(GausstrError, match="fire hydrant"):
        query_batch(model, batch, ["fire hydrant"], tmp_path / "q", cfg, prototypes=protos,
                    prompts=prompts)
    assert not list(tmp_path.rglob("*.tmp"))


def test_viz_imports_light():
    """`import gausstr.viz` (the drawing functions) does not load torch; the API names do."""
    import subprocess
    import sys

    code = ("import sys, gausstr.viz as v; a = 'torch' in sys.modules; v.draw_sample; "
            "print(a, 'torch' in sys.modules, sorted(set(v.__all__) - set(dir(v))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False", "True", "[]"]


def test_voxel_query_activation_is_the_mean_of_the_gaussians_probabilities():
    """A weak small-object Gaussian (prompt 0, opacity 0.3) inside a strong neighbour (prompt 1,
    opacity 0.9), same mean and shape: the shared voxel's activation of prompt 0 is their
    opacity-weighted mean probability (~0.25), computed here by hand in float64; a softmax of
    the mean cosine would give prompt 0 almost nothing."""
    from gausstr.config import load_config
    from gausstr.geometry import covariance
    from gausstr.model.gaussians import Gaussians
    from gausstr.viz.pictures import voxel_query_activations

    protos = torch.nn.functional.normalize(torch.randn(5, 16, generator=torch.Generator()
                                                       .manual_seed(0)), dim=-1)
    means = torch.tensor([[[10.2, 4.2, 1.0]] * 2])  # a voxel centre of the demo grid
    scales = torch.full((1, 2, 3), 0.5)
    quats = torch.tensor([[[1.0, 0, 0, 0]] * 2])
    feats = protos[[0, 1]][None] * torch.tensor([2.0, 0.7])[None, :, None]  # norms play no part
    g = Gaussians(means=means, quats=quats, scales=scales, covariances=covariance(scales, quats),
                  opacities=torch.tensor([[0.3, 0.9]]), features=feats)
    cfg = load_config("demo")
    act = voxel_query_activations(g, protos, [0, 1], cfg, temperature=50.0)
    P = protos.double()
    cos = torch.nn.functional.normalize(feats[0].double(), dim=-1) @ P.T  # [2, 5]
    p = torch.softmax(50.0 * cos, dim=-1)
    want = (0.3 * p[0] + 0.9 * p[1]) / 1.2
    i, j, k = int((10.2 + 40) / 0.4), int((4.2 + 40) / 0.4), int((1.0 + 1) / 0.4)
    assert torch.allclose(act[i, j, k].double(), want[[0, 1]], atol=1e-4)
    assert 0.2 < float(act[i, j, k, 0]) < 0.3
    mixed = torch.softmax(50.0 * (0.3 * cos[0] + 0.9 * cos[1]) / 1.2, dim=-1)
    assert float(mixed[0]) < 0.01  # what the softmax of the mean cosine would have said
