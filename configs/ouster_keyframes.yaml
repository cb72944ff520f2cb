# Ouster OS1-64 keyframes of a car (e.g. ../shared/data/real/mulran_riverside02_ouster): ~13k points,
# keyframes ~6 m apart with gaps of tens of metres, which break KISS-ICP's constant-velocity guess.
odometry:
  rebase_every_m: null  # the default's 100 m re-basing of the local map: not yet measured on keyframe drives
  data:
    max_range: 80.0
    deskew: false
  adaptive_threshold:
    initial_threshold: 6.0
  health:                 # a car: failed registrations are retried from other motion priors
    max_speed_mps: 60.0   # keyframe times are coarse: bound the step loosely, the inlier check does the rest
    max_turn_rate_dps: 45.0
    step_slack_m: 2.0
    step_slack_deg: 5.0
    yaw_search_deg: [15.0, 30.0]
  priors:
    mode: always          # keyframes: every step may be a gap or a turn the constant velocity misses
keynodes:
  spacing_m: 10.0
  cloud: scan             # one 360 deg scan of ~13k points is enough, and it is the keynode's own evidence
descriptor:
  sensor_height: 1.8
detector:
  exclude_recent_m: 100.0
  exclude_recent_s: 30.0
