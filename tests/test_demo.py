"""`gausstr demo --quick`: the demo's whole path (synth -> train -> eval next to baselines ->
pictures -> report) on a tiny world."""

import json

from gausstr.cli import main


def test_demo_quick_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "baseline: free" in stdout and "baseline: unproject" in stdout
    report = (out / "report.md").read_text()
    assert "GaussTR (demo)" in report and "## Next" in report
    for name in ("free", "unproject", "demo"):
        res = json.loads((out / "metrics" / f"{name}.json").read_text())
        assert {"miou", "miou_15", "iou", "per_class"} <= set(res)
    assert json.loads((out / "metrics" / "free.json").read_text())["iou"] == 0.0
    for png in ("images", "bev", "voxels_3d", "renders", "gaussians"):
        assert (out / "pictures" / f"{png}.png").stat().st_size > 1000
    assert (out / "run" / "model.pt").is_file()
    assert not list(out.rglob("*.tmp"))
    # a second run reuses the data and the finished training
    assert main(["demo", "--quick", "--out", str(out)]) == 0
