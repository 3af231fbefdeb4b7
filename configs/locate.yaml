# egoloc locate with its defaults spelled out: the pipeline section as infer.py's, except the
# peaks and the localisation (egoloc.locate.config.default_pipeline).
# egoloc locate --config configs/locate.yaml --video VIDEO --query PHOTO [--out DIR]
max_side: 640   # longest side of the decoded frames (null: as recorded); fast on a CPU
device: cpu
report: true    # index.html, map.png, scene.ply
pipeline:
  sfm:
    camera_model: RADIAL_FISHEYE   # self-calibrated unless --intrinsics gives the camera
    overlap: 10
    mapper: null                   # incremental up to 600 frames; a longer video: global
    localize: true
  peaks:
    median_kernel: 5
    distance: 25
    prominence: 0.2
    strategy: peak_window   # every sighting grown into its window of frames
    score_threshold: 0.5    # the head's decision boundary: a peak below it is no sighting
    window_ratio: 0.5
  consensus:                # the clip decides: where the candidates agree in 3D
    enabled: true           # (off: the per-frame sightings of the peaks above)
  localization:
    method: triangulate     # the box centres of the views, from the poses: no depth needed
    aggregation: weighted
    depth: sfm              # for backproject (the fallback): SfM points inside the box
