# The canbus arm (six Damiao DM-J motors, MIT mode) at the paper's 1 kHz on CAN FD: 1 Mbit/s nominal,
# 5 Mbit/s data, bit-rate switching; the same 8-byte payloads, sent as FD frames.
#   hilctl run --profile canbus-fd --emulate --yes     against an emulated arm answering in FD frames
#   hilctl run --profile canbus-fd                     the real arm (can0 in FD mode, motors set for FD)
# Bring can0 up in FD mode first: ip link set can0 type can bitrate 1000000 dbitrate 5000000 fd on
description: six Damiao DM-J motors (MIT mode) on can0, CAN FD 1 / 5 Mbit/s, 1 kHz
extends: canbus
rate_hz: 1000               # 12 FD frames of 8 bytes = 679 µs worst case: 68 % of the bus (at most 1177 Hz)

safety:
  # The limits in N·m, rad and rad/s are the canbus profile's, unchanged; the rate limit is per second,
  # so a cycle's step shrinks with the period (0.4 N·m at 1 kHz). What counts cycles is set for the same
  # time or less than canbus allows:
  max_stale_cycles: 7       # 7 ms without a joint's reply (canbus: 3 × 2.5 = 7.5 ms). Fewer would stop a
                            # run on a few late replies; more would let the observer coast longer on
                            # its prediction than it does on the classic bus.
  max_consecutive_overruns: 10   # 10 ms of late cycles in a row (canbus: 25 ms): stricter, kept
  max_missed_periods: 10    # a stall of 10 ms before one cycle (canbus: 25 ms): stricter, kept

bus:
  fd: true
  data_bitrate: 5000000
  bitrate_switch: true
  # A cycle: the six commands leave first (340 µs worst case on the wire), each motor answers as its
  # command arrives, and the last reply is through at 679 µs after the first command starts. 0.85 ms
  # leaves 170 µs for the motors' turnaround and the host's reading on top of that, and 150 µs of the
  # 1 ms period for the observer, controller and log hand-off (about 70-100 µs on the bench machine);
  # a reply later than that is counted missing, and a joint missing for max_stale_cycles stops the run.
  reply_timeout_s: 0.00085

emulator:
  physics_rate_hz: 1000     # one physics step per period
