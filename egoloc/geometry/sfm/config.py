"""The settings of the pose stage, :class:`SfMConfig`, and the failure of a clip that cannot be
posed, :class:`SfMFailure`.

Cached results carry :meth:`SfMConfig.fingerprint`: the hash of the settings they depend on
and of their inputs. ``num_threads`` changes how fast a result is made, not what it is, and
never counts.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from egoloc.errors import EgolocError, InputError
from egoloc.geometry.camera import MODELS
from egoloc.utils.checks import require_one_of
from egoloc.utils.io import settings_hash

_STEP_SETTINGS: dict[str, tuple[str, ...]] = {
    # the camera and the features in the database
    "features": (
        "camera_model",
        "camera_per_image",
        "initial_focal_factor",
        "max_image_size",
        "max_num_features",
        "peak_threshold",
        "first_octave",
    ),
    # the matches and the mapper's models
    "mapping": (
        "matching",
        "exhaustive_max_images",
        "retrieval_neighbors",
        "retrieval_words",
        "overlap",
        "quadratic_overlap",
        "vocab_tree_path",
        "loop_detection_period",
        "two_view_min_inliers",
        "guided_matching",
        "mapper",
        "camera_group_tolerance",
        "abs_pose_min_num_inliers",
        "init_min_tri_angle",
        "abs_pose_min_inlier_ratio",
        "ba_global_max_num_iterations",
        "min_model_size",
        "map_every",
        "map_neighbors",
        "map_frames",
        "seed",
    ),
}
_SPEED_ONLY = ("num_threads",)
# settings of a camera each: they change nothing while it is off, and then count in no hash
# (results cached before they existed stay valid)
_PER_IMAGE = ("camera_per_image", "camera_group_tolerance")


class SfMFailure(EgolocError):
    """A clip that cannot be posed (the message says why, in words)."""


@dataclass(frozen=True)
class SfMConfig:
    """Settings of the pose stage (calibration, reconstruction, localisation, registration).

    The mapping defaults are the paper's (``abs_pose_min_num_inliers`` 15,
    ``init_min_tri_angle`` 12, ``abs_pose_min_inlier_ratio`` 0.2,
    ``ba_global_max_num_iterations`` 30).
    """

    # camera
    camera_model: str = "RADIAL_FISHEYE"
    initial_focal_factor: float = 0.55  # unknown intrinsics: f = factor * max(width, height)
    # unknown intrinsics of each image its own, each refined by the mapper (photos taken at
    # different zooms, renderings of different fields of view); False: one camera shared by
    # every frame (a video). A clip's frames always share one (the stages read poses.camera)
    camera_per_image: bool = False
    # with camera_per_image, the images of a model whose refined focal lengths agree within
    # this fraction (no group spans more, from its smallest) are one camera's: intrinsics set
    # to the group's median and the model adjusted again with them fixed (the freedom of a
    # camera each costs accuracy where there is only one camera: 4.4 mm against 1.4 mm on
    # scan 002 of EgoLoc's renderings)
    camera_group_tolerance: float = 0.03
    # features
    max_image_size: int = -1  # longest side SIFT sees (-1: full resolution)
    max_num_features: int = 8192
    peak_threshold: float = 0.003  # SIFT contrast threshold (COLMAP: 0.0067); more in blur
    # SIFT's first octave: -1 (COLMAP's) doubles the image first, for fine detail; 0 starts at
    # full size: about 4x faster and 4x fewer keypoints; None: by the clip's length (for_clip)
    first_octave: int | None = None
    # matching: "sequential" (a video's frames, each with its successors: overlap, quadratic
    # steps, loop detection) or "unordered" (a folder of photos: every pair up to
    # exhaustive_max_images images; beyond it each image with its retrieval_neighbors most
    # similar by a bag of retrieval_words SIFT words learnt from the images themselves)
    matching: str = "sequential"
    exhaustive_max_images: int = 150
    retrieval_neighbors: int = 30
    retrieval_words: int = 256
    overlap: int = 10
    quadratic_overlap: bool = True
    vocab_tree_path: str | None = None  # enables loop detection
    loop_detection_period: int = 10
    two_view_min_inliers: int = 15
    # guided matching finds more matches along each verified two-view geometry; it helped on
    # fast turns but can corrupt the map where a pair is fitted by a homography (rotation)
    guided_matching: bool = False
    # mapping
    mapper: str | None = None  # "incremental" or "global"; None: by the clip's length (for_clip)
    abs_pose_min_num_inliers: int = 15
    init_min_tri_angle: float = 12.0
    abs_pose_min_inlier_ratio: float = 0.2
    ba_global_max_num_iterations: int = 30
    min_model_size: int = 10
    # the mapper sees one frame in each run of map_every (the one with most keypoints), matched
    # with the others it sees; every other frame is matched with its map_neighbors nearest map
    # frames and localised against the map; None: by the clip's length (for_clip)
    map_every: int | None = None
    map_neighbors: int = 4
    map_frames: int = 600  # a clip longer than this is posed as a long one (for_clip)
    # localisation of unregistered frames
    localize: bool = True
    loc_neighbors: int = 10  # nearest posed frames each unposed frame is matched against
    loc_guided_matching: bool = False  # match those pairs again, with guided matching
    loc_keyframes: bool = True  # also match unposed frames to keyframes of the whole clip
    keyframes: int = 30  # posed frames an image of unknown place is first matched against
    keyframe_refs: int = 3  # best of those whose neighbourhoods are matched next
    keyframe_span: int = 20  # posed frames of each such neighbourhood
    loc_rounds: int = 2  # localised frames serve as references in the next round
    loc_min_inliers: int = 15
    loc_min_inlier_ratio: float = 0.1
    loc_max_error: float = 8.0  # pixels
    loc_min_tri_angle: float = 2.0  # degrees: parallax of points triangulated for localisation
    loc_tri_max_error: float = 4.0  # pixels: their reprojection error in every reference
    # extension: frames still unposed after localisation are registered by the incremental
    # mapper continued from the largest model (the localisation's matches help it, its bundle
    # adjustment keeps them consistent), with looser registration thresholds than mapping's
    extend: bool = True
    extend_min_num_inliers: int = 8
    extend_min_inlier_ratio: float = 0.1
    # self-calibration (egoloc.geometry.calibration)
    calib_num_frames: int = 100
    calib_min_sharpness: float = 100.0  # variance of the Laplacian
    calib_min_frames: int = 30
    calib_min_registered: float = 0.5  # fraction of the chosen frames the model must pose
    # registration to the scan frame (egoloc.geometry.registration)
    reg_min_renderings: int = 3
    reg_max_error: float = 0.3  # metres: Sim3 inlier distance of a rendering's centre
    # a model with too few renderings for its own Sim3 joins the registered map through those
    # localised in both (their whole poses); off with reg_join False
    reg_join: bool = True
    reg_join_max_angle: float = 2.0  # degrees: disagreement of a shared rendering's orientation
    reg_join_min_baseline: float = 0.5  # metres: the shared renderings' spread (fixes the scale)
    # verification of every pose (egoloc.geometry.sfm.verify): a pose refused is flagged, and
    # the stages do not answer from it
    verify: bool = True
    verify_min_points: int = 30
    verify_min_cells: int = 3  # of the 4x4 grid over the image
    verify_error_ratio: float = 2.0  # times the median of its model's mean reprojection errors
    verify_error_floor: float = 0.5  # pixels: a mean error below this is never refused
    # run
    num_threads: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        require_one_of("SfMConfig", "camera_model", tuple(MODELS), self.camera_model)
        require_one_of("SfMConfig", "matching", ("sequential", "unordered"), self.matching)
        if self.mapper not in ("incremental", "global", None):
            raise InputError(
                "SfMConfig", "mapper", '"incremental", "global" or null (by length)', self.mapper
            )
        if self.map_every is not None and self.map_every < 1:
            raise InputError(
                "SfMConfig", "map_every", "a positive integer or null (by length)", self.map_every
            )
        if self.map_frames < 1:
            raise InputError("SfMConfig", "map_frames", "a positive integer", self.map_frames)
        if (self.map_every or 1) > 1 and self.vocab_tree_path:
            raise InputError(
                "SfMConfig", "map_every", "1 with loop detection (vocab_tree_path)", self.map_every
            )
        if self.map_neighbors < 1:
            raise InputError("SfMConfig", "map_neighbors", "a positive integer", self.map_neighbors)
        if self.camera_group_tolerance < 0:
            raise InputError("SfMConfig", "camera_group_tolerance", "a fraction of at least 0",
                             self.camera_group_tolerance)  # fmt: skip
        if self.reg_min_renderings < 3:
            raise InputError(
                "SfMConfig",
                "reg_min_renderings",
                "at least 3 (a Sim3 needs three)",
                self.reg_min_renderings,
            )

    def for_clip(self, frames: int) -> SfMConfig:
        """These settings with the ones left to the clip's length (``None``) decided: a clip
        of up to ``map_frames`` frames is mapped whole (``map_every`` 1) by the incremental
        mapper with SIFT from the doubled image (``first_octave`` -1, COLMAP's); a longer one
        is mapped on one frame in ``ceil(frames / map_frames)`` by the global mapper, the rest
        localised, with SIFT from the full-size image (``first_octave`` 0), so its cost grows
        about as the clip does (``map_every`` 1, ``first_octave`` -1 and the incremental mapper
        throughout are the paper's way, whatever the length)."""
        long = frames > self.map_frames
        return dataclasses.replace(
            self,
            map_every=self.map_every or (-(-frames // self.map_frames) if long else 1),
            first_octave=(0 if long else -1) if self.first_octave is None else self.first_octave,
            mapper=self.mapper or ("global" if long else "incremental"),
        )

    @property
    def threads(self) -> int:
        """The threads pycolmap is given: ``num_threads``, at least one."""
        return max(1, int(self.num_threads))

    def fingerprint(self, *inputs: Any, step: str | None = None) -> str:
        """The settings hash a cached result made with these settings carries.

        Args:
            *inputs: what else the result depends on (frames, intrinsics, renderings), in a
                form :func:`egoloc.utils.io.settings_hash` takes.
            step: ``"features"`` or ``"mapping"``: only the settings that step of
                :func:`egoloc.geometry.sfm.reconstruction.reconstruct` depends on; ``None``:
                every setting.

        Returns:
            A short hex string.
        """
        settings = dataclasses.asdict(self)
        if step is None:
            names = tuple(name for name in settings if name not in _SPEED_ONLY)
        else:
            names = _STEP_SETTINGS[step]
        if not self.camera_per_image:
            names = tuple(name for name in names if name not in _PER_IMAGE)
        return settings_hash({name: settings[name] for name in names}, *inputs)
