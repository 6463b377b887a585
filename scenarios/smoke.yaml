# Tiny and fast: for tests and for trying the tool. Not a physical study.
name: smoke
description: 3 UAVs in 200 m x 200 m, short horizon, a 2 x 2 sweep
method: isha1
seed: 0
world:
  num_uavs: 3
  area_m: [200, 200]
  altitude_m: 50
  destination_m: [0, 0]
  start: {mode: uniform, cluster_center_m: [150, 150], cluster_radius_m: 30, min_separation_m: 15}
  max_speed_mps: 20
  max_accel_mps2: 5
  wind: {model: gaussian, std_mps: 0.5, tau_s: 5.0}
  arrival_radius_m: 15
  collision_radius_m: 5
  horizon_s: 20
  substep_s: 0.1
radio:
  bandwidth_hz: 5.0e+6
  noise_dbm_per_hz: -100
  carrier_ghz: 2.0
  bs_position_m: [200, 200]
  bs_height_m: 10
  los_model: los
  uplink: {power_dbm: 30, max_delay_s: 0.5}
  downlink: {power_dbm: 20, max_delay_s: 0.5}
control:
  min_interval_s: 0.1
training:
  episodes: 4
  n_envs: 4
  batch_size: 64
  buffer_size: 10000
  warmup_steps: 100
  checkpoint_every: 2
evaluation:
  episodes: 2
sweep:
  radio.downlink.power_dbm: [10, 30]
  method: [isha1, mha3]
