"""Ego4D Visual Queries files: typed records, loaders and writers, one module per format.

The files (``shared/docs/FORMATS.md`` describes them; the real files win where they differ):

* :mod:`~egoloc.data.ego4d.vq2d`: VQ2D annotations (``vq_*.json``);
* :mod:`~egoloc.data.ego4d.vq3d`: VQ3D annotations and templates (``vq3d_*.json``);
* :mod:`~egoloc.data.ego4d.mapping`: the VQ3D-to-VQ2D query mapping;
* :mod:`~egoloc.data.ego4d.predictions`: submissions (a VQ3D template with predictions);
* :mod:`~egoloc.data.ego4d.intrinsics`: per-scan fisheye intrinsics;
* :mod:`~egoloc.data.ego4d.renderings`: reference-rendering lists of a scan;

with the records and the ``videos`` nesting they share in :mod:`~egoloc.data.ego4d.records`
and the checked field reads in :mod:`~egoloc.data.ego4d.fields`.

Conventions (this package owns them):

* A query is identified by a :class:`~egoloc.data.ego4d.records.QueryKey`
  ``(clip_uid, annotation_index, qset_id)``: ``annotation_index`` is the index in the clip's
  ``annotations`` list *including* the empty ``{}`` placeholders of VQ3D files, ``qset_id`` the
  query-set key (``"1"``, ``"2"``, ...). Clip uids are unique within a file.
* Image boxes become :class:`~egoloc.data.ego4d.records.FrameBox` ``x1, y1, x2, y2`` (float
  pixels of the original frame) at the loader; ``FrameBox.to_ego4d`` converts back to Ego4D's
  ``x, y, width, height`` (top-left corner and size).
* 3D boxes (:class:`~egoloc.data.ego4d.vq3d.Box3D`) stay in the scan's annotation frame, as in
  the files; ``Box3D.center_scan`` is the centre in the scan frame
  (:func:`egoloc.geometry.pose.annotation_to_scan`).
* A VQ3D query set that carries none of ``object_title``, ``3d_annotation_1``,
  ``3d_annotation_2`` is unannotated (the test template's ``{}``): its boxes are ``None``. One
  that carries any of them must carry both boxes.
* Predictions are written into, and read from, the query sets of a VQ3D file under the keys in
  :data:`~egoloc.data.ego4d.predictions.PREDICTION_KEYS`; nothing else of the file is touched.
* Every bad input raises :class:`egoloc.errors.InputError` naming the file and the field path,
  e.g. ``videos[3].clips[0].annotations[2].query_sets['1'].visual_crop``.
"""
