"""`edopipe split`, the writer: assign samples (cloths) to train/val/test by sample id, never
by datapoint.

All episodes of one sample (its pull, lift and bandage recordings) land in the same split. The
split is a function of the sorted sample ids, the ratios, the options and the seed only, so the
order the inputs are listed in does not matter.

Options:

- ``stratify``: draw each non-train split (val, then test) over the physical-parameter grid so
  that every parameter's quantile bins and the joint grid cells fill evenly (each draw is a random
  one of the samples in the emptiest bins), so val and test cover the whole parameter range.
- ``holdout``: parameter ranges (closed intervals, all of them must hold) whose samples all go
  to the last split (test) and nowhere else, for extrapolation tests. The other samples are then
  divided among the other splits by their ratios.
- ``folds`` and ``fold``: K-fold cross-validation by sample. The sorted sample ids are permuted
  by the seed and cut into ``folds`` parts of near-equal size; part ``fold`` is the test split
  and the other samples are divided among the other splits by their ratios. The K splits of one
  seed (``fold`` = 0 .. K-1) test every sample exactly once, so a model's scores over them cover
  every sample. The test ratio must be 1/K.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from edopipe import __version__
from edopipe.core.records import EpisodeMeta, Source
from edopipe.datasets.splitfile import (
    SPLIT_ID_ABOUT,
    SPLIT_SCHEMA,
    SPLIT_SCHEMA_VERSION,
    EpisodeRecord,
    SplitFile,
    check_disjoint,
    from_data,
    split_id,
)
from edopipe.errors import DuplicateSampleError, InputError, OutputExistsError, UsageError
from edopipe.io import episodes as ep_mod
from edopipe.io.atomic import write_bytes_atomic
from edopipe.io.inputs import episode_inputs
from edopipe.io.jsonio import STORE_KEY_ABOUT, digest, dump_json, episode_stages

DEFAULT_RATIOS: dict[Source, tuple[float, ...]] = {
    Source.SIM: (0.8, 0.1, 0.1),
    Source.REAL: (0.8, 0.2),
}
SPLIT_NAMES: dict[int, tuple[str, ...]] = {2: ("train", "test"), 3: ("train", "val", "test")}


@dataclass(frozen=True)
class SplitResult:
    """What :func:`split` wrote: the split file's path and its content."""

    path: Path
    split: SplitFile

    @property
    def id(self) -> str:
        """The split's version id."""
        return self.split.id

    @property
    def splits(self) -> Mapping[str, tuple[str, ...]]:
        """Sample ids per split."""
        return self.split.splits

    @property
    def counts(self) -> dict[str, int]:
        """Number of samples per split."""
        return self.split.counts


@dataclass(frozen=True)
class _Seen:
    path: Path
    meta: EpisodeMeta
    content_hash: str


def _read_all(inputs: Iterable[Path]) -> list[_Seen]:
    paths = episode_inputs(inputs)
    seen: list[_Seen] = []
    by_key: dict[tuple[str, str], Path] = {}
    for p in paths:
        with ep_mod.open(p) as ep:  # the record's hash when it is of these very bytes
            meta, h = ep.meta, ep_mod.recorded_content_hash(p) or ep.content_hash()
        key = (meta.sample_id, meta.environment.value)
        if key in by_key:
            raise DuplicateSampleError(
                f"Sample {key[0]!r} has two {key[1]} episodes: {by_key[key].name} and {p.name}. "
                "Each cloth must have one episode per environment; remove one, or give the "
                "other cloth its own sample id."
            )
        by_key[key] = p
        seen.append(_Seen(p, meta, h))
    return seen


def _physical(seen: Sequence[_Seen]) -> dict[str, dict[str, float]]:
    phys: dict[str, dict[str, float]] = {}
    where: dict[str, str] = {}
    for s in seen:
        sid = s.meta.sample_id
        p = {k: float(v) for k, v in sorted(s.meta.physical.items())}
        if sid in phys and phys[sid] != p:
            raise DuplicateSampleError(
                f"Sample id {sid!r} is used for two different cloths: {where[sid]} has physical "
                f"parameters {phys[sid]} but {s.path.name} has {p}. Give each cloth its own "
                "sample id (a sample id must not end up in two splits)."
            )
        phys[sid] = p
        where[sid] = s.path.name
    return phys


