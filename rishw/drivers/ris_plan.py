"""A plan's steps encoded ahead, one frame each, so a timing layer only writes bytes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

import firmware_protocol as fp
from rishw.drivers.ris_link import RisError


@dataclass
class PreparedStep:
    t_s: float
    seq: int
    frame: bytes
    crc: int  # TABLE_CRC of the table after this step
    rows: list[int]


@dataclass
class PreparedPlan:
    """A plan's frames, encoded ahead so the timing layer only writes bytes."""

    steps: list[PreparedStep] = field(default_factory=list)


def prepare(ris, plan) -> PreparedPlan:
    """Encode every step of a plan as one WRITE_ROWS-and-latch frame with its own seq, for the
    controller `ris` (its shape, bits, payload limit and sequence numbers)."""
    prepared = PreparedPlan()
    table = ris.check_table(plan.start_table)
    for step in plan.steps:
        new = ris.check_table(step.table)
        rows = [int(m) for m in np.flatnonzero((new != table).any(axis=1))]
        if rows:
            if len(ris.chunks(rows)) > 1:
                raise RisError(f"step at {step.t_s:g} s changes {len(rows)} rows, more than one frame holds")
            packed = ris.packed_rows(new)
            seq = ris.next_seq()
            frame = fp.encode(fp.WriteRows(rows=tuple((m, packed[m]) for m in rows), latch=True, seq=seq))
            prepared.steps.append(PreparedStep(step.t_s, seq, frame, ris.crc_of(new), rows))
        table = new
    return prepared
