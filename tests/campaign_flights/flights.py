"""User flights (`flight.kind = "flights.py:by_index"`) for tests/test_campaign.py: run 0 flies a
take-off and landing through the client and returns its own metric; run 1 hangs (the campaign's
timeout must end it); run 2's process dies outright (a crash)."""
from __future__ import annotations

import os
import time


def by_index(ap, monitor, run) -> dict:
    if run.index == 1:
        time.sleep(3600)
    if run.index == 2:
        os._exit(3)
    ap.wait_ready(60)
    ap.arm()
    ap.takeoff(1.5)
    top = -min(s.position_ned_m[2] for s in monitor.samples)
    ap.land()
    assert top > 1.0, f"climbed to {top:.2f} m only"
    return {"flight.top_m": top}


def hang(ap, monitor, run) -> dict:
    """Never returns: what Ctrl-C has to stop."""
    time.sleep(3600)
    return {}
