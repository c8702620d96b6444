# The canbus arm on six CANopen CiA 402 servo drives in cyclic synchronous torque mode (CST, mode 10),
# SYNC-driven: each cycle is one RPDO (controlword + target torque) per drive, then a SYNC; the drives
# answer with a TPDO (statusword + position + torque) sampled at the SYNC.
#   hilctl run --profile canbus-cia402 --emulate --yes
description: the canbus arm on six CiA 402 drives (cyclic synchronous torque) on can0, 400 Hz
extends: canbus
bus:
  reply_timeout_s: 0.0019   # 13 frames take up to 1.44 ms on the wire; the period is 2.5 ms
driver:
  name: cia402
  params:
    node_ids: [1, 2, 3, 4, 5, 6]
    counts_per_rad: 20860.756   # a 17-bit encoder at the joint: 2^17 / 2π increments per rad
    rated_torque_mNm: [10000, 10000, 10000, 2000, 2000, 2000]   # 0x6076; bring-up checks the drives agree
    max_torque_permille: [800, 800, 800, 1500, 1500, 1500]    # 0x6072: 8 N·m and 3 N·m, like safety.torque_limit
    velocity_pdo: false         # position only; the observer estimates velocity
    step_timeout_s: 0.5
