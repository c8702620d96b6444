"""The `/hil/cycle` message: protobuf `hilctl.Cycle`, written and read in a fixed layout.

Every hilctl cycle message carries the same fields with the same number of joints, so its protobuf
encoding has the same bytes in the same places every time: `k` (sfixed64), `t` (double), then one
packed `repeated double` per array field. Writing fills a byte template; reading a block of messages
is one `np.frombuffer` and a vectorised check that every tag byte is where the layout puts it. Any
protobuf reader (Foxglove, `mcap-protobuf-support`, `google.protobuf`) decodes the same bytes
generically; a message that does not fit the layout is decoded that way too.
"""

from __future__ import annotations

import struct

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

CYCLE_FIELDS: tuple[str, ...] = tuple(
    "q_des qd_des qdd_des q_meas q_hat qd_hat a_hat d_hat e s tau_ctrl tau_applied".split()
)
TRUTH_FIELDS: tuple[str, ...] = ("q_true", "qd_true", "d_true")
EXTRA_FIELDS: tuple[str, ...] = ("d_residual",)  # only in logs written by `hilctl replay` of hardware runs
ARRAY_FIELDS = CYCLE_FIELDS + TRUTH_FIELDS + EXTRA_FIELDS
FIELD_NUMBER = {"k": 1, "t": 2} | {name: 3 + i for i, name in enumerate(ARRAY_FIELDS)}
MESSAGE_NAME = "hilctl.Cycle"

DESCRIPTIONS = {
    "k": "cycle index, 0 at the first control cycle",
    "t": "time since start of the run [s]",
    "q_des": "desired joint position [rad]",
    "qd_des": "desired joint velocity [rad/s]",
    "qdd_des": "desired joint acceleration [rad/s²]",
    "q_meas": "measured joint position [rad]",
    "q_hat": "estimated joint position (observer) [rad]",
    "qd_hat": "estimated joint velocity (observer) [rad/s]",
    "a_hat": "estimated lumped disturbance in acceleration units [rad/s²]",
    "d_hat": "estimated disturbance torque M0(q̂)·â [N·m]",
    "e": "tracking error e = q_des − q_hat [rad]",
    "s": "sliding variable [rad]; zeros for controllers without a surface",
    "tau_ctrl": "controller output torque, before safety shaping [N·m]",
    "tau_applied": "torque applied after safety shaping [N·m]",
    "q_true": "true joint position, simulation ground truth [rad]",
    "qd_true": "true joint velocity, simulation ground truth [rad/s]",
    "d_true": "true lumped disturbance M0(q)·q̈ + n0(q, q̇) − τ, simulation ground truth [N·m]",
    "d_residual": "inverse-dynamics residual M0(q)·q̈ + n0(q, q̇) − τ of the nominal model, q, q̇, q̈ from a "
                  "smoothed fit of q_meas (replayed logs without ground truth) [N·m]",
}


def file_descriptor_set() -> bytes:
    """The MCAP schema data: a FileDescriptorSet holding hilctl.Cycle (all fields, units in comments)."""
    proto = descriptor_pb2.FileDescriptorProto(name="hilctl/cycle.proto", package="hilctl", syntax="proto3")
    message = proto.message_type.add(name="Cycle")
    F = descriptor_pb2.FieldDescriptorProto
    message.field.add(name="k", number=1, type=F.TYPE_SFIXED64, label=F.LABEL_OPTIONAL)
    message.field.add(name="t", number=2, type=F.TYPE_DOUBLE, label=F.LABEL_OPTIONAL)
    for name in ARRAY_FIELDS:
        message.field.add(name=name, number=FIELD_NUMBER[name], type=F.TYPE_DOUBLE, label=F.LABEL_REPEATED)
    info = proto.source_code_info
    for i, name in enumerate(("k", "t", *ARRAY_FIELDS)):
        info.location.add(path=[4, 0, 2, i], span=[0, 0, 0], leading_comments=f" {DESCRIPTIONS[name]}\n")
    return descriptor_pb2.FileDescriptorSet(file=[proto]).SerializeToString()


def message_class(schema: bytes):
    """A protobuf class for a log's hilctl.Cycle schema, for generic decoding."""
    pool = descriptor_pool.DescriptorPool()
    for proto in descriptor_pb2.FileDescriptorSet.FromString(schema).file:
        pool.Add(proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(MESSAGE_NAME))


def _tag(number: int, wire_type: int) -> bytes:
    value, out = (number << 3) | wire_type, bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


