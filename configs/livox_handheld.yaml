# Handheld Livox Avia keyframes (e.g. ../shared/data/real/hku1_livox_loop): ~3-5k points per scan,
# 70-80 deg field of view, ~0.2 m between keyframes, a campus loop of ~60 m.
odometry:
  rebase_every_m: null  # the default's 100 m re-basing of the local map: not yet measured on handheld walks
  data:
    max_range: 100.0      # kiss-icp scales the rotation part of its adaptive threshold by max_range
    deskew: false
  mapping:
    voxel_size: 0.4
  adaptive_threshold:
    initial_threshold: 10.0  # handheld keyframes turn far more than kiss-icp's default 2.0 allows for (docs/results/suite.md)
  health:                 # a walking person: failed registrations are retried from other motion priors
    max_speed_mps: 2.0
    max_turn_rate_dps: 120.0
    step_slack_m: 0.2
    step_slack_deg: 10.0
    yaw_search_deg: [15.0, 30.0, 45.0]
    free_space_margin: null # a few thousand points in a non-repetitive pattern fill a scan's range image too
                            # sparsely to judge a pose by its free space (docs/results/keyframe_drives.md)
    degenerate_ratio: null  # a 70 deg field of view sees few surface directions in any scene: the check would flag most scans (docs/results/suite.md)
  priors:
    mode: "off"           # keyframe time steps vary from keyframe to keyframe: not yet measured with the gap priors
keynodes:
  spacing_m: 1.0          # short: handheld
  cloud: submap           # a single Livox scan is too sparse and narrow: the keynode's own neighbouring scans
  submap_scans: 10        # each side of the keynode scan (~2 m of walking, a wider field of view when turning)
  submap_m: 3.0
  cloud_range: 30.0       # the range of a place: the keynode cloud, Scan Context and the BEV correlation
descriptor:
  sensor_height: null     # heights above the lowest point (the sensor height is not fixed)
  query_offsets_m: []     # no offset views: the narrow field of view moves whole under a shift (docs/results/query_views.md)
detector:
  exclude_recent_m: 15.0
  exclude_recent_s: 30.0      # walking pace: travel alone is overstated by jittery odometry
  exclude_recent_keynodes: 21 # > 2 x submap_scans: no two compared submaps share a scan
verification:
  voxel_size: 0.25
  coarse_voxel_size: 0.5
  min_fitness: 0.4
graph:
  odom_trans_sigma_floor: 0.01
