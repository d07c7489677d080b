"""Hostile input, end to end: each file is built here and ingested by the CLI in a subprocess
whose address space is capped (``resource.RLIMIT_AS``), and which must stay under a stated
resident-memory bound, fail (or succeed) with one sentence naming the file, and write nothing
outside ``--out``.

The cases are those of issue 16: symlink loops, symlinked clouds leaving the recording, a YAML
alias bomb in a rosbag2 ``metadata.yaml``, a PCD header that lies about its size, a sparse PLY
that declares 80 M vertices, names with a trailing newline, and a pipeline name that is a path.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.ingest.test_folder import make_folder

ADDRESS_SPACE = 3 << 30
"""The cap on the child's virtual memory [bytes]: importing open3d alone maps about 1 GiB."""
MAX_RSS = 768 << 20
"""The stated bound on the child's peak resident memory [bytes] (idle, with open3d: ~220 MiB)."""
MAX_CPU_SECONDS = 30.0
"""The bound on the child's CPU time (not wall time: the tests run niced on a busy machine)."""

_CHILD = """
import json, resource, sys
resource.setrlimit(resource.RLIMIT_AS, ({cap}, {cap}))
from edopipe.cli.app import main
rc = main(sys.argv[2:])
use = resource.getrusage(resource.RUSAGE_SELF)
# VmHWM: this process's own peak RSS (ru_maxrss would carry the parent's over fork + exec)
hwm = next(int(ln.split()[1]) for ln in open("/proc/self/status") if ln.startswith("VmHWM"))
with open(sys.argv[1], "w") as f:
    json.dump({{"rc": rc, "maxrss": hwm * 1024, "cpu": use.ru_utime + use.ru_stime}}, f)
"""


def tree(root: Path) -> set[str]:
    """Every path under ``root``, relative, not following links."""
    out = set()
    for folder, dirs, files in os.walk(root):
        for name in dirs + files:
            out.add(os.path.relpath(os.path.join(folder, name), root))
    return out


def edopipe(work: Path, *argv: str, out: str = "out") -> tuple[int, str]:
    """Run ``edopipe ARGV`` in ``work`` under the caps; return the exit code and stderr.

    Asserts the memory and CPU-time bounds and that nothing was written outside ``work/out``.
    """
    before = tree(work)
    report = work.parent / f"{work.name}.report.json"
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD.format(cap=ADDRESS_SPACE), str(report), *argv],
        cwd=work,
        capture_output=True,
        text=True,
        timeout=900,  # wall time: only against a hang
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])},
    )
    err = " ".join(proc.stderr.split())
    assert "Traceback" not in proc.stderr, proc.stderr
    result = json.loads(report.read_text())
    report.unlink()
    assert result["maxrss"] < MAX_RSS, f"peak RSS {result['maxrss'] >> 20} MiB: {err}"
    assert result["cpu"] < MAX_CPU_SECONDS, f"{result['cpu']:.1f} s of CPU: {err}"
    new = tree(work) - before
    outside = sorted(p for p in new if p != out and not p.startswith(out + os.sep))
    assert not outside, f"written outside --out: {outside}"
    for p in new:
        assert "\n" not in p, f"a name with a newline: {p!r}"
    return int(result["rc"]), err


def manifest(work: Path, *entries: tuple[str, str]) -> str:
    lines = []
    for recording, sample in entries:
        sample_toml = json.dumps(sample)
        lines += [
            "[[recording]]",
            f'recording = "{recording}"',
            f"sample_id = {sample_toml}",
            'environment = "pull"',
        ]
    (work / "m.toml").write_text("\n".join(lines) + "\n")
    return "m.toml"


@pytest.fixture
def work(tmp_path: Path) -> Path:
    """A working folder holding one good cloud folder, ``good``."""
    w = tmp_path / "work"
    make_folder(w / "good", n=1)
    return w


def test_a_symlink_loop(work: Path) -> None:
    rec = work / "loop"
    rec.mkdir()
    (rec / "c1").symlink_to("c2")
    (rec / "c2").symlink_to("c1")
    (rec / "folder.toml").write_text('clouds = "c1"\n')
    (work / "self").symlink_to("self")  # a source that is itself a loop
    m = manifest(work, ("loop", "l1"), ("self", "s1"), ("good", "g1"))
    rc, err = edopipe(work, "ingest", "loop", "self", "good", "--manifest", m, "--out", "out")
    assert rc == 1
    assert "loop/c1: the clouds folder cannot be resolved" in err and "symlink loop" in err
    assert "failed self" in err
    assert (work / "out" / "g1.pull.mcap").is_file()


