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
    # one query picture per prompt, each on a named val frame
    for q in ("traffic_light", "fire_hydrant", "street_sign", "car"):
        assert (out / "query" / f"query_{q}.png").stat().st_size > 1000
    assert "Query pictures (`query/`)" in report and "traffic light: val sample" in report
    assert not list(out.rglob("*.tmp"))
    # a second run reuses the data and the finished training: it says so, takes no training
    # step, and leaves the dataset's files and the training checkpoints as they were (not
    # rewritten: the same files, modification times and bytes); the training log and model.pt
    # are written again (the log up to the resumed step, the model from the last checkpoint),
    # so only their bytes stay the same
    run = out / "run"
    kept = _reused_files(out)
    steps = [int(p.stem.split("_")[1]) for p in kept if p.name.startswith("step_")]
    assert len(kept) > 10 and steps
    before = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in kept}
    rewritten = {p: p.read_bytes() for p in (run / "log.jsonl", run / "model.pt")}
    assert main(["demo", "--quick", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"synthetic data: reusing {out / 'data'}" in err, err
    assert "one step takes" not in err, err  # the step-time estimate comes only before training
    assert f"at step {max(steps)}/{max(steps)}" in err, err  # resumed at its end
    assert _reused_files(out) == kept
    for p, (mtime, data) in before.items():
        assert p.stat().st_mtime_ns == mtime and p.read_bytes() == data, p
    for p, data in rewritten.items():
        assert p.read_bytes() == data, p


def _reused_files(out):
    """The files a second demo run into ``out`` must leave untouched: the dataset's and the
    training checkpoints."""
    return (sorted(p for p in (out / "data").rglob("*") if p.is_file())
            + sorted((out / "run" / "checkpoints").glob("step_*.pt")))


def test_the_report_verdict_names_both_baselines_and_the_classes_above_unproject():
    from gausstr.demo import compare_sentence

    model = {"iou": 31.4, "miou_15": 14.9,
             "per_class": {"car": 8.5, "pedestrian": 0.0, "terrain": 37.0, "bus": None}}
    unproject = {"iou": 35.9, "miou_15": 24.3,
                 "per_class": {"car": 21.0, "pedestrian": 11.4, "terrain": 33.5, "bus": 35.2}}
    free = {"iou": 0.0, "miou_15": 0.0, "per_class": {}}
    s = compare_sentence(model, unproject, free)
    assert "below by 4.50 points (IoU)" in s and "below by 9.40 points (mIoU15)" in s
    assert "above the `free` baseline" in s
    assert "Classes above `unproject`: terrain 37.00 (unproject 33.50)." in s
    model["per_class"]["terrain"] = 30.0
    assert "No class is above `unproject`." in compare_sentence(model, unproject, free)
