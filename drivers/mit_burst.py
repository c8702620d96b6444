"""A cycle's MIT frames in one compiled call each: the host's torque commands, and the emulated motors'
answers to them.

torque_commands: the host's six commands of a cycle, pack_command(0, 0, 0, 0, t) for each motor (the
bytes are torque_command's, clamping included; tests/test_codec_properties.py) in one call instead of
≈ 4 µs of Python a frame.

answer_burst: at 1 kHz the emulated arm answers six commands a millisecond. Frame by frame in Python (MitDevice.handle)
that is ≈ 25 µs a frame, half of an exchange; here the decoding, the motors' PD-plus-feed-forward law
and the replies' encoding of a whole burst are one kernel call. It computes what MitDevice.handle does
for an ordinary command to an unfaulted motor in MIT mode, with the same floating-point operations in
the same order, so the replies are byte-identical and the torques bit-identical (tests/test_mit_burst.py
holds it to handle). Anything else — special frames, register access, faults — stays frame by frame.
"""

from __future__ import annotations

import numpy as np

from hilctl.jit import kernel


@kernel
def _to_uint(x, lo, hi, bits):
    """mit_codec.float_to_uint; -1 for NaN (which that function refuses)."""
    if x != x:
        return -1
    top = (1 << bits) - 1
    if x >= hi:
        return top
    if x <= lo:
        return 0
    u = int((x - lo) * top / (hi - lo))
    return min(max(u, 0), top)


@kernel
def _to_float(u, lo, hi, bits):
    return u * (hi - lo) / ((1 << bits) - 1) + lo


@kernel
def torque_commands(tau, t_max, heads, out):
    """out (n, 8): each motor's pure torque command for its (finite) torque tau, heads (n, 8) the
    motors' torque_command_head bytes (7 of them)."""
    for j in range(tau.shape[0]):
        ti = _to_uint(tau[j], -t_max[j], t_max[j], 12)
        for b in range(6):  # loops, not slice assignments: see hilctl.observers._copy_into
            out[j, b] = heads[j, b]
        out[j, 6], out[j, 7] = heads[j, 6] | ti >> 8, ti & 0xFF


@kernel
def answer_burst(commands, joints, q, v, tau, enabled, p_max, v_max, t_max, kp_max, kd_max, direction, offset,
                 enabled_reply, disabled_reply, replies, torques):
    """commands: (k, 8) command frames' data, for the distinct `joints` (k); q, v, tau, enabled: every
    joint's state before the burst (q in the motors' zero); then each joint's ranges, direction and
    offset, and its reply (n, 8) as an enabled and as a disabled motor with zero p, v and tau. Writes
    each command's reply into `replies` (k, 8) and every joint's torque after the burst into `torques`
    (n: an enabled motor's from its command, the others' as they were). False if a state is NaN: those
    frames are the frame-by-frame path's to refuse."""
    for j in range(tau.shape[0]):
        torques[j] = tau[j]
    for i in range(joints.shape[0]):
        j = joints[i]
        d, c = direction[j], commands[i]
        q_m, v_m = d * (q[j] - offset[j]), d * v[j]
        pi = _to_uint(q_m, -p_max[j], p_max[j], 16)
        vi = _to_uint(v_m, -v_max[j], v_max[j], 12)
        ti = _to_uint(d * tau[j], -t_max[j], t_max[j], 12)
        if pi < 0 or vi < 0 or ti < 0:
            return False
        reply = enabled_reply if enabled[j] else disabled_reply
        for b in range(8):
            replies[i, b] = reply[j, b]
        replies[i, 1], replies[i, 2], replies[i, 3] = pi >> 8, pi & 0xFF, vi >> 4
        replies[i, 4], replies[i, 5] = (vi & 0xF) << 4 | ti >> 8, ti & 0xFF
        if enabled[j]:
            p_des = _to_float(np.int64(c[0]) << 8 | c[1], -p_max[j], p_max[j], 16)
            v_des = _to_float(np.int64(c[2]) << 4 | c[3] >> 4, -v_max[j], v_max[j], 12)
            kp = _to_float((np.int64(c[3]) & 0xF) << 8 | c[4], 0.0, kp_max[j], 12)
            kd = _to_float(np.int64(c[5]) << 4 | c[6] >> 4, 0.0, kd_max[j], 12)
            t_ff = _to_float((np.int64(c[6]) & 0xF) << 8 | c[7], -t_max[j], t_max[j], 12)
            t = kp * (p_des - q_m) + kd * (v_des - v_m) + t_ff
            # Python's max(t, lo) then min(·, hi), NaN and all
            lo, hi = -t_max[j], t_max[j]
            t = lo if lo > t else t
            t = hi if hi < t else t
            torques[j] = d * t
    return True


def warm() -> None:
    """Load (or compile) the kernels now, not in the first cycle: called with arrays of the types a cycle
    passes (commands, heads and reply templates read-only, as np.frombuffer makes them)."""
    z, b = np.zeros(1), np.zeros(1, np.bool_)
    rows = np.frombuffer(bytes(8), np.uint8).reshape(1, 8)
    torque_commands(z, z + 1.0, rows, np.zeros((1, 8), np.uint8))
    answer_burst(rows[:0], np.zeros(0, np.int64), z, z, z, b, z, z, z, z, z, z, z, rows, rows,
                 np.zeros((0, 8), np.uint8), np.zeros(1))
