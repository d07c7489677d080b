"""The README's departures quote what the scripts measured (benchmarks/departures.py): each
block's sentence from its source, and a rewrite that touches only its own block."""

from __future__ import annotations

import re
from pathlib import Path

from benchmarks.departures import (
    CHOSEN_INPUTS,
    CHOSEN_RULE,
    README,
    REAL_PIPELINE,
    delta_scale,
    inputs,
    observations,
    pipeline_rule,
    real_observations,
    real_split,
    rewrite,
    schedule,
    sensors,
)

BLOCKS = (
    "sensors",
    "inputs",
    "observations",
    "schedule",
    "real-split",
    "delta-scale",
    "real-observations",
)


def test_every_block_is_in_the_readme_once() -> None:
    text = README.read_text(encoding="utf-8")
    for name in BLOCKS:
        assert text.count(f"<!-- departures:{name} -->") == 1, name
        assert text.count(f"<!-- /departures:{name} -->") == 1, name


def test_a_rewrite_replaces_only_its_own_block() -> None:
    text = "a <!-- departures:x -->old<!-- /departures:x --> b <!-- departures:y -->keep<!-- /"
    assert rewrite(text, "x", "new") == text.replace(">old<", ">new<")


def test_the_sentences_come_from_the_figures() -> None:
    card = {
        "sensors": {
            "graph_error_mm": {"mean": 2.3816, "max": 196.3, "nodes": 930, "invalid_nodes": 70,
                               "invalid_mean": 7.47}
        }
    }  # fmt: skip
    assert sensors(card) == (
        "on sim-paper-subset the camera graphs' valid nodes are 2.38 mm from the mesh on "
        "average (max 196 mm), and the 7 % of the nodes placed from their neighbours (next "
        "bullet) 7.5 mm"
    )
    probe = {"1": [0.8, 0.6], "5": [0.5, 0.5], "30": [0.4, 0.4]}
    obs = {
        "rig": {
            "seeds": [0, 1],
            "val_mse": {
                CHOSEN_RULE: {"bandage": [0.11, 0.09], "lift": [0.002, 0.002]},
                "EDO-Net, even-end, T fixed 5": {"bandage": [0.08, 0.08], "lift": [0.004] * 2},
                "EDO1, first observation": {"bandage": [0.2, 0.2], "lift": [0.003] * 2},
            },
            "probe": {CHOSEN_RULE: probe},
        }
    }
    text = observations(obs)
    assert text.startswith(
        "in bandage the paper's rule is +25 % against the best row (even-end, T fixed 5); "
        "in lift the paper's rule is +0 % against the best row (first, T fixed 5); "
        "the probe of z for T = 1, 5, 30 is 0.70, 0.50, 0.40 with the paper's rule; "
        "EDO1 / EDO-Net is 2.00× in bandage and 1.50× in lift"
    ), text
    assert text.endswith("(val, mean of 2 seeds)")
    env = {"bandage": [0.1], "lift": [0.002]}
    study = {
        "rig": {
            "seeds": [0],
            "val_mse": {
                CHOSEN_INPUTS: env,
                "EDO-Net, global, graphs and wrenches": {"bandage": [0.2], "lift": [0.006]},
                "EDO-Net, per-node, graphs only": {"bandage": [0.11], "lift": [0.002]},
                "EDO1, global, graphs only": env,
                "NC": {"bandage": [0.3], "lift": [0.03]},
                "OF": {"bandage": [0.1], "lift": [0.003]},
            },
        }
    }
    text = inputs(study)
    assert (
        "bandage: EDO-Net 100.000 with the graphs alone against 200.000 with the wrenches "
        "too, per-node scale +10 %, EDO1 100.000, OF 100.000, NC 300.000" in text
    )
    assert "lift: EDO-Net 2.000 " in text and text.endswith("(val MSE ×10⁻³, mean of 1 seeds)")
    runs = [
        {"schedule": s, "budget": b, "epochs": e, "val": v}
        for s, b, e, v in [
            ("constant", 20, 48, 0.100), ("cosine", 20, 48, 0.101),
            ("constant", 80, 191, 0.099), ("cosine", 80, 191, 0.098),
        ]
    ]  # fmt: skip
    assert schedule({"runs": runs}) == (
        "191 epochs gain 2.0 % of val error over 48, and constant, cosine and onecycle stay "
        "within 1.0 % of each other"
    )
    scale = {
        label: {
            "seeds": [0, 1],
            "val_mse": {
                "NC": {"bandage": [0.2, 0.2], "lift": [0.03, 0.03]},
                "EDO-Net": {"bandage": [edo, edo], "lift": [0.001, 0.001]},
                "EDO1": {"bandage": [0.1, 0.1], "lift": [0.002, 0.002]},
            },
            "noise_floor": {"bandage": floor, "lift": 0.0005},
            "delta_std": {"bandage": [0.0, 0.0024, 0.029], "lift": [0.0, 0.0033, 0.042]},
        }
        for label, edo, floor in (("per-axis", 0.1, 0.1), ("isotropic", 0.02, 0.01))
    }
    expected = (
        "the train δG's std along x, y, z is bandage 0.0, 2.4, 29.0 mm and lift 0.0, 3.3, 42.0 mm; "
        "with the per-axis scale bandage NC / EDO-Net 2.00×, at most 2.0× by its noise floor, "
        "EDO1 / EDO-Net 1.00×; lift NC / EDO-Net 30.00×, at most 60.0× by its noise floor, "
        "EDO1 / EDO-Net 2.00×; with the isotropic scale bandage NC / EDO-Net 10.00×, at most "
        "20.0× by its noise floor, EDO1 / EDO-Net 5.00×; lift NC / EDO-Net 30.00×, at most "
        "60.0× by its noise floor, EDO1 / EDO-Net 2.00× (val, mean of 2 seeds)"
    )
    assert delta_scale(scale) == expected
    counts = {"train": 28, "val": 4, "test": 8}
    split = {"splits": {s: {"counts": {"samples": n}} for s, n in counts.items()}}
    assert real_split(split) == "28 / 4 / 8 textiles"


