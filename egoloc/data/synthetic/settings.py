"""What a synthetic world is made of: :class:`WorldSettings` and the difficulty presets
(:data:`DIFFICULTIES`: camera motion, sensor effects, lens distortion and objects that
move)."""

from __future__ import annotations

from dataclasses import dataclass, field

from egoloc.data.synthetic.queries import QueryRules
from egoloc.data.synthetic.scene import SceneSettings
from egoloc.data.synthetic.trajectory import MotionSettings
from egoloc.errors import InputError


@dataclass(frozen=True)
class Difficulty:
    """What ``easy``, ``medium`` and ``hard`` change.

    Attributes:
        motion: walking and head-turn speeds, glances.
        shutter: exposure time in seconds (motion blur length = angular speed x shutter).
        exposure_jitter: relative amplitude of the slow exposure drift.
        noise: read noise, 8-bit levels.
        vignetting: darkening at the corners.
        k1, k2: RADIAL_FISHEYE distortion of the clip camera.
        moved_fraction: share of a clip's queries that ask for an object the wearer carries
            elsewhere twice during the clip (:mod:`egoloc.data.synthetic.moves`).
    """

    motion: MotionSettings
    shutter: float
    exposure_jitter: float
    noise: float
    vignetting: float
    k1: float
    k2: float
    moved_fraction: float


_MOTIONS = {
    "easy": MotionSettings(walk_speed=0.5, max_turn_speed=60.0, glance_rate=0.05),
    "medium": MotionSettings(walk_speed=0.7, max_turn_speed=100.0, glance_rate=0.15),
    "hard": MotionSettings(walk_speed=1.0, max_turn_speed=200.0, glance_rate=0.3, turn_gain=0.8),
}
# per difficulty: shutter, exposure_jitter, noise, vignetting, k1, k2 (Difficulty's order)
_SENSORS = {
    "easy": (1 / 250, 0.05, 1.0, 0.1, 0.02, 0.0),
    "medium": (1 / 100, 0.15, 2.0, 0.2, 0.06, 0.0),
    "hard": (1 / 40, 0.3, 4.0, 0.3, 0.3, 0.2),
}
_MOVED = {"easy": 0.0, "medium": 1 / 3, "hard": 0.5}
DIFFICULTIES: dict[str, Difficulty] = {
    name: Difficulty(motion, *_SENSORS[name], _MOVED[name]) for name, motion in _MOTIONS.items()
}


@dataclass(frozen=True)
class WorldSettings:
    """What :func:`~egoloc.data.synthetic.export.generate_world` makes.

    Attributes:
        scenes: number of rooms (one scan and one video each).
        clips_per_scene: clips per video.
        frames: frames per clip (5 fps).
        queries_per_clip: VQ2D query sets per clip (grouped by 3 into annotations).
        difficulty: ``"easy"``, ``"medium"`` or ``"hard"`` (:data:`DIFFICULTIES`).
        width: frame width in pixels.
        height: frame height in pixels.
        renderings_per_scan: reference renderings of each scan.
        jpeg_quality: JPEG quality of frames and renderings.
        scene: room, furniture and object ranges.
        queries: visibility thresholds of response tracks and visual crops.
    """

    scenes: int = 1
    clips_per_scene: int = 2
    frames: int = 300
    queries_per_clip: int = 6
    difficulty: str = "medium"
    width: int = 480
    height: int = 360
    renderings_per_scan: int = 36
    jpeg_quality: int = 92
    scene: SceneSettings = field(default_factory=SceneSettings)
    queries: QueryRules = field(default_factory=QueryRules)

    def __post_init__(self) -> None:
        if self.difficulty not in DIFFICULTIES:
            raise InputError(
                "settings", "difficulty", f"one of {', '.join(DIFFICULTIES)}", self.difficulty
            )
        for name in ("scenes", "clips_per_scene", "frames", "width", "height"):
            if int(getattr(self, name)) < 1:
                raise InputError("settings", name, "a positive integer", getattr(self, name))
        for name in ("queries_per_clip", "renderings_per_scan"):
            if int(getattr(self, name)) < 0:
                raise InputError("settings", name, "a non-negative integer", getattr(self, name))
        if not 1 <= self.jpeg_quality <= 100:
            raise InputError(
                "settings", "jpeg_quality", "an integer in [1, 100]", self.jpeg_quality
            )
