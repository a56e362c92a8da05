"""The RIS controller's clock seen from the host: TIME round trips into a ClockHistory, fitted."""

from __future__ import annotations

import time

import firmware_protocol as fp
from rishw.drivers.clock_sync import ClockFit, ClockHistory
from rishw.drivers.ris_link import RisLink, RisStateError, RisTimeoutError


def sync_clock(link: RisLink, history: ClockHistory, samples: int = 16) -> ClockFit:
    """Add `samples` TIME round trips over `link` to the clock history and fit it."""
    exchange(link, history, samples)
    return fit(link, history)


def exchange(link: RisLink, history: ClockHistory, samples: int) -> None:
    """Add `samples` TIME round trips over `link` to the clock history.

    A sample is (host clock just before the write, host clock at the read that delivered
    the reply, device reading): bounds of the reading's instant even if the write is
    preempted or the link is faster than its baud. The fit adds the request's wire time to
    the first. ClockHistory holds back readings at odds with the history.
    """
    replies = accepted = 0
    for _ in range(samples):
        seq = link.next_seq()
        written, reply = link.round_trip(fp.encode(fp.Time(seq=seq)), seq)
        if not isinstance(reply, fp.TimeReply):
            continue
        replies += 1
        outcome = history.add((written, link.rx_ns, reply.t_us))
        accepted += outcome != "held"
        if outcome == "restarted":
            link.log.warning("ris clock restarted, clock history dropped", device_us=reply.t_us)
        elif outcome == "held":
            link.log.info("ris clock reading at odds with its history, held back", device_us=reply.t_us)
    if samples and not replies:
        raise RisTimeoutError(f"RIS controller at {link.url}: no reply to {samples} TIME requests; check the link")
    if samples and not accepted:
        raise RisStateError(f"RIS controller at {link.url}: its clock readings disagree with their history (the "
                            f"device may have restarted); synchronise again to confirm")


def fit(link: RisLink, history: ClockHistory) -> ClockFit:
    """The fit of the history: no use of the port, so the clock keeper does it outside its lock."""
    try:
        lead_ns = len(fp.encode(fp.Time(seq=0))) * 10e9 / link.baudrate
        return history.fit(time.monotonic_ns(), lead_ns)
    except ValueError:
        raise RisTimeoutError(f"RIS controller at {link.url}: too few TIME replies to estimate its clock; "
                              f"synchronise with more samples") from None
