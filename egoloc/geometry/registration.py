"""Registration of a clip's reconstruction to the scan frame through reference renderings.

A scan comes with renderings of known camera centres (``name X Y Z`` lines, scan frame,
metres; :func:`egoloc.data.ego4d.renderings.load_renderings`). Each rendering is matched to
the clip's posed frames (:func:`egoloc.geometry.sfm.matching.match_to_keyframes`) and localised
in each model of the reconstruction like an unregistered frame
(:func:`egoloc.geometry.sfm.localization.localize_images`: its matches to posed frames give
2D-3D correspondences; the focal length is estimated when the renderings' intrinsics are
unknown). A robust Sim3 from the localised centres to the given ones (RANSAC,
``SfMConfig.reg_max_error`` metres) then maps poses and points to the scan frame; the residual
is the RMS distance over its inliers. A model localising fewer than
``SfMConfig.reg_min_renderings`` renderings has no Sim3 of its own; it joins the registered
map through the renderings localised both in it and in a registered model, whose whole poses
(orientation too) fix a Sim3 from two of them (:func:`join_registration`). A model that neither
registers nor joins is not registered: when no model is, the clip's registration fails (its
poses stay in reconstruction units, ``failure`` says why); when another model is, its frames
lose their poses (they are in no common frame). They, and after a join the frames still
unposed, are localised again in the registered map like any unposed frame
(:func:`relocalize_in_registered_map`); those that cannot be are listed with why in
``report["localization"]["unposed"]``.

Rendering images appear in the clip's database as ``renderings/<name>``.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from egoloc.geometry.camera import Camera
from egoloc.geometry.sfm.config import SfMConfig
from egoloc.geometry.sfm.database import (
    frame_images,
    image_ids_by_name,
    image_size,
    link_images,
    open_database,
    writing_database,
)
from egoloc.geometry.sfm.features import extract_features
from egoloc.geometry.sfm.localization import (
    Localization,
    localize_images,
    localize_unregistered,
)
from egoloc.geometry.sfm.matching import match_to_keyframes
from egoloc.geometry.sfm.record import ClipPoses
from egoloc.geometry.sim3 import Sim3, estimate_sim3_from_poses, estimate_sim3_ransac

log = logging.getLogger("egoloc.registration")

RENDERINGS_FOLDER = "renderings"


@dataclass(frozen=True)
class ReferenceRenderings:
    """Reference renderings of a scan.

    Attributes:
        images_dir: the folder of the rendering images.
        centres: ``(image name, camera centre (3,))`` in the scan frame, metres (a list as
            :func:`egoloc.data.ego4d.renderings.load_renderings` reads it).
        camera: the renderings' intrinsics, if known (else their focal length is estimated).
    """

    images_dir: Path
    centres: tuple[tuple[str, np.ndarray], ...]
    camera: Camera | None = None

    def fingerprint(self) -> list[Any]:
        """What the registration depends on, for settings hashes."""
        return [
            str(self.images_dir),
            [(name, np.asarray(c).tolist()) for name, c in self.centres],
            None if self.camera is None else self.camera.to_dict(),
        ]


@dataclass(frozen=True)
class Registration:
    """The outcome of registering one model of a clip.

    Attributes:
        model_id: the model.
        sim3: reconstruction to scan frame, ``None`` when it failed.
        residual: RMS centre distance over the inliers, metres.
        names: the renderings localised against this model.
        errors: their centre errors after the Sim3, metres, shape ``(R,)``.
        inliers: which of them the Sim3 fits, shape ``(R,)``.
        failure: why it failed, in words.
        joined_to: the registered model it was joined to through shared renderings (then
            ``names`` are those renderings), ``None`` when registered by its own.
    """

    model_id: int
    sim3: Sim3 | None
    residual: float | None
    names: list[str]
    errors: np.ndarray
    inliers: np.ndarray
    failure: str | None = None
    joined_to: int | None = None


def _rendering_items(renderings: ReferenceRenderings) -> tuple[list[tuple[str, Path]], int]:
    """``(database name, path)`` of the renderings whose image exists, and the count missing."""
    items, missing = [], 0
    for name, _ in renderings.centres:
        path = renderings.images_dir / name
        if path.is_file():
            items.append((f"{RENDERINGS_FOLDER}/{name}", path))
        else:
            missing += 1
    if missing:
        log.warning(
            "%d of %d rendering images are missing in %s",
            missing,
            len(renderings.centres),
            renderings.images_dir,
        )
    return items, missing


def _rendering_camera(renderings: ReferenceRenderings, first: Path) -> Camera:
    """The renderings' intrinsics, or a pinhole guess (focal length = the longer side) that the
    localisation replaces by an estimate."""
    if renderings.camera is not None:
        return renderings.camera
    width, height = image_size(first)
    return Camera(
        "SIMPLE_PINHOLE",
        width,
        height,
        np.array([float(max(width, height)), width / 2.0, height / 2.0]),
    )


def estimate_registration(
    model_id: int,
    names: Sequence[str],
    centres_reconstruction: np.ndarray,
    centres_scan: np.ndarray,
    conf: SfMConfig,
) -> Registration:
    """Robust Sim3 from rendering centres in a model to their scan-frame positions.

    Args:
        model_id: the model the centres are in.
        names: the renderings.
        centres_reconstruction: their localised centres, shape ``(R, 3)``.
        centres_scan: their given centres, shape ``(R, 3)``, metres.
        conf: ``reg_min_renderings`` (fewest inliers) and ``reg_max_error`` (metres).

    Returns:
        The registration; ``sim3`` is ``None`` (and ``failure`` says why) when fewer than
        ``reg_min_renderings`` renderings agree on one Sim3.
    """
    names = list(names)
    n = len(names)
    src = np.asarray(centres_reconstruction, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(centres_scan, dtype=np.float64).reshape(-1, 3)

    def failed(why: str) -> Registration:
        return Registration(
            model_id, None, None, names, np.full(n, np.nan), np.zeros(n, dtype=bool), why
        )

    if n < conf.reg_min_renderings:
        return failed(
            f"{n} renderings localised in model {model_id}, {conf.reg_min_renderings} needed"
        )
    try:
        sim3, inliers, errors = estimate_sim3_ransac(
            src,
            dst,
            threshold=conf.reg_max_error,
            min_inliers=conf.reg_min_renderings,
            seed=conf.seed,
        )
    except ValueError as e:
        return failed(f"no Sim3 from the {n} renderings localised in model {model_id}: {e}")
    residual = float(np.sqrt(np.mean(errors[inliers] ** 2)))
    return Registration(model_id, sim3, residual, names, errors, inliers)


def join_registration(
    failed: Registration,
    own: dict[str, np.ndarray],
    registered: Sequence[tuple[Registration, dict[str, np.ndarray]]],
    conf: SfMConfig,
) -> Registration:
    """Join a model that did not register to the scan frame through renderings localised both
    in it and in a registered model.

    Each shared rendering (one the registered model's Sim3 fits) is posed in both worlds,
    orientation included, so two of them fix the Sim3
    (:func:`~egoloc.geometry.sim3.estimate_sim3_from_poses`) where the centres alone need
    ``reg_min_renderings``. Every shared rendering must agree with it: its centre within
    ``conf.reg_max_error`` metres and its orientation within ``conf.reg_join_max_angle``
    degrees; and their centres must spread at least ``conf.reg_join_min_baseline`` metres (the
    scale rests on that spread).

    Args:
        failed: the model's registration that found no Sim3.
        own: ``name -> T_world_cam (4, 4)`` of the renderings localised in that model.
        registered: each registered model's registration, with its renderings' poses (its
            own world).
        conf: the thresholds above.

    Returns:
        The joined registration (``joined_to`` set), or ``failed`` with the reason the join
        was refused added to its ``failure``.
    """
    for reg, theirs in registered:
        trusted = {n for n, inlier in zip(reg.names, reg.inliers, strict=True) if inlier}
        shared = sorted(set(own) & set(theirs) & trusted)
        if len(shared) < 2 or reg.sim3 is None:
            continue
        T_scan = reg.sim3.apply_pose(np.array([theirs[n] for n in shared]))
        spread = float(np.max(np.linalg.norm(T_scan[:, :3, 3] - T_scan[:1, :3, 3], axis=1)))
        refusal = None
        if spread < conf.reg_join_min_baseline:
            refusal = f"their centres lie {spread:.2f} m apart (reg_join_min_baseline)"
        else:
            try:
                sim3, centre, angle = estimate_sim3_from_poses(
                    np.array([own[n] for n in shared]), T_scan
                )
            except ValueError as e:  # coincident in this model, though apart in the scan
                refusal = str(e)
            else:
                if np.max(centre) > conf.reg_max_error or np.max(angle) > conf.reg_join_max_angle:
                    refusal = (
                        f"they disagree by up to {np.max(centre):.2f} m and "
                        f"{np.max(angle):.1f} degrees (reg_max_error, reg_join_max_angle)"
                    )
        if refusal is not None:
            why = f"{failed.failure}; not joined to model {reg.model_id} by {len(shared)} "
            return dataclasses.replace(failed, failure=f"{why}shared renderings: {refusal}")
        residual = float(np.sqrt(np.mean(centre**2)))
        inliers = np.ones(len(shared), dtype=bool)
        return Registration(failed.model_id, sim3, residual, shared, centre, inliers,
                            joined_to=reg.model_id)  # fmt: skip
    return failed


def apply_registration(poses: ClipPoses, registrations: Sequence[Registration]) -> ClipPoses:
    """Map the models that registered to the scan frame and unpose the frames of those that
    did not (when at least one did); the clip's ``sim3`` is that of the model with the most
    posed frames among the registered ones. A joined model's frames and points take the id of
    the model it joined: they share its frame now, as the models that
    :func:`~egoloc.geometry.sfm.mapping.merge_models` aligns do.

    Returns:
        The new poses (``units="metres"``), or ``poses`` unchanged when none registered.
    """
    done = [(r, r.sim3) for r in registrations if r.sim3 is not None]
    if not done:
        return poses
    T = poses.T_world_cam.copy()
    pts = poses.points3d.copy()
    model_id, point_model = poses.model_id.copy(), poses.point_model_id.copy()
    keep = np.zeros(len(T), dtype=bool)
    for r, sim3 in done:
        rows = poses.model_id == r.model_id
        T[rows] = sim3.apply_pose(T[rows])
        keep |= rows
        prow = poses.point_model_id == r.model_id
        pts[prow] = sim3.apply(pts[prow])
        if r.joined_to is not None:
            model_id[rows], point_model[prow] = r.joined_to, r.joined_to
    dropped = poses.posed & ~keep
    counts = np.array([np.sum(poses.model_id == r.model_id) for r, _ in done])
    main, main_sim3 = done[int(np.argmax(counts))]
    if dropped.any():
        log.warning(
            "%d posed frames dropped: their model did not register to the scan", int(dropped.sum())
        )
    registered = dataclasses.replace(
        poses,
        T_world_cam=T,
        points3d=pts,
        model_id=model_id,
        point_model_id=point_model,
        sim3=main_sim3,
        sim3_residual=main.residual,
        units="metres",
    )
    return registered.unpose(dropped)


def register(
    poses: ClipPoses,
    renderings: ReferenceRenderings,
    work_dir: str | os.PathLike[str],
    conf: SfMConfig,
) -> ClipPoses:
    """Register a clip's reconstruction to the scan frame with reference renderings.

    Args:
        poses: the clip's poses in reconstruction units
            (:func:`egoloc.geometry.sfm.reconstruction.reconstruct`).
        renderings: the scan's reference renderings.
        work_dir: the clip's SfM folder (its ``database.db`` and ``images/``).
        conf: settings (``reg_*``, features, matching, localisation thresholds).

    Returns:
        Poses in the scan frame (metres) when registered; otherwise ``poses`` with
        ``failure`` saying why. ``report["registration"]`` lists every rendering's outcome.
    """
    t = time.perf_counter()
    conf = conf.for_clip(len(poses.frame_numbers))  # the clip's features: the same SIFT
    work_dir = Path(work_dir)
    db_path = work_dir / "database.db"
    items, missing = _rendering_items(renderings)
    report: dict[str, Any] = {"renderings": len(renderings.centres), "images_missing": missing}
    centres = {
        f"{RENDERINGS_FOLDER}/{name}": np.asarray(c, dtype=np.float64)
        for name, c in renderings.centres
    }
    if not poses.posed.any() or not items:
        failure = "no rendering images" if not items else "no posed frames"
        return _failed(poses, f"registration failed: {failure}", report, t)
    names = link_images(items, work_dir / "images")
    camera = _rendering_camera(renderings, items[0][1])
    with open_database(db_path) as db:
        have = {im.name for im in db.read_all_images() if db.exists_keypoints(im.image_id)}
    todo = [n for n in names if n not in have]
    # reading rewrites the file too (SQLite folds its write-ahead log back in), so the reads
    # are inside the block that seals it again
    with writing_database(db_path):
        if todo:
            extract_features(
                db_path,
                work_dir / "images",
                todo,
                camera,
                conf,
                prior_focal=renderings.camera is not None,
            )
        match_to_keyframes(db_path, names, poses, conf)
        ids = image_ids_by_name(db_path)
        frames = {fn: image_id for fn, (image_id, _) in frame_images(db_path).items()}
        by_id = {ids[n]: n for n in names}
        registrations: list[Registration] = []
        localized: set[int] = set()
        posed_in: list[dict[str, np.ndarray]] = []  # each model's renderings: name -> pose
        for model in np.unique(poses.model_id[poses.model_id >= 0]):
            found: dict[int, Localization] = localize_images(
                db_path,
                [ids[n] for n in names],
                poses,
                frames,
                camera,
                conf,
                estimate_focal=renderings.camera is None,
                desc=f"localising renderings (model {model})",
                model_ids=[int(model)],
            )
            localized.update(found)
            posed_in.append({by_id[i]: loc.T_world_cam for i, loc in found.items()})
            registrations.append(
                estimate_registration(
                    int(model),
                    [by_id[i] for i in found],
                    np.array([loc.T_world_cam[:3, 3] for loc in found.values()]).reshape(-1, 3),
                    np.array([centres[by_id[i]] for i in found]).reshape(-1, 3),
                    conf,
                )
            )
    if conf.reg_join:
        done = [
            (r, own) for r, own in zip(registrations, posed_in, strict=True) if r.sim3 is not None
        ]
        registrations = [
            r if r.sim3 is not None else join_registration(r, own, done, conf)
            for r, own in zip(registrations, posed_in, strict=True)
        ]
    report["localized"] = len(localized)
    report["models"] = [
        {
            "model_id": r.model_id,
            "registered": r.sim3 is not None,
            "joined_to": r.joined_to,
            "residual": r.residual,
            "scale": None if r.sim3 is None else r.sim3.scale,
            "renderings": [
                {
                    "name": n.split("/", 1)[1],
                    "error": None if not np.isfinite(e) else float(e),
                    "inlier": bool(i),
                }
                for n, e, i in zip(r.names, r.errors, r.inliers, strict=True)
            ],
            "failure": r.failure,
        }
        for r in registrations
    ]
    if not any(r.sim3 is not None for r in registrations):
        reasons = "; ".join(r.failure or "" for r in registrations)
        return _failed(
            poses,
            f"registration failed: {len(localized)} of {len(names)} renderings localised "
            f"({reasons})",
            report,
            t,
        )
    out = apply_registration(poses, registrations)
    dropped = poses.posed & ~out.posed
    joined = any(r.joined_to is not None for r in registrations)
    if conf.localize and (dropped.any() or (joined and not out.posed.all())):
        out = relocalize_in_registered_map(out, poses.frame_numbers[dropped], db_path, conf)
    assert out.sim3 is not None  # a model registered
    log.info(
        "registered: %d renderings localised, residual %.3f m, scale %.4f",
        len(localized),
        out.sim3_residual,
        out.sim3.scale,
    )
    return dataclasses.replace(
        out,
        report={**out.report, "registration": report},
        timings={**poses.timings, "registration": time.perf_counter() - t},
    )


def relocalize_in_registered_map(
    registered: ClipPoses, dropped: np.ndarray, db_path: Path, conf: SfMConfig
) -> ClipPoses:
    """Localise again, in the registered map, the frames left without a pose: those whose
    model did not register, and those a joined model's frames may now reach.

    Args:
        registered: the poses after :func:`apply_registration` (scan frame).
        dropped: ``(D,)`` frame numbers that lost their pose with their model (may be empty).
        db_path: the clip's database (its matches; new ones are added).
        conf: the localisation settings.

    Returns:
        The poses with those frames (and any other unposed frame the new references reach)
        localised; ``report["localization"]`` gains ``after_registration`` (how many frames
        were dropped, the rounds' counts) and its ``unposed`` says, for every frame still
        without a pose, why (a dropped one first says that its model did not register).
    """
    with writing_database(db_path):  # the new matches are kept for a rerun
        out, again = localize_unregistered(registered, db_path, conf)
    lost = {int(fn) for fn in dropped}
    log.info(
        "%d frames of models that did not register: %d localised in the registered map",
        len(lost),
        len(lost) - sum(int(fn) in lost for fn in again["unposed"]),
    )
    before = registered.report.get("localization") or {}
    localization = {
        **before,
        "after_registration": {"dropped": len(lost), "rounds": again["rounds"]},
        "unposed": {
            fn: (
                f"its model did not register to the scan, and in the registered map: {why}"
                if int(fn) in lost
                else why
            )
            for fn, why in again["unposed"].items()
        },
    }
    return dataclasses.replace(out, report={**registered.report, "localization": localization})


def _failed(poses: ClipPoses, failure: str, report: dict[str, Any], t: float) -> ClipPoses:
    log.error("%s", failure)
    return dataclasses.replace(
        poses,
        failure=failure,
        report={**poses.report, "registration": report},
        timings={**poses.timings, "registration": time.perf_counter() - t},
    )
