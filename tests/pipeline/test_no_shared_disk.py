"""Stages on a Ray node that cannot see the driver's disk: extract-graphs, smooth-forces, the
train stage, and `sim-quick` end to end into an S3 store (moto's server on 127.0.0.1).

On one machine every Ray node shares the filesystem, so the worker node here starts in a mount
namespace of its own (``unshare -m``, as root, which CI is) with an empty tmpfs over the test's
folder, where the driver keeps its inputs and its store. Any use of a driver path by a worker
then fails; the head node books no CPU, so every task runs on that worker node.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from edopipe.preprocess.params import ExtractParams, SmoothParams
from edopipe.preprocess.run import run_stage
from tests.preprocess.test_run import sim_episode

pytestmark = pytest.mark.slow

RAY = Path(sys.executable).with_name("ray")
ROOT = Path(__file__).resolve().parents[2]

DRIVER = """
import json, os, sys
from pathlib import Path
import ray
from edopipe.preprocess.params import ExtractParams, SmoothParams
from edopipe.preprocess.run import run_stage

hidden = sys.argv[1]
ray.init(address=os.environ["RAY_ADDRESS"], log_to_driver=False)
seen = ray.get(ray.remote(num_cpus=1)(lambda p: os.path.exists(p)).remote(hidden + "/in"))
ray.shutdown()
root = Path(hidden)
g = run_stage("extract-graphs", [root / "in"], root / "ray" / "g", ExtractParams(),
              executor="ray", workers=2)
s = run_stage("smooth-forces", [root / "ray" / "g"], root / "ray" / "s", SmoothParams(),
              executor="ray", workers=2)
