# The paper's VQ3D settings (EgoLoc, Mai et al., ICCV 2023): SfM on the clip with the paper's
# mapper settings, find_peaks with the paper's parameters, the last peak as the response,
# monocular depth (DPT in the paper; here Depth Anything V2, see egoloc/models/depth_net.py)
# and detection-score weighted multi-view aggregation.
# python infer.py --config configs/infer_paper.yaml --data DIR --out OUT --depth_weights FILE
pipeline:
  sfm:
    camera_model: RADIAL_FISHEYE
    overlap: 10
    mapper: incremental
    map_every: 1        # the mapper sees every frame, however long the clip
    first_octave: -1    # COLMAP's SIFT (the image doubled first)
    abs_pose_min_num_inliers: 15
    init_min_tri_angle: 12.0
    abs_pose_min_inlier_ratio: 0.2
    ba_global_max_num_iterations: 30
  peaks:
    median_kernel: 5
    distance: 25
    width: 3.0
    prominence: 0.2
    wlen: 50
    rel_height: 0.5
    strategy: last_peak
  consensus:
    enabled: false      # the paper decides per frame: no clip-level consensus
  localization:
    method: backproject
    aggregation: weighted
    depth: network
    triangulate_missing: false  # the paper has no depth-free fallback
device: cuda
