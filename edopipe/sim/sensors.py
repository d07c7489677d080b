"""The sensor model of the recording rig: what a force/torque sensor and a depth camera add.

Simulated observations are exact (mesh vertices, joint readings); the real rig's are not. This
module holds the one model of the rig's sensors that both sides use: :mod:`edopipe.preprocess.run`
applies it to simulated episodes after simulation (so one simulation serves noise-free and
noisy datasets), and :mod:`edopipe.ingest.synthetic` records its sample bags through it. Its figures
live in two typed, frozen records, validated once (:class:`ForceNoise`, :class:`DepthCamera`,
together a :class:`SensorModel`); :mod:`edopipe.sim.depthcam` renders the camera.

**Presets.** ``none`` is the exact sensor (no noise, bias, dropout or depth-edge loss; the
camera still sees only what is in its view). ``rig`` is the paper's real rig: two Franka Panda
arms with OptoForce (now OnRobot) HEX-E 6-axis F/T sensors, and a stereo depth camera of the
Intel RealSense D400 kind (the paper does not name the camera; we model the D435).
Every field can be overridden by name (:func:`sensor_model`).

**Where the figures come from.** Force/torque (:data:`HEX_E`): the OnRobot HEX-E QC
datasheet's "signal noise" (1 sigma of a typical one-second no-load signal: Fx, Fy 0.035 N,
Fz 0.15 N, Tx, Ty 0.002 N m, Tz 0.001 N m) is the white noise of every sample; its
"noise-free resolution" (Fx, Fy 0.2 N, Fz 0.8 N, Tx, Ty 0.01 N m, Tz 0.002 N m) is the 1 sigma
of the bias left in a recording, reasoning that a tare before each recording is good only to
the smallest change the sensor resolves. These figures are from the datasheet as we know it;
the datasheet could not be found in the reference web pages and documentation searched while
writing this (queries "OnRobot HEX-E noise-free resolution datasheet", "OptoForce HEX-70
noise", "HEX-E QC signal noise"), so they are not checked against it here. The datasheet gives no
separate zero-offset figure; override ``bias_*`` where a better one is known.

Depth camera (:data:`D435`): 848 x 480 pixels, the D435's optimal depth resolution (Intel,
"Tuning depth cameras for best performance",
https://dev.intelrealsense.com/docs/tuning-depth-cameras-for-best-performance) and a 90 degree
horizontal field of view (Intel, "Subpixel linearity improvement for Intel RealSense depth
cameras",
https://dev.intelrealsense.com/docs/white-paper-subpixel-linearity-improvement-for-intel-realsense-depth-cameras),
so f = 424 px. The depth RMS error grows with the square of the depth: RMS(z) = z^2 x subpixel
/ (f x baseline) (the tuning paper); with its typical subpixel RMS of 0.08 px and the D435's
50 mm baseline (both recalled from the tuning paper and the D400 datasheet, not found in the
excerpts searched) that is 3.8 mm at 1 m, 2.2 mm at the cloth. The baseline also places the
second imager, whose view decides the invalid band beside near objects. Random dropouts
(1.2 % of the pixels) and depth lost along discontinuities (60 % of the pixels where the depth
jumps by more than 2 cm) have no datasheet figure: they are the values the sample recordings
used by hand before this model, kept as they were. The pose is the sample rig's: 0.77 m from
the cloth, 36 degrees off the vertical, looking along +x across the jaws (the paper gives no
pose).

**Seeds.** Every draw comes from :func:`stream_rng`: a numpy ``SeedSequence`` of the ``seed``
parameter and a stable hash of the sample id, environment and stream name, so the same inputs
give the same bytes, and no wall clock or global random state is used.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edopipe.core.series import WrenchSeries
from edopipe.errors import UsageError, choice

__all__ = [
    "D435",
    "HEX_E",
    "NO_CAMERA_NOISE",
    "NO_FORCE_NOISE",
    "DepthCamera",
    "ForceNoise",
    "GraphSource",
    "Preset",
    "SensorModel",
    "add_force_noise",
    "check_seed",
    "sensor_model",
    "stream_rng",
]


class Preset(StrEnum):
    """The named sensor models: exact, or the paper's real rig."""

    NONE = "none"
    RIG = "rig"


class GraphSource(StrEnum):
    """Where extract-graphs takes a simulated episode's graph from."""

    MESH = "mesh"  # the simulation mesh's vertices (exact)
    CAMERA = "camera"  # a simulated depth camera's cloud, through graph_from_cloud


