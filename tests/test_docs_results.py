"""docs/results.md's tables come from the pipelines' own evaluation outputs
(benchmarks/results_tables.py): the rows it picks, the paper's column, every target met or
missed, and a rewrite that touches only its own section."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from benchmarks.noise_floor import NoiseFloor
from benchmarks.results_tables import PIPELINES, RESULTS, Row, _below_floors, load, rewrite, section

HEADER = "table,label,variant,env,run,T,split,samples,mean,std,samples_of,kind,seed,seeds,seed_std"
FORWARD = {  # (label, env): mean of the seed aggregate
    ("NC", "bandage"): 0.080, ("EDO1", "bandage"): 0.0030, ("EDO-Net", "bandage"): 0.0016,
    ("OS", "bandage"): 0.0020, ("OF", "bandage"): 0.0014,
    ("NC", "lift"): 0.040, ("EDO1", "lift"): 0.0020, ("EDO-Net", "lift"): 0.0025,
    ("OS", "lift"): 0.0030, ("OF", "lift"): 0.0010,
}  # fmt: skip


def _store(tmp: Path) -> Path:
    store = tmp / "store"
    out = store / "evaluate" / "abc"
    out.mkdir(parents=True)
    rows = []
    for (label, env), mean in FORWARD.items():
        # one seed's row, then the aggregate of three, which the tables must use
        rows.append(["generalisation", label, label, env, "r", 5, "test", 8, mean * 2, 0.001,
                     "", "model", 0, 1, ""])  # fmt: skip
        rows.append(["generalisation", label, label, env, "r;r-s1;r-s2", 5, "test", 8, mean,
                     0.0005, "", "model", "", 3, 0.0001])  # fmt: skip
    for env in ("bandage", "lift"):
        rows.append(["generalisation", "floor: per-level mean", "mean", env, "", "", "test", 7,
                     0.05, 0.01, 8, "reference", "", 1, ""])  # fmt: skip
    rows += [
        ["bandage2lifting", "NC", "NC", "lift", "", 5, "test", 8, 0.04, 0.0, "", "model", "",
         1, ""],
        ["bandage2lifting", "EDO-Net", "EDO", "lift", "", 5, "test", 8, 0.002, 0.0, "", "model",
         "", 1, ""],
        ["inverse", "OI", "OI", "bandage", "", 5, "test", 8, 0.010, 0.0, "", "model", "", 1, ""],
        ["inverse", "EDO-Net", "EDO", "bandage", "", 5, "test", 8, 0.020, 0.0, "", "model", "",
         1, ""],
        ["inverse", "floor: nearest cloth by parameters (action at the nearest δG)", "p",
         "bandage", "", "", "test", 8, 0.05, 0.0, "", "reference", "", 1, ""],
    ]  # fmt: skip
    with (out / "results.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER.split(","))
        w.writerows(rows)
    probe = {"bandage": [1.0, 0.8, 0.7, 0.6, 0.6, 0.5], "lift": [1.0, 0.5, 0.9, 0.6, 0.6, 1.1]}
    with (out / "probe.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["label", "env", "run", "T", "unseen", "unseen_samples", "unseen_k",
                    "unseen_b"])  # fmt: skip
        for env, values in probe.items():
            for t, v in zip((1, 2, 5, 10, 20, 30), values, strict=True):
                # each parameter's MSE: the stiffness read well, the bending not
                w.writerow(["EDO-Net", env, "edo", t, v, 8, 0.0, 2 * v])
                w.writerow(["EDO-Net", env, "edo-s1", t, v + 0.2, 8, 0.2, 2 * v + 0.2])
    (store / "refs").mkdir()
    ref = {"stages": [{"stage": "evaluate", "path": "evaluate/abc"}]}
    (store / "refs" / "sim-paper.json").write_text(json.dumps(ref))
    return store


def test_the_tables_and_targets_come_from_the_evaluation_s_results(tmp_path: Path) -> None:
    res = load(_store(tmp_path), "sim-paper")
    assert res is not None and load(tmp_path / "store", "real-bandage") is None
    text = section(res, real=False)
    # the seed aggregate with its seed std, the paper's figure beside it
    assert "| NC | 80.000 ± 0.500 (± 0.100) | 29.6 | 40.000 ± 0.500 (± 0.100) | 6.585 |" in text
    assert "| floor: per-level mean | 50.000 ± 10.000 (7 of 8) |  |" in text
    assert "- bandage: NC / EDO-Net: met (50.00×, target ≥ 40×)" in text
    assert "- lift: NC / EDO-Net: missed (16.00×, target ≥ 40×)" in text
    assert "- bandage: EDO1 / EDO-Net: met (1.88×" in text
    assert "- lift: EDO1 / EDO-Net: missed (0.80×" in text
    assert "- lift: EDO-Net / OF: missed (2.50×, target ≤ 1.3×)" in text
    edo1, of = (res.rows[("generalisation", v, "bandage")].mean for v in ("EDO1", "OF"))
    gain = "- bandage: what both true parameters gain over one observation, EDO1 / OF: "
    gain += f"{edo1 / of:.2f}×"
    assert gain in text
    assert "bandage: probe lower at T = 30 than at T = 1, no T 1.5× worse than the best " \
        "smaller T: met" in text  # fmt: skip
    assert "lift: probe lower at T = 30 than at T = 1" in text and "worst step 2.00×" in text
    assert "1.100, 0.600, 1.000, 0.700, 0.700, 1.200" in text  # the mean over the two seeds
    # and each parameter's, where probe.csv has them
    assert "1.200; b: 2.100, 1.100, 1.900, 1.300, 1.300, 2.300; k: 0.100, 0.100, 0.100" in text
    assert "- Bandage2Lifting: NC / EDO-Net: met (20.00×, target ≥ 10×)" in text
    assert "below the nearest-by-parameters floor: met (0.010 and 0.020 against 0.050)" in text
    assert "- inverse: EDO-Net / OI: missed (2.00×, target ≤ 1.5×)" in text
    assert "noise floor" not in text  # none measured, none shown
    noise = NoiseFloor(
        "test", {"bandage": 0.020, "lift": 0.0004}, {"bandage": 0.002, "lift": 0.0001}, 8
    )
    text = section(res, real=False, noise=noise)
    assert "| floor: sensor noise: half the MSE of two measurements of each G_t | 20.000 ± " \
        "2.000 |  | 0.400 ± 0.100 |  |" in text  # fmt: skip
    assert "- bandage: the most NC / EDO-Net can be, NC / the noise floor: 4.00×" in text
    assert "- lift: the most NC / EDO-Net can be, NC / the noise floor: 100.00×" in text
    edo1 = res.rows[("generalisation", "EDO1", "bandage")].mean
    bound = f"- bandage: the most EDO1 / EDO-Net can be, EDO1 / the noise floor: {edo1 / 0.02:.2f}×"
    assert bound in text


def test_the_real_targets(tmp_path: Path) -> None:
    res = load(_store(tmp_path), "sim-paper")
    assert res is not None
    text = section(res, real=True)
    assert "- bandage: NC / EDO-Net: met (50.00×, target ≥ 5×)" in text
    assert "- bandage: EDO1 / EDO-Net: 1.88× (no target; the paper's real column: 2.06×)" in text
    assert (
        "- bandage: EDO-Net below every floor, each on the cloths it scores: met (EDO-Net / "
        "floor: 0.03× per-level mean)" in text
    )
    assert "EDO-Net / OF" not in text and "target ≥ 40×" not in text


def test_a_rewrite_replaces_only_its_own_section() -> None:
    text = "a\n<!-- results:x -->\nold\n<!-- /results:x -->\nb\n<!-- results:y -->\nkeep\n"
    assert rewrite(text, "x", "new") == text.replace("\nold\n", "\nnew\n")
    doc = RESULTS.read_text(encoding="utf-8")
    for name in PIPELINES:
        assert f"<!-- results:{name} -->" in doc and f"<!-- /results:{name} -->" in doc, name


def _row(label: str, per: dict[str, float], samples_of: int | None = None) -> Row:
    mean = sum(per.values()) / len(per)
    return Row("generalisation", label, "bandage", mean, 0.0, 3, 0.0, len(per), samples_of,
               tuple(per.items()))  # fmt: skip


def test_a_floor_that_scores_fewer_cloths_is_compared_on_those_cloths() -> None:
    # EDO-Net is poor on t8, which the parameters floor cannot score (no properties): over
    # every cloth it is above that floor, on the seven the floor scores it is well below
    edo = _row("EDO-Net", {**{f"t{i}": 0.02 for i in range(1, 8)}, "t8": 0.9})
    params = _row("floor: nearest cloth by parameters", {f"t{i}": 0.08 for i in range(1, 8)}, 8)
    level = _row("floor: per-level mean", {f"t{i}": 0.3 for i in range(1, 9)})
    line = _below_floors("bandage", edo, [level, params])
    assert line == (
        "bandage: EDO-Net below every floor, each on the cloths it scores: met (EDO-Net / floor: "
        "0.43× per-level mean; 0.25× nearest cloth by parameters on the 7 of 8 cloths it scores)"
    )
    # EDO-Net above that floor on its own cloths is a miss
    worse = _row("EDO-Net", {f"t{i}": 0.1 for i in range(1, 9)})
    assert ": missed (EDO-Net / floor: 0.33× per-level mean; 1.25× nearest" in _below_floors(
        "bandage", worse, [level, params]
    )


def test_per_cloth_scores_are_read_for_the_row_the_tables_use(tmp_path: Path) -> None:
    store = _store(tmp_path)
    out = store / "evaluate" / "abc"
    with (out / "per_cloth.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["table", "label", "variant", "env", "dataset_version", "run", "split",
                    "kind", "seed", "seeds", "sample_id", "mse"])  # fmt: skip
        for run, mse in (("r", 0.5), ("r;r-s1;r-s2", 0.25)):  # one seed, then the aggregate
            for c in ("t1", "t2"):
                w.writerow(["generalisation", "EDO-Net", "EDO", "bandage", "v", run, "test",
                            "model", "", 3, c, mse])  # fmt: skip
    res = load(store, "sim-paper")
    assert res is not None
    edo = res.rows[("generalisation", "EDO-Net", "bandage")]
    assert edo.per_cloth == (("t1", 0.25), ("t2", 0.25))
    assert edo.on(["t2"]) == 0.25 and edo.on(["t3"]) is None
    assert res.rows[("generalisation", "NC", "bandage")].per_cloth == ()


def test_a_cross_validation_s_section_pools_every_sample() -> None:
    from benchmarks.results_tables import crossval_section
    from edopipe.evaluate.crossval import ClothScore, pool

    def s(fold: int, label: str, kind: str, sample: str, mse: float) -> ClothScore:
        return ClothScore(fold, "generalisation", label, "bandage", kind, None, sample, mse)

    scores = [
        *(s(0, "NC", "model", c, 0.3) for c in ("a", "b")),
        *(s(1, "NC", "model", c, 0.1) for c in ("c", "d")),
        *(s(0, "EDO-Net", "model", c, 0.02) for c in ("a", "b")),
        *(s(1, "EDO-Net", "model", c, 0.04) for c in ("c", "d")),
        *(s(f, "floor: nearest cloth by parameters", "reference", c, 0.05) for f, c in
          ((0, "a"), (1, "c"), (1, "d"))),
    ]  # fmt: skip
    text = crossval_section(pool(2, scores), real=True)
    assert "| NC | 200.000 ± 100.000 | 59.37 |" in text
    assert "| floor: nearest cloth by parameters | 50.000 ± 0.000 (3 of 4) |  |" in text
    assert "- bandage: NC / EDO-Net: met (6.67×, target ≥ 5×)" in text
    assert "- bandage: NC / EDO-Net in each fold: 15.00×, 2.50×" in text
    # on the 3 samples the floor scores, EDO-Net's mean is (0.02 + 0.04 + 0.04) / 3
    assert (
        "met (EDO-Net / floor: 0.67× nearest cloth by parameters on the 3 of 4 cloths it scores)"
        in text
    )
