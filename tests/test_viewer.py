"""The interactive HTML viewer (gausstr.viz.viewer): one offline file, looked at in a headless
browser as a person would (skipped where no Chromium is installed)."""

import re
import shutil
import subprocess

import numpy as np
import pytest
import torch

from gausstr.errors import GausstrError

plotly = pytest.importorskip("plotly")

from gausstr.viz.viewer import write_viewer  # noqa: E402

CAR, ROAD, VEG = 4, 11, 16
COLOURS = {CAR: (255, 158, 0), ROAD: (0, 207, 191), VEG: (0, 175, 0)}


def _scene():
    """A road plane, a car and a tree on the Occ3D grid; the ground truth has the car a voxel
    further on; Gaussians on the car."""
    sem = np.full((200, 200, 16), 17, np.uint8)
    sem[60:140, 90:110, 2] = ROAD
    sem[100:112, 95:101, 3:7] = CAR
    sem[80:90, 120:130, 3:12] = VEG
    gt = sem.copy()
    gt[100:112, 95:101, 3:7] = 17
    gt[101:113, 95:101, 3:7] = CAR
    mask = np.zeros(sem.shape, bool)
    mask[:, :, :10] = True
    g = torch.Generator().manual_seed(0)
    means = torch.tensor([2.5, -1.0, 1.0]) + torch.randn(50, 3, generator=g) * 0.5
    K = torch.tensor([[100.0, 0, 80], [0, 100.0, 45], [0, 0, 1]]).expand(6, 3, 3)
    cam2ego = torch.eye(4).repeat(6, 1, 1)
    cam2ego[:, :3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # looking forward
    cam2ego[:, 2, 3] = 1.6
    return dict(prediction=sem, ground_truth=gt, mask=mask, density=np.ones(sem.shape) * 0.5,
                gaussians={"means": means, "scales": torch.full((50, 3), 0.3),
                           "opacities": torch.rand(50, generator=g),
                           "labels": torch.full((50,), CAR)},
                cam2ego=cam2ego, cam2img=K, image_size=(90, 160),
                queries={"car": np.where(sem == CAR, 0.9, 0.0),
                         "tree": np.where(sem == VEG, 0.7, 0.0)})


def test_viewer_is_one_offline_file(tmp_path):
    out = write_viewer(tmp_path / "v.html", title="test", **_scene())
    html = out.read_text()
    assert html.lstrip().lower().startswith(("<!doctype html", "<html")) and "Plotly.newPlot" in html
    # nothing loaded from elsewhere: no script / link / iframe sources, plotly.js inline
    assert not re.search(r"<(script|link|iframe|img)[^>]+(src|href)=", html)
    assert len(html) < 8e6  # (plotly.js names its CDN in strings it never fetches here)
    # each class is its own (switchable) trace, prediction and ground truth apart
    for name in ("prediction: 4 car", "ground truth: 4 car", "prediction: 16 vegetation",
                 "camera frusta", "ego car", "Gaussians: car", "query: car", "query: tree"):
        assert f'"name":"{name}"' in html, name
    assert not list(tmp_path.glob(".*tmp*"))  # written through a temporary name


def test_viewer_refuses_nothing_and_mismatched_grids(tmp_path):
    with pytest.raises(GausstrError, match="nothing to show"):
        write_viewer(tmp_path / "v.html")
    with pytest.raises(GausstrError, match="differ in shape"):
        write_viewer(tmp_path / "v.html", prediction=np.zeros((4, 4, 2), np.uint8),
                     mask=np.ones((4, 4, 3), bool))
    assert not (tmp_path / "v.html").exists()


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
needs_browser = pytest.mark.skipif(CHROMIUM is None, reason="no chromium installed")
_FLAGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
          "--enable-unsafe-swiftshader", "--hide-scrollbars", "--virtual-time-budget=20000",
          # every host unreachable: a page that needs the network shows nothing
          "--host-resolver-rules=MAP * ~NOTFOUND"]


def _chromium(tmp_path, *args, timeout=120):
    return subprocess.run([CHROMIUM, *_FLAGS, f"--user-data-dir={tmp_path / 'profile'}", *args],
                          capture_output=True, text=True, timeout=timeout)


@needs_browser
def test_viewer_draws_the_scene_in_a_headless_browser(tmp_path):
    from PIL import Image

    out = write_viewer(tmp_path / "v.html", **dict(_scene(), queries=None))
    shot = tmp_path / "shot.png"
    _chromium(tmp_path, "--window-size=1000,700", f"--screenshot={shot}", out.as_uri())
    img = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    # the 3D canvas (left of the legend) is not blank
    scene = img[60:650, :700]
    assert (np.abs(scene - scene[5, 5]).sum(-1) > 30).mean() > 0.05
    # and shows the classes in their Occ3D colours
    for label, rgb in COLOURS.items():
        near = (np.abs(scene - np.array(rgb)).sum(-1) < 40).sum()
        assert near > 30, (label, near)


@needs_browser
def test_viewer_makes_no_network_request(tmp_path):
    html = write_viewer(tmp_path / "v.html", **_scene()).read_text()
    # the page reports every resource it fetched and whether plotly drew its WebGL scene
    probe = ("<script>setTimeout(function(){document.title='RES:'+JSON.stringify("
             "performance.getEntriesByType('resource').map(function(e){return e.name}))"
             "+';GL:'+document.querySelectorAll('canvas').length+';PLOT:'"
             "+document.querySelectorAll('.js-plotly-plot').length},4000)</script></body>")
    page = tmp_path / "probe.html"
    page.write_text(html.replace("</body>", probe, 1))
    r = _chromium(tmp_path, "--dump-dom", page.as_uri())
    title = re.search(r"<title>(.*?)</title>", r.stdout)
    assert title, r.stdout[-500:] + r.stderr[-500:]
    m = re.fullmatch(r"RES:(.*);GL:(\d+);PLOT:(\d+)", title.group(1))
    assert m and m.group(1) == "[]", title.group(1)  # no request at all
    assert int(m.group(2)) > 0 and int(m.group(3)) == 1  # the scene is up


def test_rerun_export_logs_every_layer(tmp_path):
    rr = pytest.importorskip("rerun")  # the rerun extra (not in dev: a 190 MB wheel)
    from gausstr.viz.rerun_export import write_rerun

    s = _scene()
    s.pop("density")
    s["gaussians"]["quats"] = torch.tensor([[1.0, 0, 0, 0]]).repeat(50, 1)
    out = write_rerun(tmp_path / "v.rrd", images=torch.rand(6, 3, 90, 160),
                      camera_names=[f"CAM_{v}" for v in range(6)], **s)
    assert out.stat().st_size > 10_000 and not list(tmp_path.glob(".*tmp"))
    cli = shutil.which("rerun")
    if cli is None:
        return
    assert subprocess.run([cli, "rrd", "verify", str(out)], capture_output=True,
                          timeout=120).returncode == 0
    text = subprocess.run([cli, "rrd", "print", str(out)], capture_output=True, text=True,
                          timeout=120).stdout
    for ent in ("world/prediction/car", "world/ground_truth/vegetation",
                "world/prediction/outside_mask", "world/gaussians", "world/ego",
                "world/cameras/CAM_3/image", "world/query/tree"):
        assert f"/{ent}" in text, ent
    assert rr.__version__
