"""``egoloc locate``: where did I last see this object, in my own video?

Given a video (any common container) and a photo of an object, it answers the VQ3D question
for the video's last frame (or the frame ``--at`` names): when the object was last seen, the
3D vector from the query frame's camera to it, that vector in words, and a confidence; and it
writes a report (:mod:`egoloc.report.locate`). Its modules, by job:

* :mod:`~egoloc.locate.config`: the settings (:class:`~egoloc.locate.config.LocateConfig`).
* :mod:`~egoloc.locate.inputs`: the video, the query moment, the photo and the intrinsics,
  read and checked.
* :mod:`~egoloc.locate.run`: the chain of stages (:func:`~egoloc.locate.run.locate`).
* :mod:`~egoloc.locate.answer`: the answer, its words, confidence and provenance, and the exit
  codes.
* :mod:`~egoloc.locate.command`: the command line (a typed ``main`` under jsonargparse).
"""
