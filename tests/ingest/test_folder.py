"""Cloud-folder ingest: real PLY/PCD files written by open3d, CSVs, and a real EpisodeWriter."""

from __future__ import annotations

import random
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from edopipe.errors import ConfigError, InputError, UnsafeNameError
from edopipe.ingest.base import ConvertReport, IngestOptions
from edopipe.ingest.csvfiles import parse_stamp_s, read_wrench_csv
from edopipe.ingest.folder import convert_folder, is_cloud_folder, parse_filename_stamp
from edopipe.io import episodes
from edopipe.io.episodes import EpisodeWriter
from edopipe.io.mcapfile import Limits
from tests.conftest import make_meta

WRENCH_HEADER = "t_ns,sensor,fx,fy,fz,tx,ty,tz\n"


def write_cloud(
    path: Path,
    points: NDArray[np.float64],
    *,
    text: bool = False,
    compressed: bool = False,
    colors: NDArray[np.float64] | None = None,
) -> Path:
    """Write a real cloud file with open3d."""
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.asarray(points, np.float64))
    if colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(colors)
    path.parent.mkdir(parents=True, exist_ok=True)
    assert o3d.io.write_point_cloud(path, pcd, write_ascii=text, compressed=compressed)
    return path


def wrench_rows(times: Iterable[int], sensors: str = "ab") -> str:
    return "".join(
        f"{t},{s},{i * 0.5},{-i * 0.25},{9.81 if s == 'a' else -9.81},0.1,0.2,0.3\n"
        for i, t in enumerate(times)
        for s in sensors
    )


