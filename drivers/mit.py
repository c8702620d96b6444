"""MIT-mode actuators (Damiao DM-J, CubeMars AK V1/V2, Mini Cheetah) driven in pure torque mode.

Protocol facts: docs/can-protocols.md §1 (frames §1.1–§1.2, truncating float↔uint mapping §1.3, IDs §1.4,
special frames §1.5, Damiao registers §1.6, CAN FD §1.8) and §3 (bus arithmetic). Two reply variants:

- ``damiao``: 8-byte replies on a per-motor MST_ID, data[0] = ERR nibble (high) | ID[3:0] (low),
  then pos16, vel12, tau12, T_MOS, T_rotor. Routed by arbitration ID.
- ``classic``: replies on the host's master ID with the motor ID in data[0], then pos16, vel12,
  tau12 and, on 8-byte firmware, temperature and an error byte. Routed by data[0].

Sign and zero conventions: q_joint = direction·q_motor + offset, v and tau scale by direction.

driver.params (per-joint keys take one value for every joint or a list of n_joints):
  variant          "damiao" | "classic"                              required
  command_ids      list of n 11-bit IDs (classic: ≤ 0xFF, sent back in data[0])   required
  reply_ids        damiao only: list of n MST_IDs, ≠ 0, ≠ 0x7FF        required
  master_id        classic only: the host ID replies arrive on         default 0
  reply_dlc        classic only: 6 (Mini Cheetah), 7 (current Mini Cheetah firmware: + bus voltage,
                   8 bits over 0–40 V) or 8 (AK, + temperature, error)            default 8
  p_max, v_max, t_max   per joint, symmetric ±max ranges set in the motor   required
  kp_max, kd_max   per joint                                           default 500, 5
  direction        per joint, +1 or −1                                 default 1
  offset           per joint, rad                                      default 0
  reply_timeout_s  reply wait in bring-up, shut-down and probe          default 0.25
  watchdog_s       damiao: the motors' own CAN timeout (TIMEOUT, RID 9), set in RAM at bring-up
                   before any enable frame and read back         default 25 control periods

Bring-up (damiao) first reads each motor's configuration registers (drivers/damiao.py) and refuses the
run on any difference from the profile; classic firmware has no such registers, and the preflight says
so: its motors run with no watchdog hilctl can set.

By concern: `mit_codec` (the frames), `mit_params` (driver.params, on the model drivers/common.py shares
with the CiA 402 driver), `damiao` (Damiao's register protocol), `mit_device` (the emulated motors) and
this module, the host side (MitDriver). The codec's names stay importable from here.
"""

from __future__ import annotations

import logging
from typing import Any

import can
import numpy as np
from hilctl_drivers import damiao, mit_burst
from hilctl_drivers.common import frame
from hilctl_drivers.mit_codec import (  # noqa: F401 - importable from here, as before the split
    AK_ERRORS,
    BUS_VOLTAGE_MAX,
    CLEAR_ERROR,
    DAMIAO_REFRESH,
    DAMIAO_REGISTER_ID,
    DAMIAO_STATUS,
    DISABLE,
    DM_J4310,
    ENABLE,
    INJECTABLE_FAULTS,
    SET_ZERO,
    SPECIAL_PREFIX,
    Ranges,
    Reply,
    ak_fault,
    damiao_fault,
    float_to_uint,
    pack_command,
    pack_reply,
    refresh_request,
    special_frame,
    torque_command,
    torque_command_head,
    uint_to_float,
    unpack_command,
    unpack_reply,
)
from hilctl_drivers.mit_device import MitDevice
from hilctl_drivers.mit_params import VARIANTS, ClassicConfig, DamiaoConfig, MitConfig, parse_params  # noqa: F401

from hilctl.driver import (  # noqa: F401 - frame_bits: the bus arithmetic, as the tests read it from here
    CycleFrames,
    DecodeError,
    Driver,
    DriverError,
    JointState,
    MotorConfigMismatch,
    Transport,
    frame_bits,
    watchdog_seconds,
)

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------- host side


class _BringUpRefused(Exception):
    """Internal: some motors did not answer or did not come up; becomes a DriverError after disabling."""


