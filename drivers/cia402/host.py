"""Host side: the cycle's codec, the drives' configuration and bring-up over SDO/NMT/PDO (the power state
machine's walks are `power`), shut-down and probe."""

from __future__ import annotations

import logging
import math
import time
from functools import partial
from typing import Any

import can
import canopen
import hilctl_drivers.cia402.watch as watch  # not `from hilctl_drivers.cia402`: the package imports this module
import numpy as np
from canopen.sdo import SdoAbortedError, SdoCommunicationError
from hilctl_drivers.cia402.dictionary import build_object_dictionary
from hilctl_drivers.cia402.params import parse_params
from hilctl_drivers.cia402.power import PowerStateMachine, Refused
from hilctl_drivers.cia402.protocol import (
    CST_SUPPORTED_BIT,
    CW_ENABLE_OPERATION,
    EMCY_BASE,
    ERROR_CODE,
    HEARTBEAT_BASE,
    INTERPOLATION_PERIOD,
    INTERPOLATION_TOLERANCE,
    MAX_TORQUE,
    MODE_CST,
    MODES_OF_OPERATION,
    MODES_OF_OPERATION_DISPLAY,
    NMT_PRE_OPERATIONAL,
    NMT_START,
    OBJECT_MISSING,
    OPERATION_ENABLED,
    POSITION_ACTUAL,
    RATED_TORQUE,
    READ_ONLY,
    RPDO1_BASE,
    SDO_TX_BASE,
    STATUSWORD,
    SUBINDEX_MISSING,
    SUPPORTED_DRIVE_MODES,
    SW_FAULT_BIT,
    TARGET_TORQUE,
    TORQUE_ACTUAL,
    TPDO1_BASE,
    TPDO2_BASE,
    VELOCITY_ACTUAL,
    emcy_text,
    interpolation_error,
    interpolation_period,
    pack_rpdo1,
    state_of,
    sync_frame,
    torque_to_permille,
    unpack_emcy,
    unpack_tpdo1,
    unpack_tpdo2,
)
from hilctl_drivers.cia402.sdo import configure_pdos, download, sdo, upload
from hilctl_drivers.common import frame