def check_ratios(ratios: Sequence[float]) -> tuple[float, ...]:
    """Validate split ratios: 2 (train/test) or 3 (train/val/test) non-negative, summing to 1."""
    r = tuple(float(x) for x in ratios)
    if len(r) not in SPLIT_NAMES:
        raise UsageError(
            f"Give 2 ratios (train/test) or 3 (train/val/test), not {len(r)}: {list(r)}."
        )
    if any(not math.isfinite(x) or x < 0 for x in r) or r[0] <= 0:
        raise UsageError(f"Split ratios must be non-negative with train > 0, got {list(r)}.")
    if abs(sum(r) - 1.0) > 1e-6:
        raise UsageError(f"Split ratios must sum to 1, got {list(r)} (sum {sum(r):.6g}).")
    return r


def split_counts(n: int, ratios: Sequence[float]) -> list[int]:
    """Samples per split: largest remainders, and at least one per non-zero ratio when possible."""
    raw = [n * r for r in ratios]
    counts = [math.floor(x) for x in raw]
    order = sorted(range(len(raw)), key=lambda i: (-(raw[i] - counts[i]), i))
    for i in order[: n - sum(counts)]:
        counts[i] += 1
    positive = [i for i, r in enumerate(ratios) if r > 0]
    if n >= len(positive):
        for i in positive:
            if counts[i] == 0:
                j = max(range(len(counts)), key=lambda k: (counts[k], -k))
                counts[j] -= 1
                counts[i] += 1
    return counts


def _in_box(p: Mapping[str, float], box: Mapping[str, tuple[float, float]], sid: str) -> bool:
    for key, (lo, hi) in box.items():
        if key not in p:
            raise InputError(
                f"Sample {sid!r} has no physical parameter {key!r}, so the holdout range on it "
                f"cannot place it; its parameters are {sorted(p) or 'none'}."
            )
        if not lo <= p[key] <= hi:
            return False
    return True


def _check_holdout(holdout: Mapping[str, Sequence[float]] | None) -> dict[str, tuple[float, float]]:
    out: dict[str, tuple[float, float]] = {}
    for key, rng in sorted((holdout or {}).items()):
        vals = tuple(float(x) for x in rng)
        if len(vals) != 2 or not vals[0] <= vals[1]:
            raise UsageError(
                f"The holdout range of {key!r} must be [low, high] with low <= high, not "
                f"{list(rng)}."
            )
        out[str(key)] = (vals[0], vals[1])
    return out


def _param_keys(ids: Sequence[str], phys: Mapping[str, Mapping[str, float]]) -> list[str]:
    keys = sorted({k for s in ids for k in phys[s]})
    if not keys:
        raise UsageError(
            "Stratifying needs physical parameters, but none of the samples has any; split "
            "without --stratify."
        )
    for s in ids:
        missing = [k for k in keys if k not in phys[s]]
        if missing:
            raise UsageError(
                f"Sample {s!r} lacks the physical parameter(s) {missing}, so it cannot be placed "
                "on the parameter grid; split without --stratify or complete its metadata."
            )
    return keys