class CycleLayout:
    """The fixed byte layout of one message with `fields` (in ARRAY_FIELDS order) of n joints each."""

    def __init__(self, fields: tuple[str, ...], n_joints: int):
        if not 0 < 8 * n_joints < 128:  # the packed length must fit one varint byte
            raise ValueError(f"n_joints must be 1..15, got {n_joints}")
        self.fields, self.n = tuple(fields), int(n_joints)
        template, data_at = bytearray(), []
        template += _tag(1, 1)
        self.k_at = len(template)
        template += bytes(8)
        template += _tag(2, 1)
        self.t_at = len(template)
        template += bytes(8)
        prefixes = []  # the tag and length bytes before each field's doubles
        for name in self.fields:
            prefixes.append(_tag(FIELD_NUMBER[name], 2) + bytes([8 * self.n]))
            template += prefixes[-1]
            data_at.append(len(template))
            template += bytes(8 * self.n)
        self.size = len(template)
        self.template = np.frombuffer(bytes(template), np.uint8)
        values = np.concatenate([np.arange(a, a + 8 * self.n) for a in data_at])
        self._values = values  # byte positions of the doubles, in field order
        is_data = np.zeros(self.size, bool)
        is_data[values] = True
        is_data[self.k_at:self.k_at + 8] = is_data[self.t_at:self.t_at + 8] = True
        self._fixed = np.flatnonzero(~is_data)  # tag and length bytes: the same in every message
        self._k = np.arange(self.k_at, self.k_at + 8)
        self._t = np.arange(self.t_at, self.t_at + 8)
        # encode_one: k and t with their tags in one pack, then each field's prefix and doubles.
        self._head = struct.Struct(f"<{self.k_at}sq{self.t_at - self.k_at - 8}sd")
        self._head_tags = _tag(1, 1), _tag(2, 1)
        self._prefixes = prefixes

    def encode_block(self, k: np.ndarray, t: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Messages (B, size) uint8 of cycles k (B,), t (B,), values float64 (B, len(fields), n)."""
        count = len(k)
        raw = np.broadcast_to(self.template, (count, self.size)).copy()
        raw[:, self._k] = np.asarray(k, "<i8").reshape(count, 1).view(np.uint8)
        raw[:, self._t] = np.asarray(t, "<f8").reshape(count, 1).view(np.uint8)
        raw[:, self._values] = np.ascontiguousarray(values, "<f8").reshape(count, -1).view(np.uint8)
        return raw

    def encode_one(self, k: int, t: float, values: np.ndarray) -> bytes:
        """One message, the same bytes as encode_block's, for a few messages at a time: no fixed cost of array
        set-up (encode_block's ≈ 0.1 ms pays off over blocks of tens of cycles)."""
        data, step = memoryview(np.ascontiguousarray(values, "<f8").tobytes()), 8 * self.n
        parts = [self._head.pack(self._head_tags[0], k, self._head_tags[1], t)]
        for i, prefix in enumerate(self._prefixes):
            parts += (prefix, data[i * step:(i + 1) * step])
        return b"".join(parts)

    def encode(self, k: int, t: float, values: np.ndarray) -> bytes:
        """One message; values float64 (len(fields), n)."""
        return self.encode_block(np.array([k]), np.array([t]), np.asarray(values)[None]).tobytes()

    def decode(self, payloads: list[bytes]) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(k, t, values (N, fields, n)) of messages in this layout, or None if any message is not."""
        blob = b"".join(payloads)
        if len(blob) != self.size * len(payloads):
            return None
        raw = np.frombuffer(blob, np.uint8).reshape(len(payloads), self.size)
        if not np.array_equal(raw[:, self._fixed], np.broadcast_to(self.template[self._fixed],
                                                                    (len(payloads), self._fixed.size))):
            return None
        k = raw[:, self._k].copy().view("<i8").ravel()
        t = raw[:, self._t].copy().view("<f8").ravel()
        values = raw[:, self._values].copy().view("<f8").reshape(len(payloads), len(self.fields), self.n)
        return k, t, values


def decode_generic(cls, payloads: list[bytes], fields: tuple[str, ...], n: int):
    """The slow, general path: any valid encoding (field order, omitted defaults, unpacked arrays)."""
    k = np.zeros(len(payloads), np.int64)
    t = np.zeros(len(payloads))
    values = np.full((len(payloads), len(fields), n), np.nan)
    for i, payload in enumerate(payloads):
        msg = cls.FromString(payload)
        k[i], t[i] = msg.k, msg.t
        for j, name in enumerate(fields):
            arr = getattr(msg, name)
            if len(arr) != n:
                raise ValueError(f"{name} has {len(arr)} values in cycle {msg.k}, expected {n}")
            values[i, j] = arr
    return k, t, values
