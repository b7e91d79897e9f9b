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
        # Per topic, its subscribers then the all-topic ones, in the order publish() calls them: made
        # at a topic's first publication after a subscription (a dozen publications a lockstep step).
        self._route: dict[str, tuple[Callback, ...]] = {}
        self.latest: dict[str, Any] = {}

    def subscribe(self, topic: str, callback: Callback) -> None:
        self._subs[topic].append(callback)
        self._route.clear()

    def subscribe_all(self, callback: Callback) -> None:
        self._all.append(callback)
        self._route.clear()

    def publish(self, topic: str, msg: Any) -> None:
        self.latest[topic] = msg
        route = self._route.get(topic)
        if route is None:
            route = self._route[topic] = (*self._subs.get(topic, ()), *self._all)
        for cb in route:
            cb(topic, msg)
