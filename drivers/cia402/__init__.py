"""CANopen CiA 402 servo drives in Cyclic Synchronous Torque mode (CST, mode 10), one drive per joint.

Protocol facts: docs/can-protocols.md §2 (COB-IDs §2.1, objects and units §2.2, the power state machine
§2.3, the PDO image and the cycle §2.4, the heartbeat watchdog §2.5, the `canopen` library and what
hilctl works around §2.6) and §3 (bus arithmetic).

Process image per drive, configured by `bring_up` with transmission type 1 (every SYNC):

- RPDO1 0x200+node, 4 B: controlword 0x6040 U16 LE, target torque 0x6071 I16 LE (‰ of 0x6076)
- TPDO1 0x180+node, 8 B: statusword 0x6041 U16, position actual 0x6064 I32 (increments),
  torque actual 0x6077 I16 (‰ of 0x6076)
- TPDO2 0x280+node, 4 B, only with ``velocity_pdo: true``: velocity actual 0x606C I32

A cycle is one RPDO1 per drive, then one SYNC (0x080, 0 B). The drives apply the RPDO at that SYNC
and answer it with TPDOs sampled at the SYNC, i.e. with the state from before the command: one SYNC
period of command latency is inherent to CiA 301 synchronous PDOs.

Units and signs: q_joint = direction·counts/counts_per_rad + offset; v_joint = direction·counts/s /
counts_per_rad_per_s; τ_joint = direction·‰·rated_torque/1000. The driver assumes 0x6076/0x6077
describe the torque *at the joint* (output-side scaling in the drive, or a direct drive); a gear
between motor and joint must be folded into the drive's configuration.

Velocity: without ``velocity_pdo`` the drives send no velocity and JointState.v is NaN — the host
differentiates q. With it, a joint's state spans two frames: `decode` keeps TPDO1 until the TPDO2 of
the same SYNC arrives (CiA 301 sends TPDO1 first; its lower COB-ID also wins arbitration) and returns
the merged state on TPDO2 (TPDO1 alone decodes to None). `cycle` forgets a TPDO1 left over from the
previous cycle, so a TPDO2 never gets paired with an older TPDO1.

Parameters (the profile's ``driver.params``; per-joint keys take one value or a list of n_joints):

=========================  =============================================================  ==========
key                        meaning                                                        default
=========================  =============================================================  ==========
node_ids                   CANopen node-ID of each joint's drive, unique, 1..127          required
counts_per_rad             position increments per rad of the drive (0x6064 units)        required
rated_torque_mNm           0x6076 per joint, mNm; bring-up refuses a drive reporting      read from
                           another value                                                  the drive
max_torque_permille        ±clamp of the target torque and 0x6072, ‰ of rated, 1..32767   1000
velocity_pdo               map 0x606C into TPDO2                                          false
counts_per_rad_per_s       0x606C units per rad/s (required with velocity_pdo)            —
direction                  +1 or -1 per joint                                             1
offset                     rad per joint, added after direction                           0
step_timeout_s             limit for each state-machine step / fault reset, (0, 60] s     0.5
=========================  =============================================================  ==========

Safety behaviour worth knowing: torque commands are clamped (never wrapped) to ±max_torque_permille
and I16; a non-finite command raises SafetyFault instead of reaching the bus; after `bring_up` a
statusword other than OPERATION ENABLED decodes as a fault (a drive that quick-stops or drops out
would otherwise silently stop producing torque); a failed bring-up disables every drive again.

The package, by concern: `protocol` (COB-IDs, objects, controlwords, power states, the PDO codec),
`params` (driver.params, on the model drivers/common.py shares with the MIT driver), `dictionary` (the
object dictionary both sides use), `sdo` (bring-up's SDO work and PDO mapping), `watch` (the heartbeat and
the drives' watchdog), `power` (the power state machine's walks up and down), `host` (Cia402Driver) and
`device` (the emulated drive, Cia402Device).
"""

from hilctl_drivers.cia402.device import EMULATED_RATED_TORQUE_MNM, INJECTABLE_FAULTS, Cia402Device
from hilctl_drivers.cia402.dictionary import build_object_dictionary
from hilctl_drivers.cia402.host import Cia402Driver
from hilctl_drivers.cia402.params import KEYS, Cia402Config, parse_params
from hilctl_drivers.cia402.protocol import (
    FAULT,
    FAULT_REACTION_ACTIVE,
    NOT_READY,
    OPERATION_ENABLED,
    QUICK_STOP_ACTIVE,
    READY,
    SWITCH_ON_DISABLED,
    SWITCHED_ON,
    UNKNOWN,
    emcy_text,
    interpolation_period,
    pack_rpdo1,
    state_of,
    torque_to_permille,
    unpack_emcy,
    unpack_tpdo1,
    unpack_tpdo2,
)

__all__ = [
    "EMULATED_RATED_TORQUE_MNM", "FAULT", "FAULT_REACTION_ACTIVE", "INJECTABLE_FAULTS", "KEYS", "NOT_READY",
    "OPERATION_ENABLED", "QUICK_STOP_ACTIVE", "READY", "SWITCHED_ON", "SWITCH_ON_DISABLED", "UNKNOWN",
    "Cia402Config", "Cia402Device", "Cia402Driver", "build_object_dictionary", "emcy_text",
    "interpolation_period", "pack_rpdo1",
    "parse_params", "state_of", "torque_to_permille", "unpack_emcy", "unpack_tpdo1", "unpack_tpdo2",
]

DRIVER = Cia402Driver
DEVICE = Cia402Device
