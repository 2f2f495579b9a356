"""``regformer replay BAG``: publish a rosbag2 bag through rclpy (a ``ros2 bag play`` stand-in).

    regformer replay run.bag                        # every topic rclpy has a type for, 1x
    regformer replay run.bag --topics /points --rate 0.5 --loop
    regformer replay run.bag --clock --reliable     # /clock for use_sim_time nodes

Messages go out exactly as recorded: the serialized CDR bytes stored in the bag are published
as they are (``Publisher.publish(bytes)``), so data, header stamps and frame ids are the
recorded ones, byte for byte, and nothing is decoded on the way. They are timed by the bag's
receive (log) times, scaled by ``--rate``. With ``--clock`` a ``rosgraph_msgs/Clock`` on
``/clock`` follows the bag time (at ``HZ`` and just before every message), so nodes with
``use_sim_time`` run on bag time.

QoS: best effort by default, like a sensor driver; ``--reliable`` for reliable subscribers (a
best-effort publisher does not reach a reliable subscription; a reliable one reaches both).
With ``--loop`` the bag's stamps start over each pass: a node checking stamps (like
registration_node) rejects them as going backwards until it is reset.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional, Tuple

from .main import CliError

DEFAULT_CLOCK_HZ = 100.0
#: Seconds the publishers stay up after the last message (delivery of the tail).
LINGER_S = 1.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="rosbag2 directory (or .mcap / .db3 file)")
    parser.add_argument("--topics", nargs="+", metavar="TOPIC",
                        help="topics to publish (default: every topic whose message type rclpy "
                             "can import, e.g. the PointCloud2 and ground-truth Odometry)")
    parser.add_argument("--rate", type=float, default=1.0,
                        help="playback speed factor (default 1.0 = recorded timing)")
    parser.add_argument("--loop", action="store_true", help="start over at the end, forever")
    parser.add_argument("--clock", nargs="?", type=float, const=DEFAULT_CLOCK_HZ, default=None,
                        metavar="HZ", help=f"publish /clock with the bag time at HZ "
                                           f"(default {DEFAULT_CLOCK_HZ:g} when given alone)")
    parser.add_argument("--reliable", action="store_true",
                        help="publish with reliable QoS (default: best effort)")
    parser.add_argument("--depth", type=int, default=10, help="QoS history depth (default 10)")
    parser.add_argument("--start-delay", type=float, default=0.0, metavar="S",
                        help="seconds to wait after creating the publishers (discovery)")
    parser.add_argument("--wait-for-subscribers", type=float, default=0.0, metavar="S",
                        help="before starting, wait up to S seconds until every published "
                             "topic has a subscriber (0 = do not wait)")
    parser.add_argument("--remap", action="append", default=[], metavar="FROM:=TO",
                        help="publish topic FROM under the name TO (repeatable)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _message_class(msgtype: str):
    """'pkg/msg/Type' -> the rclpy message class (ImportError / AttributeError if absent)."""
    parts = msgtype.split("/")
    if len(parts) != 3:
        raise ImportError(f"unexpected message type name {msgtype!r}")
    pkg, kind, name = parts
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def _parse_remaps(remaps: List[str]) -> Dict[str, str]:
    out: Dict[str, str] = {}
    for r in remaps:
        src, sep, dst = r.partition(":=")
        if not sep or not src.startswith("/") or not dst.startswith("/"):
            raise CliError(f"--remap {r!r}: expected /FROM:=/TO with absolute topic names")
        out[src] = dst
    return out


def _select(bag: Path, wanted: Optional[List[str]]) -> List[Tuple[str, str, int, type]]:
    """-> [(topic, msgtype, count, rclpy class)] in bag order."""
    from ..data.bag import BagError, bag_topics

    try:
        topics = bag_topics(bag)
    except BagError as exc:
        raise CliError(str(exc)) from None
    present = ", ".join(sorted(topics)) or "none"
    if wanted:
        missing = [t for t in wanted if t not in topics]
        if missing:
            raise CliError(f"topic {missing[0]!r} is not in {bag}; topics present: {present}")
        names = list(dict.fromkeys(wanted))
    else:
        names = sorted(topics)
    chosen, skipped = [], []
    for t in names:
        info = topics[t]
        try:
            cls = _message_class(info.msgtype)
        except (ImportError, AttributeError):
            if wanted:
                raise CliError(f"topic {t!r} has type {info.msgtype}, which rclpy cannot import "
                               "here (its interface package is not installed)") from None
            skipped.append(f"{t} ({info.msgtype})")
            continue
        chosen.append((t, info.msgtype, info.count, cls))
    if skipped:
        print(f"regformer replay: skipping topics without an rclpy type: {', '.join(skipped)}",
              file=sys.stderr)
    if not chosen:
        raise CliError(f"nothing to publish from {bag}; topics present: {present}")
    return chosen


def run(args: argparse.Namespace) -> int:
    bag = Path(args.bag)
    _check_args(args, bag)
    remaps = _parse_remaps(args.remap)
    selected = _select(bag, args.topics)
    unknown_remaps = set(remaps) - {t for t, *_ in selected}
    if unknown_remaps:
        raise CliError(f"--remap {sorted(unknown_remaps)[0]!r}: not a replayed topic")

    import rclpy

    context = rclpy.context.Context()
    rclpy.init(args=[], context=context)
    node = None
    try:
        node = rclpy.create_node(f"regformer_replay_{os.getpid()}", context=context)
        pubs, clock_pub = _publishers(node, args, selected, remaps)
        _wait_for_subscribers(pubs, args.wait_for_subscribers)
        if args.start_delay:
            time.sleep(args.start_delay)
        t_start = time.monotonic()
        sent = _play(bag, args, selected, pubs, clock_pub)
        _linger(pubs, args.reliable)
        topics = ", ".join(remaps.get(t, t) for t, *_ in selected)
        print(f"regformer replay: published {sent} messages on {topics} in "
              f"{time.monotonic() - t_start:.1f} s", file=sys.stderr)
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


def _check_args(args: argparse.Namespace, bag: Path) -> None:
    if not (args.rate > 0 and args.rate < float("inf")):
        raise CliError(f"--rate must be a positive number, got {args.rate}")
    if args.clock is not None and not args.clock > 0:
        raise CliError(f"--clock HZ must be positive, got {args.clock}")
    if args.depth < 1:
        raise CliError(f"--depth must be >= 1, got {args.depth}")
    if args.start_delay < 0 or args.wait_for_subscribers < 0:
        raise CliError("--start-delay and --wait-for-subscribers must be >= 0")
    if not bag.exists():
        raise CliError(f"bag not found: {bag}")


def _publishers(node, args: argparse.Namespace, selected, remaps: Dict[str, str]):
    """One publisher per replayed topic (remapped; --reliable or best effort, --depth) and
    the /clock publisher with --clock -> ({bag topic: publisher}, clock publisher or None)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=args.depth,
                     reliability=(ReliabilityPolicy.RELIABLE if args.reliable
                                  else ReliabilityPolicy.BEST_EFFORT),
                     durability=DurabilityPolicy.VOLATILE)
    pubs = {t: node.create_publisher(cls, remaps.get(t, t), qos)
            for t, _type, _n, cls in selected}
    clock_pub = None
    if args.clock is not None:
        from rosgraph_msgs.msg import Clock
        clock_pub = node.create_publisher(
            Clock, "/clock", QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
    return pubs, clock_pub


def _play(bag: Path, args: argparse.Namespace, selected, pubs, clock_pub) -> int:
    """The bag once, or again and again with --loop -> messages sent."""
    total = sum(n for _t, _type, n, _c in selected)
    n_pass = 0
    sent = 0
    while True:
        n = _play_once(bag, selected, pubs, clock_pub, args.rate,
                       args.clock or DEFAULT_CLOCK_HZ, total, args.quiet, n_pass)
        if n == 0:
            raise CliError(f"{bag} holds no messages on the selected topics")
        sent += n
        n_pass += 1
        if not args.loop:
            return sent


def _linger(pubs, reliable: bool) -> None:
    """Let readers receive the tail before the publishers go away. Reliable: wait for the
    acknowledgements, at most LINGER_S in all (Fast DDS acks on its heartbeat period, so
    waiting longer only delays the exit); best effort: a short pause."""
    from rclpy.duration import Duration

    deadline = time.monotonic() + (LINGER_S if reliable else 0.2)
    for pub in pubs.values():
        left = deadline - time.monotonic()
        if reliable and left > 0:
            pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))
    time.sleep(max(0.0, deadline - time.monotonic()))


