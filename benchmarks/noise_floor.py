"""The sensor's noise floor of a simulated pipeline: how close two measurements of one δG come.

    python -m benchmarks.noise_floor [STORE] --pipeline NAME [--split test]

A model is scored against the δG the rig *measures*. Part of what separates a measurement from
the cloth's true δG is systematic (the same cloth state gives the same camera graph, and a
model can learn it); the rest is the sensor's randomness (depth noise, dropouts), which no
model can predict. This script measures that random part: for every cloth of ``--split`` (the
evaluation's test split by default) and every interaction environment of the pipeline's
export, the simulated episode is seen by the camera a second time, by the pipeline's own
extract-graphs and smooth-forces parameters with the camera's ``seed`` one higher (an
independent draw of every random figure), and read by the export's own datapoint rule. Half
the MSE between the two measured δG, normalised with the export's train statistics and
averaged like a model's error (per cloth, then over cloths), is the expected error of a
perfect predictor of the measured δG: no model can score below it on average, so the ratio of
NC's error to it is the most any conditioned model can gain over NC.

The pipeline must be simulated and read through the simulated camera (``graph_source =
"camera"``); for others (real recordings, mesh graphs) there is nothing to measure and
:func:`noise_floor` returns None. The rendering takes about 3 s per episode on one core here.
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from edopipe.datasets.versions import lineage

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class NoiseFloor:
    """Half the MSE between two measurements of each δG, per interaction environment: the mean
    and std over the cloths of ``split``, and how many cloths."""

    split: str
    mean: dict[str, float]
    std: dict[str, float]
    cloths: int


def _stage_paths(store: Path, pipeline: str) -> dict[str, Path]:
    """The store folder of each stage behind the pipeline's last export, through its lineage."""
    ref = json.loads((store / "refs" / f"{pipeline}.json").read_text())
    exports = [s["path"] for s in ref["stages"] if s["stage"] == "export"]
    return lineage(store / exports[-1]).folders()


def _params(manifest_dir: Path, kind: type) -> Any:
    """The stage's recorded parameters as ``kind`` (execution parameters left out)."""
    params = json.loads((manifest_dir / "manifest.json").read_text())["params"]
    known = {f.name for f in fields(kind)}
    return kind(**{k: v for k, v in params.items() if k in known})


def noise_floor(
    store: Path, pipeline: str, split: str = "test", offset: int = 1
) -> NoiseFloor | None:
    """The noise floor of ``pipeline``'s last run in ``store`` (see the module docstring): the
    second measurement draws with the camera's seed plus ``offset`` (0 repeats the first
    exactly, and the floor is then 0: the check that the pipeline's measurement is rebuilt)."""
    return _floor(_stage_paths(store, pipeline), split, offset)


def export_noise_floor(export: Path, split: str = "val", offset: int = 1) -> NoiseFloor | None:
    """The noise floor of the store export folder ``export`` (``STORE/export/VERSION``), as
    :func:`noise_floor` measures it for a pipeline's."""
    return _floor(lineage(Path(export)).folders(), split, offset)


def _floor(paths: dict[str, Path], split: str, offset: int) -> NoiseFloor | None:
    from edopipe.datasets.export_validate import check_options, read_episode
    from edopipe.preprocess.params import ExtractParams, SmoothParams
    from edopipe.preprocess.run import extract_episode, smooth_episode

    if "simulate" not in paths:
        return None
    extract = _params(paths["extract-graphs"], ExtractParams)
    if extract.graph_source != "camera":
        return None
    smooth = _params(paths["smooth-forces"], SmoothParams)
    card = json.loads((paths["export"] / "dataset.json").read_text())
    p = card["params"]
    opts = check_options(
        rows=p["rows"],
        cols=p["cols"],
        sensors=p["sensors"],
        explore_length=p["explore_length"],
        interaction_envs=p["interaction_envs"],
        param_names=p["param_names"],
        datapoints=p["datapoints"],
        action_tolerance_ms=p["action_tolerance_ms"],
        shard_rows=p["shard_rows"],
        check_hashes=False,
        delta_scale=p.get("delta_scale", "per-axis"),
    )
    by_env = card["statistics"]["by_environment"]
    again = replace(extract, seed=extract.seed + offset)
    per_cloth: dict[str, list[float]] = {}
    samples = card["splits"][split]["samples"]
    with tempfile.TemporaryDirectory(prefix="edopipe-noise-") as tmp:
        for sid in samples:
            for env in opts.interaction_envs:
                name = f"{sid}.{env}.mcap"
                first = read_episode(paths["smooth-forces"] / name, opts)
                graphs, smoothed = Path(tmp) / "g" / name, Path(tmp) / "s" / name
                graphs.parent.mkdir(exist_ok=True)
                smoothed.parent.mkdir(exist_ok=True)
                extract_episode(paths["simulate"] / name, graphs, again)
                smooth_episode(graphs, smoothed, smooth)
                second = read_episode(smoothed, opts)
                scale = np.asarray(by_env[env]["delta"]["scale"], np.float64)
                d1 = (first.positions - first.g0).astype(np.float64) / scale
                d2 = (second.positions - second.g0).astype(np.float64) / scale
                per_cloth.setdefault(env, []).append(0.5 * float(((d1 - d2) ** 2).mean()))
                graphs.unlink()
                smoothed.unlink()
                print(f"noise floor: {name} done", file=sys.stderr, flush=True)
    return NoiseFloor(
        split=split,
        mean={e: statistics.fmean(v) for e, v in per_cloth.items()},
        std={e: statistics.pstdev(v) for e, v in per_cloth.items()},
        cloths=len(samples),
    )


def main(argv: list[str]) -> int:
    args = list(argv)
    pipeline, split = None, "test"
    for flag in ("--pipeline", "--split"):
        if flag in args:
            k = args.index(flag)
            value = args[k + 1]
            del args[k : k + 2]
            if flag == "--pipeline":
                pipeline = value
            else:
                split = value
    if pipeline is None:
        print(__doc__, file=sys.stderr)
        return 2
    store = Path(args[0]) if args else ROOT / "data" / "store"
    floor = noise_floor(store, pipeline, split)
    if floor is None:
        print(f"{pipeline}: no simulated camera, no noise floor to measure")
        return 0
    for env, mean in floor.mean.items():
        print(
            f"{pipeline} {env}: noise floor {mean * 1e3:.3f} ± {floor.std[env] * 1e3:.3f} ×10⁻³ "
            f"over {floor.cloths} {split} cloths"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