class MitDriver(Driver):
    name = "mit"

    def __init__(self, params: dict[str, Any], n_joints: int):
        super().__init__(params, n_joints)
        self.config = c = parse_params(params, n_joints)
        self._joint_by_reply_id = {rid: j for j, rid in enumerate(c.reply_ids)} if c.variant == "damiao" else {}
        self._joint_by_motor_id = {cid: j for j, cid in enumerate(c.command_ids)}
        heads = b"".join(torque_command_head(r).ljust(8, b"\0") for r in c.ranges)
        self._torque_heads = np.frombuffer(heads, np.uint8).reshape(n_joints, 8)
        self._t_max = np.array([r.t_max for r in c.ranges])
        mit_burst.warm()
        # True between a successful bring-up and shut-down: a Damiao motor that then reports "disabled"
        # (e.g. after a brown-out reset) applies no torque, so decode reports it as a fault.
        self._running = False

    # -- frames
    def _special(self, code: int) -> list[can.Message]:
        return [frame(cid, special_frame(code)) for cid in self.config.command_ids]

    def enable_frames(self) -> list[can.Message]:
        return self._special(ENABLE)

    def disable_frames(self) -> list[can.Message]:
        return self._special(DISABLE)

    def set_zero_frames(self) -> list[can.Message]:
        """Not used by bring-up: setting zero writes flash and moves every q reading."""
        return self._special(SET_ZERO)

    def clear_error_frames(self) -> list[can.Message]:
        if self.config.variant != "damiao":
            # Classic firmware would read FF…FB as a command with kp, kd and p at full scale.
            raise DriverError("clear-error (FB) exists only for variant 'damiao'")
        return self._special(CLEAR_ERROR)

    def cycle(self, tau: np.ndarray) -> CycleFrames:
        # The last line of defence: a non-finite torque never reaches a motor.
        motor = np.array(self.config.motor_torques(tau))
        # Pure torque: kp = kd = 0 makes p and v irrelevant; the encoding clamps t to ±t_max.
        payloads = np.empty((self.n, 8), np.uint8)
        mit_burst.torque_commands(motor, self._t_max, self._torque_heads, payloads)
        raw = payloads.tobytes()
        frames = [frame(cid, raw[8 * j:8 * j + 8]) for j, cid in enumerate(self.config.command_ids)]
        return CycleFrames(frames, expected=self.n)

    # -- replies
    def decode(self, msg: can.Message) -> tuple[int, JointState] | None:
        if msg.is_extended_id or msg.is_error_frame:
            return None
        c, aid = self.config, msg.arbitration_id
        if c.variant == "damiao":
            j = self._joint_by_reply_id.get(aid)
            if j is None:
                return None
            reply = unpack_reply(self._payload(msg, 8), c.ranges[j], "damiao")
            if reply.motor_id != c.command_ids[j] & 0xF:
                # Catches swapped reply_ids, which would otherwise feed one joint's state to another.
                raise DecodeError(f"reply on 0x{aid:03X} carries ID nibble {reply.motor_id}, expected "
                                  f"{c.command_ids[j] & 0xF} for joint {j + 1}; check driver.params.reply_ids")
            fault = damiao_fault(reply.code)
            if fault is None and reply.code == 0x0 and self._running:
                fault = "disabled while running"
        else:
            if aid != c.reply_ids[0]:
                return None
            data = self._payload(msg, c.reply_dlc)
            j = self._joint_by_motor_id.get(data[0])
            if j is None:
                raise DecodeError(f"reply on master ID 0x{aid:03X} from unknown motor id {data[0]}")
            reply = unpack_reply(data, c.ranges[j], "classic")
            fault = ak_fault(reply.code)
        d = c.direction[j]
        return j, JointState(q=c.joint_position(j, reply.p), v=d * reply.v, tau=d * reply.tau, status=reply.code,
                             fault=fault, temperatures=reply.temperatures, bus_voltage=reply.bus_voltage)

    @staticmethod
    def _payload(msg: can.Message, dlc: int) -> bytes:
        if msg.is_remote_frame:
            raise DecodeError(f"remote frame on reply ID 0x{msg.arbitration_id:03X}")
        if len(msg.data) != dlc or msg.dlc != dlc:
            raise DecodeError(f"reply on 0x{msg.arbitration_id:03X} has DLC {msg.dlc}, expected {dlc}")
        return bytes(msg.data)

    def reply_filters(self) -> list[dict]:
        return [{"can_id": rid, "can_mask": 0x7FF, "extended": False} for rid in self.config.reply_ids]

    def bits_per_cycle(self) -> int:
        return self.n * (frame_bits(8) + frame_bits(self.config.reply_dlc))

    def frame_sizes(self) -> list[int]:
        return [8] * self.n + [self.config.reply_dlc] * self.n

    # -- the motors' own configuration
    NO_WATCHDOG = "none: classic MIT / CubeMars AK firmware has no CAN-timeout register hilctl can set"

    def configure(self, transport: Transport, strict: bool = True) -> list[dict]:
        """damiao: read the configuration registers, set TIMEOUT in RAM, read it back, compare everything
        with the profile (MotorConfigMismatch names each difference). classic: nothing to read."""
        c = self.config
        self.mismatches = [[] for _ in range(self.n)]
        if c.variant != "damiao":
            self.motors = [{"watchdog": self.NO_WATCHDOG} for _ in range(self.n)]
            return self.motors
        timeout_s = watchdog_seconds(self.params, self.period_s)
        raw: list[dict[int, float | int]] = [{} for _ in range(self.n)]
        for rid in (damiao.CTRL_MODE, damiao.PMAX, damiao.VMAX, damiao.TMAX, damiao.MST_ID, damiao.ESC_ID,
                    damiao.CAN_BR, damiao.SW_VER):
            self._registers(transport, rid, [damiao.read_request(cid, rid) for cid in c.command_ids], raw)
        units = damiao.timeout_units(timeout_s)
        self._registers(transport, damiao.TIMEOUT,
                        [damiao.write_request(cid, damiao.TIMEOUT, units) for cid in c.command_ids], raw)
        self._registers(transport, damiao.TIMEOUT, [damiao.read_request(cid, damiao.TIMEOUT) for cid in c.command_ids],
                        raw)
        for j in range(self.n):
            want = damiao.Expected(c.command_ids[j], c.reply_ids[j], c.ranges[j].p_max, c.ranges[j].v_max,
                                   c.ranges[j].t_max, timeout_s)
            self.mismatches[j] = damiao.mismatches(j, raw[j], want, self.bus_bitrate, self.bus_fd)
        problems = [line for joint in self.mismatches for line in joint]
        if problems and strict:
            raise MotorConfigMismatch("motor configuration differs from the profile: " + "; ".join(problems))
        self.motors = [damiao.motor_config(r) | {"watchdog": "TIMEOUT (RID 9), set in RAM"} for r in raw]
        return self.motors

    def persist(self, transport: Transport) -> None:
        """damiao: store every register to flash (0xAA), motors disabled; classic firmware has no store."""
        if self.config.variant != "damiao":
            raise DriverError("classic MIT firmware has no register store")
        transport.send([damiao.store_request(cid) for cid in self.config.command_ids])

    def _registers(self, transport: Transport, rid: int, frames: list[can.Message],
                   into: list[dict[int, float | int]]) -> None:
        """One register of every motor: the requests, then each motor's reply (a write's is its echo)."""
        c = self.config
        transport.send(frames)
        got = transport.collect(damiao.RegisterReplies(c.reply_ids, c.command_ids, rid), self.n, c.reply_timeout_s)
        silent = [j for j in range(self.n) if j not in got]
        if silent:
            raise DriverError("no answer to a register request (RID " + f"{rid} {damiao.NAMES.get(rid, '')})".strip()
                              + " from " + ", ".join(f"joint {j + 1} (ESC_ID 0x{c.command_ids[j]:03X})" for j in silent)
                              + "; are they powered and on this bus, Damiao firmware, and do their MST_IDs match "
                                "driver.params.reply_ids?")
        for j, reply in got.items():
            into[j][rid] = reply.value

    # -- I/O phases
    def bring_up(self, transport: Transport) -> dict[int, JointState]:
        if self.motors is None:  # the preflight has not done it: the watchdogs before any enable frame
            try:
                self.configure(transport)
            except MotorConfigMismatch:
                raise
            except DriverError as exc:
                raise DriverError(f"MIT bring-up failed: {exc}; no motor was enabled") from exc
            except Exception as exc:  # noqa: BLE001 - a transport's error, as one line
                raise DriverError(f"reading the motors' configuration failed ({type(exc).__name__}: {exc}); "
                                  f"no motor was enabled") from exc
        states: dict[int, JointState] = {}
        try:
            for phase, frames in (("enable", self.enable_frames()),
                                  ("zero-torque command", self.cycle(np.zeros(self.n)).frames)):
                transport.send(frames)
                states = transport.collect(self, self.n, self.config.reply_timeout_s)
                problems = self._problems(states)
                if problems:
                    raise _BringUpRefused(f"at {phase}: {'; '.join(problems)}")
        except BaseException as exc:  # anything after the first enable frame: leave no motor enabled
            disabled = self._disable_best_effort(transport)
            if not isinstance(exc, Exception):  # KeyboardInterrupt, SystemExit: propagate as they are
                raise
            detail = str(exc) if isinstance(exc, _BringUpRefused) else f"({type(exc).__name__}: {exc})"
            what = "disable was sent to every motor" if disabled else "SENDING DISABLE FAILED, check the motors"
            raise DriverError(f"MIT bring-up failed {detail}; {what}") from exc
        self._running = True
        return states

    def _problems(self, states: dict[int, JointState]) -> list[str]:
        out = []
        for j, cid in enumerate(self.config.command_ids):
            s = states.get(j)
            if s is None:
                out.append(f"joint {j + 1} (ID 0x{cid:03X}) did not answer")
            elif s.fault is not None:
                out.append(f"joint {j + 1} (ID 0x{cid:03X}) reports fault: {s.fault}")
            elif self.config.variant == "damiao" and s.status != 0x1:
                out.append(f"joint {j + 1} (ID 0x{cid:03X}) did not enable (status: disabled)")
        return out

    def _disable_best_effort(self, transport: Transport) -> bool:
        """Disable every motor; True when the frames were sent (replies are collected but not required)."""
        try:
            transport.send(self.disable_frames())
        except Exception:
            log.exception("MIT: sending disable to every motor failed")
            return False
        try:
            transport.collect(self, self.n, self.config.reply_timeout_s)
        except Exception:
            log.exception("MIT: collecting the replies to disable failed")
        return True

    def shut_down(self, transport: Transport) -> None:
        self._running = False
        timeout = self.config.reply_timeout_s
        try:
            try:
                transport.send(self.cycle(np.zeros(self.n)).frames)
                transport.collect(self, self.n, timeout)
            except Exception:
                log.exception("MIT shut-down: zero-torque command failed; disabling anyway")
        finally:  # disable even when the zero-torque step was interrupted
            try:
                transport.send(self.disable_frames())
                answered = transport.collect(self, self.n, timeout)
                silent = [j for j in range(self.n) if j not in answered]
                if silent:  # one retry for motors that did not confirm; CAN already retransmits on error
                    log.warning("MIT shut-down: joint(s) %s did not confirm disable; retrying",
                                [j + 1 for j in silent])
                    transport.send([self.disable_frames()[j] for j in silent])
                    transport.collect(self, len(silent), timeout)
            except Exception:
                log.exception("MIT shut-down: disabling the motors failed")

    def probe(self, transport: Transport) -> dict[int, JointState]:
        c = self.config
        if c.variant == "damiao":
            frames = [frame(DAMIAO_REGISTER_ID, refresh_request(cid)) for cid in c.command_ids]
        else:  # FD is answered by every classic firmware and leaves the motor disabled
            frames = self.disable_frames()
        transport.send(frames)
        return transport.collect(self, self.n, c.reply_timeout_s)


DRIVER = MitDriver
DEVICE = MitDevice