def param_bins(
    ids: Sequence[str], phys: Mapping[str, Mapping[str, float]], keys: Sequence[str], bins: int
) -> dict[str, tuple[int, ...]]:
    """Per sample, its quantile bin (of the distinct values) along each parameter in ``keys``."""
    out: dict[str, list[int]] = {s: [] for s in ids}
    for k in keys:
        uniq = sorted({phys[s][k] for s in ids})
        rank = {v: i for i, v in enumerate(uniq)}
        nb = max(1, min(bins, len(uniq)))
        for s in ids:
            out[s].append(rank[phys[s][k]] * nb // len(uniq))
    return {s: tuple(b) for s, b in out.items()}


def _balanced_draw(
    pool: Sequence[str],
    count: int,
    phys: Mapping[str, Mapping[str, float]],
    keys: Sequence[str],
    rng: np.random.Generator,
) -> list[str]:
    """Draw ``count`` of ``pool`` so each parameter's bins and the joint cells fill evenly.

    Each draw takes, at random, one of the samples whose marginal bins (``count`` quantile bins
    per parameter) plus joint cell (``ceil(count ** (1 / d))`` bins per parameter) hold the
    fewest samples drawn so far.
    """
    if count <= 0:
        return []
    marg = param_bins(pool, phys, keys, count)
    cell = param_bins(pool, phys, keys, max(1, math.ceil(count ** (1 / len(keys)))))
    filled_m: list[dict[int, int]] = [{} for _ in keys]
    filled_c: dict[tuple[int, ...], int] = {}
    left = list(pool)
    chosen: list[str] = []
    for _ in range(count):
        scores = np.array(
            [
                sum(filled_m[d].get(b, 0) for d, b in enumerate(marg[s])) + filled_c.get(cell[s], 0)
                for s in left
            ]
        )
        best = np.flatnonzero(scores == scores.min())
        pick = left.pop(int(best[int(rng.integers(len(best)))]))
        chosen.append(pick)
        for d, b in enumerate(marg[pick]):
            filled_m[d][b] = filled_m[d].get(b, 0) + 1
        filled_c[cell[pick]] = filled_c.get(cell[pick], 0) + 1
    return chosen


@dataclass(frozen=True)
class Folds:
    """Which fold of a K-fold cross-validation a split is: ``fold`` of ``count`` (0-based)."""

    count: int
    fold: int


def check_folds(
    folds: object, fold: object, ratios: Sequence[float], n_samples: int | None = None
) -> Folds | None:
    """Validate ``folds`` and ``fold`` against the ratios (and the number of samples, when
    known); ``None`` when no cross-validation is asked for."""
    if folds is None:
        if fold not in (None, 0):
            raise UsageError(
                f"fold = {fold!r} is given without folds; give folds (the number of folds, 2 or "
                "more) as well, or leave fold out."
            )
        return None
    if isinstance(folds, bool) or not isinstance(folds, int) or folds < 2:
        raise UsageError(f"folds must be a whole number of folds, 2 or more, not {folds!r}.")
    if isinstance(fold, bool) or not isinstance(fold, int) or not 0 <= fold < folds:
        raise UsageError(
            f"fold must be a whole number from 0 to {folds - 1} (one of the {folds} folds), "
            f"not {fold!r}."
        )
    if abs(ratios[-1] - 1.0 / folds) > 1e-6:
        raise UsageError(
            f"With folds = {folds} each sample is tested in one fold of {folds}, so the test "
            f"ratio must be 1/{folds} = {1.0 / folds:.6g}, not {ratios[-1]:.6g}; give ratios "
            f"that end in {1.0 / folds:.6g}."
        )
    if n_samples is not None and folds > n_samples:
        raise UsageError(
            f"There are {n_samples} samples, too few for {folds} folds; give folds = "
            f"{n_samples} or fewer."
        )
    return Folds(folds, fold)


def _assign_samples(
    ids: list[str],
    names: Sequence[str],
    ratios: Sequence[float],
    box: Mapping[str, tuple[float, float]],
    seed: int,
    stratify: bool,
    phys: Mapping[str, Mapping[str, float]],
    folds: Folds | None = None,
) -> dict[str, list[str]]:
    """The sample ids of each split: with a holdout ``box``, the samples inside it are the last
    split; with ``folds``, the samples of the fold; the rest are drawn into the other splits by
    their ratios. Else all are drawn."""
    rng = np.random.default_rng(seed)
    if folds is not None:
        parts = np.array_split(rng.permutation(len(ids)), folds.count)
        held = sorted(ids[int(i)] for i in parts[folds.fold])
    elif not box:
        return _assign(ids, names, ratios, rng, stratify, phys)
    else:
        held = [s for s in ids if _in_box(phys[s], box, s)]
    if not held:
        raise UsageError(
            f"No sample falls inside the holdout range {dict(box)}; widen it or leave it out."
        )
    pool = [s for s in ids if s not in set(held)]
    rest = ratios[:-1]
    total = sum(rest)
    assigned = _assign(pool, names[:-1], [x / total for x in rest], rng, stratify, phys)
    assigned[names[-1]] = held
    return assigned


def _assign(
    ids: list[str],
    names: Sequence[str],
    ratios: Sequence[float],
    rng: np.random.Generator,
    stratify: bool,
    phys: Mapping[str, Mapping[str, float]],
) -> dict[str, list[str]]:
    counts = split_counts(len(ids), ratios)
    out: dict[str, list[str]] = {n: [] for n in names}
    if not stratify:
        perm = rng.permutation(len(ids))
        pos = 0
        for name, c in zip(names, counts, strict=True):
            out[name] = sorted(ids[i] for i in perm[pos : pos + c])
            pos += c
        return out
    if not ids:
        return out
    keys = _param_keys(ids, phys)
    remaining = list(ids)
    for name, c in list(zip(names, counts, strict=True))[1:]:
        picked = _balanced_draw(remaining, c, phys, keys, rng)
        out[name] = sorted(picked)
        taken = set(picked)
        remaining = [s for s in remaining if s not in taken]
    out[names[0]] = sorted(remaining)
    return out


def split(
    inputs: list[Path],
    out: Path,
    *,
    ratios: Sequence[float] | None = None,
    seed: int = 0,
    stratify: bool = False,
    holdout: Mapping[str, tuple[float, float]] | None = None,
    folds: int | None = None,
    fold: int = 0,
    overwrite: bool = False,
    store_key: str | None = None,
) -> SplitResult:
    """Split the samples of ``inputs`` by sample id and write the split file ``out``.

    ``ratios`` default to 80/10/10 for simulated and 80/20 for real episodes (from
    ``meta.source``). ``folds`` and ``fold`` make the test split fold ``fold`` of ``folds``
    (K-fold cross-validation by sample, module docstring); the test ratio must then be
    1/``folds``. The result depends on the set of sample ids, never on the input order.
    The file's ``id`` is the split's content id; ``store_key`` (a pipeline's cache key, the
    store folder name) is recorded next to it when given.
    """
    out = Path(out)
    if out.exists() and not overwrite:
        raise OutputExistsError(f"{out} already exists; remove it or pass --overwrite.")
    seen = _read_all(inputs)
    sources = sorted({s.meta.source.value for s in seen})
    if ratios is None:
        if len(sources) != 1:
            raise UsageError(
                f"The episodes mix sources ({', '.join(sources)}), so there is no default ratio; "
                "give the ratios explicitly."
            )
        ratios = DEFAULT_RATIOS[Source(sources[0])]
    r = check_ratios(ratios)
    names = SPLIT_NAMES[len(r)]
    box = _check_holdout(holdout)
    cv = check_folds(folds, fold, r)
    if cv is not None and box:
        raise UsageError(
            "A split takes either a holdout range or folds, not both: both decide the test "
            "samples. Leave one out."
        )
    phys = _physical(seen)
    check_folds(folds, fold, r, len(phys))
    assigned = _assign_samples(sorted(phys), names, r, box, int(seed), stratify, phys, cv)
    splits = {n: tuple(sorted(assigned.get(n, []))) for n in names}
    check_disjoint(splits, str(out))
    envs: dict[str, list[str]] = {}
    for s in seen:
        envs.setdefault(s.meta.sample_id, []).append(s.meta.environment.value)
    episodes = sorted(
        (
            EpisodeRecord(s.path.name, s.meta.sample_id, s.meta.environment.value, s.content_hash)
            for s in seen
        ),
        key=lambda e: e.file,
    )
    options: dict[str, Any] = {
        "stratify": bool(stratify),
        "holdout": {k: list(v) for k, v in box.items()} or None,
    }
    if cv is not None:  # absent otherwise, so that a split without folds keeps its bytes and id
        options["folds"] = cv.count
        options["fold"] = cv.fold
    data: dict[str, Any] = {
        "schema": SPLIT_SCHEMA,
        "schema_version": SPLIT_SCHEMA_VERSION,
        "edopipe_version": __version__,
        "source": sources[0] if len(sources) == 1 else "mixed",
        "names": list(names),
        "ratios": list(r),
        "seed": int(seed),
        "options": options,
        "splits": {n: list(v) for n, v in splits.items()},
        "samples": {
            s: {"physical": phys[s], "environments": sorted(envs[s])} for s in sorted(phys)
        },
        "episodes": [e.to_json() for e in episodes],
        "upstream": episode_stages(list(s.meta.lineage) for s in seen),
    }
    data["id"] = split_id(data)
    data["id_descriptions"] = {"id": SPLIT_ID_ABOUT}
    if store_key is not None:
        data["store_key"] = str(store_key)
        data["id_descriptions"]["store_key"] = STORE_KEY_ABOUT
    data["digest"] = digest(data)
    write_bytes_atomic(out, dump_json(data), overwrite=overwrite)
    return SplitResult(out, from_data(data, out))
