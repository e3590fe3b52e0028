"""A cyclic request of the master (a node-guarding request, a position query) and whether its answers keep coming.

Each request is judged when the next one is sent: unanswered by then, it counts as missed. A supervisor that runs late
sends late and judges late, so its own delay never counts as a silent controller; only requests that were sent and
went unanswered do.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class CyclicRequest:
    """A cyclic request (guard request or position query) and the answers to it, judged when the next one is sent."""

    sent_s: float | None = None
    answered: bool = False
    misses: int = 0
    first_missed_s: float | None = None

    def judge_and_renew(self, now_s: float) -> int:
        """Count the outstanding request as missed (or reset the count), start a new one at now_s; the misses."""
        if self.sent_s is not None and not self.answered:
            if self.misses == 0:
                self.first_missed_s = self.sent_s
            self.misses += 1
        elif self.sent_s is not None:
            self.misses = 0
            self.first_missed_s = None
        self.sent_s = now_s
        self.answered = False
        return self.misses

    def clear(self) -> None:
        self.sent_s = None
        self.answered = False
        self.misses = 0
        self.first_missed_s = None