from hilctl.driver import (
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


class Cia402Driver(PowerStateMachine, Driver):
    """Host side. The per-cycle path (`cycle`, `decode`) is a pure codec: no canopen objects, no SDO, no
    waiting. `bring_up` and `probe` also need ``transport.canopen_network()`` (a canopen.Network on the
    transport's bus and reader thread, as hilctl.plants.can.CanTransport provides) for SDO and NMT; the
    state machine itself runs over the transport's send/collect, like the cycle."""

    name = "cia402"

    def __init__(self, params: dict[str, Any], n_joints: int):
        super().__init__(params, n_joints)
        self.config = c = parse_params(params, n_joints)
        self._rated: list[int | None] = list(c.rated_torque_mNm) if c.rated_torque_mNm else [None] * self.n
        self._kinds: dict[int, tuple[str, int]] = {}
        for j, nid in enumerate(c.node_ids):
            self._kinds[TPDO1_BASE + nid] = ("tpdo1", j)
            self._kinds[EMCY_BASE + nid] = ("emcy", j)
            if c.velocity_pdo:
                self._kinds[TPDO2_BASE + nid] = ("tpdo2", j)
        self._rpdo_ids = tuple(RPDO1_BASE + nid for nid in c.node_ids)
        self._pending: dict[int, JointState] = {}  # velocity_pdo: TPDO1 waiting for its TPDO2
        self._last_sw: list[int | None] = [None] * self.n  # last statusword seen per joint
        self._running = False  # between a successful bring_up and shut_down
        self._pdos_live = False  # NMT start was sent: PDOs may flow
        self._heartbeat = None  # the host's heartbeat task, from configure() to shut_down()

    # -- codec
    def rated_torque_mNm(self) -> list[int | None]:
        """0x6076 per joint as used for the ‰ conversion (from the profile, or read by bring_up)."""
        return list(self._rated)

    def _frames(self, controlwords: list[int], permille: list[int]) -> CycleFrames:
        self._pending.clear()
        frames = [frame(cob, pack_rpdo1(cw, p))
                  for cob, cw, p in zip(self._rpdo_ids, controlwords, permille, strict=True)]
        frames.append(sync_frame())
        return CycleFrames(frames, expected=self.n)

    def permille(self, tau: np.ndarray) -> list[int]:
        """Joint torques (N·m) as clamped target torques (‰ of each drive's rated torque)."""
        c = self.config
        tau = c.motor_torques(tau)  # last line of defence: a non-finite torque never reaches a drive
        if None in self._rated:
            missing = [j + 1 for j, r in enumerate(self._rated) if r is None]
            raise DriverError(f"rated torque of joint(s) {missing} unknown: set driver.params.rated_torque_mNm or "
                              f"run bring_up (it reads 0x6076)")
        return [torque_to_permille(tau[j], self._rated[j], c.max_torque_permille[j]) for j in range(self.n)]

    def cycle(self, tau: np.ndarray) -> CycleFrames:
        """RPDO1 per drive (controlword 0x0F, clamped ‰ torque), then SYNC; expects one state per drive."""
        return self._frames([CW_ENABLE_OPERATION] * self.n, self.permille(tau))

    def decode(self, msg: can.Message) -> tuple[int, JointState] | None:
        """TPDO1 (TPDO2 with velocity_pdo) → the joint's state, status = statusword, fault text when the
        fault bit is set or, after bring_up, the drive is not OPERATION ENABLED. An EMCY is a fault state
        too: q, v, tau NaN, status 0x0008 (the FAULT bits; an EMCY has no statusword); an EMCY "error
        reset" (code 0x00xx) decodes to None, as do SDO responses and heartbeats."""
        if msg.is_extended_id or msg.is_error_frame:
            return None
        kind = self._kinds.get(msg.arbitration_id)
        if kind is None:
            return None
        what, j = kind
        if msg.is_remote_frame:
            raise DecodeError(f"remote frame on 0x{msg.arbitration_id:03X} ({what} of node "
                              f"{self.config.node_ids[j]})")
        data = bytes(msg.data)
        if what == "tpdo1":
            state = self._tpdo1_state(j, *unpack_tpdo1(data))
            if self.config.velocity_pdo:
                self._pending[j] = state
                return None
            return j, state
        if what == "tpdo2":
            counts = unpack_tpdo2(data)
            state = self._pending.pop(j, None)
            if state is None:  # no TPDO1 of this cycle: an unpaired velocity is no joint state
                return None
            state.v = self.config.direction[j] * counts / self.config.counts_per_rad_per_s[j]
            return j, state
        code, register = unpack_emcy(data)
        if code & 0xFF00 == 0:  # "error reset / no error": not a fault, and no feedback either
            return None
        nid = self.config.node_ids[j]
        text = f"EMCY from node {nid}: error code 0x{code:04X} ({emcy_text(code)}), error register 0x{register:02X}"
        # An EMCY carries no statusword: status reads as the FAULT state bits, q/v/tau are unknown.
        return j, JointState(q=math.nan, v=math.nan, tau=math.nan, status=SW_FAULT_BIT, fault=text)

    def _tpdo1_state(self, j: int, sw: int, position: int, torque_permille: int) -> JointState:
        c = self.config
        self._last_sw[j] = sw
        d, rated = c.direction[j], self._rated[j]
        tau = math.nan if rated is None else d * torque_permille * rated / 1e6
        return JointState(q=c.joint_position(j, position / c.counts_per_rad[j]), v=math.nan, tau=tau, status=sw,
                          fault=self._statusword_fault(j, sw))

    def _statusword_fault(self, j: int, sw: int) -> str | None:
        nid = self.config.node_ids[j]
        if sw & SW_FAULT_BIT:
            return f"node {nid} in {state_of(sw)} (statusword 0x{sw:04X})"
        if self._running and state_of(sw) != OPERATION_ENABLED:
            return f"node {nid} left OPERATION ENABLED: {state_of(sw)} (statusword 0x{sw:04X})"
        return None

    def reply_filters(self) -> list[dict]:
        """TPDO1 (+TPDO2), EMCY, and for canopen's configuration phase SDO responses and heartbeat /
        boot-up: the transport's bus is opened with these filters and canopen shares that bus."""
        ids = []
        for nid in self.config.node_ids:
            ids += [TPDO1_BASE + nid, EMCY_BASE + nid, SDO_TX_BASE + nid, HEARTBEAT_BASE + nid]
            if self.config.velocity_pdo:
                ids.append(TPDO2_BASE + nid)
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]

    def joint_of(self, msg: can.Message) -> int | None:
        """By node-ID: a silent drive is silent on every COB-ID of its own (PDOs, SDO answers, EMCY, heartbeat)."""
        aid = msg.arbitration_id
        if msg.is_extended_id or aid & ~0x7F not in (EMCY_BASE, TPDO1_BASE, TPDO2_BASE, SDO_TX_BASE, HEARTBEAT_BASE):
            return None
        nodes = self.config.node_ids
        return nodes.index(aid & 0x7F) if aid & 0x7F in nodes else None

    def periodic_frames(self) -> list[tuple[int, float]]:
        return [(1, self._heartbeat_period_s())]

    def _heartbeat_period_s(self) -> float:
        return watch.consumer_ms(watchdog_seconds(self.params, self.period_s)) / 1000 / watch.HEARTBEATS_PER_TIMEOUT

    def bits_per_cycle(self) -> int:
        per_drive = frame_bits(4) + frame_bits(8) + (frame_bits(4) if self.config.velocity_pdo else 0)
        return self.n * per_drive + frame_bits(0)

    # -- canopen helpers
    def _network(self, transport: Transport) -> canopen.Network:
        get = getattr(transport, "canopen_network", None)
        if get is None:
            raise DriverError("the CiA 402 driver needs a transport with canopen_network() for SDO/NMT "
                              f"(got {type(transport).__name__})")
        return get()

    def _attach_nodes(self, network: canopen.Network) -> list[canopen.RemoteNode]:
        """RemoteNodes for SDO and the PDO API, attached to the network without registering them in
        network.nodes (the transport may keep nodes of its own there)."""
        nodes = []
        for nid in self.config.node_ids:
            node = canopen.RemoteNode(nid, build_object_dictionary(nid))
            node.associate_network(network)
            nodes.append(node)
        return nodes

    @staticmethod
    def _detach_nodes(network: canopen.Network, nodes: list[canopen.RemoteNode]) -> None:
        for node in nodes:
            # PdoMap.save() subscribed the maps; remove_network() does not unsubscribe them, and the
            # cyclic phase must not decode every TPDO a second time in the reader thread.
            for pdo_map in list(node.tpdo.map.values()) + list(node.rpdo.map.values()):
                if pdo_map.cob_id is not None:
                    try:
                        network.unsubscribe(pdo_map.cob_id, pdo_map.on_message)
                    except (KeyError, ValueError):
                        pass
            try:
                node.remove_network()
            except Exception:  # noqa: BLE001 - cleanup must go on for the other nodes
                log.exception("CiA 402: detaching node %d from the canopen network failed", node.id)

    # -- bring-up
    def configure(self, transport: Transport, strict: bool = True) -> list[dict]:
        """Before any enable: start the host's heartbeat, set each drive's consumer heartbeat time 0x1016
        and abort connection option 0x6007 (quick stop), read them back with what the drive says of itself
        (0x6060/0x6061, 0x6076, 0x6072, 0x1017, 0x1018); MotorConfigMismatch names every difference."""
        c = self.config
        time_ms = watch.consumer_ms(watchdog_seconds(self.params, self.period_s))
        network = self._network(transport)
        if self._heartbeat is None:
            self._heartbeat = transport.send_periodic(watch.heartbeat_frame(c.heartbeat_node_id),
                                                      self._heartbeat_period_s())
        nodes = self._attach_nodes(network)
        motors, self.mismatches = [], []
        try:
            for j, node in enumerate(nodes):
                rated = None if c.rated_torque_mNm is None else c.rated_torque_mNm[j]
                config, wrong = watch.configure_drive(j, node, c.heartbeat_node_id, time_ms, rated)
                motors.append(config)
                self.mismatches.append(wrong)
        finally:
            self._detach_nodes(network, nodes)
        problems = [line for joint in self.mismatches for line in joint]
        if problems and strict:
            raise MotorConfigMismatch("drive configuration differs from the profile: " + "; ".join(problems))
        self.motors = motors
        return motors

    def _stop_heartbeat(self) -> None:
        if self._heartbeat is not None:
            try:
                self._heartbeat.stop()
            except Exception:  # noqa: BLE001 - the bus may be gone already
                log.exception("CiA 402: stopping the host's heartbeat failed")
            self._heartbeat = None
        self.motors = None  # a next bring-up configures (and starts the heartbeat) again

    def bring_up(self, transport: Transport) -> dict[int, JointState]:
        if self.motors is None:  # the preflight has not done it: the watchdogs before any enable
            self.configure(transport)
        self._running = False
        self._pdos_live = False
        self._last_sw = [None] * self.n
        self._found_sw: list[int | None] = [None] * self.n
        network = self._network(transport)
        nodes = self._attach_nodes(network)
        try:
            try:
                for node in nodes:
                    node.nmt.send_command(NMT_PRE_OPERATIONAL)
                # Every drive's torque target to zero before configuring any: a drive still enabled from an
                # earlier session keeps its last RPDO value while pre-operational.
                for j, node in enumerate(nodes):
                    self._check_and_zero(j, node)
                for j, node in enumerate(nodes):
                    self._configure(j, node)
                for node in nodes:
                    node.nmt.send_command(NMT_START)
                self._pdos_live = True
                states = self._walk_to_operation_enabled(transport, nodes)
            except BaseException as exc:  # leave no drive enabled
                try:
                    self._power_down(transport)
                except Exception:  # noqa: BLE001 - the original error is the one to report
                    log.exception("CiA 402: disabling the drives after a failed bring-up failed")
                if not isinstance(exc, Exception):  # KeyboardInterrupt, SystemExit: as they are
                    raise
                cause = str(exc) if isinstance(exc, (DriverError, Refused)) else f"{type(exc).__name__}: {exc}"
                raise DriverError(f"CiA 402 bring-up failed: {cause}; every drive was sent disable "
                                  f"(0x07, 0x06) and NMT pre-operational") from exc
        finally:
            self._detach_nodes(network, nodes)
        self._running = True
        return states

    def _check_and_zero(self, j: int, node: canopen.RemoteNode) -> None:
        """The drive answers, supports CST, and its target torque is 0."""
        nid = node.id
        modes = None
        try:
            modes = upload(node, SUPPORTED_DRIVE_MODES, 0, "<L")
        except SdoAbortedError as exc:  # optional on some firmware; 0x6061 is the real check
            log.warning("CiA 402 node %d: cannot read supported drive modes 0x6502 (%s)", nid, exc)
        except SdoCommunicationError as exc:
            raise DriverError(f"node {nid} (joint {j + 1}): no SDO answer reading 0x6502 ({exc}); is the "
                              f"drive powered and node-ID {nid} right?") from None
        if modes is not None and not modes & CST_SUPPORTED_BIT:
            raise DriverError(f"node {nid} (joint {j + 1}): does not support cyclic synchronous torque "
                              f"(0x6502 = 0x{modes:08X}, bit 9 clear)")
        sdo(node, j, "writing target torque 0x6071 = 0", partial(download, node, TARGET_TORQUE, 0, "<h", 0))
        # Before any controlword: where the drive stands, so that the walk holds it there instead of
        # stepping a drive found switched on or enabled back with a blind 0x06.
        self._found_sw[j] = sdo(node, j, "reading statusword 0x6041", partial(upload, node, STATUSWORD, 0, "<H"))

    def _configure(self, j: int, node: canopen.RemoteNode) -> None:
        """SDO phase for one drive (NMT pre-operational): torque limit, rated torque, PDO image, mode 10."""
        c, nid = self.config, node.id
        limit = c.max_torque_permille[j]
        sdo(node, j, f"writing max torque 0x6072 = {limit}", partial(download, node, MAX_TORQUE, 0, "<H", limit))
        got = sdo(node, j, "reading max torque 0x6072", partial(upload, node, MAX_TORQUE, 0, "<H"))
        if got != limit:
            raise DriverError(f"node {nid} (joint {j + 1}): max torque 0x6072 reads {got} after writing {limit}")

        rated = sdo(node, j, "reading motor rated torque 0x6076", partial(upload, node, RATED_TORQUE, 0, "<L"))
        if rated <= 0:
            raise DriverError(f"node {nid} (joint {j + 1}): motor rated torque 0x6076 is {rated} mNm; torque "
                              f"in ‰ cannot be converted")
        if c.rated_torque_mNm is not None and rated != c.rated_torque_mNm[j]:
            raise DriverError(f"driver.params.rated_torque_mNm[{j}]: {c.rated_torque_mNm[j]} mNm, but node {nid} "
                              f"reports 0x6076 = {rated} mNm; fix the profile (the ‰ scale depends on it)")
        self._rated[j] = rated

        configure_pdos(self.config, j, node)
        self._set_interpolation_period(j, node)

        # The op_mode setter swallows errors: write 0x6060 and read 0x6061 back ourselves.
        sdo(node, j, "writing modes of operation 0x6060 = 10",
             partial(download, node, MODES_OF_OPERATION, 0, "<b", MODE_CST))
        deadline = time.monotonic() + c.step_timeout_s
        while True:
            shown = sdo(node, j, "reading modes of operation display 0x6061",
                         partial(upload, node, MODES_OF_OPERATION_DISPLAY, 0, "<b"))
            if shown == MODE_CST:
                break
            if time.monotonic() > deadline:
                raise DriverError(f"node {nid} (joint {j + 1}): modes of operation display 0x6061 = {shown} "
                                  f"{c.step_timeout_s:g} s after writing 0x6060 = 10 (CST)")
            time.sleep(0.005)

    def _set_interpolation_period(self, j: int, node: canopen.RemoteNode) -> None:
        """0x60C2 = the cycle period, the time the drive is to expect between SYNCs (CiA 402): its index
        (sub 2) where it differs, then its value (sub 1), read back. The object is optional: a drive
        without it is let through with a warning. A drive whose index is read-only gets the value for
        its own, if that comes within INTERPOLATION_TOLERANCE of the period; one that refuses otherwise,
        keeps another value, or cannot come that near is refused (and given its index back)."""
        if self.period_s is None:  # no cycle to match (a probe)
            return
        nid, period = node.id, self.period_s
        value, index = interpolation_period(period)

        def refused(why: str) -> DriverError:
            return DriverError(f"node {nid} (joint {j + 1}): interpolation time period 0x60C2: {why}")

        try:
            try:
                found = upload(node, INTERPOLATION_PERIOD, 2, "<b")
            except SdoAbortedError as exc:
                if exc.code not in (OBJECT_MISSING, SUBINDEX_MISSING):
                    raise refused(f"reading its index (sub 2) refused: {exc}") from None
                log.warning("CiA 402 node %d: no interpolation time period 0x60C2 with an index (sub 2) (%s); the "
                            "drive keeps its own idea of the SYNC period", nid, exc)
                return
            if found != index:
                try:
                    download(node, INTERPOLATION_PERIOD, 2, "<b", index)
                except SdoAbortedError as exc:
                    if exc.code != READ_ONLY:
                        raise refused(f"writing its index (sub 2) = {index} refused: {exc}") from None
                    value, index = interpolation_period(period, found)
                    if interpolation_error(period, value, index) > INTERPOLATION_TOLERANCE:
                        raise refused(f"the drive keeps its index (sub 2) at {found} (read-only), and the "
                                      f"{period * 1e3:g} ms cycle is no U8 × 10^{found} s: choose a rate_hz whose "
                                      "period is one") from None
            try:
                download(node, INTERPOLATION_PERIOD, 1, "<B", value)
            except SdoAbortedError as exc:
                if index != found:
                    try:
                        download(node, INTERPOLATION_PERIOD, 2, "<b", found)
                    except Exception:  # noqa: BLE001 - the refusal is the error to report
                        log.exception("CiA 402 node %d: putting 0x60C2's index back to %d failed", nid, found)
                raise refused(f"writing {value}×10^{index} s refused: {exc}") from None
        except ValueError:  # an index the drive holds that no U8 value fits
            raise refused(f"the drive keeps its index (sub 2) at {found} (read-only), out of reach of the "
                          f"{period * 1e3:g} ms cycle") from None
        except (SdoCommunicationError, can.CanError) as exc:
            raise refused(f"no SDO answer ({exc})") from None
        got = (sdo(node, j, "reading 0x60C2 sub 1", partial(upload, node, INTERPOLATION_PERIOD, 1, "<B")),
               sdo(node, j, "reading 0x60C2 sub 2", partial(upload, node, INTERPOLATION_PERIOD, 2, "<b")))
        if got != (value, index):
            raise refused(f"reads {got[0]}×10^{got[1]} s after writing {value}×10^{index} s (the cycle period)")
        if interpolation_error(period, value, index):
            log.warning("CiA 402 node %d: the %g ms cycle is no U8×10^n s the drive takes; 0x60C2 set to %d×10^%d s",
                        nid, period * 1e3, value, index)

    # -- shut-down
    def shut_down(self, transport: Transport) -> None:
        """Zero torque (0x0F) for one cycle, then disable operation (0x07) and shut down (0x06), each with a
        SYNC and confirmed from the statuswords for up to step_timeout_s, then NMT pre-operational.
        Drives not known to be in OPERATION ENABLED get 0x06 throughout, so nothing is ever enabled here.
        Best effort: never raises."""
        self._running = False
        try:
            self._power_down(transport)
        except Exception:  # noqa: BLE001 - shut_down runs on every stop and must not raise
            log.exception("CiA 402 shut-down failed")
        self._stop_heartbeat()  # after the disable: the drives' watchdogs then see the host gone, and stay off

    # -- preflight
    def probe(self, transport: Transport) -> dict[int, JointState]:
        """Statusword, position and error code by SDO, without enabling anything; a drive that does not
        answer is missing from the result. Torque (0x6077) and velocity (0x606C, with velocity_pdo) are read
        when possible, else NaN."""
        try:
            network = self._network(transport)
        except DriverError as exc:
            log.warning("CiA 402 probe: %s", exc)
            return {}
        nodes = self._attach_nodes(network)
        states = {}
        try:
            for j, node in enumerate(nodes):
                state = self._probe_one(j, node)
                if state is not None:
                    states[j] = state
        finally:
            self._detach_nodes(network, nodes)
        return states

    def _probe_one(self, j: int, node: canopen.RemoteNode) -> JointState | None:
        c, nid = self.config, node.id
        try:
            sw = upload(node, STATUSWORD, 0, "<H")
        except SdoCommunicationError:
            return None
        except SdoAbortedError as exc:
            return JointState(math.nan, math.nan, math.nan, 0, f"node {nid} refuses to read statusword 0x6041: {exc}")

        problems = []

        def read(index: int, fmt: str, label: str, required: bool) -> int | None:
            try:
                return upload(node, index, 0, fmt)
            except (SdoCommunicationError, SdoAbortedError) as exc:
                if required:
                    problems.append(f"cannot read {label} 0x{index:04X}: {exc}")
                return None

        position = read(POSITION_ACTUAL, "<l", "position actual", True)
        error = read(ERROR_CODE, "<H", "error code", True)
        d = c.direction[j]
        q = math.nan if position is None else c.joint_position(j, position / c.counts_per_rad[j])
        rated = self._rated[j] if self._rated[j] is not None else read(RATED_TORQUE, "<L", "rated torque", False)
        torque = read(TORQUE_ACTUAL, "<h", "torque actual", False)
        tau = d * torque * rated / 1e6 if torque is not None and rated else math.nan
        v = math.nan
        if c.counts_per_rad_per_s is not None:
            velocity = read(VELOCITY_ACTUAL, "<l", "velocity actual", False)
            if velocity is not None:
                v = d * velocity / c.counts_per_rad_per_s[j]
        fault = None
        if sw & SW_FAULT_BIT:
            code = "" if error is None else f", error code 0x{error:04X} ({emcy_text(error)})"
            fault = f"node {nid} in {state_of(sw)} (statusword 0x{sw:04X}{code})"
        if problems:
            fault = "; ".join(([fault] if fault else []) + [f"node {nid}: {p}" for p in problems])
        return JointState(q=q, v=v, tau=tau, status=sw, fault=fault)
