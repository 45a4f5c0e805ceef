"""What every benchmark prints beside its figures: the machine's load, since the cores are shared
and a figure taken under load is not the code's cost."""

from __future__ import annotations

import os


def load_average() -> str:
    """The 1-, 5- and 15-minute load averages, as `uptime` prints them."""
    return " ".join(f"{x:.2f}" for x in os.getloadavg())