def _check_number(
    owner: Any, name: str, *, positive: bool = False, at_most: float | None = None
) -> float:
    value = getattr(owner, name)
    what = f"{owner.KEY}.{name}"
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise UsageError(f"The sensor parameter {what} must be a number, not {value!r}.")
    out = float(value)
    if not math.isfinite(out) or out < 0 or (positive and out == 0):
        need = "a positive" if positive else "a non-negative"
        raise UsageError(f"The sensor parameter {what} must be {need} finite number, not {value}.")
    if at_most is not None and out > at_most:
        raise UsageError(f"The sensor parameter {what} must be at most {at_most}, not {value}.")
    return out


@dataclass(frozen=True)
class ForceNoise:
    """Per-axis noise of a 6-axis F/T sensor, in the axes of the wrench stream it is added to.

    ``noise_*``: 1 sigma of the white noise added to every sample [N, N m]. ``bias_*``: 1
    sigma of the bias drawn once per recording and sensor, per axis, and added to every sample
    of it. ``_xy`` applies to the x and y axes, ``_z`` to z (for the HEX-E, z is the axis
    through the flange, its noisiest one). The stream's own rate stands for the sensor's: the
    noise is drawn per sample.
    """

    KEY = "force_noise"

    noise_force_xy: float = 0.0
    noise_force_z: float = 0.0
    noise_torque_xy: float = 0.0
    noise_torque_z: float = 0.0
    bias_force_xy: float = 0.0
    bias_force_z: float = 0.0
    bias_torque_xy: float = 0.0
    bias_torque_z: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name, _check_number(self, f.name))

    @property
    def noise(self) -> NDArray[np.float64]:
        """White-noise sigma per axis (force x y z, torque x y z)."""
        f, t = self.noise_force_xy, self.noise_torque_xy
        return np.array([f, f, self.noise_force_z, t, t, self.noise_torque_z])

    @property
    def bias(self) -> NDArray[np.float64]:
        """Bias sigma per axis (force x y z, torque x y z)."""
        f, t = self.bias_force_xy, self.bias_torque_xy
        return np.array([f, f, self.bias_force_z, t, t, self.bias_torque_z])

    @property
    def exact(self) -> bool:
        """True when it adds nothing."""
        return not (self.noise.any() or self.bias.any())


@dataclass(frozen=True)
class DepthCamera:
    """A stereo depth camera: pose, intrinsics, depth noise and lost depth.

    ``offset`` [m, world axes] places the camera relative to the point it looks at (world z
    up; the image's x axis stays horizontal). ``width`` x ``height`` pixels with square pixels
    and a horizontal field of view of ``hfov_deg`` (principal point at the image centre).
    ``depth_noise_at_1m`` is the depth RMS error [m] at 1 m; it grows with depth squared.
    ``baseline`` [m] puts the second imager along the image's +x: a pixel whose surface point
    it cannot see has no depth (0 turns this off). ``dropout`` is the fraction of pixels lost
    at random; ``edge_dropout`` the fraction of pixels lost where the true depth jumps by more
    than ``edge_jump`` [m] to a neighbour.
    """

    KEY = "camera"

    offset: tuple[float, float, float] = (-0.45, 0.05, 0.62)
    width: int = 848
    height: int = 480
    hfov_deg: float = 90.0
    depth_noise_at_1m: float = 0.0
    baseline: float = 0.0
    dropout: float = 0.0
    edge_jump: float = 0.02
    edge_dropout: float = 0.0

    def __post_init__(self) -> None:
        raw = self.offset
        if not isinstance(raw, list | tuple) or len(raw) != 3:
            raise UsageError(
                f"The sensor parameter camera.offset must be three numbers [x, y, z] in metres, "
                f"not {raw!r}."
            )
        vals = []
        for i, v in enumerate(raw):
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise UsageError(
                    f"The sensor parameter camera.offset[{i}] must be a finite number, not {v!r}."
                )
            vals.append(float(v))
        if math.hypot(*vals) < 0.05:
            raise UsageError(
                "The sensor parameter camera.offset puts the camera within 5 cm of the point it "
                f"looks at ({vals}); give its offset in metres."
            )
        object.__setattr__(self, "offset", (vals[0], vals[1], vals[2]))
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 2 <= v <= 8192:
                raise UsageError(
                    f"The sensor parameter camera.{name} must be a whole number of pixels from "
                    f"2 to 8192, not {v!r}."
                )
        hfov = _check_number(self, "hfov_deg", positive=True, at_most=170.0)
        object.__setattr__(self, "hfov_deg", hfov)
        for name in ("depth_noise_at_1m", "baseline", "edge_jump"):
            object.__setattr__(self, name, _check_number(self, name))
        for name in ("dropout", "edge_dropout"):
            object.__setattr__(self, name, _check_number(self, name, at_most=1.0))

    @property
    def focal(self) -> float:
        """The focal length in pixels (square pixels)."""
        return 0.5 * self.width / math.tan(math.radians(self.hfov_deg) / 2)

    def depth_sigma(self, depth: NDArray[np.float64]) -> NDArray[np.float64]:
        """The depth RMS error [m] at ``depth`` [m]."""
        return self.depth_noise_at_1m * np.square(depth)