def make_folder(root: Path, n: int = 3, points: int = 50, seed: int = 0) -> Path:
    """A cloud folder with ``n`` binary PLY clouds named in ns and a two-sensor wrench CSV."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        write_cloud(root / f"cloud_{1_000_000 + i * 100_000:012d}.ply", rng.random((points, 3)))
    (root / "wrench.csv").write_text(
        WRENCH_HEADER + wrench_rows(range(1_000_000, 1_400_000, 10_000))
    )
    return root


def ingest(
    folder: Path, out: Path, options: IngestOptions | None = None
) -> tuple[ConvertReport, Path]:
    target = out / "s001.bandage.mcap"
    with EpisodeWriter(target, make_meta()) as writer:
        report = convert_folder(folder, writer, options or IngestOptions())
    return report, target


def test_mixed_formats_roundtrip_in_time_order(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    src = tmp_path / "run"
    clouds = {
        # name: (t_ns, writer kwargs)
        "cloud_000002000000000.ply": (2_000_000_000, {"text": True}),
        "cloud_000001000000000.ply": (1_000_000_000, {}),
        "3.0.pcd": (3_000_000_000, {"text": True}),
        "scan-4.5.pcd": (4_500_000_000, {}),
        "5.000000001.pcd": (5_000_000_001, {"compressed": True}),
    }
    written: dict[int, NDArray[np.float64]] = {}
    names = list(clouds)
    random.Random(0).shuffle(names)
    for name in names:
        t, kwargs = clouds[name]
        pts = rng.random((40, 3))
        pts[3] = [np.nan, 0.0, 0.0]
        write_cloud(src / name, pts, colors=rng.random((40, 3)), **kwargs)
        written[t] = pts
    t_w = list(range(900_000_000, 5_100_000_000, 100_000_000))
    (src / "wrench.csv").write_text(WRENCH_HEADER + wrench_rows(t_w))
    (src / "tf.csv").write_text(
        "t_ns,parent,child,x,y,z,qx,qy,qz,qw\n"
        "900000000,world,gripper_a,0.1,0.2,0.3,0,0,0,1\n"
        "900000000,world,gripper_b,-0.1,0.2,0.3,0,0,0,1\n"
        "1900000000,world,gripper_a,0.15,0.2,0.3,0,0,0.7071068,0.7071068\n"
    )
    assert is_cloud_folder(src)
    report, path = ingest(src, tmp_path / "out")
    assert report.clouds == 5 and report.dropped_points == 5
    assert report.topics == {
        "cloud": ".",
        "wrench/a": "wrench.csv",
        "wrench/b": "wrench.csv",
        "tf": "tf.csv",
    }
    assert report.messages == 5 + 2 * len(t_w) + 3
    with episodes.open(path) as ep:
        got = list(ep.clouds())
        assert [c.t_ns for c in got] == sorted(written)
        for c in got:
            want = written[c.t_ns]
            want = want[np.isfinite(want).all(axis=1)]
            assert c.frame_id == "camera" and len(c) == 39
            np.testing.assert_allclose(c.points, want, atol=1e-5)
            assert set(c.fields) == {"red", "green", "blue"}
            assert 0.0 <= c.fields["red"].min() <= c.fields["red"].max() <= 1.0
        w = ep.wrenches()
        assert sorted(w) == ["a", "b"]
        assert w["a"].t_ns.tolist() == t_w and w["a"].frame_id == "ft_a"
        np.testing.assert_array_equal(w["b"].force[:, 2], -9.81)
        np.testing.assert_array_equal(w["a"].torque[0], [0.1, 0.2, 0.3])
        tf = ep.transform("world", "gripper_a")
        assert tf.t_ns.tolist() == [900_000_000, 1_900_000_000]
        np.testing.assert_allclose(np.linalg.norm(tf.rotation, axis=1), 1.0)


def test_cloud_index_with_seconds_and_layout(tmp_path: Path) -> None:
    src = tmp_path / "run"
    rng = np.random.default_rng(2)
    for name in ("b.ply", "a.pcd", "unlisted.ply"):
        write_cloud(src / "clouds" / name, rng.random((10, 3)))
    (src / "index.csv").write_text(
        "# written by the recorder\nfile,stamp_s,comment\n"
        "a.pcd,1699999999.123456,first\n\nb.ply,1699999999.223456789,second\n"
    )
    (src / "ft.csv").write_text(
        "stamp_s,left_fx,left_fy,left_fz,left_tx,left_ty,left_tz,"
        "right.fx,right.fy,right.fz,right.tx,right.ty,right.tz,seq\n"
        "1699999999.1,1,2,3,4,5,6,1,1,1,1,1,1,0\n"
        "1699999999.2,1,2,3,4,5,6,,,,,,,1\n"
        "1699999999.3,1,2,3,4,5,6,2,2,2,2,2,2,2\n"
    )
    (src / "folder.toml").write_text(
        'clouds = "clouds"\ncloud_index = "index.csv"\ncloud_frame = "kinect"\n'
        'wrench = "ft.csv"\nsensors = { left = "a", right = "b" }\n'
        'wrench_frames = { a = "ft_left" }\n'
    )
    report, path = ingest(src, tmp_path / "out")
    assert report.topics["cloud"] == "index.csv"
    assert any("seq" in n for n in report.notes)
    with episodes.open(path) as ep:
        got = list(ep.clouds())
        assert [c.t_ns for c in got] == [1_699_999_999_123_456_000, 1_699_999_999_223_456_789]
        assert {c.frame_id for c in got} == {"kinect"}
        w = ep.wrenches()
        assert w["a"].frame_id == "ft_left" and w["b"].frame_id == "ft_b"
        assert len(w["a"]) == 3 and len(w["b"]) == 2
        np.testing.assert_array_equal(w["b"].force[1], [2, 2, 2])


def test_options_wrench_topics_and_filename_unit(tmp_path: Path) -> None:
    src = tmp_path / "run"
    write_cloud(src / "frame_1500.ply", np.ones((4, 3)) * [1, 2, 3])
    (src / "wrench.csv").write_text(
        "t_ns,fx,fy,fz,tx,ty,tz\n1500000000,1,2,3,4,5,6\n1600000000,1,2,3,4,5,6\n"
    )
    (src / "folder.toml").write_text('filename_unit = "ms"\n')
    options = IngestOptions(wrench_topics={"a": "left"})
    _, path = ingest(src, tmp_path / "out", options)
    with episodes.open(path) as ep:
        assert [c.t_ns for c in ep.clouds()] == [1_500_000_000]
        assert list(ep.wrenches()) == ["left"]


def test_long_form_frame_column(tmp_path: Path) -> None:
    src = tmp_path / "run"
    (src).mkdir()
    (src / "w.csv").write_text(
        "t_ns,sensor,fx,fy,fz,tx,ty,tz,frame\n1,a,0,0,0,0,0,0,tool_a\n2,a,0,0,0,0,0,0,tool_a\n"
    )
    (series,) = read_wrench_csv(src / "w.csv", IngestOptions())
    assert series.frame_id == "tool_a" and series.t_ns.tolist() == [1, 2]
    (src / "w.csv").write_text(
        "t_ns,sensor,fx,fy,fz,tx,ty,tz,frame\n1,a,0,0,0,0,0,0,tool_a\n2,a,0,0,0,0,0,0,tool_b\n"
    )
    with pytest.raises(InputError, match=r"line 3: sensor 'a' changes frame"):
        read_wrench_csv(src / "w.csv", IngestOptions())


# --- errors -------------------------------------------------------------------------------


def expect(src: Path, tmp_path: Path, error: type[Exception], match: str, **kw: object) -> None:
    """Ingest must raise ``error`` and leave no episode behind."""
    out = tmp_path / "out"
    with pytest.raises(error, match=match):
        ingest(src, out, IngestOptions(**kw))  # type: ignore[arg-type]
    assert not out.exists() or list(out.iterdir()) == []


def test_not_a_ply(tmp_path: Path) -> None:
    src = make_folder(tmp_path / "run")
    (src / "cloud_000009000000.ply").write_bytes(b"this is not a point cloud\n")
    expect(
        src, tmp_path, InputError, r"cloud_000009000000\.ply: the file does not start with 'ply'"
    )


def test_ply_declaring_more_points_than_its_size(tmp_path: Path) -> None:
    src = make_folder(tmp_path / "run")
    bad = src / "cloud_000001000000.ply"
    data = bad.read_bytes().replace(b"element vertex 50", b"element vertex 9000000")
    bad.write_bytes(data)
    expect(
        src, tmp_path, InputError, r"declares 9000000 points, which need at least 216000000 bytes"
    )


def test_truncated_binary_ply(tmp_path: Path) -> None:
    src = make_folder(tmp_path / "run")
    bad = src / "cloud_000001100000.ply"
    bad.write_bytes(bad.read_bytes()[:-30])
    expect(src, tmp_path, InputError, r"cloud_000001100000\.ply: the header declares 50 points")


def test_cloud_over_the_message_limit(tmp_path: Path) -> None:
    src = make_folder(tmp_path / "run")
    expect(
        src, tmp_path, InputError, r"declares 50 points, more than the 41", limits=Limits(500, 500)
    )


def test_garbled_ascii_ply(tmp_path: Path) -> None:
    src = make_folder(tmp_path / "run", n=1)
    bad = write_cloud(src / "cloud_000002000000.ply", np.ones((5, 3)), text=True)
    lines = bad.read_text().splitlines()
    lines[-2] = "1 oops 1"
    bad.write_text("\n".join(lines) + "\n")
    expect(src, tmp_path, InputError, r"line 12: point 3 has y = b'oops', which is not a number")
    lines[-2] = "1      1"  # as long as a full line, one value short
    bad.write_text("\n".join(lines) + "\n")
    expect(src, tmp_path, InputError, r"line 12: point 3 has 2 values where the header declares 3")
    lines[-2] = lines[-1] = " " * len(lines[-1])  # blank lines keep the size, lose points
    bad.write_text("\n".join(lines) + "\n")
    expect(src, tmp_path, InputError, r"the ascii body holds 3 of the 5 points")


def test_ascii_ply_that_open3d_wrote_with_inf(tmp_path: Path) -> None:
    # open3d fails half-way writing inf in ascii, then reads the file back as garbage.
    src = make_folder(tmp_path / "run", n=1)
    pts = np.ones((5, 3))
    pts[2, 2] = np.inf
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    o3d.io.write_point_cloud(src / "cloud_000002000000.ply", pcd, write_ascii=True)
    expect(
        src,
        tmp_path,
        InputError,
        r"the header declares 5 points, which need at least 29 bytes, but only 28",
    )


def test_bad_header_line(tmp_path: Path) -> None:
    src = make_folder(tmp_path / "run", n=1)
    bad = write_cloud(src / "cloud_000002000000.ply", np.ones((5, 3)))
    bad.write_bytes(bad.read_bytes().replace(b"property double y", b"property quad y"))
    expect(src, tmp_path, InputError, r"the header line 'property quad y' is malformed")


def test_pcd_truncated_and_crafted_compressed(tmp_path: Path) -> None:
    src = make_folder(tmp_path / "run", n=1)
    bad = write_cloud(src / "2.pcd", np.ones((20, 3)))
    bad.write_bytes(bad.read_bytes()[:-10])
    expect(src, tmp_path, InputError, r"2\.pcd: the header declares 20 points")
    bad.unlink()
    crafted = write_cloud(src / "2.pcd", np.ones((20, 3)), compressed=True)
    data = crafted.read_bytes()
    at = data.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    data = data[:at] + (10**6).to_bytes(4, "little") + data[at + 4 :]
    crafted.write_bytes(data)
    expect(src, tmp_path, InputError, r"the compressed PCD declares 1000000 bytes")


def test_empty_cloud(tmp_path: Path) -> None:
    src = make_folder(tmp_path / "run")
    (src / "cloud_000001050000.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n"
    )
    expect(
        src, tmp_path, InputError, r"cloud_000001050000\.ply \(t = 1050000 ns\) is an empty cloud"
    )


def test_cloud_of_only_nan_points(tmp_path: Path) -> None:
    src = make_folder(tmp_path / "run")
    write_cloud(src / "cloud_000001050000.ply", np.full((7, 3), np.nan))
    expect(src, tmp_path, InputError, r"t = 1050000 ns\) is an empty cloud: all its 7 points")


def test_nan_in_wrench(tmp_path: Path) -> None:
    src = make_folder(tmp_path / "run")
    (src / "wrench.csv").write_text(
        WRENCH_HEADER + "1000,a,0,0,0,0,0,0\n2000,a,nan,0,0,0,0,0\n3000,a,0,inf,0,0,0,0\n"
    )
    expect(src, tmp_path, InputError, r"wrench\.csv \(sensor 'a'.*NaN or inf at t = 2000 ns")


def test_duplicated_and_backwards_wrench_stamps(tmp_path: Path) -> None:
    src = make_folder(tmp_path / "run")
    (src / "wrench.csv").write_text(WRENCH_HEADER + wrench_rows([10, 20, 20, 30]))
    expect(src, tmp_path, InputError, r"sensor 'a'.*timestamps are duplicated .*t = 20 ns")
    (src / "wrench.csv").write_text(WRENCH_HEADER + wrench_rows([10, 30, 20]))
    expect(src, tmp_path, InputError, r"timestamps are going backwards .*t = 20 ns after 30")


def test_duplicated_cloud_stamps(tmp_path: Path) -> None:
    src = make_folder(tmp_path / "run")
    write_cloud(src / "0.0011.pcd", np.ones((3, 3)))  # 1.1 ms = cloud_000001100000.ply
    expect(src, tmp_path, InputError, r"0\.0011\.pcd and cloud_000001100000\.ply have the same")


def test_non_monotonic_cloud_index(tmp_path: Path) -> None:
    src = make_folder(tmp_path / "run")
    names = sorted(p.name for p in src.glob("*.ply"))
    (src / "clouds.csv").write_text(f"file,t_ns\n{names[0]},200\n{names[1]},100\n{names[2]},300\n")
    expect(src, tmp_path, InputError, r"clouds\.csv, line 3: cloud .* is before line 2's")
    (src / "clouds.csv").write_text(f"file,t_ns\n{names[0]},200\n{names[1]},200\n")
    expect(src, tmp_path, InputError, r"line 3: cloud .* at t = 200 ns is the same as line 2's")


def test_malformed_csv_lines(tmp_path: Path) -> None:
    src = make_folder(tmp_path / "run")
    (src / "wrench.csv").write_text(WRENCH_HEADER + "10,a,0,0,0,0,0,0\n20,a,0,0,0,0,0\n")
    expect(src, tmp_path, InputError, r"wrench\.csv, line 3: 7 fields where the header has 8")
    (src / "wrench.csv").write_text(WRENCH_HEADER + "10,a,0,0,abc,0,0,0\n")
    expect(src, tmp_path, InputError, r"wrench\.csv, line 2: fz 'abc' is not a number")
    (src / "wrench.csv").write_text(WRENCH_HEADER + "1.5,a,0,0,0,0,0,0\n")
    expect(src, tmp_path, InputError, r"line 2: t_ns '1.5' is not a non-negative integer")
    (src / "wrench.csv").write_text(WRENCH_HEADER + "10,a," + "0" * 70_000 + ",0,0,0,0,0\n")
    expect(src, tmp_path, InputError, r"wrench\.csv, line 2: .* longer than 65536 characters")
    (src / "wrench.csv").write_text(WRENCH_HEADER + '10,"a"b,0,0,0,0,0,0\n')
    expect(src, tmp_path, InputError, r"wrench\.csv, line 2: the wrench CSV is not valid CSV")
    (src / "wrench.csv").write_bytes(WRENCH_HEADER.encode() + b"10,\xff,0,0,0,0,0,0\n")
    expect(src, tmp_path, InputError, r"wrench\.csv, line 2: the wrench CSV is not UTF-8")
    (src / "wrench.csv").write_text("t_ns,sensor,fx,fy,fz\n")
    expect(src, tmp_path, InputError, r"line 1: the long-form wrench header lacks tx, ty, tz")
    (src / "wrench.csv").write_text("t_ns,a_fx,a_fy,a_fz,a_tx,a_ty\n")
    expect(src, tmp_path, InputError, r"sensor 'a' lacks the column\(s\) a_tz")
    (src / "wrench.csv").write_text("time,sensor,fx,fy,fz,tx,ty,tz\n")
    expect(src, tmp_path, InputError, r"line 1: the header needs exactly one time column")
    (src / "wrench.csv").write_text(WRENCH_HEADER)
    expect(src, tmp_path, InputError, r"holds no wrench samples")


def test_unsafe_sensor_and_frame_names(tmp_path: Path) -> None:
    src = make_folder(tmp_path / "run")
    (src / "wrench.csv").write_text(WRENCH_HEADER + "10,../a,0,0,0,0,0,0\n")
    expect(src, tmp_path, UnsafeNameError, r"sensor '\.\./a'.*sensor id '\.\./a' is not allowed")
    (src / "wrench.csv").write_text(WRENCH_HEADER + wrench_rows([10]))
    (src / "tf.csv").write_text("t_ns,parent,child,x,y,z,qx,qy,qz,qw\n1,world,a/b,0,0,0,0,0,0,1\n")
    expect(src, tmp_path, UnsafeNameError, r"tf\.csv, line 2: The frame name 'a/b'")


def test_bad_transforms(tmp_path: Path) -> None:
    src = make_folder(tmp_path / "run")
    head = "t_ns,parent,child,x,y,z,qx,qy,qz,qw\n"
    (src / "tf.csv").write_text(head + "1,world,g,0,0,0,0,0,0,2\n")
    expect(src, tmp_path, InputError, r"tf\.csv, line 2: the quaternion .* has length 2")
    (src / "tf.csv").write_text(head + "1,world,g,nan,0,0,0,0,0,1\n")
    expect(src, tmp_path, InputError, r"tf\.csv, line 2: the transform world -> g .* NaN or inf")
    (src / "tf.csv").write_text(head + "5,world,g,0,0,0,0,0,0,1\n5,world,g,0,0,0,0,0,0,1\n")
    expect(src, tmp_path, InputError, r"transform world -> g\): timestamps are duplicated")
    (src / "tf.csv").write_text(head + "5,base,g,0,0,0,0,0,0,1\n")
    expect(
        src, tmp_path, InputError, r"no transform has the world frame 'world'", world_frame="world"
    )


def test_missing_parts_and_bad_layout(tmp_path: Path) -> None:
    src = make_folder(tmp_path / "run")
    (src / "wrench.csv").unlink()
    expect(src, tmp_path, InputError, r"the wrench CSV 'wrench.csv' does not exist")
    src = make_folder(tmp_path / "run")
    write_cloud(src / "calibration.ply", np.ones((3, 3)))
    expect(src, tmp_path, InputError, r"calibration\.ply: the file name holds no time stamp")
    (src / "calibration.ply").unlink()
    (src / "folder.toml").write_text('wrench = "wrench.csv"\ncolour = "red"\n')
    expect(src, tmp_path, ConfigError, r"folder\.toml: unknown key\(s\) 'colour'")
    (src / "folder.toml").write_text('wrench = "../../secret.csv"\n')
    expect(src, tmp_path, UnsafeNameError, r"points outside the recording folder")
    (src / "folder.toml").write_text('cloud_frame = "a/b"\n')
    expect(src, tmp_path, UnsafeNameError, r"frame name 'a/b' is not allowed")
    (src / "folder.toml").write_text("wrench = [1\n")
    expect(src, tmp_path, ConfigError, r"folder\.toml is not valid TOML")
    (src / "folder.toml").write_text('filename_unit = "hours"\n')
    expect(src, tmp_path, ConfigError, r"filename_unit 'hours' is not one of")
    (src / "folder.toml").unlink()
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "wrench.csv").write_text(WRENCH_HEADER + wrench_rows([1]))
    assert not is_cloud_folder(empty)
    expect(empty, tmp_path, InputError, r"no \.ply or \.pcd clouds found")


# --- time stamps --------------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(
    ns=st.integers(0, (1 << 63) - 1),
    prefix=st.text("abcXYZ_-", max_size=8).filter(lambda p: not p[-1:].isdigit()),
    pad=st.integers(0, 20),
    suffix=st.sampled_from([".ply", ".pcd", ".PLY"]),
)
def test_filename_ns_roundtrip(ns: int, prefix: str, pad: int, suffix: str) -> None:
    assert parse_filename_stamp(f"{prefix}{ns:0{pad}d}{suffix}") == ns


@settings(max_examples=200, deadline=None)
@given(
    sec=st.integers(0, 9_000_000_000),
    frac=st.text("0123456789", min_size=1, max_size=9),
    prefix=st.sampled_from(["", "cloud_", "scan-", "v1.2_"]),
)
def test_filename_seconds_roundtrip(sec: int, frac: str, prefix: str) -> None:
    want = sec * 1_000_000_000 + int(frac.ljust(9, "0"))
    assert parse_filename_stamp(f"{prefix}{sec}.{frac}.pcd") == want
    assert parse_stamp_s(f"{sec}.{frac}", "here") == want


def test_filename_stamp_edge_cases() -> None:
    assert parse_filename_stamp("calibration.ply") is None
    assert parse_filename_stamp("1.0000000005.ply") == 1_000_000_000  # rounds half to even
    assert parse_filename_stamp("1.0000000015.ply") == 1_000_000_002
    assert parse_filename_stamp("frame_12.ply", "ms") == 12_000_000
    assert parse_filename_stamp("1.5.ply", "ms") == 1_500_000
    with pytest.raises(InputError, match="beyond the year 2262"):
        parse_filename_stamp("99999999999999999999.ply")
    with pytest.raises(ConfigError, match="file-name unit 'h'"):
        parse_filename_stamp("1.ply", "h")
    assert parse_stamp_s("1.7e9", "x") == 1_700_000_000_000_000_000
    with pytest.raises(InputError, match=r"x: stamp_s '-1' is not"):
        parse_stamp_s("-1", "x")
    with pytest.raises(InputError, match=r"stamp_s 'nan' is not"):
        parse_stamp_s("nan", "x")


@settings(max_examples=30, deadline=None)
@given(
    data=st.lists(
        st.tuples(
            st.integers(1, 10**6),
            st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=6, max_size=6),
        ),
        min_size=1,
        max_size=30,
    )
)
def test_wrench_csv_roundtrip(tmp_path_factory: pytest.TempPathFactory, data: list) -> None:
    t = np.cumsum([d[0] for d in data]).tolist()
    lines = [f"{ti},{','.join(repr(v) for v in d[1])}" for ti, d in zip(t, data, strict=True)]
    path = tmp_path_factory.mktemp("w") / "wrench.csv"
    path.write_text("t_ns,fx,fy,fz,tx,ty,tz\n" + "\n".join(lines) + "\n")
    (series,) = read_wrench_csv(path, IngestOptions())
    assert series.sensor_id == "a" and series.t_ns.tolist() == t
    values = np.array([d[1] for d in data])
    np.testing.assert_array_equal(series.force, values[:, :3])
    np.testing.assert_array_equal(series.torque, values[:, 3:])


def test_cli_ingests_folders_with_a_manifest(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from edopipe.cli.app import main

    good = make_folder(tmp_path / "day1" / "run_001")
    bad = make_folder(tmp_path / "day1" / "run_002")
    (bad / "wrench.csv").write_text(WRENCH_HEADER + "10,a,nan,0,0,0,0,0\n")
    (tmp_path / "m.toml").write_text(
        '[defaults]\nenvironment = "pull"\nsensor = { jaw_width = 0.02 }\n'
        '[[recording]]\nrecording = "day1/run_001"\nsample_id = "cotton-01"\n'
        "physical = { mass = 0.03 }\n"
        '[[recording]]\nrecording = "run_002"\nsample_id = "cotton-02"\n'
    )
    out = tmp_path / "out"
    rc = main(
        ["ingest", str(good), str(bad), "--manifest", str(tmp_path / "m.toml"), "--out", str(out)]
    )
    assert rc == 1
    assert "run_002" in capsys.readouterr().err
    assert [p.name for p in out.iterdir() if not p.name.startswith(".")] == ["cotton-01.pull.mcap"]
    with episodes.open(out / "cotton-01.pull.mcap") as ep:
        assert ep.meta.physical == {"mass": 0.03}
        assert ep.meta.config["sensor"] == {"jaw_width": 0.02}
        assert ep.meta.config["ingest"]["kind"] == "cloud-folder"
        assert len(list(ep.clouds())) == 3


# --- hostile layouts (issue 16) ------------------------------------------------------------


def test_a_pcd_whose_points_disagree_with_width_and_height(tmp_path: Path) -> None:
    from edopipe.ingest.clouds import check_cloud_file

    path = tmp_path / "cloud_000000000001.pcd"
    path.write_text(
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 100\nHEIGHT 1\n"
        "POINTS 10\nDATA ascii\n" + "0 0 0\n" * 100
    )
    with pytest.raises(
        InputError,
        match=r"cloud_000000000001\.pcd: the PCD header declares POINTS 10, but WIDTH x HEIGHT "
        r"is 100 x 1 = 100; the header lies about its size\. Re-export the cloud\.",
    ):
        check_cloud_file(path, Limits())


def test_memory_per_cloud_is_bounded_not_only_the_count(tmp_path: Path) -> None:
    from edopipe.ingest.clouds import check_cloud_file, cloud_memory

    n = 1_000_000
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    ).encode()
    path = tmp_path / "cloud_000000000001.ply"
    with path.open("wb") as f:
        f.write(header)
        f.truncate(len(header) + 12 * n)  # sparse
    limits = Limits(max_message_bytes=64 << 20)
    assert 12 * n < limits.max_message_bytes < cloud_memory(check_cloud_file(path, Limits()))
    with pytest.raises(
        InputError,
        match=r"reading its 1000000 points would take about \d+ MiB of memory, more than the "
        r"64 MiB one cloud may use .*downsample the cloud",
    ):
        check_cloud_file(path, limits)


def test_a_symlinked_cloud_or_layout_outside_the_folder_is_refused(tmp_path: Path) -> None:
    folder = make_folder(tmp_path / "rec", n=2)
    cloud = sorted(folder.glob("*.ply"))[0]
    outside = tmp_path / "elsewhere.ply"
    cloud.rename(outside)
    cloud.symlink_to(outside)
    with pytest.raises(UnsafeNameError, match=r"the cloud file is a symlink to .*elsewhere\.ply"):
        ingest(folder, tmp_path / "out")
    cloud.unlink()
    (folder / "clouds.csv").write_text("file,t_ns\n../elsewhere.ply,5\n")
    with pytest.raises(UnsafeNameError, match=r"points outside the recording folder"):
        ingest(folder, tmp_path / "out2")
    (folder / "clouds.csv").unlink()
    (tmp_path / "layout.toml").write_text('clouds = "."\n')
    (folder / "folder.toml").symlink_to(tmp_path / "layout.toml")
    with pytest.raises(UnsafeNameError, match=r"folder\.toml: the layout file is a symlink to"):
        ingest(folder, tmp_path / "out3")


def test_a_symlink_loop_is_an_input_error(tmp_path: Path) -> None:
    folder = make_folder(tmp_path / "rec", n=1)
    (folder / "c1").symlink_to("c2")
    (folder / "c2").symlink_to("c1")
    (folder / "folder.toml").write_text('clouds = "c1"\n')
    with pytest.raises(
        InputError, match=r"c1: the clouds folder cannot be resolved .*symlink loop"
    ):
        ingest(folder, tmp_path / "out")
