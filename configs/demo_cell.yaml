# The demo cell: a belt brings blanks and L-brackets under a structured-light scanner, a UR arm picks
# each part, loads the stamping press, unloads it and places it on the output tray.
# Every physical quantity carries its unit; frames are in the robot base frame (z up, mm).
station: demo-stamping-cell

devices:
  trigger: {kind: sim}
  scanner: {kind: sim}
  conveyor: {kind: sim}
  robot: {kind: sim}
  press: {kind: sim}

frames:
  T_base_camera: {position: 450 0 600 mm, rpy: 180 0 0 deg}   # looking straight down
  conveyor_direction: [0, 1, 0]
  scan_station: 450 0 0 mm

parts:
  - parts/blank_100x100x5.yaml
  - parts/l_bracket_80x50x40.yaml

cycle:
  index_distance: 300 mm
  index_speed: 300 mm/s
  index_accel: 1500 mm/s^2
  robot_speed: 800 mm/s
  robot_accel: 3000 mm/s^2
  contact_speed: 120 mm/s
  home: {position: 300 0 300 mm, rpy: 180 0 0 deg}
  output_place: {position: -100 -450 80 mm, rpy: 180 0 0 deg}
  reject_place: {position: 150 -450 80 mm, rpy: 180 0 0 deg}
  trigger: {patterns: 1, exposure: 4 ms, settle: 1 ms}
  timeouts: {device: 2 s, move: 20 s, capture: 5 s, stroke: 10 s, vacuum: 0.5 s}
  retries: {scan: 2, pick: 2, index: 3}

safety:
  workspace: {min: -700 -700 -10 mm, max: 850 700 700 mm}
  max_tcp_speed: 1000 mm/s
  max_tcp_accel: 5000 mm/s^2

perception:
  roi_min: 270 -170 -5 mm
  roi_max: 630 170 80 mm
  voxel: 1 mm
  cluster_distance: 3 mm
  min_cluster_points: 200
  rest_prior_sigma: 0.02 mm  # the fit holds a part's resting face on the belt this tightly (0: off)
  seed: 0
  second_process: false  # true: a second process matches a frame's segments ahead (pays with several parts a frame)

records:
  database: records/demo_cell.sqlite

sim:
  seed: 1
  speed: 4
  scene:
    mix: {blank_100x100x5: 1, l_bracket_80x50x40: 1}
    pitch: 300 mm
    jitter_along: 15 mm
    jitter_across: 25 mm
    random_yaw: true
  camera: {width: 800, height: 600, fx: 1100, fy: 1100}
  sensor: {profile: structured_light}
  timing: {stroke: 1.2 s}
