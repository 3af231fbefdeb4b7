"""A dataset's annotation files as a VQ3D run reads them, each loaded once
(:func:`load_annotations`): the dataset checks (:func:`egoloc.data.validate.validate_dataset`)
and the pipeline (:meth:`egoloc.pipeline.Dataset.from_manifest`) take the same objects.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from egoloc.data.ego4d.mapping import load_mapping
from egoloc.data.ego4d.records import QueryKey
from egoloc.data.ego4d.vq2d import VQ2DFile, load_vq2d
from egoloc.data.ego4d.vq3d import VQ3DFile, load_vq3d
from egoloc.data.manifest import Manifest


@dataclass(frozen=True)
class Annotations:
    """The loaded files.

    Attributes:
        vq2d: the manifest's VQ2D file.
        vq3d: the VQ3D file to answer (``None``: the manifest names none, a VQ2D dataset).
        vq3d_path: where ``vq3d`` was read.
        mapping: VQ3D query to VQ2D query (``None``: the manifest names no mapping file).
    """

    vq2d: VQ2DFile
    vq3d: VQ3DFile | None
    vq3d_path: Path | None
    mapping: dict[QueryKey, QueryKey] | None


def load_annotations(manifest: Manifest, vq3d: str | os.PathLike[str] | None = None) -> Annotations:
    """Load a dataset's annotation files; ``vq3d`` overrides the manifest's VQ3D file (as
    ``infer.py --vq3d`` does), which is otherwise its annotations, else its template.

    Raises:
        InputError: a file that is missing or malformed (named, with the field).
    """
    target = vq3d or manifest.vq3d or manifest.template
    return Annotations(
        vq2d=load_vq2d(manifest.vq2d),
        vq3d=None if target is None else load_vq3d(target),
        vq3d_path=None if target is None else Path(target),
        mapping=None if manifest.mapping is None else load_mapping(manifest.mapping),
    )
