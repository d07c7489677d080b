"""The sensor's noise floor of a pipeline: how close two measurements of one graph come.

    python -m benchmarks.noise_floor [STORE] --pipeline NAME [--split test] [--recordings DIR]

A model is scored against the δG the rig *measures*: δG = G_t - G_0, both graphs measured.
Part of what separates a measurement from the cloth's true state is systematic (the same cloth
state gives the same camera graph, and a model can learn it); the rest is the sensor's
randomness (depth noise, dropouts). This script measures that random part: for every cloth of
``--split`` (the evaluation's test split by default) and every interaction environment of the
pipeline's export, the episode is measured a second time with independent draws of every
random figure, by the pipeline's own extract-graphs and smooth-forces parameters, and read by
the export's own datapoint rule.

A model reads the measured G_0 of the very datapoint it predicts, so the noise of G_0 is in its
input, and a model can learn to undo part of it. Only the noise of G_t is beyond every model.
The floor is therefore half the MSE between the two measurements of each G_t, normalised like
δG with the export's train statistics and averaged like a model's error (per cloth, then over
cloths): no model can score below it on average, and NC / the floor is the most any
conditioned model can gain over NC. Half the MSE between the two measured δG
(``with_g0``) counts G_0's noise too; it is what a model that knew the cloth exactly but
could not undo G_0's noise would score, and models can score below it.

The pipeline must be simulated and read through the simulated camera (``graph_source =
"camera"``), or ingest a sample set of ``edopipe samples real``. For a simulated pipeline the
rendering takes about 3 s per episode on one core here. For a sample set, the same textiles
are recorded again with the sensors' seed ``offset`` higher
(:func:`edopipe.ingest.synthetic.write_real_samples` with ``sensor_seed``: the same textiles,
motions and stamps through independent camera and F/T noise; about 3 min for 40 textiles),
ingested by the pipeline's own ingest stage and parameters, and each test episode extracted
and smoothed by its own extract-graphs and smooth-forces parameters. The spec that wrote the
set is read from the first line of its manifest (:func:`edopipe.ingest.textiles.spec_header`);
the set written again must have the same manifest otherwise and the same bag metadata
(durations, stamps, message counts). The set is the ingest stage's source as the pipeline
named it, relative to ``pipelines/``, unless ``--recordings DIR`` names it. For other
pipelines (a lab's own recordings, mesh graphs) there is nothing to measure and
:func:`noise_floor` returns None.
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from edopipe.datasets.versions import lineage

if TYPE_CHECKING:
    from edopipe.ingest.textiles import RealSpec

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class NoiseFloor:
    """Half the MSE between two measurements of each G_t, normalised like δG, per interaction
    environment: the mean and std over the cloths of ``split``, and how many cloths; and the
    mean of half the MSE between two measured δG (G_0's noise as well)."""

    split: str
    mean: dict[str, float]
    std: dict[str, float]
    cloths: int
    with_g0: dict[str, float] = field(default_factory=dict)  # half the MSE of two measured δG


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
    store: Path,
    pipeline: str,
    split: str = "test",
    offset: int = 1,
    recordings: Path | None = None,
) -> NoiseFloor | None:
    """The noise floor of ``pipeline``'s last run in ``store`` (see the module docstring): the
    second measurement draws with the sensors' seed plus ``offset`` (0 repeats the first
    exactly, and the floor is then 0: the check that the pipeline's measurement is rebuilt).
    ``recordings``: a real pipeline's sample set, where its ingest source is not relative to
    ``pipelines/``."""
    return _floor(_stage_paths(store, pipeline), split, offset, recordings)


def export_noise_floor(export: Path, split: str = "val", offset: int = 1) -> NoiseFloor | None:
    """The noise floor of the store export folder ``export`` (``STORE/export/VERSION``), as
    :func:`noise_floor` measures it for a pipeline's."""
    return _floor(lineage(Path(export)).folders(), split, offset)


def _recordings(ingest: Path, given: Path | None) -> tuple[Path, RealSpec] | None:
    """The recordings folder the ingest stage read (``given``, else its source relative to the
    pipelines folder, as the built-in pipelines name it) and the spec that wrote it, where it
    is a sample set of ``samples real``."""
    from edopipe.ingest.textiles import spec_of_header

    inputs = json.loads((ingest / "manifest.json").read_text())["inputs"]
    sources = [e["path"] for e in inputs if str(e.get("name", "")).startswith("source:")]
    folders = (
        [given] if given is not None else [(ROOT / "pipelines" / s).resolve() for s in sources]
    )
    for folder in folders:
        manifest = folder / "manifest.toml"
        head = manifest.read_text(encoding="utf-8").splitlines()[:1] if manifest.is_file() else []
        spec = spec_of_header(head[0]) if head else None
        if spec is not None:
            return folder, spec
    return None


