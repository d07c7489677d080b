"""What the command line checks before it calls the library, and how it words an error.

Kept out of :mod:`edopipe.cli.app` (which holds the commands): the choices of the enum-like
options, checked with a "did you mean" suggestion before anything is written; and the
message of an operating-system error (a folder that cannot be created, a file that cannot be
read), so that an everyday mistake is one sentence and an exit code, never a traceback.
"""

from __future__ import annotations

from pathlib import Path

from edopipe.core.choices import DEVICES, ENVIRONMENTS, EXECUTORS, INTERACTIONS, SCHEDULES
from edopipe.errors import OutputExistsError, UsageError, choice


def environment(value: str, option: str = "--env") -> str:
    """A checked environment (pull, lift or bandage)."""
    return choice(value, ENVIRONMENTS, "environment", option)


def environments(value: str, option: str = "--env") -> list[str]:
    """Comma-separated environments, each checked."""
    return [environment(v.strip(), option) for v in value.split(",") if v.strip()]


def executor(value: str) -> str:
    """A checked executor name."""
    return choice(value, EXECUTORS, "executor", "--executor")


def sensors(sensor_model: str, graph_source: str | None = None) -> None:
    """Check --sensor-model (none or rig) and --graph-source (mesh or camera)."""
    from edopipe.sim.sensors import GraphSource, Preset

    choice(sensor_model, [p.value for p in Preset], "sensor model", "--sensor-model")
    if graph_source is not None:
        choice(graph_source, [g.value for g in GraphSource], "graph source", "--graph-source")


def train_options(
    variant: str, env: str, schedule: str, device: str, explore_sampling: str, t_sampling: str
) -> None:
    """Check the enum-like options of ``edopipe train``."""
    from edopipe.model.config import Variant  # loads torch: only when a train is checked
    from edopipe.train.params import ObservationRule, TSampling

    Variant.parse(variant, "--variant")
    choice(env, INTERACTIONS, "interaction environment", "--env")
    choice(schedule, SCHEDULES, "lr schedule", "--schedule")
    rules = tuple(r.value for r in ObservationRule)
    choice(explore_sampling, rules, "observation rule", "--explore-sampling")
    choice(t_sampling, tuple(m.value for m in TSampling), "T sampling", "--T-sampling")
    if not device.startswith("cuda:"):
        choice(device, DEVICES, "device", "--device")


def refuse_existing(out_dir: Path, overwrite: bool, what: str) -> None:
    """Refuse an ``--out`` folder that already holds something, unless ``--overwrite``."""
    if overwrite or not out_dir.exists():
        return
    if out_dir.is_dir() and not any(out_dir.iterdir()):
        return
    raise OutputExistsError(
        f"{out_dir} already exists and holds {what}; choose another --out folder, or pass "
        "--overwrite to replace it."
    )


def os_error_message(err: OSError) -> str:
    """One sentence for an operating-system error that reached the command line."""
    name = err.filename if err.filename is not None else "a file"
    why = err.strerror or type(err).__name__
    other = f" (and {err.filename2})" if getattr(err, "filename2", None) else ""
    return (
        f"Cannot use {name}{other}: {why}. Check that the path exists and that you may read "
        "it, and give --out a folder you can write to."
    )


def kv(pairs: list[str], what: str, cast: type = str) -> dict[str, object]:
    """Parse repeated KEY=VALUE options (``--param``, ``--sensor``...) into a dict."""
    result: dict[str, object] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise UsageError(f"--{what} expects KEY=VALUE, got {pair!r}.")
        try:
            result[key] = cast(value)
        except ValueError as err:
            raise UsageError(f"--{what} {pair!r}: {value!r} is not a number.") from err
    return result


def ratios(text: str | None) -> tuple[float, ...] | None:
    """Parse ``--ratios`` (80/10/10) into fractions."""
    if text is None:
        return None
    try:
        parts = [float(x) for x in text.replace(",", "/").split("/")]
    except ValueError as err:
        raise UsageError(f"--ratios expects numbers like 80/10/10, got {text!r}.") from err
    total = sum(parts)
    if total <= 0 or any(x < 0 for x in parts):
        raise UsageError(f"--ratios must be non-negative and not all zero, got {text!r}.")
    return tuple(x / total for x in parts)


def integers(text: str, option: str) -> tuple[int, ...]:
    """Parse a comma-separated list of integers (``--probe-T 1,2,5``)."""
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError as err:
        raise UsageError(f"{option} expects integers like 1,2,5, got {text!r}.") from err


def names(text: str) -> tuple[str, ...]:
    """Parse a comma-separated list of names (``--sensors a,b``)."""
    return tuple(x.strip() for x in text.split(",") if x.strip())
