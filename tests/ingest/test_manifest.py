"""Sidecar manifests (TOML and CSV): parsing, validation, duplicates and lookup."""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edopipe.core.rig import ActionFrom, ActionSpec, SensorConfig, TfMeasure, Unit
from edopipe.errors import ConfigError, DuplicateSampleError, UnsafeNameError
from edopipe.ingest import manifest as manifest_mod
from edopipe.ingest.base import SampleInfo
from edopipe.ingest.manifest import load_manifest, lookup, recording_key


def doc_blocks() -> list[str]:
    """The literal blocks (after '::') of the module docstring, dedented."""
    doc = manifest_mod.__doc__ or ""
    blocks = []
    for part in doc.split("::\n\n")[1:]:
        lines = []
        for line in part.splitlines():
            if line and not line.startswith("    "):
                break
            lines.append(line)
        blocks.append(textwrap.dedent("\n".join(lines)).strip() + "\n")
    return blocks


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def test_documented_toml_example(tmp_path: Path) -> None:
    toml_block, _ = doc_blocks()
    m = load_manifest(write(tmp_path, "m.toml", toml_block))
    assert sorted(m) == ["run_002", "runs/run_001"]
    one = m["runs/run_001"]
    assert one == SampleInfo(
        sample_id="cotton-01",
        environment="pull",
        physical={"bending": 0.1, "elastic_stiffness": 12.5, "mass": 0.031},
        textile={"material": "cotton", "weave": "plain"},
        sensor=SensorConfig(jaw_axis=(0.0, 1.0, 0.0), jaw_width=0.02, world_frame="base_link"),
        action=ActionSpec(ActionFrom.TF, measure=TfMeasure.SEPARATION, unit=Unit.M),
    )
    two = m["run_002"]
    assert two.environment == "bandage" and two.physical == {"mass": 0.029}
    assert two.sensor.world_frame == "base_link"
    assert two.action == ActionSpec(
        ActionFrom.TOPIC, topic="/bandage/force_cmd", field="data", unit=Unit.N
    )
    assert m.root == tmp_path


def test_documented_csv_example(tmp_path: Path) -> None:
    _, csv_block = doc_blocks()
    m = load_manifest(write(tmp_path, "m.csv", csv_block))
    assert m["runs/run_001"] == SampleInfo(
        "cotton-01", "pull", {"mass": 0.031}, {"material": "cotton"}, SensorConfig(jaw_width=0.02)
    )
    assert m["run_002"].physical == {} and m["run_002"].environment == "lift"


def test_toml_defaults_merge_and_types(tmp_path: Path) -> None:
    m = load_manifest(
        write(
            tmp_path,
            "m.toml",
            """
            [defaults]
            environment = "lift"
            physical = { mass = 1 }
            textile = { material = "wool" }
            sensor = { jaw_axis = "-x", gripper_a_frame = "left_tcp" }

            [[recording]]
            recording = "./day1/run/"
            sample_id = "w.01"
            physical = { bending = 2.5e-3 }
            textile = { gsm = 180 }
            sensor = { jaw_axis = [0, 0, 2], camera = "D435" }
            """,
        )
    )
    info = m["day1/run"]
    assert info.environment == "lift"
    assert info.physical == {"mass": 1.0, "bending": 0.0025}
    assert info.textile == {"material": "wool", "gsm": "180"}
    assert info.sensor.as_config() == {
        "jaw_axis": [0.0, 0.0, 1.0],
        "camera": "D435",
        "gripper_a_frame": "left_tcp",
    }


def test_csv_comments_quotes_and_axis_cells(tmp_path: Path) -> None:
    m = load_manifest(
        write(
            tmp_path,
            "m.csv",
            """\
            # our lab's cloths
            recording,sample_id,environment,textile.note,sensor.jaw_axis_local

            a.bag,c1,Bandage,"knit, loose",0 0 1
            b.bag,c2,pull,,"1,0,0"
            """,
        )
    )
    assert m["a.bag"].textile == {"note": "knit, loose"}
    assert m["a.bag"].environment == "bandage"
    assert m["a.bag"].sensor.as_config() == {"jaw_axis_local": [0.0, 0.0, 1.0]}
    assert m["b.bag"].sensor == SensorConfig(jaw_axis_local=(1.0, 0.0, 0.0))