def test_a_symlinked_cloud_outside_the_recording(work: Path, tmp_path: Path) -> None:
    rec = make_folder(work / "linked", n=2)
    outside = tmp_path / "secret.ply"
    first = sorted(rec.glob("*.ply"))[0]
    os.replace(first, outside)
    first.symlink_to(outside)
    m = manifest(work, ("linked", "k1"), ("good", "g1"))
    rc, err = edopipe(work, "ingest", "linked", "good", "--manifest", m, "--out", "out")
    assert rc == 1
    assert f"the cloud file is a symlink to {outside}, outside the recording folder" in err
    assert "copy the file into the folder" in err
    assert (work / "out" / "g1.pull.mcap").is_file() and not (
        work / "out" / "k1.pull.mcap"
    ).exists()


def test_a_yaml_alias_bomb(work: Path) -> None:
    bag = work / "bag"
    bag.mkdir()
    levels = ['a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    for prev, name in zip("abcdefgh", "bcdefghi", strict=True):
        levels.append(f"{name}: &{name} [{', '.join([f'*{prev}'] * 9)}]")
    levels.append("rosbag2_bagfile_information: *i")
    (bag / "metadata.yaml").write_text("\n".join(levels) + "\n")
    assert (bag / "metadata.yaml").stat().st_size < 600  # 9^9 strings once expanded
    rc, err = edopipe(
        work, "ingest", "bag", "--sample-id", "b1", "--env", "bandage", "--out", "out"
    )
    assert rc == 1
    assert "metadata.yaml, line 1: the rosbag2 metadata uses a YAML anchor or alias (&a)" in err


def test_a_pcd_header_that_lies_about_its_size(work: Path) -> None:
    rec = make_folder(work / "pcd", n=1)
    for ply in rec.glob("*.ply"):
        ply.unlink()
    header = (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        "WIDTH 100\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 10\nDATA ascii\n"
    )
    body = "".join(f"{i * 0.01} 0.5 0.25\n" for i in range(100))
    (rec / "cloud_000001000000.pcd").write_text(header + body)
    rc, err = edopipe(
        work, "ingest", "pcd", "--sample-id", "p1", "--env", "bandage", "--out", "out"
    )
    assert rc == 1
    assert "the PCD header declares POINTS 10, but WIDTH x HEIGHT is 100 x 1 = 100" in err
    assert not (work / "out" / "p1.bandage.mcap").exists()


def test_a_sparse_ply_with_80_million_vertices(work: Path) -> None:
    rec = make_folder(work / "sparse", n=1)
    for ply in rec.glob("*.ply"):
        ply.unlink()
    n = 80_000_000
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    ).encode()
    path = rec / "cloud_000001000000.ply"
    with path.open("wb") as f:
        f.write(header)
        f.truncate(len(header) + 12 * n)  # 960 MB, all holes: no disk used
    assert path.stat().st_size > 900_000_000
    rc, err = edopipe(
        work, "ingest", "sparse", "--sample-id", "s1", "--env", "bandage", "--out", "out"
    )
    assert rc == 1
    assert f"reading its {n} points would take about" in err
    assert "more than the 1024 MiB one cloud may use" in err


def test_names_with_a_trailing_newline(work: Path) -> None:
    rc, err = edopipe(
        work, "ingest", "good", "--sample-id", "t01\n", "--env", "bandage", "--out", "out"
    )
    assert rc == 1 and "The sample id (--sample-id) 't01\\n' is not allowed" in err
    m = manifest(work, ("good", "t01\n"))
    rc, err = edopipe(work, "ingest", "good", "--manifest", m, "--out", "out")
    assert rc == 1 and "The sample id 't01\\n' is not allowed" in err
    assert not (work / "out").exists()  # a failed ingest leaves no folder behind


def test_a_pipeline_name_that_is_a_path(work: Path, tmp_path: Path) -> None:
    for name in ("../../x", str(tmp_path / "abs")):
        (work / "p.toml").write_text(
            f'[pipeline]\nname = "{name}"\nstore = "out"\n[[stages]]\nstage = "split"\n'
        )
        rc, err = edopipe(work, "run", "p.toml")
        assert rc == 2 and "the pipeline name" in err and "is not allowed" in err
    assert not (tmp_path / "x.json").exists() and not (tmp_path / "abs.json").exists()
