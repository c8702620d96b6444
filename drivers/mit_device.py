"""The emulated MIT-mode motors, for `hilctl emulate` and the tests: the device side of drivers/mit.py."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import can
import numpy as np
from hilctl_drivers import damiao, mit_burst
from hilctl_drivers.common import frame
from hilctl_drivers.mit_codec import (
    _AK_FAULT_CODES,
    _AK_GENERIC_FAULT,
    _DAMIAO_FAULT_CODES,
    _DAMIAO_GENERIC_FAULT,
    CLEAR_ERROR,
    DAMIAO_REFRESH,
    DAMIAO_REGISTER_ID,
    DISABLE,
    ENABLE,
    SET_ZERO,
    SPECIAL_PREFIX,
    Ranges,
    pack_reply,
    unpack_command,
)
from hilctl_drivers.mit_params import parse_params

from hilctl.driver import Device, EmulatedArm

# FF…FB on classic firmware is not special: it is an ordinary command with kp, kd and p at full scale.
_SPECIALS = {"damiao": (ENABLE, DISABLE, SET_ZERO, CLEAR_ERROR), "classic": (ENABLE, DISABLE, SET_ZERO)}


@dataclass(frozen=True)
class _BurstTables:
    """What mit_burst.answer_burst needs of every motor (as its registers set it), and each one's reply
    as an enabled and as a disabled motor with zero p, v and tau: bytes 1..5 are the kernel's to fill."""

    arrays: tuple[np.ndarray, ...]  # p_max, v_max, t_max, kp_max, kd_max, direction, offset
    enabled: np.ndarray  # (n, 8) uint8
    disabled: np.ndarray
    reply_ids: tuple[int, ...]
    dlc: int


def _fault_code(name: str, variant: str) -> int:
    key = "".join(ch for ch in name.lower() if ch.isalnum())
    if variant == "damiao":
        return _DAMIAO_FAULT_CODES.get(key, _DAMIAO_GENERIC_FAULT)
    return _AK_FAULT_CODES.get(key, _AK_GENERIC_FAULT)


