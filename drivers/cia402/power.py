"""The CiA 402 power state machine, walked over the cycle's own RPDO1 + SYNC exchanges: up to OPERATION
ENABLED at bring-up (with one fault reset), and down again at shut-down."""

import logging
import time

import canopen
from hilctl_drivers.cia402.protocol import (
    CW_DISABLE_OPERATION,
    CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    ERROR_CODE,
    EXCHANGE_TIMEOUT_S,
    FAULT,
    FAULT_REACTION_ACTIVE,
    MIN_EXCHANGE_PERIOD_S,
    NMT_PRE_OPERATIONAL,
    OPERATION_ENABLED,
    QUICK_STOP_ACTIVE,
    READY,
    SWITCHED_ON,
    TPDO1_BASE,
    TPDO2_BASE,
    WALK_LIMIT_STEPS,
    emcy_text,
    nmt_frame,
    state_of,
)
from hilctl_drivers.cia402.sdo import upload

from hilctl.driver import JointState, Transport

log = logging.getLogger(__name__)


class Refused(Exception):
    """Internal: the drives did not come up; becomes a DriverError after disabling them again."""


class PowerStateMachine:
    """The walks of Cia402Driver, which provides `config`, `n`, `_frames` (one exchange's RPDO1s and
    SYNC), `_found_sw` (each drive's statusword as bring-up found it by SDO), `_last_sw` (as the latest
    TPDO1 reported it) and `_pdos_live` (NMT start was sent)."""

    def _walk_to_operation_enabled(self, transport: Transport, nodes: list) -> dict[int, JointState]:
        """The CiA 402 power state machine over RPDO1 + SYNC exchanges with zero target torque, per drive
        from its own TPDO statusword: 0x06 → READY TO SWITCH ON, 0x07 → SWITCHED ON, 0x0F → OPERATION
        ENABLED. A drive in FAULT gets one fault reset (0x00, then 0x80: a rising edge of bit 7). Each
        drive must make its next step within step_timeout_s. 0x0F is only sent to a drive seen SWITCHED ON.

        A reply carries the state from before its own SYNC, so each step shows one exchange late and the
        command is repeated meanwhile (every command here holds the state it leads to)."""
        c, n = self.config, self.n
        step = c.step_timeout_s
        exchange_timeout = min(EXCHANGE_TIMEOUT_S, step)
        start = time.monotonic()
        limit = start + step * WALK_LIMIT_STEPS
        sw: list[int | None] = [None] * n
        last: dict[int, JointState] = {}
        since = [start] * n  # when each drive was first seen in its current state
        reset_phase: list[str | None] = [None] * n  # None, "low" (0x00 sent), "high" (0x80 sent)
        reset_at = [0.0] * n
        resets = [0] * n
        # The first controlword holds each drive where its statusword (read by SDO) found it.
        cw = [{OPERATION_ENABLED: CW_ENABLE_OPERATION, SWITCHED_ON: CW_SWITCH_ON, FAULT: CW_DISABLE_VOLTAGE,
               QUICK_STOP_ACTIVE: CW_DISABLE_VOLTAGE}.get(state_of(s), CW_SHUTDOWN) for s in self._found_sw]
        zero = [0] * n

        def who(j: int) -> str:
            return f"node {c.node_ids[j]} (joint {j + 1})"

        while True:
            started = time.monotonic()
            sent = list(cw)  # this exchange's replies predate these commands
            transport.send(self._frames(cw, zero).frames)
            states = transport.collect(self, n, exchange_timeout)
            _pace(started)
            now = time.monotonic()
            for j, s in states.items():
                if state_of(s.status) != state_of(sw[j]):
                    since[j] = now
                sw[j] = s.status
                last[j] = s
            done = True
            for j in range(n):
                state = state_of(sw[j])
                if sw[j] is None:
                    done = False
                    if now - since[j] > step:
                        pdos = f"TPDO1 0x{TPDO1_BASE + c.node_ids[j]:03X}" + (
                            f" + TPDO2 0x{TPDO2_BASE + c.node_ids[j]:03X}" if c.velocity_pdo else "")
                        raise Refused(f"{who(j)}: no feedback ({pdos}) within {step:g} s of NMT start and SYNC")
                    continue
                if state in (FAULT, FAULT_REACTION_ACTIVE):
                    done = False
                    fault = last[j].fault or f"statusword 0x{sw[j]:04X}"
                    if reset_phase[j] is None:
                        if resets[j]:
                            raise Refused(f"{who(j)} faulted again after its fault reset: {fault}"
                                           f"{self._error_code_text(nodes[j])}")
                        if state == FAULT:  # fault reaction active: wait for FAULT, then reset
                            log.warning("CiA 402 %s in FAULT at bring-up (%s): one fault reset", who(j), fault)
                            reset_phase[j], reset_at[j], resets[j] = "low", now, 1
                        elif now - since[j] > step:
                            raise Refused(f"{who(j)} stays in FAULT REACTION ACTIVE for {step:g} s: {fault}")
                        cw[j] = CW_DISABLE_VOLTAGE
                    else:
                        if reset_phase[j] == "low":
                            reset_phase[j] = "high"
                        elif now - reset_at[j] > step:
                            raise Refused(f"{who(j)} stays in FAULT after a fault reset (0x00 then 0x80): "
                                           f"{fault}{self._error_code_text(nodes[j])}")
                        cw[j] = CW_FAULT_RESET  # held high: only the edge resets
                    continue
                reset_phase[j] = None  # a reset, if any, is complete
                if state == OPERATION_ENABLED:
                    cw[j] = CW_ENABLE_OPERATION
                    if sent[j] != CW_ENABLE_OPERATION:  # the reply predates a command that may step it back
                        done = False
                    continue
                done = False
                cw[j] = {SWITCHED_ON: CW_ENABLE_OPERATION, READY: CW_SWITCH_ON,
                         QUICK_STOP_ACTIVE: CW_DISABLE_VOLTAGE}.get(state, CW_SHUTDOWN)
                if now - since[j] > step:
                    raise Refused(f"{who(j)} still {state} {step:g} s after controlword 0x{cw[j]:02X} "
                                   f"(last statusword 0x{sw[j]:04X})")
            if done:
                return {j: last[j] for j in range(n)}
            if now > limit:
                left = ", ".join(f"{who(j)}: {state_of(sw[j])}" for j in range(n)
                                 if state_of(sw[j]) != OPERATION_ENABLED)
                raise Refused(f"drives not in OPERATION ENABLED after {now - start:.2f} s: {left}")

    @staticmethod
    def _error_code_text(node: canopen.RemoteNode) -> str:
        """', error code 0x…' from 0x603F by SDO, for a fault message; empty when it cannot be read."""
        try:
            code = upload(node, ERROR_CODE, 0, "<H")
        except Exception:  # noqa: BLE001 - only decorates an error message
            return ""
        return f", error code 0x603F = 0x{code:04X} ({emcy_text(code)})"

    def _power_down(self, transport: Transport) -> None:
        c, n = self.config, self.n
        if self._pdos_live:
            enabled = [state_of(s) == OPERATION_ENABLED for s in self._last_sw]
            self._exchange_best_effort(transport, [CW_ENABLE_OPERATION if e else CW_SHUTDOWN for e in enabled])
            self._step_down(transport, [CW_DISABLE_OPERATION if e else CW_SHUTDOWN for e in enabled],
                            (OPERATION_ENABLED,), "disable operation (0x07)")
            self._step_down(transport, [CW_SHUTDOWN] * n, (OPERATION_ENABLED, SWITCHED_ON, QUICK_STOP_ACTIVE),
                            "shutdown (0x06)")
        try:
            transport.send([nmt_frame(NMT_PRE_OPERATIONAL, nid) for nid in c.node_ids])
        except Exception:  # noqa: BLE001
            log.exception("CiA 402 shut-down: sending NMT pre-operational failed")
        self._pdos_live = False

    def _exchange_best_effort(self, transport: Transport, controlwords: list[int]) -> dict[int, JointState] | None:
        """One paced exchange; None when the transport failed (logged once per call)."""
        started = time.monotonic()
        try:
            transport.send(self._frames(controlwords, [0] * self.n).frames)
            states = transport.collect(self, self.n, min(EXCHANGE_TIMEOUT_S, self.config.step_timeout_s))
        except Exception:  # noqa: BLE001
            log.exception("CiA 402 shut-down: exchange with controlwords %s failed", controlwords)
            return None
        _pace(started)
        return states

    def _step_down(self, transport: Transport, controlwords: list[int], leave: tuple[str, ...], what: str) -> None:
        """Repeat one power-down command until no drive with a known statusword is in a state of `leave`."""
        deadline = time.monotonic() + self.config.step_timeout_s
        while True:
            if self._exchange_best_effort(transport, controlwords) is None:
                return  # the transport is broken: retrying at once would only spin
            stuck = [j for j in range(self.n) if state_of(self._last_sw[j]) in leave]
            if not stuck:
                return
            if time.monotonic() > deadline:
                log.warning("CiA 402 shut-down: %s not confirmed by %s", what,
                            ", ".join(f"node {self.config.node_ids[j]} ({state_of(self._last_sw[j])})"
                                      for j in stuck))
                return


def _pace(started: float) -> None:
    """Sleep out the rest of MIN_EXCHANGE_PERIOD_S since `started`: never flood the bus with SYNCs."""
    rest = started + MIN_EXCHANGE_PERIOD_S - time.monotonic()
    if rest > 0:
        time.sleep(rest)
