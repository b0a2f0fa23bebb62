"""`hiflpc play BAG [--rate R] [--topics T ...]`: a rosbag2 bag onto the ROS graph with its
recorded timing (hiflpc_ros.io.player) and /clock: the bag's own /clock when it holds one,
else the messages' log times. Messages are published as recorded (serialized bytes)."""
from __future__ import annotations

import importlib
import sys


def add_arguments(p) -> None:
    p.add_argument("bag", metavar="BAG", help="a rosbag2 bag directory")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed (default 1: real time)")
    p.add_argument("--topics", nargs="+", default=None, metavar="TOPIC",
                   help="only these topics (default: every topic of the bag)")
    p.add_argument("--wait", type=float, default=5.0, metavar="S",
                   help="wait up to S s for a subscriber on every topic before playing")
    p.add_argument("--namespace", default="", metavar="NS",
                   help="publish the bag's topics under /NS (not /clock, /diagnostics)")


def run(args) -> int:
    from ..io.bag import BagError
    from ..io.player import BagPlayer
    try:
        player = BagPlayer(args.bag, args.topics, args.rate)
    except BagError as exc:
        print(f"hiflpc play: {exc}", file=sys.stderr)
        return 2
    import rclpy
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from ..io import codec
    rclpy.init()
    node = rclpy.create_node("player")
    pubs = {}
    q = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5000,
                   reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
    try:
        for topic, msgtype in player.topics.items():
            pkg, _, name = msgtype.split("/")
            cls = getattr(importlib.import_module(f"{pkg}.msg"), name)
            out = topic
            if args.namespace and topic not in ("/clock", "/diagnostics", "/rosout"):
                out = "/" + args.namespace.strip("/") + topic
            pubs[topic] = node.create_publisher(cls, out, q)
        clock = None
        if not player.has_clock:
            from rosgraph_msgs.msg import Clock
            clock = node.create_publisher(Clock, "/clock", q)
        B = codec.rclpy_backend()
        import time
        # let subscribers match before the first message (up to --wait s for every topic to
        # have one, then 0.5 s for their other subscriptions)
        t_wait = time.monotonic() + args.wait
        while time.monotonic() < t_wait and not all(
                p.get_subscription_count() > 0 for t, p in pubs.items() if t != "/clock"):
            time.sleep(0.05)
        time.sleep(0.5)

        def publish(topic, msgtype, raw, t_ns):
            if clock is not None:
                sec, ns = divmod(t_ns, 1_000_000_000)
                clock.publish(B[codec.CLOCK](clock=B["builtin_interfaces/msg/Time"](sec=sec, nanosec=ns)))
            pubs[topic].publish(raw)
        n = player.run(publish, should_stop=lambda: not rclpy.ok())
        time.sleep(0.5)            # let the last messages leave
        print(f"hiflpc play: {n} messages from {args.bag} at {args.rate:g}x", file=sys.stderr)
        return 0
    except KeyboardInterrupt:
        return 130
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
