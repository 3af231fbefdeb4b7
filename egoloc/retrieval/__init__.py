"""VQ2D retrieval: where in a clip was the visual query seen, before its query frame?

- :mod:`egoloc.retrieval.scoring`: one pass over a clip scores every query of that clip
  (``score_clip``), giving per query the top-1 box and score of every searched frame;
- :mod:`egoloc.retrieval.peaks`: the score signal's peaks and the selected response frames
  (``PeakConfig``, ``select_frames``);
- :mod:`egoloc.retrieval.result`: the VQ2D result JSON (``QueryResponse``, ``VQ2DResult``);
- :mod:`egoloc.retrieval.plot`: a plot of a query's score signal.

Submodules are imported on demand: only scoring needs torch.
"""
