# A six-joint arm of Damiao DM-J MIT-mode actuators on a 1 Mbit/s CAN bus (can0), in pure torque mode.
#   hilctl run --profile canbus --emulate --yes     the whole CAN path against an emulated arm
#   hilctl run --profile canbus                     the real arm: preflight, then asks before torque
description: six Damiao DM-J motors (MIT mode) on can0 at 1 Mbit/s, 400 Hz, small slow trajectory
extends: sim
rate_hz: 400                # 6 × (8-byte command + reply) = 1620 bits worst case: 65 % of 1 Mbit/s
duration_s: 10
controllers: [e-e-nftsmc]

robot:
  urdf: arm6_dm             # the UR5 shape at 0.4 scale, sized for DM-J4340 / DM-J4310 motors
  armature: [0.03, 0.03, 0.03, 0.002, 0.002, 0.002]   # reflected rotor inertia (assumed, kg·m²)

plant:
  kind: can
  # Used only by the emulated arm (--emulate, hilctl emulate): the "true" arm behind the motors.
  uncertainty: {mass_scale: 1.2, inertia_scale: 1.2}
  friction:
    viscous: [0.05, 0.05, 0.05, 0.01, 0.01, 0.01]
    coulomb: [0.1, 0.1, 0.1, 0.02, 0.02, 0.02]
  noise_std: 0.0            # the motors' own 16-bit position encoding is the sensor

disturbance:
  kind: none                # the paper's disturbance is for the simulated study, not for hardware

trajectory:                 # small and slow: ±0.15 rad at 0.5 rad/s around the start pose
  amplitude: 0.15
  omega: 0.5
  offset: 0.0
  relative: true            # offset counts from the measured start pose: the arm moves where it stands
  blend_s: 2.0              # from the measured pose into the reference, no jump

observer:
  kalman:
    omega0: 40.0
    measurement_std: 1.1e-4   # one 16-bit step over ±12.5 rad is 3.8e-4 rad: σ = step/√12

controller:
  reaching: {epsilon: 0.5, k: 5.0, gain_rate: 5.0, eta: 0.5, boundary: 0.05}

safety:
  torque_limit: [8.0, 8.0, 8.0, 3.0, 3.0, 3.0]   # N·m, well inside the motors' 28 / 10 N·m
  torque_rate_limit: 400.0  # N·m/s: no step reaches the arm faster than this
  position_margin: 0.05
  velocity_margin: 0.5
  max_tracking_error: 0.2   # rad: far off the reference is a fault, not a result
  max_stale_cycles: 3       # 7.5 ms without a joint's reply
  max_consecutive_overruns: 10

bus:
  interface: socketcan
  channel: can0
  bitrate: 1000000
  max_load: 0.8
  reply_timeout_s: 0.0019   # the 12 frames take up to 1.62 ms on the wire; the period is 2.5 ms

driver:
  name: mit
  params:
    variant: damiao
    command_ids: [0x01, 0x02, 0x03, 0x04, 0x05, 0x06]   # ESC_ID
    reply_ids: [0x11, 0x12, 0x13, 0x14, 0x15, 0x16]     # MST_ID (vendor advice: ESC_ID + 0x10)
    p_max: 12.5
    v_max: [8.0, 8.0, 8.0, 30.0, 30.0, 30.0]            # DM-J4340 ×3, DM-J4310 ×3 (check RID 21–23)
    t_max: [28.0, 28.0, 28.0, 10.0, 10.0, 10.0]

realtime:
  priority: 40
  cpu: null
  gc_freeze: true

emulator:
  physics_rate_hz: 1000
