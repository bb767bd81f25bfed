"""The inbox between Zenoh's callback threads and a process's main loop."""

from __future__ import annotations

import threading
import time

from fleet.transport import Inbox, Item


def test_inbox_keeps_order_and_counts_what_overflows() -> None:
    inbox = Inbox(capacity=3)
    for i in range(5):
        inbox.push(Item("t", str(i)))
    assert inbox.dropped == 2
    assert [inbox.get(timeout=0).key for _ in range(3)] == ["0", "1", "2"]
    assert inbox.get(timeout=0) is None


def test_inbox_get_waits_for_a_push_from_another_thread() -> None:
    inbox = Inbox()
    threading.Timer(0.05, inbox.push, args=(Item("t", "late"),)).start()
    t0 = time.monotonic()
    assert inbox.get(timeout=5).key == "late"
    assert time.monotonic() - t0 < 4
    t0 = time.monotonic()
    assert inbox.get(timeout=0.05) is None and time.monotonic() - t0 >= 0.04
