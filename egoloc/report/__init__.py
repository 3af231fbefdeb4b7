"""Reports a person looks at. The pieces are independent so that the VQ3D inference report
(:mod:`~egoloc.report.vq3d`) and the report of ``egoloc locate`` (:mod:`~egoloc.report.locate`)
share them: the top-down map (:mod:`~egoloc.report.figures`), frames with boxes
(:mod:`~egoloc.report.images`), the PLY scene (:mod:`~egoloc.report.ply`) and the HTML page
(:mod:`~egoloc.report.page`); the score-signal plot is :mod:`egoloc.retrieval.plot`'s.
"""
