"""The bus (bus.py): publication order, and subscriptions made after a topic was published."""

from __future__ import annotations

from autopilot.bus import Bus


def test_subscribers_in_order_then_all_topic_ones_and_later_subscriptions_get_the_next_publication():
    """publish() routes a topic through a tuple made at its first publication: a subscription made
    after that (a topic's or every topic's) must still get the next one."""
    bus, got = Bus(), []
    bus.subscribe("/a", lambda topic, msg: got.append(("a1", msg)))
    bus.publish("/a", 1)
    bus.publish("/b", 0)
    bus.subscribe("/a", lambda topic, msg: got.append(("a2", msg)))
    bus.subscribe_all(lambda topic, msg: got.append(("all", topic, msg)))
    bus.publish("/a", 2)
    bus.publish("/b", 3)
    bus.subscribe("/b", lambda topic, msg: got.append(("b", msg)))
    bus.publish("/b", 4)
    assert got == [("a1", 1), ("a1", 2), ("a2", 2), ("all", "/a", 2), ("all", "/b", 3), ("b", 4), ("all", "/b", 4)]
    assert bus.latest == {"/a": 2, "/b": 4}
