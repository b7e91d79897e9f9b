"""Topics by name: modules publish typed messages, others (and the logger) subscribe.

Synchronous and single-threaded, like a uORB callback chain run in lockstep: publish() calls every
subscriber before it returns, so the order of a control tick is the order of its publications.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any, Callable

Callback = Callable[[str, Any], None]


class Bus:
    def __init__(self) -> None:
        self._subs: dict[str, list[Callback]] = defaultdict(list)
        self._all: list[Callback] = []
        self.latest: dict[str, Any] = {}

    def subscribe(self, topic: str, callback: Callback) -> None:
        self._subs[topic].append(callback)

    def subscribe_all(self, callback: Callback) -> None:
        self._all.append(callback)

    def publish(self, topic: str, msg: Any) -> None:
        self.latest[topic] = msg
        for cb in self._subs.get(topic, ()):
            cb(topic, msg)
        for cb in self._all:
            cb(topic, msg)