HEX_E = ForceNoise(
    noise_force_xy=0.035,
    noise_force_z=0.15,
    noise_torque_xy=0.002,
    noise_torque_z=0.001,
    bias_force_xy=0.2,
    bias_force_z=0.8,
    bias_torque_xy=0.01,
    bias_torque_z=0.002,
)
"""The OnRobot (OptoForce) HEX-E: datasheet signal noise and noise-free resolution (module doc)."""

D435 = DepthCamera(
    depth_noise_at_1m=0.08 / (424.0 * 0.050),
    baseline=0.050,
    dropout=0.012,
    edge_jump=0.02,
    edge_dropout=0.6,
)
"""An Intel RealSense D435 at 848 x 480 (module doc), posed as the sample rig's camera."""

NO_FORCE_NOISE = ForceNoise()
NO_CAMERA_NOISE = DepthCamera()


@dataclass(frozen=True)
class SensorModel:
    """The rig's sensors: the force noise of every F/T sensor and the depth camera."""

    preset: Preset = Preset.NONE
    force: ForceNoise = field(default_factory=ForceNoise)
    camera: DepthCamera = field(default_factory=DepthCamera)

    def to_json(self) -> dict[str, Any]:
        """The resolved figures, JSON-ready (for the episode lineage and the dataset card)."""
        cam = dataclasses.asdict(self.camera)
        cam["offset"] = list(self.camera.offset)
        return {
            "preset": self.preset.value,
            "force_noise": dataclasses.asdict(self.force),
            "camera": cam,
        }


_PRESETS = {
    Preset.NONE: (NO_FORCE_NOISE, NO_CAMERA_NOISE),
    Preset.RIG: (HEX_E, D435),
}


def _overridden(base: Any, overrides: Mapping[str, Any] | None) -> Any:
    if overrides is None:
        return base
    if not isinstance(overrides, Mapping):
        raise UsageError(
            f"The sensor overrides {base.KEY} must be a table of name = value, not {overrides!r}."
        )
    names = [f.name for f in fields(base)]
    for key in overrides:
        if key not in names:
            choice(str(key), names, f"{base.KEY} parameter", error=UsageError)
    return replace(base, **dict(overrides))


def sensor_model(
    preset: Preset | str = Preset.NONE,
    *,
    camera: Mapping[str, Any] | None = None,
    force_noise: Mapping[str, Any] | None = None,
) -> SensorModel:
    """The sensor model of ``preset`` ('none' or 'rig') with some fields overridden by name.

    An unknown preset or field name, or a bad value (negative, NaN, out of range), is a
    UsageError naming it.
    """
    name = preset.value if isinstance(preset, Preset) else preset
    p = Preset(choice(name, [x.value for x in Preset], "sensor model", error=UsageError))
    force, cam = _PRESETS[p]
    return SensorModel(p, _overridden(force, force_noise), _overridden(cam, camera))


def check_seed(seed: Any, what: str = "seed") -> int:
    """A sensor seed: a non-negative integer; UsageError otherwise."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise UsageError(f"The sensor {what} must be a non-negative integer, not {seed!r}.")
    return seed


def stream_rng(seed: int, sample_id: str, environment: str, stream: str) -> np.random.Generator:
    """The random generator of one sensor stream of one episode.

    Seeded by ``seed`` and a stable hash (SHA-256) of the sample id, environment and stream
    name: the same arguments give the same draws in every process, and another sample, episode
    or stream other draws.
    """
    key = f"{sample_id}\0{environment}\0{stream}".encode()
    digest = hashlib.sha256(key).digest()
    words = [int.from_bytes(digest[i : i + 4], "little") for i in range(0, 16, 4)]
    return np.random.default_rng(np.random.SeedSequence([check_seed(seed), *words]))


def add_force_noise(
    series: WrenchSeries, noise: ForceNoise, rng: np.random.Generator
) -> WrenchSeries:
    """``series`` as the modelled sensor reads it: one bias per axis, then white noise.

    The bias is drawn first (six values), then the noise (six per sample, row by row), so the
    bias of a recording does not depend on its length.
    """
    bias = rng.standard_normal(6) * noise.bias
    white = rng.standard_normal((len(series.t_ns), 6)) * noise.noise
    data = np.concatenate([series.force, series.torque], axis=1) + bias + white
    return WrenchSeries(series.sensor_id, series.frame_id, series.t_ns, data[:, :3], data[:, 3:])