def _again(paths: dict[str, Path], found: tuple[Path, RealSpec], tmp: Path, offset: int) -> Path:
    """The pipeline's sample set (``found``: its folder and spec) recorded again through other
    sensor draws and ingested by its ingest stage: the folder of the second episodes."""
    from edopipe.ingest.synthetic import write_real_samples
    from edopipe.pipeline.stages.ingest import ingest_stage

    first, spec = found
    lines = (first / "manifest.toml").read_text(encoding="utf-8").splitlines()
    again = replace(spec, sensor_seed=spec.sensors + offset)
    second = write_real_samples(tmp / "recordings", again)
    same = second.manifest.read_text(encoding="utf-8").splitlines()[1:] == lines[1:] and all(
        (first / bag.name / "metadata.yaml").read_bytes()  # durations, stamps, message counts
        == (bag / "metadata.yaml").read_bytes()
        for bag in second.recordings
    )
    if not same:
        raise ValueError(
            f"{first} is not the sample set its manifest's first line names (the manifest or the "
            "recordings' metadata differ from a set written again); no second recording of it "
            "can be made."
        )
    params = json.loads((paths["ingest"] / "manifest.json").read_text())["params"]
    ingest_stage([second.root], tmp / "ingest", dict(params))
    return tmp / "ingest"


def _floor(
    paths: dict[str, Path], split: str, offset: int, recordings: Path | None = None
) -> NoiseFloor | None:
    from edopipe.datasets.export_validate import check_options, read_episode
    from edopipe.preprocess.params import ExtractParams, SmoothParams
    from edopipe.preprocess.run import extract_episode, smooth_episode

    extract = _params(paths["extract-graphs"], ExtractParams)
    smooth = _params(paths["smooth-forces"], SmoothParams)
    found = _recordings(paths["ingest"], recordings) if "ingest" in paths else None
    if "simulate" in paths:
        if extract.graph_source != "camera":
            return None
        again = replace(extract, seed=extract.seed + offset)
    elif found is not None:
        again = extract  # the second recording carries its own sensor draws
    else:
        return None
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
    per_cloth: dict[str, list[float]] = {}  # G_t's noise: the floor
    both: dict[str, list[float]] = {}  # δG's: G_t's and G_0's
    samples = card["splits"][split]["samples"]
    with tempfile.TemporaryDirectory(prefix="edopipe-noise-") as tmp:
        raw = paths.get("simulate")
        if raw is None:
            assert found is not None
            raw = _again(paths, found, Path(tmp), offset)
        for sid in samples:
            for env in opts.interaction_envs:
                name = f"{sid}.{env}.mcap"
                first = read_episode(paths["smooth-forces"] / name, opts)
                graphs, smoothed = Path(tmp) / "g" / name, Path(tmp) / "s" / name
                graphs.parent.mkdir(exist_ok=True)
                smoothed.parent.mkdir(exist_ok=True)
                extract_episode(raw / name, graphs, again)
                smooth_episode(graphs, smoothed, smooth)
                second = read_episode(smoothed, opts)
                scale = np.asarray(by_env[env]["delta"]["scale"], np.float64)
                gt = (first.positions - second.positions).astype(np.float64) / scale
                g0 = (first.g0 - second.g0).astype(np.float64) / scale
                per_cloth.setdefault(env, []).append(0.5 * float((gt**2).mean()))
                both.setdefault(env, []).append(0.5 * float(((gt - g0) ** 2).mean()))
                graphs.unlink()
                smoothed.unlink()
                print(f"noise floor: {name} done", file=sys.stderr, flush=True)
    return NoiseFloor(
        split=split,
        mean={e: statistics.fmean(v) for e, v in per_cloth.items()},
        std={e: statistics.pstdev(v) for e, v in per_cloth.items()},
        cloths=len(samples),
        with_g0={e: statistics.fmean(v) for e, v in both.items()},
    )


def main(argv: list[str]) -> int:
    args = list(argv)
    pipeline, split, recordings = None, "test", None
    for flag in ("--pipeline", "--split", "--recordings"):
        if flag in args:
            k = args.index(flag)
            value = args[k + 1]
            del args[k : k + 2]
            if flag == "--pipeline":
                pipeline = value
            elif flag == "--split":
                split = value
            else:
                recordings = Path(value)
    if pipeline is None:
        print(__doc__, file=sys.stderr)
        return 2
    store = Path(args[0]) if args else ROOT / "data" / "store"
    floor = noise_floor(store, pipeline, split, recordings=recordings)
    if floor is None:
        print(f"{pipeline}: no simulated camera and no sample set, no noise floor to measure")
        return 0
    for env, mean in floor.mean.items():
        print(
            f"{pipeline} {env}: noise floor {mean * 1e3:.3f} ± {floor.std[env] * 1e3:.3f} ×10⁻³ "
            f"over {floor.cloths} {split} cloths (two measured δG: "
            f"{floor.with_g0[env] * 1e3:.3f})"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
