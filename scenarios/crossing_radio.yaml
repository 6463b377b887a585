# The crossing benchmark trained as it is flown: scenarios/crossing.yaml with only its training
# section changed (and its name), so both files fly the same starts for the same seed. Training
# goes through the batched control round with this radio (training.channel: emulated), the BS
# power drawn per episode over the sweep's range, so one policy serves the whole power sweep.
# The shipped policies (cosim/policies/crossing_radio/) were fine-tuned from the perfect-channel
# ones (cosim/policies/crossing/) under this radio, with the collision priced 3x on the command
# line (--set world.reward.collision_penalty=3.0, so that this file keeps crossing.yaml's world);
# their README says how and for how long, results/crossing_radio/ what it gave.
#
# What follows is crossing.yaml's own header.
# A benchmark where coordination needs the helper's messages (ours, beyond the paper).
# Sixteen UAVs start on a circle and each flies to a point near the opposite side, so the routes
# cross inside the circle, at places and times that differ from episode to episode. A UAV observes only
# its own state (offset to its own destination, velocity, position): nothing it senses says
# where the others are or when they reach the centre. That knowledge can only come in the
# downlink. The BS sits 707 m from the centre, so that the conflict zone's downlink crosses
# the 0.5 s cap inside the power sweep for every method. Each value is marked:
#   [paper]  as in the paper's simulation   [ours]  our choice and why   [TR] 3GPP default
# `cosim validate scenarios/crossing.yaml` checks it.
name: crossing_radio
description: the crossing benchmark, trained under the emulated radio (DL 24-48 dBm); DL power sweep
method: isha3            # [paper] the proposed method; the sweep below runs all five
seed: 0

world:
  num_uavs: 16           # [ours] sixteen routes crossing inside a 240 m circle: straight
                         # flights have collision risk 0.189, a controller that knows every
                         # position 0.0044 (benchmarks/bench_message_ceiling.py, 200 starts).
                         # At 8 routes (risk 0.092) a policy flying on its own state alone
                         # (`none`) was as safe as every communicating method: the denser
                         # crossing leaves a convention less room (policies README, attempt 9)
  area_m: [1000, 1000]   # [paper] 1000 m x 1000 m
  altitude_m: 50         # [paper] h = 50 m
  destination_m: [0, 0]  # unused: the crossing start gives each UAV its own destination
  start:
    mode: crossing
    crossing_center_m: [500, 500]  # [ours] the centre of the area: 707 m from the BS
    crossing_radius_m: 120         # [ours] 240 m trips (12 s at full speed) on a circle small
                                   # enough that 16 routes crowd its inside
    crossing_radius_jitter_m: 24   # [ours] +-24 m (a fifth of the radius): arrival times at the
                                   # crossings differ by up to +-1.2 s, so the order in which
                                   # UAVs meet cannot be known from one's own state
    crossing_destination_jitter: 0.5  # [ours] destinations +-45 deg around the antipodal point:
                                   # routes are chords that cross off-centre, so no fixed
                                   # "bend around the centre" convention avoids them all
    crossing_angle_jitter: 0.8     # [ours] each UAV anywhere in the central 80 % of its 45 deg
                                   # slot (slots taken in a random order): the directions the
                                   # others come from are not known either
    min_separation_m: 20           # [ours] no UAV starts inside another's collision radius
    crossing_reference_uavs: 16    # [ours] the radius, its jitter and the horizon are for N = 16;
                                   # at another world.num_uavs they grow with sqrt(N / 16): the
                                   # same density of routes inside the circle (a shared policy
                                   # flies any N; see cosim/scenario_scale.py)
  max_speed_mps: 20      # [ours] slow enough to react: a UAV told of a neighbour 40 m away
                         # has 1 s to turn. A controller that knows every position (what a
                         # perfect message could carry) cuts the risk from 0.189 to 0.0044
                         # at 20 m/s; at N = 8, from 0.092 to 0.001 at 20 m/s but only from
                         # 0.078 to 0.044 at 50 m/s: at the paper's speed there is little for
                         # a message to win
  max_accel_mps2: 25     # [ours] as the paper scenario: 2.5 g, full speed in 2 s
  wind:
    model: gaussian      # [paper] random wind perturbation
    std_mps: 1.0         # [ours] as the paper scenario
    tau_s: 5.0
  arrival_radius_m: 20   # [ours] as the paper scenario
  collision_radius_m: 10 # [ours] as the paper scenario
  horizon_s: 30          # [ours] the longest straight trip (288 m) takes 14.4 s plus 0.8 s to
                         # reach full speed: room for detours, and failing episodes end soon
  substep_s: 0.1         # [ours] integration step; contacts are sampled on it
  observe_position: true # [ours] with own destinations, the offset to one's destination no
                         # longer says where a UAV is; the others' embeddings must carry it
  reward:
    goal_cap: 1.0        # [paper] r_g = 1
    distance_unit_m: 20  # [ours] as the paper scenario (r+ = r_g on the arrival circle)
    collision_weight: 0.0  # [ours] the paper's r- is off: with 16 UAVs its sum over everybody is a
                           # ~-0.25 per round that a UAV can neither see nor change far from the
                           # others (noise in the return); the penalty below replaces it
    min_distance_m: 1.0    # [ours] guard of the ^-0.5 singularity
    collision_penalty: 1.0   # [ours] per round and neighbour, ramped from 0 at 40 m to 1 at
                             # contact: flying straight through the others costs about 28 per
                             # UAV at N = 8 (more at 16), so avoiding pays, and arriving
                             # still pays more than hovering
                             # (at 10 with a 30 m ramp, an earlier geometry's SAC learnt to keep
                             # away and never arrive)
    safety_radius_m: 40.0    # [ours] 4 collision radii, 2 s at full speed: the cost starts
                             # while there is still time to turn
    progress_weight: 8.0     # [ours] 8 per 20 m gained towards the destination: at 20 m/s on
                             # 240 m trips the paper's r+ pays hovering at the start about as
                             # well as arriving (27.7 against 27.4, discounted); with it, flying
                             # on pays 2.5 times more than hovering

