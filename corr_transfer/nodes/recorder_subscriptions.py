"""recorder_node's subscriptions: one TopicRecorder per recorded state topic, subscribed once it has
publishers with the QoS they offer, its messages checked and written, drained on ~/stop
(StateSubscriptions, a base of RecorderNode in nodes/recorder_node.py)."""

from __future__ import annotations

import time

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from corr_transfer.data.bags import qos_profile
from corr_transfer.data.states import StateError, state_from_message
from corr_transfer.nodes.common import message_class
from corr_transfer.robots import Robot


class TopicRecorder:
    """One robot's state topic: its subscription (made once a publisher is seen) and its QoS."""

    def __init__(self, robot: Robot) -> None:
        self.robot = robot
        self.subscription = None
        self.reliable = False
        self.offered = None  # rosbags Qos to record
        self.count = 0
        self.skipped: dict[str, int] = {}  # kind of fault -> messages not written, this bag
        self.message_type = None  # the rclpy class, to check what arrives (skip_bad)
        self.last_received = 0.0  # monotonic
        self.seen_after_stop = False


class StateSubscriptions:
    """RecorderNode's subscriptions to the robots' state topics, and what it does with their messages."""

    def _discover(self) -> None:
        """Subscribe to each topic once it has publishers, with QoS that matches all of them."""
        for topic in self.topics:
            infos = self.get_publishers_info_by_topic(topic.robot.state_topic)
            if not infos:
                continue
            reliable = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
            if topic.subscription is not None and (reliable or not topic.reliable):
                continue  # still compatible with every publisher
            if topic.subscription is not None:
                self.destroy_subscription(topic.subscription)
            first = infos[0].qos_profile
            topic.offered = qos_profile(
                reliable=first.reliability == ReliabilityPolicy.RELIABLE,
                transient_local=first.durability == DurabilityPolicy.TRANSIENT_LOCAL,
                depth=max(1, int(first.depth) or 10),
            )
            topic.reliable = reliable
            # Reliable topics get KEEP_ALL: a slow recorder then holds the writer back instead of losing data.
            qos = QoSProfile(
                history=HistoryPolicy.KEEP_ALL if reliable else HistoryPolicy.KEEP_LAST,
                depth=self.depth,
                reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                durability=DurabilityPolicy.VOLATILE,
            )
            topic.subscription = self.create_subscription(
                message_class(topic.robot.state_type),
                topic.robot.state_topic,
                lambda data, info, t=topic: self._on_message(t, data, info),
                qos,
                raw=True,
            )
            self.get_logger().info(
                f"subscribed to {topic.robot.state_topic} "
                f"({'reliable' if reliable else 'best effort'}, {len(infos)} publisher(s))"
            )

    def _on_message(self, topic: TopicRecorder, data: bytes, info) -> None:
        if self.writer is None:
            return
        sent = int(info.get("source_timestamp", 0) or 0) if isinstance(info, dict) else 0
        received = int(info.get("received_timestamp", 0) or 0) if isinstance(info, dict) else 0
        topic.last_received = time.monotonic()
        if self._stop_ns is not None and sent > self._stop_ns:
            topic.seen_after_stop = True  # in-order delivery: everything before it has arrived
            return  # published after ~/stop: belongs to no demonstration
        if sent and sent < self._start_ns:
            return  # published before ~/start
        if self.skip_bad and not self._usable(topic, data):
            return
        if topic.count == 0:
            self.writer.add_topic(topic.robot.state_topic, topic.robot.state_type, topic.offered)
        self.writer.write_raw(topic.robot.state_topic, data, received or time.time_ns(), sent or None)
        topic.count += 1

    def _usable(self, topic: TopicRecorder, data: bytes) -> bool:
        """Does the message give the robot's state? If not, count it by kind and warn (throttled per kind)."""
        from rclpy.serialization import deserialize_message

        if topic.message_type is None:
            topic.message_type = message_class(topic.robot.state_type)
        try:
            state_from_message(topic.robot, deserialize_message(data, topic.message_type))
            return True
        except StateError as exc:
            kind, text = exc.kind, str(exc)
        except Exception as exc:  # not even decodable as its type
            kind, text = "undecodable message", f"cannot decode it as {topic.robot.state_type}: {exc!r}"
        topic.skipped[kind] = topic.skipped.get(kind, 0) + 1
        report = self._throttle(
            f"{topic.robot.state_topic}: {kind}", f"not recording a message on {topic.robot.state_topic}: {text}"
        )
        if report:
            self.get_logger().warning(report)
        return False

    def _drain(self) -> int:
        """Take every message already queued on our subscriptions (not yet handed to a callback)."""
        taken = 0
        for topic in self.topics:
            sub = topic.subscription
            if sub is None:
                continue
            while True:
                try:
                    with sub.handle:
                        item = sub.handle.take_message(sub.msg_type, sub.raw)
                except Exception:  # internal API: if it is not there, the grace wait still helps
                    break
                if item is None:
                    break
                self._on_message(topic, item[0], item[1] if len(item) > 1 else {})
                taken += 1
        return taken

    def _match_publishers(self) -> list[str]:
        """Subscribe now to topics whose publishers have appeared since the last look, and wait (at
        most `match_timeout`) until every subscription is matched with the publishers the graph shows:
        a recording started before that loses the first messages. Returns the topics still unmatched."""
        self._discover()
        deadline = time.monotonic() + self.match_timeout
        while True:
            unmatched = [
                t.robot.state_topic
                for t in self.topics
                if t.subscription is not None
                and t.subscription.get_publisher_count() < len(self.get_publishers_info_by_topic(t.robot.state_topic))
            ]
            if not unmatched or time.monotonic() >= deadline:
                return unmatched
            time.sleep(0.01)
