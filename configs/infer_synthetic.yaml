# VQ3D inference on a synthetic world with the shipped synthetic model (the defaults, spelled out).
# python infer.py --config configs/infer_synthetic.yaml --data DIR --out OUT
pipeline:
  sfm:
    camera_model: RADIAL_FISHEYE
    overlap: 10
    mapper: null        # incremental up to map_frames frames, global beyond
    abs_pose_min_num_inliers: 15
    init_min_tri_angle: 12.0
    abs_pose_min_inlier_ratio: 0.2
    ba_global_max_num_iterations: 30
    map_frames: 600     # up to 600 frames: every frame mapped, COLMAP's SIFT; a longer clip:
    map_every: null     #   one frame in ceil(frames / 600) mapped (global mapper), the rest
    first_octave: null  #   localised, SIFT from the full-size image
    localize: true
  peaks:
    median_kernel: 5
    distance: 25
    width: 3.0
    prominence: 0.2
    wlen: 50
    rel_height: 0.5
    strategy: peak_window   # every peak and the frames around it scoring >= 0.8 x it
    window_ratio: 0.8
  consensus:            # the clip-level decision (egoloc/stages/consensus.py) replaces the peaks
    enabled: true
    bandwidth: 0.25     # metres: candidates nearer than this are one place
    min_score: 0.2
    relative_sigma: 0.05
    min_frames: 2
    recency: 0.8        # the most recent place supported >= 0.8 x the best wins
    max_gap: 5
    crop_radius: 0.5    # the visual crop's own place recognises the object's cluster
    appearance: 2.0     # a candidate weighs its head score x (colour agreement with the crop)^2
    support_views: 2    # a place is chosen by its best 2 frame scores, not their sum over all
    crop_colour: 0.5    # the crop's place counts as seen before the query frame when its views
                        # there agree in colour >= 0.5 x as well as those after the crop's frame
    presence: colour    # (classifier: where it has 3 views, when >= 10% of 24 of them show
                        # the object to a classifier of it learnt from the views of the crop's
                        # place around its frame, egoloc/retrieval/presence.py)
    fuse_iou: 1.0       # a response frame's box: its best one (< 1: the score-weighted mean of
                        # the place's boxes there overlapping the best by at least that IoU)
  localization:
    method: backproject
    aggregation: weighted
    depth: sfm          # median z-depth of the sparse SfM points inside the box: no weights needed
    place: answer       # the clip decision's place is the answer (fallback: back-project the views)
device: cpu