class MitDevice(Device):
    """The motors, for `hilctl emulate`. Each handled frame gets one reply with the state from before the
    frame is applied (as the firmware packs it in the RX interrupt) and the mode after it (an enable is
    answered "enabled"). If the arm has `clear_fault(joint)`, Damiao FB calls it."""

    name = "mit"
    temperatures_c = 25.0  # the emulated arm has no thermal model

    def __init__(self, params: dict[str, Any], n_joints: int):
        super().__init__(params, n_joints)
        self.config = c = parse_params(params, n_joints)
        self._joint_by_command_id = {cid: j for j, cid in enumerate(c.command_ids)}
        self.set_factory({}, 1_000_000)
        mit_burst.warm()

    def set_factory(self, motor_config: Mapping[str, Any], bus_bitrate: int) -> None:
        """damiao: the registers (drivers/damiao.py RegisterBank), TIMEOUT 0 (no watchdog) unless
        motor_config says otherwise; the ranges the motors encode with are their PMAX/VMAX/TMAX."""
        c = self.config
        self._burst: _BurstTables | None | bool = None  # None: to be made; False: not every motor in MIT mode
        if c.variant != "damiao":
            super().set_factory(motor_config, bus_bitrate)
            self.bank = None
            return
        self.bank = damiao.RegisterBank(c.command_ids, c.reply_ids, c.ranges, bus_bitrate, motor_config)
        self._factory_watchdog_set = False
        self._motors: list[tuple[Ranges, int, bool] | None] = [None] * self.n

    def _motor(self, j: int) -> tuple[Ranges, int, bool]:
        """Joint j's motor as its registers set it: the ranges it encodes with (PMAX, VMAX, TMAX), the ID
        it answers on (MST_ID), whether it is in MIT mode. Read once, again after a register write: every
        frame needs them, and the registers change only when written."""
        if self.bank is None:
            return self.config.ranges[j], self.config.reply_ids[0], True
        motor = self._motors[j]
        if motor is None:
            b, r = self.bank, self.config.ranges[j]
            ranges = Ranges(float(b.value(j, damiao.PMAX)), float(b.value(j, damiao.VMAX)),
                            float(b.value(j, damiao.TMAX)), r.kp_max, r.kd_max)
            motor = self._motors[j] = (ranges, int(b.value(j, damiao.MST_ID)),
                                       b.value(j, damiao.CTRL_MODE) == damiao.MODE_MIT)
        return motor

    def _register_access(self, j: int, data: bytes, arm: EmulatedArm) -> list[can.Message]:
        """A read, write or store on 0x7FF, answered on MST_ID like the firmware; TIMEOUT sets the watchdog."""
        command, rid, regs = data[2], data[3], self.bank.regs[j]
        if command == damiao.STORE:
            self.bank.stores += 1
            return []
        if rid not in regs:
            return []  # a register the emulation does not hold: no answer, as for an unknown RID
        if command == damiao.WRITE:
            regs[rid] = damiao.decode_value(rid, data[4:8])
            self._motors[j], self._burst = None, None
            if rid == damiao.TIMEOUT:
                _set_watchdog(arm, j, regs[rid] * damiao.TIMEOUT_UNIT_S)
        reply = data[:4] + damiao.encode_value(rid, regs[rid])
        return [frame(self._motor(j)[1], reply)]

    def handle(self, msg: can.Message, arm: EmulatedArm) -> list[can.Message]:
        c = self.config
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return []
        data = bytes(msg.data)
        if self.bank is not None and not self._factory_watchdog_set:
            self._factory_watchdog_set = True  # what the motors left the factory with
            for j in range(self.n):
                _set_watchdog(arm, j, self.bank.value(j, damiao.TIMEOUT) * damiao.TIMEOUT_UNIT_S)
        if c.variant == "damiao" and msg.arbitration_id == DAMIAO_REGISTER_ID:
            j = self._joint_by_command_id.get(data[0] | data[1] << 8) if len(data) == 8 else None
            if j is None:
                return []
            _feed(arm, j)
            if data[2] in (damiao.READ, damiao.WRITE, damiao.STORE):
                return self._register_access(j, data, arm)
            return [self._reply(j, *arm.state(j), arm.fault(j), arm.enabled(j))] if data[2] == DAMIAO_REFRESH else []
        j = self._joint_by_command_id.get(msg.arbitration_id)
        if j is None or len(data) != 8:
            return []
        _feed(arm, j)
        ranges, _, mit_mode = self._motor(j)
        if not mit_mode:
            return []  # in another control mode an MIT frame is no command

        q, v, tau = arm.state(j)  # before this frame is applied
        special = data[7] if data[:7] == SPECIAL_PREFIX and data[7] in _SPECIALS[c.variant] else None
        if special == CLEAR_ERROR and hasattr(arm, "clear_fault"):
            arm.clear_fault(j)
        fault = arm.fault(j)
        if fault is not None or special == DISABLE:
            arm.set_torque(j, 0.0)  # a faulted motor drops out, like the hardware
            arm.set_enabled(j, False)
        elif special == ENABLE:
            arm.set_enabled(j, True)
        reply = self._reply(j, q, v, tau, fault, arm.enabled(j))

        if special == SET_ZERO:
            arm.zero_position(j)
        elif special is None and fault is None and arm.enabled(j):
            p_des, v_des, kp, kd, t_ff = unpack_command(data, ranges)
            d, t_max = c.direction[j], ranges.t_max
            q_m, v_m = c.motor_position(j, q), d * v
            tau_m = min(max(kp * (p_des - q_m) + kd * (v_des - v_m) + t_ff, -t_max), t_max)
            arm.set_torque(j, d * tau_m)
        return [reply]

    def handle_burst(self, msgs: list[can.Message], arm: EmulatedArm) -> list[can.Message] | None:
        """Ordinary commands, one to each of distinct motors, all in MIT mode, none faulted: answered and
        applied in one kernel call (hilctl_drivers.mit_burst), exactly as `handle` would one by one."""
        view = getattr(arm, "burst_view", None)
        if view is None or (self.bank is not None and not self._factory_watchdog_set):
            return None
        by_id, joints = self._joint_by_command_id, []
        for m in msgs:
            j = by_id.get(m.arbitration_id)
            if (j is None or m.is_extended_id or m.is_error_frame or m.is_remote_frame or len(m.data) != 8
                    or m.data[:7] == SPECIAL_PREFIX):
                return None
            joints.append(j)
        tables = self._burst_tables()
        state = view() if tables and len(set(joints)) == len(joints) else None
        if state is None:
            return None
        q, v, tau, enabled = state
        js = np.array(joints)
        commands = np.frombuffer(b"".join(m.data for m in msgs), np.uint8).reshape(-1, 8)
        replies, torques = np.empty((len(js), 8), np.uint8), np.empty(self.n)
        if not mit_burst.answer_burst(commands, js, q, v, tau, enabled, *tables.arrays, tables.enabled,
                                      tables.disabled, replies, torques):
            return None
        arm.apply_burst(js, torques)
        ids, dlc, raw = tables.reply_ids, tables.dlc, replies.tobytes()
        return [frame(ids[j], raw[8 * i:8 * i + dlc]) for i, j in enumerate(joints)]

    def _burst_tables(self) -> _BurstTables | bool:
        if self._burst is None:
            c = self.config
            motors = [self._motor(j) for j in range(self.n)]
            if not all(mit_mode for _, _, mit_mode in motors):
                self._burst = False
                return False
            ranges = [r for r, _, _ in motors]
            arrays = tuple(np.array([getattr(r, name) for r in ranges], float)
                           for name in ("p_max", "v_max", "t_max", "kp_max", "kd_max"))

            def templates(on: bool) -> np.ndarray:
                rows = [self._reply(j, 0.0, 0.0, 0.0, None, on).data for j in range(self.n)]
                return np.frombuffer(b"".join(bytes(r).ljust(8, b"\0") for r in rows), np.uint8).reshape(self.n, 8)

            self._burst = _BurstTables(
                (*arrays, np.array(c.direction, float), np.array(c.offset, float)), templates(True),
                templates(False), tuple(reply_id for _, reply_id, _ in motors), c.reply_dlc)
        return self._burst

    def request_filters(self) -> list[dict]:
        ids = list(self.config.command_ids)
        if self.config.variant == "damiao":
            ids.append(DAMIAO_REGISTER_ID)  # refresh requests (the preflight's probe)
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]

    def _reply(self, j: int, q: float, v: float, tau: float, fault: str | None, enabled: bool) -> can.Message:
        """The reply with state (q, v, tau), the motor's `fault` (None: none) and its mode as it is now."""
        c = self.config
        d, cid = c.direction[j], c.command_ids[j]
        ranges, reply_id, _ = self._motor(j)
        if c.variant == "damiao":
            code = _fault_code(fault, "damiao") if fault else (0x1 if enabled else 0x0)
            temps = (self.temperatures_c, self.temperatures_c)
        else:
            code = _fault_code(fault, "classic") if fault else 0
            temps = (self.temperatures_c,)
        data = pack_reply(cid, c.motor_position(j, q), d * v, d * tau, ranges, c.variant,
                          code=code, temperatures=temps, dlc=c.reply_dlc)
        return frame(reply_id, data)


def _feed(arm: EmulatedArm, j: int) -> None:
    feed = getattr(arm, "feed_watchdog", None)  # an arm without watchdogs (a test's) has nothing to feed
    if feed is not None:
        feed(j)


def _set_watchdog(arm: EmulatedArm, j: int, seconds: float) -> None:
    set_ = getattr(arm, "set_watchdog", None)
    if set_ is not None:
        set_(j, seconds)