def test_the_real_block_quotes_the_rule_the_real_pipeline_trains_with(tmp_path: Path) -> None:
    fig = {
        "real-bandage": {
            "seeds": [0, 1, 2],
            "val_mse": {
                "EDO-Net, first, T fixed 5": {"bandage": [0.04, 0.04, 0.04]},
                "EDO-Net, even-end, T fixed 5": {"bandage": [0.02, 0.02, 0.02]},
                "EDO-Net, even, T fixed 5": {"bandage": [0.025, 0.025, 0.025]},
                "EDO1, first observation": {"bandage": [0.05, 0.05, 0.05]},
                "EDO1, last observation": {"bandage": [0.03, 0.03, 0.03]},
                "NC": {"bandage": [0.06, 0.06, 0.06]},
            },
        }
    }
    assert real_observations(fig, "even-end") == (
        "on the val textiles EDO-Net's bandage MSE ×10⁻³ is 40.0 with the first 5 "
        "observations, 20.0 with 5 evenly spaced ending at the last, 25.0 with 5 evenly spaced "
        "over the whole pull (NC 60.0; EDO1 50.0 at rest and 30.0 fully pulled); real-bandage "
        "reads 5 evenly spaced ending at the last: NC / EDO-Net 3.00× against 1.50× with the "
        "first 5 (val, mean of 3 seeds)"
    )
    toml = tmp_path / "p.toml"
    toml.write_text('[[stages]]\nstage = "train"\n[stages.params]\nexplore_sampling = "even"\n')
    assert pipeline_rule(toml) == "even"
    toml.write_text('[[stages]]\nstage = "train"\n')
    assert pipeline_rule(toml) == "first"  # the trainer's default
    assert pipeline_rule(REAL_PIPELINE) in ("first", "even-end", "even")


def test_the_readme_has_no_unfilled_block() -> None:
    # once generated, no block says "not measured": every source was there when it was written
    text = README.read_text(encoding="utf-8")
    blocks = re.findall(r"<!-- departures:([a-z-]+) -->(.*?)<!-- /departures:\1 -->", text, re.S)
    assert {n for n, _ in blocks} == set(BLOCKS)
    assert [n for n, body in blocks if "not measured" in body] == []


def test_the_script_names_what_it_left(tmp_path: Path) -> None:
    from benchmarks import departures

    readme = tmp_path / "README.md"
    readme.write_text(README.read_text(encoding="utf-8"), encoding="utf-8")
    old = departures.README
    departures.README = readme
    try:
        assert departures.main([str(tmp_path / "nostore"), "--bench", str(tmp_path)]) == 0
    finally:
        departures.README = old
    assert readme.read_text(encoding="utf-8") == README.read_text(encoding="utf-8")


def test_a_script_writes_its_table_only_between_its_markers(tmp_path: Path) -> None:
    import pytest

    from benchmarks.__main__ import table
    from benchmarks.common import Row, write_block

    doc = tmp_path / "doc.md"
    doc.write_text("a\n<!-- bench:x -->\nold\n<!-- /bench:x -->\nb\n", encoding="utf-8")
    rows = [Row("job", 2.0, 4.0, "s", "<= 1.5x", lower_is_better=True, note="n")]
    write_block(doc, "bench:x", table(rows))
    text = doc.read_text(encoding="utf-8")
    assert text.startswith("a\n<!-- bench:x -->\n| benchmark |") and text.endswith("-->\nb\n")
    assert "| job |            2 |            4 | s | 0.50x | <= 1.5x | n" in text
    with pytest.raises(ValueError, match="has no <!-- bench:y --> ... <!-- /bench:y --> block"):
        write_block(doc, "bench:y", "t")
