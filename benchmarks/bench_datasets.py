"""Issue-5 benchmarks: random batches through edopipe.datasets.torchdata; export throughput.

Batches are timed with one intra-op thread on both sides. The data set is the paper's size:
143 synthetic samples (tests/datasets/fixtures.py), each with pull, lift and bandage episodes
of 30 levels on an 8 x 8 graph, split 80/10/10 and exported.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import torch

from benchmarks.common import Row, interleaved
from edopipe.datasets import export, split
from edopipe.datasets import torchdata as data
from edopipe.datasets.export_validate import PAIRED_PREFIX
from edopipe.io import episodes
from tests.datasets.fixtures import write_samples

SAMPLES = 143
BATCHES = 200
KEYS = ("g0", "gt", "delta", "action", "force", "sample", "env", "level")


def _batches(n: int, size: int, count: int) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(size)
    return [torch.randint(0, n, (size,), generator=gen) for _ in range(count)]


def _preloaded(ds: data.InteractionDataset) -> dict[str, torch.Tensor]:
    """The same columns, copied into ordinary memory as a trainer holding them would."""
    b = ds[torch.arange(len(ds))]
    return {k: v.clone() for k, v in b.items()}


def _batch_rows(ds: data.InteractionDataset, size: int, label: str, target: str = "") -> Row:
    pre = _preloaded(ds)
    idxs = _batches(len(ds), size, BATCHES)

    def ours() -> None:
        for idx in idxs:
            ds[idx]

    def reference() -> None:
        for idx in idxs:
            {k: pre[k].index_select(0, idx) for k in KEYS}

    t_ours, t_ref = interleaved(ours, reference, repeat=9)
    return Row(
        f"random batch of {size}{label}",
        BATCHES / t_ours,
        BATCHES / t_ref,
        "batches/s",
        target,
    )


def _loader_row(ds: data.InteractionDataset) -> Row:
    pre = _preloaded(ds)
    size = 256

    def ours() -> None:
        for _ in data.loader(ds, batch_size=size, seed=0):
            pass

    def reference() -> None:
        perm = torch.randperm(len(ds), generator=torch.Generator().manual_seed(0))
        for start in range(0, len(ds), size):
            idx = perm[start : start + size]
            {k: pre[k].index_select(0, idx) for k in KEYS}

    t_ours, t_ref = interleaved(ours, reference, repeat=9)
    return Row(
        "DataLoader epoch, batch 256 (incl. sampler)",
        1 / t_ours,
        1 / t_ref,
        "epochs/s",
        note="vs a randperm loop over preloaded tensors",
    )


def run() -> list[Row]:
    """Measure and return the rows."""
    rows: list[Row] = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        files = write_samples(root / "episodes", SAMPLES)
        split([root / "episodes"], root / "split.json")

        def do_export() -> None:
            export(files, root / "split.json", root / "export", overwrite=True)

        def just_read() -> None:
            for p in files:
                with episodes.open(p) as ep:
                    ep.graphs()
                    ep.actions()
                    ep.wrenches(PAIRED_PREFIX)

        t_exp, t_read = interleaved(do_export, just_read, repeat=3)
        rows.append(
            Row(
                f"export {len(files)} episodes ({SAMPLES} samples)",
                len(files) / t_exp,
                len(files) / t_read,
                "episodes/s",
                note="vs open + decode graphs, actions, paired wrenches; export also hashes "
                "every episode, writes the shards and the card",
            )
        )
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # stable on a shared box; both sides use the same setting
        raw = data.InteractionDataset(root / "export", "train", normalised=False)
        for size in (8, 256):
            rows.append(_batch_rows(raw, size, "", ">= 0.9x preloaded" if size == 256 else ""))
        norm = data.InteractionDataset(root / "export", "train", normalised=True)
        rows.append(_batch_rows(norm, 256, ", normalised on the fly"))
        rows.append(_loader_row(raw))
        torch.set_num_threads(threads)
    return rows


if __name__ == "__main__":
    for r in run():
        print(f"{r.name}: {r.ours:.4g} vs {r.reference:.4g} {r.unit} ({r.ratio:.2f}x) {r.target}")