def test_lookup_by_relative_path_and_by_name(tmp_path: Path) -> None:
    m = load_manifest(
        write(
            tmp_path,
            "m.csv",
            """\
            recording,sample_id,environment
            day1/run_001,s1,pull
            run_002,s2,pull
            """,
        )
    )
    assert lookup(m, tmp_path / "day1" / "run_001").sample_id == "s1"
    assert lookup(m, tmp_path / "day1" / ".." / "day1" / "run_001").sample_id == "s1"
    assert lookup(m, tmp_path / "day2" / "run_002").sample_id == "s2"  # by name
    assert lookup(m, Path("/elsewhere/run_002")).sample_id == "s2"
    assert lookup(dict(m), Path("day1/run_001")).sample_id == "s1"  # a plain dict
    with pytest.raises(ConfigError, match=r"run_003 is not in .*m\.csv.*Known recordings: day1"):
        lookup(m, tmp_path / "run_003")
    with pytest.raises(ConfigError, match=r"day2/run_001 is not in .*Known recordings"):
        lookup(m, tmp_path / "day2" / "run_001")  # same name, other folder, listed by path


TOML_ERRORS = [
    ('colour = "red"\n', ConfigError, r"m\.toml, top level: unknown key\(s\) 'colour'"),
    (
        '[defaults]\nsample_id = "x"\n',
        ConfigError,
        r"m\.toml, \[defaults\]: unknown key\(s\) 'sample_id'",
    ),
    (
        '[[recording]]\nrecording = "r"\nsample_id = "s"\nenvironment = "pull"\ncolor = 1\n',
        ConfigError,
        r"m\.toml, \[\[recording\]\] entry 1 \('r'\): unknown key\(s\) 'color'",
    ),
    (
        '[[recording]]\nrecording = "r"\nsample_id = "../x"\nenvironment = "pull"\n',
        UnsafeNameError,
        r"entry 1 \('r'\): The sample id '\.\./x' is not allowed",
    ),
    (
        '[[recording]]\nrecording = "r"\nsample_id = "a/b"\nenvironment = "pull"\n',
        UnsafeNameError,
        r"entry 1 \('r'\): The sample id 'a/b' is not allowed",
    ),
    (
        '[[recording]]\nrecording = "r"\nsample_id = "s"\nenvironment = "fold"\n',
        ConfigError,
        r"entry 1 \('r'\): the environment 'fold' is not one of pull, lift, bandage",
    ),
    (
        '[[recording]]\nrecording = "r"\nsample_id = "s"\n',
        ConfigError,
        r"entry 1 \('r'\): the 'environment' is missing",
    ),
    (
        '[[recording]]\nsample_id = "s"\nenvironment = "pull"\n',
        ConfigError,
        r"entry 1: the 'recording' is missing",
    ),
    (
        '[[recording]]\nrecording = "r"\nsample_id = "s"\nenvironment = "pull"\n'
        "physical = { mass = nan }\n",
        ConfigError,
        r"physical\.mass is nan; give a finite number",
    ),
    (
        '[[recording]]\nrecording = "r"\nsample_id = "s"\nenvironment = "pull"\n'
        "physical = { mass = true }\n",
        ConfigError,
        r"physical\.mass is True; give a number",
    ),
    (
        '[[recording]]\nrecording = "r"\nsample_id = "s"\nenvironment = "pull"\n'
        'physical = { "bad name" = 1 }\n',
        ConfigError,
        r"the physical name 'bad name' is not allowed",
    ),
    (
        '[[recording]]\nrecording = "r"\nsample_id = "s"\nenvironment = "pull"\n'
        "sensor = { jaw = 1 }\n",
        ConfigError,
        r"unknown sensor key 'jaw'; the known ones are jaw_width",
    ),
    (
        '[[recording]]\nrecording = "r"\nsample_id = "s"\nenvironment = "pull"\n'
        "sensor = { jaw_width = -0.1 }\n",
        ConfigError,
        r"sensor\.jaw_width is -0\.1; give a length in metres greater than 0",
    ),
    (
        '[[recording]]\nrecording = "r"\nsample_id = "s"\nenvironment = "pull"\n'
        'sensor = { jaw_axis = "w" }\n',
        ConfigError,
        r"sensor\.jaw_axis is \['w'\]; give x, y, z",
    ),
    (
        '[[recording]]\nrecording = "r"\nsample_id = "s"\nenvironment = "pull"\n'
        'sensor = { world_frame = "../base" }\n',
        UnsafeNameError,
        r"entry 1 \('r'\): The frame name sensor\.world_frame '\.\./base' is not allowed",
    ),
    (
        '[[recording]]\nrecording = "../r"\nsample_id = "s"\nenvironment = "pull"\n',
        ConfigError,
        r"the recording '\.\./r' must not use '\.\.'",
    ),
    (
        '[[recording]]\nrecording = "/abs/r"\nsample_id = "s"\nenvironment = "pull"\n',
        ConfigError,
        r"the recording '/abs/r' must be a path relative to the manifest's folder",
    ),
    ("[[recording]\n", ConfigError, r"m\.toml: the manifest is not valid TOML"),
    ("recording = 3\n", ConfigError, r"'recording' must be an array of tables"),
]


