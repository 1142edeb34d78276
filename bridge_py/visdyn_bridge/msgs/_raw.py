"""Raw-bytes serialization of `uint8[]` members for Cyclone DDS types.

Cyclone's generic sequence serializer packs a `sequence[uint8]` element by
element and returns a list (~32 ms for a 224x224 rgb8 frame, as measured in
ros2-wire.md). Its `BytesMachine` writes the
same bytes on the wire (a uint32 length, then the octets) in ~1 ms and
returns `bytes` on the way back. Swapping the member's serializer touches
Cyclone internals, so `cyclonedds` is pinned to 11.0.1 and
`bridge_py/tests/test_msgs.py` checks the bytes against the generic path.
"""

from cyclonedds.idl._machinery import (
    BytesMachine,
    PlainCdrV2SequenceOfPrimitiveMachine,
    SequenceMachine,
)


def use_raw_bytes(cls: type, member: str, bound: int | None = None) -> None:
    """Serialize `cls.member` (declared `sequence[uint8]`) as raw bytes."""
    cls.__idl__.populate()
    machines = cls.__idl__.v1_machine.members_machines
    current = machines.get(member)
    if not isinstance(
        current, (SequenceMachine, PlainCdrV2SequenceOfPrimitiveMachine, BytesMachine)
    ):
        raise TypeError(
            f"{cls.__name__}.{member}: expected a sequence[uint8] member, "
            f"found {type(current).__name__} (cyclonedds internals changed?)"
        )
    machines[member] = BytesMachine(bound)
