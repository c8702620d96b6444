"""Loaded by Python at start-up when bench/can_exchange.py puts this folder on PYTHONPATH, in the host
and in the emulated arm's child alike: it wraps the few calls that bound an exchange's phases and
appends (phase, CLOCK_MONOTONIC ns) pairs, written at exit to $HILCTL_PROBE_OUT.host / .child. Nothing
of hilctl is changed on disk; without HILCTL_PROBE_OUT this file does nothing."""

import atexit
import os
import sys
import time

if os.environ.get("HILCTL_PROBE_OUT"):
    import hilctl.plants.can as can_plant
    import hilctl.unixcan as unixcan

    records: list[tuple[str, int]] = []
    now = time.monotonic_ns

    def _wrap(owner, name, before, after=None):
        inner = getattr(owner, name)

        def wrapped(*args, **kwargs):
            records.append((before, now()))
            result = inner(*args, **kwargs)
            if after:
                records.append((after, now()))
            return result

        setattr(owner, name, wrapped)

    read = unixcan._PacketReader.read

    def read_packet(self, sock):
        result = read(self, sock)
        records.append(("packet", now()))
        return result

    unixcan._PacketReader.read = read_packet
    _wrap(unixcan.UnixCanBus, "send_batch", "send", "sent")  # the host's commands
    _wrap(can_plant.CanPlant, "exchange", "exchange", "exchanged")
    _wrap(can_plant.CanTransport, "discard_stale", "discard", "discarded")
    flush = unixcan.UnixCanServerBus.flush_tx

    def flush_replies(self):
        if self._out:
            records.append(("reply", now()))
        flush(self)

    unixcan.UnixCanServerBus.flush_tx = flush_replies

    @atexit.register
    def _dump() -> None:
        role = "child" if "hilctl.emulator_child" in " ".join(sys.argv) or sys.argv[0].endswith(
            "emulator_child.py") else "host"
        with open(f"{os.environ['HILCTL_PROBE_OUT']}.{role}", "w") as out:
            out.writelines(f"{phase} {t}\n" for phase, t in records)
