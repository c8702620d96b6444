# The default experiment: the paper's section 5 scenario on a simulated UR5.
# q_d = sin t on all six joints, the paper's disturbance, q(0) = q̇(0) = 0, 10 s at 1 kHz,
# E-E-NFTSMC, noisy position measurement, and a true arm heavier than the controller's model.
description: paper's section-5 scenario on a simulated UR5, E-E-NFTSMC, model error and noise
rate_hz: 1000
duration_s: 10
seed: 1
controllers: [e-e-nftsmc]
transient_s: 2.0            # s; "after the transient" figures start here

robot:
  urdf: ur5                 # builtin (hilctl/models/ur5.urdf) or a path relative to this file
  # Reflected rotor inertia (kg·m²). Not in UR's published parameters: an assumed order of magnitude
  # for 100:1 harmonic drives. Without it the UR5's wrist 3 (1.3e-4 kg·m²) turns the paper's 0.4 N·m
  # disturbance into 3000 rad/s², which no real joint sees.
  armature: [0.4, 0.4, 0.2, 0.05, 0.05, 0.05]

plant:
  kind: sim
  substeps: 1               # RK4 steps per control period (zero-order hold on τ)
  uncertainty:              # the true arm against the nominal model
    mass_scale: 1.2
    inertia_scale: 1.2
  friction:                 # true arm only; unknown to the controller
    viscous: [0.8, 0.8, 0.5, 0.1, 0.1, 0.1]     # N·m·s/rad
    coulomb: [1.5, 1.5, 1.0, 0.3, 0.3, 0.3]     # N·m
    coulomb_velocity: 0.05  # rad/s, smoothing of sign(q̇)
  noise_std: 1.0e-4         # rad, Gaussian position noise (seeded)
  quantization: 0.0         # rad per encoder count; 0 = off
  q0: 0.0
  v0: 0.0

disturbance:
  kind: paper               # d = [sin t + e^-10t, 0.4 sin πt, sin t + e^-10t, 0.2 sin 2πt, …] N·m
  scale: 1.0

trajectory:
  kind: sine                # q_d = offset + amplitude·sin(omega·t + phase)
  amplitude: 1.0
  omega: 1.0
  phase: 0.0
  offset: 0.0

observer:
  kind: auto                # the preset's: nftsmc → none, e-nftsmc → eso, e-e-nftsmc → ekf-eso
  eso:                      # Han's ESO, the paper's bandwidth: β = (3ω0, 3ω0², ω0³) = (24, 192, 512)
    omega0: 8.0
    alpha1: 0.5
    alpha2: 0.25
    delta: 0.01
  kalman:                   # EKF-ESO and KF-ESO
    omega0: 100.0           # rad/s, approximate bandwidth (sets the jerk noise on â); see below
    measurement_std: 1.0e-4 # rad, R = σ²
    # The paper gives no Q for its EKF. Measured on this profile: at 40 rad/s â lags the 2π rad/s
    # disturbance (mean |e| after 2 s ≈ 7.6 mrad on joint 6); at 300 the sensor noise shows in τ
    # (RMS τ1 +50 %); 100 sits between.

controller:                 # the paper's Table 1 is missing from its text; this set is stable at 1 kHz
  surface: {p1: 0.5, r1: 1.8, p2: 0.05, r2: 1.4, p3: 0.1}
  reaching: {epsilon: 1.0, k: 10.0, gain_rate: 5.0, eta: 0.5, boundary: 0.02}
  ctc: {kp: 100.0, kd: 20.0}

safety:
  torque_limit: null        # null = the URDF's effort limits (UR5: 150, 150, 150, 28, 28, 28 N·m)
  torque_rate_limit: null   # N·m/s; off in simulation so the strategies' chattering is compared raw
  position_margin: 0.05
  velocity_margin: 0.5
  max_tracking_error: null

log:
  dir: logs
