"""Status codes carried in simulation state, and the error raised from them on the host.

Inside jit a simulation cannot raise, so it ORs bits into an int32 `status` leaf of its
state; after each chunk the sweep driver reads the statuses of all members and raises a
`SimulationError` naming the member, the time and the cause.
"""

from __future__ import annotations

OK = 0
NON_FINITE = 1 << 0          # a position, velocity or force became NaN/inf
EXCESS_OVERLAP = 1 << 1      # an overlap above max_overlap (0.2 d in the shear scene)
ESCAPED = 1 << 2             # a grain left the space between the walls
NEIGHBOR_OVERFLOW = 1 << 3   # the neighbour rows or the pair list ran out of capacity
BOX_REACHED = 1 << 4         # the top wall rose to the (z-periodic) box's height

_CAUSES = {
    BOX_REACHED: ("the top wall rose to the box's height: the packing dilated to about twice "
                  "its packed height, past the room the scene's box leaves (the other causes "
                  "follow from it; a shear this fast makes a granular gas of it). A lower "
                  "packing_start gives a taller box"),
    NON_FINITE: "non-finite value (NaN or inf) in the state",
    EXCESS_OVERLAP: "overlap above the allowed threshold (time step too large or stiffness too low?)",
    ESCAPED: "a grain escaped the walls",
    NEIGHBOR_OVERFLOW: "neighbour-list overflow",
}


def describe(code: int) -> str:
    """Human-readable causes of a status bit mask."""
    code = int(code)
    causes = [text for bit, text in _CAUSES.items() if code & bit]
    unknown = code & ~sum(_CAUSES)
    if unknown:
        causes.append(f"unknown status bits {unknown:#x}")
    return "; ".join(causes) if causes else "ok"


class SimulationError(RuntimeError):
    """A simulation member hit numerical trouble; the message names member, time, cause."""

    def __init__(self, message: str, *, code: int = 0, member: dict | None = None,
                 time: float | None = None):
        super().__init__(message)
        self.code = code
        self.member = member or {}
        self.time = time
