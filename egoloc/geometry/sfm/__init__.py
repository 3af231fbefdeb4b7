"""Structure from motion of one clip with pycolmap, one module per job:

* :mod:`~egoloc.geometry.sfm.config`: the settings (``SfMConfig``, with the one fingerprint
  every cache of the pose stage uses) and ``SfMFailure``;
* :mod:`~egoloc.geometry.sfm.record`: the posed-clip record ``ClipPoses`` and its files;
* :mod:`~egoloc.geometry.sfm.database`, :mod:`~egoloc.geometry.sfm.features`,
  :mod:`~egoloc.geometry.sfm.matching`, :mod:`~egoloc.geometry.sfm.mapping`: the COLMAP
  steps;
* :mod:`~egoloc.geometry.sfm.localization`: images posed against the map (frames the mapper
  left out, reference renderings);
* :mod:`~egoloc.geometry.sfm.steps`: the step log that lets a run resume;
* :mod:`~egoloc.geometry.sfm.reconstruction`: ``reconstruct``, the chain of those steps.

Conventions: poses follow :mod:`egoloc.geometry.pose` (``T_world_cam``; COLMAP's
``cam_from_world`` is converted only there); pixel coordinates follow
:mod:`egoloc.geometry.camera` (COLMAP's: the centre of the top-left pixel is ``(0.5, 0.5)``).
"""
