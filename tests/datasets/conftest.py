"""Session fixtures: one set of synthetic processed episodes, split and exported once."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.datasets.fixtures import make_export, write_samples


@pytest.fixture(scope="session")
def sim_episodes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """20 simulated samples, each with a pull, lift and bandage episode (read-only)."""
    d = tmp_path_factory.mktemp("sim") / "episodes"
    write_samples(d, 20)
    return d


@pytest.fixture(scope="session")
def sim_export(sim_episodes: Path) -> Path:
    """The export of ``sim_episodes`` split with seed 0 (read-only)."""
    return make_export(sim_episodes.parent)
