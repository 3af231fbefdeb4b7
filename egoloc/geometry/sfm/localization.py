"""Localisation of images against a clip's map: the frames the mapper left out
(:func:`localize_unregistered`) and, for the registration, the scan's reference renderings
(:func:`localize_images`).

An image's matches to posed frames give its 2D-3D correspondences: keypoints of posed frames
that see map points (:func:`correspondences_2d3d`), plus keypoints seen by two or more posed
frames, triangulated from their poses (:func:`triangulated_correspondences`); its pose is
estimated and refined by pycolmap (LO-RANSAC, then non-linear refinement,
:func:`estimate_pose`).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
from tqdm import tqdm

from egoloc.geometry.camera import Camera
from egoloc.geometry.localize import triangulate_many
from egoloc.geometry.pose import pose_from_colmap
from egoloc.geometry.sfm.config import SfMConfig, SfMFailure
from egoloc.geometry.sfm.database import colmap_quiet, frame_images, open_database
from egoloc.geometry.sfm.matching import match_pairs, match_to_keyframes
from egoloc.geometry.sfm.record import ClipPoses, PosedFrame, posed_frames, replace_frames

log = logging.getLogger("egoloc.sfm")


@dataclass
class Localization:
    """A pose estimated for one image against the map.

    Attributes:
        T_world_cam: shape ``(4, 4)``.
        model_id: the model whose points it was posed against.
        keypoints: inlier keypoint indices of the image, shape ``(M,)``.
        pixels: their pixels, shape ``(M, 2)``.
        points: the world points they see, shape ``(M, 3)``.
        point_ids: indices of those points in the map, -1 for points triangulated for this
            image (not in the map yet), shape ``(M,)``.
        num_correspondences: 2D-3D correspondences tried.
        camera: the intrinsics used (refined when the focal length was estimated).
    """

    T_world_cam: np.ndarray
    model_id: int
    keypoints: np.ndarray
    pixels: np.ndarray
    points: np.ndarray
    point_ids: np.ndarray
    num_correspondences: int
    camera: Camera

    @property
    def inlier_ratio(self) -> float:
        """Inliers over correspondences tried."""
        return len(self.point_ids) / max(self.num_correspondences, 1)


@dataclass(frozen=True)
class Reference:
    """A posed image of the map, as a reference for localising others.

    Attributes:
        T_world_cam: its pose, shape ``(4, 4)``.
        keypoints: its keypoints that see map points, shape ``(M,)``.
        point_ids: the points they see, shape ``(M,)``.
    """

    T_world_cam: np.ndarray
    keypoints: np.ndarray
    point_ids: np.ndarray


def map_references(poses: ClipPoses, frame_ids: dict[int, int]) -> dict[int, dict[int, Reference]]:
    """The posed frames of every model as references, by model id then database image id."""
    refs: dict[int, dict[int, Reference]] = {}
    for i, fn in enumerate(poses.frame_numbers):
        if poses.source[i] == "none" or int(fn) not in frame_ids:
            continue
        sl = slice(poses.obs_offsets[i], poses.obs_offsets[i + 1])
        refs.setdefault(int(poses.model_id[i]), {})[frame_ids[int(fn)]] = Reference(
            poses.T_world_cam[i], poses.obs_keypoints[sl], poses.obs_point_ids[sl]
        )
    return refs


def pair_matches(db: pycolmap.Database, image_id: int, ref_id: int) -> np.ndarray:
    """Keypoint index pairs ``(M, 2)`` (image, reference): the verified inliers when the pair
    passed geometric verification, else the raw descriptor matches (empty if unmatched)."""
    geometry = db.read_two_view_geometry(image_id, ref_id)
    if geometry.config not in (
        pycolmap.TwoViewGeometryConfiguration.UNDEFINED,
        pycolmap.TwoViewGeometryConfiguration.DEGENERATE,
    ):
        inliers = np.asarray(geometry.inlier_matches)
        if len(inliers):
            return inliers.reshape(-1, 2).astype(np.int64)
    if not db.exists_matches(image_id, ref_id):
        return np.zeros((0, 2), dtype=np.int64)
    return np.asarray(db.read_matches(image_id, ref_id)).reshape(-1, 2).astype(np.int64)


def correspondences_2d3d(
    matches: dict[int, np.ndarray], refs: dict[int, Reference]
) -> tuple[np.ndarray, np.ndarray]:
    """2D-3D correspondences of an image through its matches to posed reference images.

    Args:
        matches: keypoint index pairs ``(M, 2)`` (image, reference) per reference image id.
        refs: the references (their keypoints that see map points).

    Returns:
        ``(keypoint indices (K,), point ids (K,))``, unique pairs.
    """
    kps, pids = [], []
    for ref_id, m in matches.items():
        ref = refs.get(ref_id)
        if ref is None or not len(ref.keypoints) or not len(m):
            continue
        lookup = np.full(int(max(ref.keypoints.max(), m[:, 1].max())) + 1, -1, dtype=np.int64)
        lookup[ref.keypoints] = ref.point_ids
        pid = lookup[m[:, 1]]
        keep = pid >= 0
        kps.append(m[keep, 0])
        pids.append(pid[keep])
    if not kps:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    pairs = np.unique(np.stack([np.concatenate(kps), np.concatenate(pids)], axis=1), axis=0)
    return pairs[:, 0], pairs[:, 1]


def triangulated_correspondences(
    matches: dict[int, np.ndarray],
    refs: dict[int, Reference],
    ref_keypoints: dict[int, np.ndarray],
    skip: np.ndarray,
    camera: Camera,
    conf: SfMConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """New 2D-3D correspondences of an image: its keypoints matched in two or more posed
    references, triangulated from those references' known poses.

    This recovers images whose overlap with the map lies in keypoints the mapper never
    triangulated (fast turns: a frame shares little with each neighbour, but its neighbours
    on either side share that little with each other through it).

    Args:
        matches: keypoint index pairs ``(M, 2)`` (image, reference) per reference image id.
        refs: the references (their poses).
        ref_keypoints: pixels of every keypoint of each reference, ``(N, 2)`` per image id,
            as ``camera`` would see them (a reference with intrinsics of its own is seen
            through ``camera`` by :func:`localize_images`).
        skip: keypoints of the image that already have a correspondence, shape ``(S,)``.
        camera: the references' intrinsics.
        conf: ``loc_min_tri_angle`` (degrees) and ``loc_tri_max_error`` (pixels).

    Returns:
        ``(keypoint indices (K,), world points (K, 3))``.
    """
    views: dict[int, list[tuple[int, int]]] = {}
    skipped = set(np.asarray(skip).tolist())
    for ref_id, m in matches.items():
        if ref_id not in refs:
            continue
        for k, r in m:
            if int(k) not in skipped:
                views.setdefault(int(k), []).append((ref_id, int(r)))
    by_count: dict[int, list[int]] = {}  # keypoints by their number of views: one batch each
    for k, seen in views.items():
        if len(seen) >= 2:
            by_count.setdefault(len(seen), []).append(k)
    kps, points = [np.zeros(0, dtype=np.int64)], [np.zeros((0, 3))]
    for keys in by_count.values():
        pixels = np.array([[ref_keypoints[ref_id][r] for ref_id, r in views[k]] for k in keys])
        T = np.array([[refs[ref_id].T_world_cam for ref_id, _ in views[k]] for k in keys])
        result = triangulate_many(pixels, camera, T, min_parallax_deg=conf.loc_min_tri_angle)
        good = result.ok & np.all(result.errors < conf.loc_tri_max_error, axis=1)
        kps.append(np.array(keys, dtype=np.int64)[good])
        points.append(result.points[good])
    return np.concatenate(kps), np.concatenate(points)


def estimate_pose(
    pixels: np.ndarray,
    points: np.ndarray,
    camera: Camera,
    conf: SfMConfig,
    estimate_focal: bool = False,
) -> tuple[np.ndarray, np.ndarray, Camera] | None:
    """Absolute pose from 2D-3D correspondences (pycolmap's LO-RANSAC and refinement).

    Args:
        pixels: shape ``(K, 2)``.
        points: world points, shape ``(K, 3)``.
        camera: the intrinsics (its focal length a guess when ``estimate_focal``).
        estimate_focal: estimate and refine the focal length too.

    Returns:
        ``(T_world_cam (4, 4), inlier mask (K,), camera)`` or ``None`` when no pose was found.
    """
    if len(pixels) < 4:
        return None
    cam = camera.to_colmap()
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.estimate_focal_length = estimate_focal
    est.ransac.max_error = conf.loc_max_error
    est.ransac.min_inlier_ratio = conf.loc_min_inlier_ratio
    est.ransac.random_seed = conf.seed
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = estimate_focal
    with colmap_quiet():
        result = pycolmap.estimate_and_refine_absolute_pose(
            np.ascontiguousarray(pixels, dtype=np.float64),
            np.ascontiguousarray(points, dtype=np.float64),
            cam,
            est,
            ref,
        )
    if result is None:
        return None
    mask = np.asarray(result["inlier_mask"], dtype=bool).reshape(-1)
    used = Camera.from_colmap(cam) if estimate_focal else camera
    return pose_from_colmap(result["cam_from_world"]), mask, used


def localize_images(
    db_path: Path,
    image_ids: Sequence[int],
    poses: ClipPoses,
    frame_ids: dict[int, int],
    camera: Camera,
    conf: SfMConfig,
    estimate_focal: bool = False,
    desc: str = "localising",
    model_ids: Sequence[int] | None = None,
    refused: dict[int, str] | None = None,
) -> dict[int, Localization]:
    """Pose images against the map of ``poses`` through their matches to its posed frames.

    For each model, the image's matches to that model's frames give 2D-3D correspondences
    (:func:`correspondences_2d3d`, plus :func:`triangulated_correspondences` for keypoints
    matched in several posed frames but seeing no map point); the model with the most is
    used. Poses with fewer than ``conf.loc_min_inliers`` inliers or an inlier ratio under
    ``conf.loc_min_inlier_ratio`` are rejected.

    Args:
        db_path: the database holding the images' features and their matches.
        image_ids: database ids of the images to pose.
        poses: the map (posed frames with their observations, points, intrinsics).
        frame_ids: database image id of every clip frame.
        camera: the images' intrinsics (a guess when ``estimate_focal``); references with
            intrinsics of their own (``ClipPoses.frame_cameras``) are seen through those.
        estimate_focal: estimate the focal length (images of unknown intrinsics).
        model_ids: the models to try (default: all).
        refused: filled with why each image not posed was refused, in words, by image id.

    Returns:
        The poses found, by image id.

    Raises:
        SfMFailure: when the map has no intrinsics.
    """
    refs_by_model = map_references(poses, frame_ids)
    if model_ids is not None:
        refs_by_model = {m: refs for m, refs in refs_by_model.items() if m in set(model_ids)}
    map_camera = poses.camera
    if map_camera is None:
        raise SfMFailure("cannot localise against a map without intrinsics")
    id_to_frame = {image_id: fn for fn, image_id in frame_ids.items()}
    ref_keypoints: dict[int, np.ndarray] = {}  # in map_camera's pixels
    found: dict[int, Localization] = {}
    why = refused if refused is not None else {}
    with open_database(db_path) as db:
        for image_id in tqdm(list(image_ids), desc=desc, unit="image", leave=False):
            image_id = int(image_id)
            keypoints = np.asarray(db.read_keypoints(image_id))
            if not len(keypoints):
                why[image_id] = "no SIFT keypoints (a blank or fully blurred image)"
                continue
            best = None
            for model_id, refs in refs_by_model.items():
                matches = {
                    r: pair_matches(db, image_id, r) for r in refs if db.exists_matches(image_id, r)
                }
                matches = {r: m for r, m in matches.items() if len(m)}
                kp, pid = correspondences_2d3d(matches, refs)
                for r in matches:
                    if r not in ref_keypoints:
                        pixels = np.asarray(db.read_keypoints(r))[:, :2].astype(np.float64)
                        own = poses.frame_cameras.get(id_to_frame.get(r, -1))
                        if own is not None:  # the same rays through the map's camera
                            pixels = map_camera.project(own.unproject(pixels))
                        ref_keypoints[r] = pixels
                kp_new, xyz_new = triangulated_correspondences(
                    matches, refs, ref_keypoints, kp, map_camera, conf
                )
                candidate = (
                    model_id,
                    np.concatenate([kp, kp_new]),
                    np.concatenate([poses.points3d[pid], xyz_new]),
                    np.concatenate([pid, np.full(len(kp_new), -1, dtype=np.int64)]),
                )
                if best is None or len(candidate[1]) > len(best[1]):
                    best = candidate
            if best is None or len(best[1]) < conf.loc_min_inliers:
                n = 0 if best is None else len(best[1])
                why[image_id] = (
                    f"{n} matches to map points, fewer than {conf.loc_min_inliers} "
                    f"(loc_min_inliers): its matched posed frames see little of what it sees"
                )
                continue
            model_id, kp, xyz, pid = best
            estimate = estimate_pose(keypoints[kp, :2], xyz, camera, conf, estimate_focal)
            if estimate is None:
                why[image_id] = f"no pose agrees with its {len(kp)} matches to map points"
                continue
            T, mask, used = estimate
            loc = Localization(
                T,
                model_id,
                kp[mask],
                keypoints[kp[mask], :2].astype(np.float64),
                xyz[mask],
                pid[mask],
                len(kp),
                used,
            )
            if (
                len(loc.point_ids) >= conf.loc_min_inliers
                and loc.inlier_ratio >= conf.loc_min_inlier_ratio
            ):
                found[image_id] = loc
                why.pop(image_id, None)
            else:
                why[image_id] = (
                    f"its best pose has {len(loc.point_ids)} inliers of {len(kp)} matches "
                    f"(needs {conf.loc_min_inliers} and a ratio of {conf.loc_min_inlier_ratio})"
                )
    return found


def _neighbour_pairs(
    targets: Sequence[int], posed: Sequence[int], names: dict[int, str], k: int
) -> list[tuple[str, str]]:
    """Pairs of each target frame with its ``k`` nearest posed frames (by frame number)."""
    posed_arr = np.array(sorted(posed), dtype=np.int64)
    pairs: list[tuple[str, str]] = []
    for t in targets:
        order = np.argsort(np.abs(posed_arr - t), kind="stable")[:k]
        pairs.extend((names[t], names[int(p)]) for p in posed_arr[order])
    return pairs


def localize_unregistered(
    poses: ClipPoses, db_path: Path, conf: SfMConfig, matched_frames: Collection[int] = ()
) -> tuple[ClipPoses, dict[str, Any]]:
    """Pose the frames the mapper left without a pose.

    In each of ``conf.loc_rounds`` rounds, every unposed frame is matched to its
    ``conf.loc_neighbors`` nearest posed frames (again, with guided matching, when
    ``conf.loc_guided_matching``; pairs of an earlier round are not matched again) and, the
    first time it is matched so, to keyframes of the whole clip (``conf.loc_keyframes``:
    :func:`~egoloc.geometry.sfm.matching.match_to_keyframes`), then localised
    (:func:`localize_images`); the points triangulated for a localised frame join the map,
    and frames posed in a round serve as references in the next.

    Args:
        matched_frames: frames already matched with their nearest map frames (those left out
            of a map of every ``map_every``-th frame): the first round localises them with
            those matches only, and they are matched as above only if it fails.

    Returns:
        ``(poses, report)``: the new poses (source ``"localized"``); the report's
        ``"rounds"`` (counts per round) and ``"unposed"`` (each frame left without a pose, by
        frame number, with why it could not be localised, in words).
    """
    camera = poses.camera
    if camera is None:
        raise SfMFailure("cannot localise frames without intrinsics")
    own_cameras = bool(poses.frame_cameras)  # a camera each: a new frame's focal length too
    images = frame_images(db_path)
    ids = {fn: image_id for fn, (image_id, _) in images.items()}
    names = {fn: name for fn, (_, name) in images.items()}
    id_to_frame = {v: k for k, v in ids.items()}
    report: dict[str, Any] = {"rounds": []}
    current = poses
    matched: set[tuple[str, str]] = set()
    searched: set[int] = set()  # frames matched to the keyframes of the whole clip
    why: dict[int, str] = {}  # why each frame was last refused
    for r in range(conf.loc_rounds):
        targets = [int(fn) for fn in current.frame_numbers[~current.posed] if int(fn) in ids]
        posed = [int(fn) for fn in current.frame_numbers[current.posed]]
        if not targets or not posed:
            break
        fresh = [t for t in targets if r > 0 or t not in matched_frames]
        pairs = [
            p for p in _neighbour_pairs(fresh, posed, names, conf.loc_neighbors) if p not in matched
        ]
        match_pairs(db_path, pairs, conf, guided=conf.loc_guided_matching)
        matched.update(pairs)
        unsearched = sorted(set(fresh) - searched)
        if conf.loc_keyframes and unsearched:
            match_to_keyframes(db_path, [names[t] for t in unsearched], current, conf)
            searched.update(unsearched)
        refused: dict[int, str] = {}
        found = localize_images(
            db_path,
            [ids[t] for t in targets],
            current,
            ids,
            camera,
            conf,
            estimate_focal=own_cameras,
            desc=f"localising (round {r + 1})",
            refused=refused,
        )
        why |= {id_to_frame[i]: reason for i, reason in refused.items()}
        records = posed_frames(current)
        points, point_model = [current.points3d], [current.point_model_id]
        n_points, n_new = len(current.points3d), 0
        for image_id, loc in found.items():
            new = loc.point_ids < 0
            point_ids = loc.point_ids.copy()
            point_ids[new] = n_points + np.arange(int(new.sum()))
            n_points += int(new.sum())
            n_new += int(new.sum())
            points.append(loc.points[new])
            point_model.append(np.full(int(new.sum()), loc.model_id, dtype=np.int64))
            records[id_to_frame[image_id]] = PosedFrame(
                loc.T_world_cam,
                "localized",
                loc.model_id,
                loc.keypoints,
                loc.pixels,
                point_ids,
                loc.inlier_ratio,
                loc.camera if own_cameras else None,
            )
        current = replace_frames(
            dataclasses.replace(
                current,
                points3d=np.concatenate(points),
                point_model_id=np.concatenate(point_model),
            ),
            records,
        )
        report["rounds"].append(
            {
                "targets": len(targets),
                "new_pairs": len(pairs),
                "localized": len(found),
                "new_points": n_new,
            }
        )
        log.info(
            "localisation round %d: %d of %d unposed frames posed", r + 1, len(found), len(targets)
        )
        if not found:
            break
    report["unposed"] = {
        str(fn): why.get(fn, "no SIFT features in the database" if fn not in ids else
                         "no posed frame to localise it against")
        for fn in (int(f) for f in current.frame_numbers[~current.posed])
    }  # fmt: skip
    return current, report