print(json.dumps({"worker_sees_driver_folder": seen,
                  "failed": [why for _, why in g.failed + s.failed],
                  "written": len(g.written) + len(s.written)}))
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _can_unshare() -> bool:
    if os.geteuid() != 0 or shutil.which("unshare") is None or not RAY.is_file():
        return False
    done = subprocess.run(["unshare", "-m", "true"], capture_output=True)
    return done.returncode == 0


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=5)  # nothing of a test node needs keeping: do not wait long
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@pytest.fixture(scope="module")
def hidden(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The folder the worker node cannot see: the driver's inputs and outputs go under it."""
    return tmp_path_factory.mktemp("hidden")


@pytest.fixture(scope="module")
def cluster(hidden: Path) -> Iterator[str]:
    """A Ray head that books no CPU, and a worker node that sees an empty ``hidden``; the
    head's address."""
    tmp_path = hidden
    if not _can_unshare():
        pytest.skip("needs root, unshare and ray to start a node in its own mount namespace")
    port = _free_port()
    address = f"127.0.0.1:{port}"
    temp = Path(tempfile.mkdtemp(prefix="edr-", dir="/tmp"))  # short: Ray's socket paths
    common = ["--disable-usage-stats", "--block"]
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    head = subprocess.Popen(
        [str(RAY), "start", "--head", f"--port={port}", "--num-cpus=0",
         "--include-dashboard=false", f"--temp-dir={temp / 'head'}", *common],
        start_new_session=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    node = None
    try:
        time.sleep(5)
        hide = f"mount -t tmpfs tmpfs {tmp_path} && exec {RAY} start --address={address} " \
            f"--num-cpus=2 --temp-dir={temp / 'node'} {' '.join(common)}"  # fmt: skip
        node = subprocess.Popen(
            ["unshare", "-m", "--propagation", "private", "sh", "-c", hide],
            start_new_session=True, env=env, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )  # fmt: skip
        # a node joins in seconds on an idle machine; beside the rest of the suite on 2 cores it
        # has taken over a minute
        deadline = time.monotonic() + 300
        status = ""
        while time.monotonic() < deadline:
            done = subprocess.run(
                [str(RAY), "status", f"--address={address}"], capture_output=True, text=True
            )
            status = done.stdout
            if "2.0 CPU" in status or "0.0/2.0 CPU" in status:
                break
            time.sleep(1)
        else:
            pytest.fail(f"the worker node did not join the cluster: {status[-800:]}")
        yield address
    finally:
        if node is not None:
            _stop(node)
        _stop(head)
        shutil.rmtree(temp, ignore_errors=True)


def test_workers_that_cannot_see_the_driver_s_disk_give_the_serial_bytes(
    cluster: str, hidden: Path
) -> None:
    tmp_path = hidden / "preprocess"
    for i in range(3):
        sim_episode(tmp_path / "in" / f"s{i}.lift.mcap", seed=i)
    script = tmp_path / "driver.py"
    script.write_text(DRIVER)
    env = {**os.environ, "RAY_ADDRESS": cluster, "RAY_USAGE_STATS_ENABLED": "0"}
    done = subprocess.run(
        [sys.executable, str(script), str(tmp_path)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    # the worker node really cannot open the driver's files, and nothing failed for it
    assert result == {"worker_sees_driver_folder": False, "failed": [], "written": 6}
    g = run_stage("extract-graphs", [tmp_path / "in"], tmp_path / "serial" / "g",
                  ExtractParams(), executor="serial")  # fmt: skip
    run_stage("smooth-forces", [tmp_path / "serial" / "g"], tmp_path / "serial" / "s",
              SmoothParams(), executor="serial")  # fmt: skip
    assert len(g.written) == 3
    for kind in ("g", "s"):
        serial = sorted((tmp_path / "serial" / kind).iterdir())
        assert [p.name for p in serial] == sorted(
            p.name for p in (tmp_path / "ray" / kind).iterdir()
        )
        for p in serial:
            assert p.read_bytes() == (tmp_path / "ray" / kind / p.name).read_bytes(), p.name


TRAIN_DRIVER = """
import json, os, sys
from pathlib import Path
from edopipe.pipeline.stages import trainwork as stage
from edopipe.pipeline.stages.train import train_stage

root = Path(sys.argv[1])
writes = []
write = stage.write_run_files
stage.write_run_files = lambda d, files: (writes.append(d.name), write(d, files))[1]
inputs = sorted(p for p in (root / "export").rglob("*") if p.is_file())
runs = [{"variant": "EDO", "env": "bandage"},
        {"name": "b2l", "variant": "EDO", "env": "lift", "init_from": "edo-bandage"}]
out = root / "ray"
out.mkdir()
train_stage(inputs, out, {"epochs": 2, "T": 4, "device": "cpu", "runs": runs,
                                "executor": "ray", "workers": 2})
print(json.dumps({"writes": sorted(writes)}))
"""


def test_training_on_workers_that_cannot_see_the_driver_s_disk_gives_the_serial_bytes(
    cluster: str, hidden: Path
) -> None:
    """The train stage's workers get the export (and the run they start from) as bytes and
    send every epoch's checkpoints to the driver, which writes them into the run folders."""
    from edopipe.pipeline.stages.train import train_stage
    from tests.datasets.fixtures import make_export, write_samples

    root = hidden / "train"
    write_samples(root / "episodes", 8, envs=("pull", "lift", "bandage"), levels=8, rows=4,
                  cols=4)  # fmt: skip
    make_export(root, rows=4, cols=4, explore_length=8, interaction_envs=["lift", "bandage"])
    script = root / "driver.py"
    script.write_text(TRAIN_DRIVER)
    env = {**os.environ, "RAY_ADDRESS": cluster, "RAY_USAGE_STATS_ENABLED": "0"}
    done = subprocess.run(
        [sys.executable, str(script), str(root)],
        cwd=root, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    writes = json.loads(done.stdout.strip().splitlines()[-1])["writes"]
    # each run's two epochs reached the driver while it trained, then the finished run
    assert writes == ["b2l"] * 3 + ["edo-bandage"] * 3
    inputs = sorted(p for p in (root / "export").rglob("*") if p.is_file())
    runs = [
        {"variant": "EDO", "env": "bandage"},
        {"name": "b2l", "variant": "EDO", "env": "lift", "init_from": "edo-bandage"},
    ]
    (root / "serial").mkdir()
    train_stage(inputs, root / "serial", {"epochs": 2, "T": 4, "device": "cpu", "runs": runs,
                                          "executor": "serial"})  # fmt: skip
    for run in ("edo-bandage", "b2l"):
        serial = sorted(p.name for p in (root / "serial" / run).iterdir())
        assert serial == sorted(p.name for p in (root / "ray" / run).iterdir())
        for name in serial:
            if not name.startswith("."):  # the hidden originals hold wall-clock times
                a = (root / "serial" / run / name).read_bytes()
                assert a == (root / "ray" / run / name).read_bytes(), (run, name)


def _sim_quick(root: Path, store: str, executor: str) -> Path:
    """``sim-quick`` as shipped, made small (6 cloths, short runs of four models) and with
    ``executor`` on every stage that has workers."""
    text = (ROOT / "pipelines" / "sim-quick.toml").read_text()
    (root / "tiny.toml").write_text(
        (ROOT / "pipelines" / "grids" / "quick.toml").read_text()
        .replace("[10.0, 22.0, 34.0, 46.0]", "[10.0, 46.0]")
    )  # fmt: skip
    text = text.replace('store = "../data/store"', f'store = "{store}"')
    text = text.replace('grid = "quick"', f'grid = "{root / "tiny.toml"}"')
    text = text.replace("epochs = 30", "epochs = 2").replace(
        "probe_epochs = 200", "probe_epochs = 5"
    )
    head, runs = text.split("runs = [", 1)
    runs = runs[runs.index("]\n") + 2 :]
    text = (
        head
        + (
            'runs = [{ variant = "EDO", env = "bandage" }, { variant = "NC", env = "lift" },\n'
            '  { name = "edo-b2l", variant = "EDO", env = "lift", init_from = "edo-bandage" },\n'
            '  { name = "inv-edo", variant = "EDO", env = "bandage", inverse = true, '
            'init_from = "edo-bandage", freeze_adaptation = true }]\n'
        )
        + runs
    )
    lines = []
    for line in text.splitlines():
        lines.append(line)
        if line.startswith("workers = 2") or line.startswith("threads = 1  "):
            lines.append(f'executor = "{executor}"')
    path = root / f"{executor}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_sim_quick_on_a_ray_node_without_the_driver_s_disk_into_s3_gives_the_local_bytes(
    cluster: str, hidden: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import fsspec
    from moto.server import ThreadedMotoServer

    from edopipe.pipeline.runner import run

    root = hidden / "sim-quick"
    root.mkdir()
    local = run(_sim_quick(root, str(root / "store"), "process"))
    assert [s.stage for s in local.stages][-2:] == ["train", "evaluate"]
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    try:
        host, port = server.get_host_and_port()
        env = {
            **os.environ, "RAY_USAGE_STATS_ENABLED": "0", "AWS_ACCESS_KEY_ID": "test",
            "AWS_SECRET_ACCESS_KEY": "test", "AWS_DEFAULT_REGION": "us-east-1",
            "AWS_ENDPOINT_URL": f"http://{host}:{port}",
            "EDOPIPE_CACHE_DIR": str(root / "cache"),  # the local copy: hidden from the node
        }  # fmt: skip
        for k in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_DEFAULT_REGION",
                  "AWS_ENDPOINT_URL"):  # fmt: skip
            monkeypatch.setenv(k, env[k])
        fs, _ = fsspec.core.url_to_fs("s3://lab", skip_instance_cache=True)
        fs.mkdir("lab")
        pipe = _sim_quick(root, "s3://lab/store", "ray")
        done = subprocess.run(
            [str(Path(sys.executable).with_name("edopipe")), "run", str(pipe),
             "--ray-address", cluster],
            cwd=root, env=env, capture_output=True, text=True, timeout=600,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr[-3000:]
        objects = {
            k.removeprefix("lab/store/"): fs.cat_file(k) for k in fs.find("lab/store")
        }  # fmt: skip
    finally:
        server.stop()
    ours = {
        p.relative_to(root / "store").as_posix(): p.read_bytes()
        for p in sorted((root / "store").rglob("*"))
        if p.is_file() and not p.name.startswith(".")
    }
    assert sorted(objects) == sorted(ours)  # the same versions, under the same ids
    differ = sorted(k for k in ours if objects[k] != ours[k])
    assert differ == []
