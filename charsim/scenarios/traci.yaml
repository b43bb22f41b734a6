# The default scenario over a TraCI socket (for sumo-gui or co-simulating clients).
name: traci
net: null
vtypes: null
sim:
  backend: traci
  gui: false
  step_length: 0.1
  steps: 600
  seed: 0
  time_to_teleport: 120.0
  collision_action: remove
  traci_port: null
  num_clients: 1
  order: 1
  client_timeout: 60.0
demand:
  density: 400.0
  total_density: null
  controlled_share: 0.3
  controlled_count: null
  max_controlled: null
  allow_uturn: false
character:
  family: truncnorm
  low: 0.0
  high: 1.0
  sigma_low: 0.0
  sigma_high: 0.2
  mode: expected
  resample_s: 5.0
control:
  controller: policy
  model: null
  guard: full
  junction_zone: 30.0
  lane_change_mode: 1
  decision_interval: 0.5
reward:
  components:
  - speed_linear
  - safety
  - comfort_accel
  time_gap_ref: 2.0
  time_gap_max: 8.0
  jerk_ref: 5.0
  lane_change_cost: 0.5
  collision_penalty: 10.0
  progress_weight: 0.9
  speed_cost: 1.0
  follower_weight: 0.0
  accel_ref: 2.0
  comfort_clip: 8.0
  standstill_gap: 2.0
# The observer (meta-agent) and the online IIN: every vehicle's character (observer.targets) is
# inferred live from noisy (o, a) pairs and published as SUMO parameters charsim.c_mu.j.
observer:
  noise: 0.0
  noise_action: null
  sensing_range: null
  position: null
  targets: all
inference:
  enabled: true
  model: null
  window: null
  publish: true
  publish_interval: 1.0
  precision: float32
  gui_colour: speed