def _wait_for_subscribers(pubs, timeout: float) -> None:
    if timeout <= 0:
        return
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if all(p.get_subscription_count() > 0 for p in pubs.values()):
            return
        time.sleep(0.05)
    lonely = [p.topic_name for p in pubs.values() if p.get_subscription_count() == 0]
    print(f"regformer replay: no subscriber after {timeout:g} s on {', '.join(lonely)}; "
          "publishing anyway", file=sys.stderr)


def _play_once(bag: Path, selected, pubs, clock_pub, rate: float, clock_hz: float, total: int,
               quiet: bool, n_pass: int) -> int:
    from tqdm import tqdm

    from ..data.bag import BagError, iter_bag_messages

    clock_msg = None
    if clock_pub is not None:
        from rosgraph_msgs.msg import Clock
        clock_msg = Clock()

    def publish_clock(bag_ns: int) -> None:
        clock_msg.clock.sec, clock_msg.clock.nanosec = divmod(int(bag_ns), 1_000_000_000)
        clock_pub.publish(clock_msg)

    period = 1.0 / clock_hz
    bar = tqdm(total=total, unit="msg", desc="replay" + (f" (pass {n_pass + 1})" if n_pass
                                                         else ""),
               disable=quiet, dynamic_ncols=True, leave=False)
    sent = 0
    bag0 = wall0 = None
    try:
        for m in iter_bag_messages(bag, [t for t, *_ in selected], deserialize=False):
            if bag0 is None:
                bag0, wall0 = m.stamp_ns, time.monotonic()
            due = wall0 + (m.stamp_ns - bag0) * 1e-9 / rate
            while True:
                now = time.monotonic()
                if now >= due:
                    break
                if clock_msg is not None:
                    publish_clock(bag0 + int((now - wall0) * rate * 1e9))
                    time.sleep(min(period, due - now))
                else:
                    time.sleep(due - now)
            if clock_msg is not None:
                publish_clock(m.stamp_ns)
            pubs[m.topic].publish(m.rawdata)
            sent += 1
            bar.update(1)
            if sent % 20 == 0:
                bar.set_postfix_str(f"bag t={(m.stamp_ns - bag0) * 1e-9:.1f} s", refresh=False)
    except BagError as exc:
        raise CliError(str(exc)) from None
    finally:
        bar.close()
    return sent