def load_and_look(path: Path, recording: str = "r") -> None:
    """Load a manifest and look up one recording: an error of the file raises at load, an
    error of one entry when its recording is looked up (the other entries are kept)."""
    lookup(load_manifest(path), path.parent / recording)


@pytest.mark.parametrize(("text", "error", "match"), TOML_ERRORS)
def test_toml_errors(tmp_path: Path, text: str, error: type[Exception], match: str) -> None:
    with pytest.raises(error, match=match):
        load_and_look(write(tmp_path, "m.toml", text))


CSV_ERRORS = [
    (
        "recording,sample_id,environment,colour\n",
        ConfigError,
        r"m\.csv, line 1: unknown column 'colour'",
    ),
    ("recording,sample_id\n", ConfigError, r"line 1: the header lacks column\(s\) environment"),
    (
        "recording,sample_id,environment,physical.mass,physical.mass\n",
        ConfigError,
        r"line 1: column\(s\) physical\.mass appear twice",
    ),
    (
        "recording,sample_id,environment\nr,s,pull,extra\n",
        ConfigError,
        r"m\.csv, line 2: 4 fields where the header has 3",
    ),
    (
        "recording,sample_id,environment,physical.mass\nr,s,pull,heavy\n",
        ConfigError,
        r"m\.csv, line 2: physical\.mass is 'heavy', which is not a number",
    ),
    (
        "recording,sample_id,environment,physical.mass\nr,s,pull,inf\n",
        ConfigError,
        r"m\.csv, line 2: physical\.mass is inf; give a finite number",
    ),
    (
        "recording,sample_id,environment,sensor.gripper\nr,s,pull,x\n",
        ConfigError,
        r"m\.csv, line 2: unknown sensor key 'gripper'",
    ),
    (
        "recording,sample_id,environment\n\n\nr,../x,pull\n",
        UnsafeNameError,
        r"m\.csv, line 4: The sample id '\.\./x' is not allowed",
    ),
    (
        "recording,sample_id,environment\nr,a/b,pull\n",
        UnsafeNameError,
        r"m\.csv, line 2: The sample id 'a/b' is not allowed",
    ),
    (
        "recording,sample_id,environment\nr,,pull\n",
        ConfigError,
        r"line 2: the sample id '' must be a non-empty text",
    ),
    (
        "recording,sample_id,environment\nr,s,\n",
        ConfigError,
        r"line 2: the environment '' is not one of",
    ),
    (
        'recording,sample_id,environment\n"r,s,pull\n',
        ConfigError,
        r"m\.csv, line 2: the manifest is not valid CSV",
    ),
    ("# only a comment\n", ConfigError, r"The manifest .*m\.csv is empty"),
    ("recording,sample_id,environment\n" + "x" * 70_000 + "\n", ConfigError, r"longer than"),
]


@pytest.mark.parametrize(("text", "error", "match"), CSV_ERRORS)
def test_csv_errors(tmp_path: Path, text: str, error: type[Exception], match: str) -> None:
    with pytest.raises(error, match=match):
        load_and_look(write(tmp_path, "m.csv", text))