radio:
  bandwidth_hz: 5.0e+6   # [paper] B = 5 MHz per UAV-helper pair
  noise_dbm_per_hz: -100 # [paper] P_N = -100 dBm/Hz (74 dB above thermal noise)
  carrier_ghz: 2.0       # [paper] 2 GHz
  bs_position_m: [1000, 1000]  # [paper] the BS at the corner: the centre is 707 m away, the
                               # circle 563-851 m. At 707 m (LoS) a DL fits the 0.5 s cap from
                               # about 27.7 dBm (ISHA_1, 672 bits), 32.4 dBm (MHA_3, ISHA_3, 2016
                               # bits), 44.2 dBm (Vanilla, 15 x 2016 bits at N = 16; 40.9 at
                               # N = 8), so the sweep below crosses each method's threshold
  bs_height_m: 10        # [TR] UMi BS antenna height
  los_model: los         # [ours] always LoS, as the paper scenario (NLoS at 700 m carries nothing)
  shadowing: false       # [ours] deterministic links, comparable cell to cell
  uplink:
    power_dbm: 40        # [ours] as the paper scenario: the UL is never the bottleneck (2016
                         # bits take 0.18 s at 1000 m)
    max_delay_s: 0.5     # [ours] as the paper scenario
  downlink:
    power_dbm: 32        # [ours] swept below
    max_delay_s: 0.5     # [ours] as the paper scenario
  timed_bits: payload    # [paper] payload bits only

control:
  min_interval_s: 0.1    # [paper] the 0.1 s control interval of training is the floor
  training_interval_s: 0.1  # [paper] training: perfect channel, fixed 0.1 s interval

message:
  dtype: float32         # [paper] 32-bit floats
  ablation: perfect      # the messages themselves; zero / frozen / shuffled measure their value

training:                # as the paper scenario unless said
  episodes: 20000        # [ours] an upper bound: trainings of the shipped policies were cut by
                         # --time-budget (cosim/policies/crossing/README.md says how long each ran)
  n_envs: 64             # [ours] as the paper scenario
  batch_size: 64         # [ours] 64 joint transitions are 1024 agent samples for the shared
                         # networks (four times what each per-agent network of the paper
                         # scenario sees at 256); updates are the cost on a CPU, and a
                         # smaller batch buys ~4x the updates of 256
  buffer_size: 200000    # [radio] a transition also holds what its messages were computed from
                         # (16 x 16 observations, 6 kB): 1.2 GB at this size
  gamma: 0.99            # [ours] as the paper scenario
  tau: 0.05              # [ours] as the paper scenario
  lr: 1.0e-3             # [ours] as the paper scenario
  entropy: auto
  entropy_init: 0.1
  entropy_lr: 3.0e-4
  updates_per_step: 1
  warmup_steps: 2000     # [radio] a short warm-up: fine-tuning from a trained policy
  checkpoint_every: 64
  share_parameters: true # [ours] the UAVs are exchangeable here (random slots, no index in the
                         # observation): one set of networks learns from 16x the samples, and
                         # its products run as one large matmul instead of 16 small ones
  threads: 1             # [ours] two trainings at a time on two cores
  validation_episodes: 50
  # --- what differs from crossing.yaml: training under the radio ---
  channel: emulated      # [ours] every training round through the batched control round with
                         # the radio below: payload-timed links, stale messages past the 0.5 s
                         # cap, the interval that emerges, actions switching at their DL
  downlink_power_dbm: [24, 48]  # [ours] the sweep's range, drawn per episode: one policy for
                         # every power of the sweep (24: every DL stale; 48: all fit)
  warmup_actions: policy # [ours] fine-tuning from a trained policy (--set
                         # training.init_from=cosim/policies/crossing/M.pt): its warm-up is
                         # flown by that policy, not at random
  critic_only_updates: 1000  # [ours] a policy file brings no critics: they learn first, the
                         # actor waits (with 5-step targets their values level off by then)
  actor_lr: 1.0e-4       # [ours] then the actor moves slower than the critics ...
  anchor_weight: 0.25    # [ours] ... and is pulled towards the actions of the policy it
                         # started from (TD3+BC's weight). Without the pull the fine-tuned
                         # actors fell to 20-50 % arrivals within 300 updates even at lr 5e-5:
                         # they exploited critics that had seen only the trained policy's
                         # own actions
  n_step: 5              # [ours] 5-step targets: the critics of a one-step start had not
                         # levelled off after 1500 updates

evaluation:
  episodes: 10

sweep:                   # value of communication under the radio: every method vs DL power
  method: [none, vanilla, mha3, isha3, isha1]
  radio.downlink.power_dbm: [24, 28, 32, 36, 40, 44, 48]  # 24: every DL stale; 48: all fit
  seed: [0, 1, 2]
