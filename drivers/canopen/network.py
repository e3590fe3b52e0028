"""The canopen Network as the master and the simulated controllers open it.

canopen's notifier waits up to NOTIFIER_CYCLE (1 s by default) for a frame before it looks whether it should stop,
and disconnect() joins it for up to NOTIFIER_SHUTDOWN_TIMEOUT before closing the bus. A short cycle makes closing
prompt (for a few idle wake-ups a second, on any interface), and the join is kept: a receive thread still running
when its bus closes raises in that thread ("Cannot operate on a closed bus").
"""

from __future__ import annotations

from typing import cast

import can
import canopen

NOTIFIER_CYCLE_S = 0.05
NOTIFIER_SHUTDOWN_TIMEOUT_S = 1.0


def new_network() -> canopen.Network:
    network = canopen.Network()
    network.NOTIFIER_CYCLE = NOTIFIER_CYCLE_S
    network.NOTIFIER_SHUTDOWN_TIMEOUT = NOTIFIER_SHUTDOWN_TIMEOUT_S
    return network


def notifier_listeners(network: canopen.Network) -> list[can.Listener]:
    """The listeners connect() hands to the network's notifier; add to it before connect().

    canopen documents Network.listeners as a list of can.Listener objects but its annotation is inferred from the
    first element (list[MessageListener]), so a listener of another class would not type-check without this view.
    """
    return cast(list[can.Listener], network.listeners)