def test_one_bad_entry_does_not_reject_the_others(tmp_path: Path) -> None:
    text = (
        '[[recording]]\nrecording = "good1"\nsample_id = "s1"\nenvironment = "pull"\n'
        '[[recording]]\nrecording = "bad"\nsample_id = "s2"\nenvironment = "bandge"\n'
        '[[recording]]\nrecording = "odd"\nsample_id = "s3"\nenvironment = "pull"\ncolour = 1\n'
        '[[recording]]\nsample_id = "s4"\nenvironment = "pull"\n'
        '[[recording]]\nrecording = "good2"\nsample_id = "s5"\nenvironment = "lift"\n'
    )
    m = load_manifest(write(tmp_path, "m.toml", text))
    assert lookup(m, tmp_path / "good1").sample_id == "s1"
    assert lookup(m, tmp_path / "good2").sample_id == "s5"
    with pytest.raises(
        ConfigError,
        match=r"m\.toml, \[\[recording\]\] entry 2 \('bad'\): the environment 'bandge' is not "
        r"one of pull, lift, bandage\. Did you mean 'bandage'\?.* Fix that entry of the manifest",
    ):
        lookup(m, tmp_path / "bad")
    with pytest.raises(ConfigError, match=r"entry 3 \('odd'\): unknown key\(s\) 'colour'"):
        lookup(m, tmp_path / "odd")
    with pytest.raises(
        ConfigError, match=r"Entries that could not be read: .*entry 4: the 'recording' is missing"
    ):
        lookup(m, tmp_path / "other")


def test_a_sample_id_with_a_trailing_newline_is_refused(tmp_path: Path) -> None:
    text = '[[recording]]\nrecording = "r"\nsample_id = "t01\\n"\nenvironment = "pull"\n'
    with pytest.raises(
        UnsafeNameError, match=r"entry 1 \('r'\): The sample id 't01\\n' is not allowed.*newline"
    ):
        load_and_look(write(tmp_path, "m.toml", text))


def test_duplicates(tmp_path: Path) -> None:
    same_recording = "recording,sample_id,environment\nr1,s1,pull\n./r1,s2,pull\n"
    with pytest.raises(ConfigError, match=r"line 3: the recording 'r1' is listed a second time"):
        load_and_look(write(tmp_path, "m.csv", same_recording), "r1")
    same_sample = "recording,sample_id,environment\nr1,s1,pull\nr2,s1,lift\nr3,s1,pull\n"
    with pytest.raises(
        DuplicateSampleError,
        match=r"recordings 'r1' \(.*m\.csv, line 2\) and 'r3' \(.*line 4\) both claim "
        r"sample 's1' in environment 'pull'",
    ):
        load_and_look(write(tmp_path, "m.csv", same_sample), "r3")
    toml = (
        '[[recording]]\nrecording = "a"\nsample_id = "s"\nenvironment = "lift"\n'
        '[[recording]]\nrecording = "b"\nsample_id = "s"\nenvironment = "lift"\n'
    )
    with pytest.raises(DuplicateSampleError, match=r"'a' \(.*entry 1 .*'b' \(.*entry 2"):
        load_and_look(write(tmp_path, "m.toml", toml), "b")


def test_files_that_cannot_be_manifests(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ConfigError, match=r"Cannot read the manifest .*missing\.toml"):
        load_manifest(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match=r"must be a \.toml or a \.csv file"):
        load_manifest(write(tmp_path, "m.yaml", "a: 1\n"))
    (tmp_path / "bin.csv").write_bytes(b"recording,sample_id,environment\nr,\xff,pull\n")
    with pytest.raises(ConfigError, match=r"bin\.csv, line 2: the manifest is not UTF-8"):
        load_manifest(tmp_path / "bin.csv")
    monkeypatch.setattr(manifest_mod, "MAX_MANIFEST_BYTES", 10)
    with pytest.raises(ConfigError, match=r"more than the 10 edopipe reads"):
        load_manifest(write(tmp_path, "big.csv", "recording,sample_id,environment\n"))


def test_recording_key() -> None:
    assert recording_key("a/./b/") == "a/b"
    assert recording_key(" run.bag ") == "run.bag"
    for bad in ("", "C:/data/x", "a\\b", "a/../b"):
        with pytest.raises(ConfigError):
            recording_key(bad)


@settings(max_examples=50, deadline=None)
@given(
    values=st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=1, max_size=20),
    env=st.sampled_from(["pull", "lift", "bandage"]),
)
def test_csv_physical_roundtrip(
    tmp_path_factory: pytest.TempPathFactory, values: list[float], env: str
) -> None:
    lines = "".join(f"run_{i},s{i},{env},{v!r}\n" for i, v in enumerate(values))
    path = tmp_path_factory.mktemp("m") / "m.csv"
    path.write_text("recording,sample_id,environment,physical.stiffness\n" + lines)
    m = load_manifest(path)
    for i, v in enumerate(values):
        got = m[f"run_{i}"].physical["stiffness"]
        assert got == v and math.copysign(1, got) == math.copysign(1, v)
