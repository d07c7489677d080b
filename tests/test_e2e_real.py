"""End to end, the real path: rosbag2 recordings of textiles -> `pipelines/real-bandage.toml` ->
the evaluation report, through the CLI, on a recording set the tests write with rosbags."""

from __future__ import annotations

import json
import re
from pathlib import Path

from benchmarks.noise_floor import noise_floor
from edopipe.cli.app import main
from edopipe.ingest.synthetic import RealSpec, write_real_samples

REPO = Path(__file__).resolve().parents[1]


def _pipeline(tmp_path: Path) -> Path:
    """The repository's real-bandage pipeline, pointed at ``tmp_path`` and trained briefly."""
    text = (REPO / "pipelines" / "real-bandage.toml").read_text()
    for old, new in (
        ('store = "../data/store"', 'store = "store"'),
        ('sources = ["../data/recordings/real-bandage"]', 'sources = ["recordings"]'),
        ("epochs = 200", "epochs = 3"),
        ("seeds = [0, 1, 2]", "seeds = [0]"),
    ):
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / "real-bandage.toml"
    path.write_text(text)
    return path


def test_real_recordings_run_to_the_report(tmp_path: Path) -> None:
    samples = write_real_samples(
        tmp_path / "recordings", RealSpec(textiles=5, points=2500, level_seconds=0.3)
    )
    assert len(samples.recordings) == 10
    toml = _pipeline(tmp_path)
    assert main(["run", str(toml)]) == 0
    store = tmp_path / "store"
    reports = sorted(store.glob("evaluate/*/report.md"))
    assert len(reports) == 1
    report = reports[0].read_text()
    assert re.search(r"^\| NC +\|", report, re.M) and re.search(r"^\| EDO-Net +\|", report, re.M)
    figures = sorted(reports[0].parent.glob("*.png"))
    assert figures, "the report draws its figures"
    cards = sorted(store.glob("export/*/dataset.json"))
    card = json.loads(cards[0].read_text())
    sources = {e["environment"]: e["action_source"] for e in card["lineage"]["episodes"]}
    assert sources == {
        "bandage": "topic /bandage/force_cmd field data",
        "pull": "tf separation of the grippers",
    }
    counts = card["splits"]["train"]["counts"]
    # 70/10/20 of 5 textiles: 3 train, 1 val, 1 test
    assert counts["samples"] == 3 and counts["by_environment"] == {"bandage": 3 * 30}
    assert card["splits"]["val"]["counts"]["samples"] == 1
    # The sensors' noise floor: the same textiles recorded again, through the pipeline's own
    # ingest, extract-graphs and smooth-forces; the same draws give the same δG exactly
    same = noise_floor(store, "real-bandage", offset=0, recordings=samples.root)
    assert same is not None and same.cloths == 1 and same.mean == {"bandage": 0.0}
    floor = noise_floor(store, "real-bandage", recordings=samples.root)
    assert floor is not None and 0 < floor.mean["bandage"] < 1, floor
    # A second run skips every stage.
    assert main(["run", str(toml)]) == 0
