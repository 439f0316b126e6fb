"""The project's one seam to ROS: rospy (ROS 1) or rclpy (ROS 2) behind one small interface.

:func:`ros_flavour` says which client library is importable. A ROS 1 installed from the
system packages (Debian/Ubuntu ``ros-core`` + ``python3-rospy``, for ``/usr/bin/python3``)
is found even when the project runs in a virtual environment: its ``dist-packages``
folder is *appended* to ``sys.path`` (never prepended, and without running its ``.pth``
files), so numpy, Pillow, PyYAML etc. still come from the environment, and only what
the environment lacks (rospy, genpy, the message packages) comes from the system.

:func:`connect` gives a :class:`RosClient` (a started node): ``subscribe``,
``publisher``, ``has_subscribers``, ``now``, ``shutdown``, and the message classes
(``sensor_msgs``, ``geometry_msgs``, ``std_msgs``, ``visualization_msgs``) which have
the same module names and fields in both ROS versions; the few differences (header
stamps, durations, ``uint8[]`` data, QoS, signals, spinning) live here only.
"""

from __future__ import annotations

import glob
import importlib
import importlib.util
import os
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

# where a system ROS 1 puts its Python packages: Debian/Ubuntu packages, or ROS's own apt repository
SYSTEM_ROS_PATHS = ("/usr/lib/python3/dist-packages", *sorted(glob.glob("/opt/ros/*/lib/python3/dist-packages")))
SHUTDOWN_WAIT_S = 0.3  # rospy's own shutdown joins a server thread for 0.5 s more; the process is exiting anyway


def _importable(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


def add_system_ros_path() -> list[str]:
    """Append the system ROS folders that hold rospy to ``sys.path``; return those added."""
    added = []
    for p in SYSTEM_ROS_PATHS:
        if p not in sys.path and glob.glob(f"{p}/rospy/__init__.py"):
            sys.path.append(p)  # appended: the environment's own packages keep winning
            added.append(p)
    if added:
        importlib.invalidate_caches()
    return added


def ros_flavour() -> str | None:
    """``"rospy"``, ``"rclpy"`` or None, by what is importable (rospy first, as the original used it).

    A sourced ROS setup (``PYTHONPATH``) is used as it is; otherwise a system ROS 1 is looked for
    in :data:`SYSTEM_ROS_PATHS`.
    """
    for attempt in range(2):
        for name in ("rospy", "rclpy"):
            if _importable(name):
                return name
        if attempt == 0 and not add_system_ros_path():
            return None
    return None


def strip_ros_args(argv: Sequence[str]) -> list[str]:
    """Command-line arguments without what roslaunch / ros2 launch append for the ROS client.

    ROS 1: ``name:=value`` remappings and ``__name:=`` / ``__log:=`` / ``__ns:=`` specials.
    ROS 2: the ``--ros-args ... [--]`` block.
    """
    out: list[str] = []
    in_ros2 = False
    for a in argv:
        if in_ros2:
            if a == "--":
                in_ros2 = False
            continue
        if a == "--ros-args":
            in_ros2 = True
        elif ":=" in a and not a.startswith("-"):
            continue
        else:
            out.append(a)
    return out


class RosClient:
    """A started ROS node; subclasses wrap rospy and rclpy."""

    flavour = "ros"

    def __init__(self) -> None:
        from geometry_msgs import msg as geometry_msgs  # type: ignore[import-not-found]
        from sensor_msgs import msg as sensor_msgs  # type: ignore[import-not-found]
        from std_msgs import msg as std_msgs  # type: ignore[import-not-found]
        from visualization_msgs import msg as visualization_msgs  # type: ignore[import-not-found]

        self.sensor_msgs, self.geometry_msgs = sensor_msgs, geometry_msgs
        self.std_msgs, self.visualization_msgs = std_msgs, visualization_msgs
        self.subscriptions: list[tuple[str, Any]] = []  # (topic, handle), for state()
        self.publishers: list[tuple[str, Any]] = []

    # the interface -------------------------------------------------------------------
    def subscribe(self, topic: str, msg_class: Any, callback: Callable[[Any], None], queue: int = 1) -> Any:
        raise NotImplementedError

    def publisher(self, topic: str, msg_class: Any, queue: int = 1, latch: bool = False) -> Any:
        raise NotImplementedError

    def has_subscribers(self, pub: Any) -> bool:
        raise NotImplementedError

    def now(self) -> float:
        """The node's clock, seconds (ROS time: simulated time when the system uses it)."""
        raise NotImplementedError

    def stamp(self, seconds: float) -> Any:
        """A header stamp for ``seconds``."""
        raise NotImplementedError

    def duration(self, seconds: float) -> Any:
        raise NotImplementedError

    def set_bytes(self, msg: Any, data: bytes) -> None:
        """Fill a message's ``uint8[] data`` field."""
        msg.data = data

    def shutdown(self) -> None:
        raise NotImplementedError

    def state(self) -> list[str]:
        """One line per subscription and publication: what the client library holds for it (for a node that
        receives nothing: whether bytes arrived, whether they reached a callback, whether it shut down)."""
        out = self._state_head()
        for kind, items in (("sub", self.subscriptions), ("pub", self.publishers)):
            for topic, handle in items:
                try:
                    out.append(f"{kind} {topic}: {self._topic_state(kind, topic, handle)}")
                except Exception as e:  # another library version, a destroyed node: say so, never fail diagnostics
                    out.append(f"{kind} {topic}: state unavailable ({type(e).__name__}: {e})")
        return out

    def _state_head(self) -> list[str]:
        return []

    def _topic_state(self, kind: str, topic: str, handle: Any) -> str:
        raise NotImplementedError


def stamp_seconds(stamp: Any) -> float:
    """Seconds of a ROS 1 (``secs``/``nsecs``) or ROS 2 (``sec``/``nanosec``) time stamp."""
    nsec = getattr(stamp, "nanosec", None)
    if nsec is None:
        return float(stamp.secs) + float(stamp.nsecs) * 1e-9
    return float(stamp.sec) + float(nsec) * 1e-9


class Ros1Client(RosClient):
    """rospy: one node per process, its own receive threads, XML-RPC to the master."""

    flavour = "rospy"

    def __init__(self, name: str, argv: Sequence[str], should_stop: Callable[[], bool] = lambda: False,
                 log: Callable[[str], None] = print, master_warn_s: float = 2.0) -> None:
        import rosgraph  # type: ignore[import-not-found]
        import rospy  # type: ignore[import-not-found]

        super().__init__()
        self.rospy = rospy
        uri = rosgraph.get_master_uri()
        # rospy.init_node blocks, uninterruptibly, until a master answers: wait for it here instead
        t0, warned = time.monotonic(), False
        while not _master_online(uri):
            if should_stop():
                raise InterruptedError("stopped while waiting for the ROS master")
            if not warned and time.monotonic() - t0 >= master_warn_s:
                log(f"warning: no ROS master at {uri} (start roscore, or set ROS_MASTER_URI); waiting for it")
                warned = True
            time.sleep(0.2)
        if warned:
            log(f"ROS master at {uri} is up")
        # disable_signals: SIGINT/SIGTERM stay with the program (rospy's handlers would only set its own flag)
        rospy.init_node(name, argv=list(argv), anonymous=False, disable_signals=True)
        self.node_name = rospy.get_name()

    def subscribe(self, topic, msg_class, callback, queue=1):
        # a large buffer: a 640x480 depth image is 600 KB, rospy's default buffer 64 KB
        sub = self.rospy.Subscriber(topic, msg_class, callback, queue_size=queue, buff_size=1 << 24, tcp_nodelay=True)
        self.subscriptions.append((topic, sub))
        return sub

    def publisher(self, topic, msg_class, queue=1, latch=False):
        pub = self.rospy.Publisher(topic, msg_class, queue_size=queue, latch=latch)
        self.publishers.append((topic, pub))
        return pub

    def _state_head(self):
        return [f"rospy is_shutdown {self.rospy.is_shutdown()}"]

    def _topic_state(self, kind, topic, handle):
        # rospy's internals (1.15): _SubscriberImpl / _PublisherImpl hold TCPROSTransport connections (a
        # QueuedConnection around one for a publisher with a queue), which count what they moved
        impl = handle.impl
        conns = list(impl.connections)
        cbs = f", {len(impl.callbacks)} callbacks" if kind == "sub" else ""
        return (f"closed {impl.closed}{cbs}, {len(conns)} connections"
                + "".join(f"; {_connection_state(c)}" for c in conns))

    def has_subscribers(self, pub):
        return pub.get_num_connections() > 0

    def now(self):
        return self.rospy.get_time()

    def stamp(self, seconds):
        return self.rospy.Time.from_sec(seconds)

    def duration(self, seconds):
        return self.rospy.Duration.from_sec(seconds)

    def shutdown(self):
        # unregisters from the master first (milliseconds, or an immediate refusal when the master is gone),
        # then joins rospy's threads; bounded so that a dead master or network never delays the exit
        t = threading.Thread(target=self.rospy.signal_shutdown, args=("done",), daemon=True)
        t.start()
        t.join(SHUTDOWN_WAIT_S)


def _connection_state(c: Any) -> str:
    """A rospy connection: its peer, socket, whether done, messages and bytes moved, queued and latched ones."""
    queued = getattr(c, "_queue", None)  # a QueuedConnection: messages published but not yet written
    t = getattr(c, "_connection", c)
    peer = getattr(t, "endpoint_id", None) or "?"  # a subscription's: the publisher's URI; a publication's: the caller
    return (f"{peer} socket {'open' if getattr(t, 'socket', None) is not None else 'none'} done {t.done} "
            f"msgs {t.stat_num_msg} bytes {t.stat_bytes}" + (f" queued {len(queued)}" if queued is not None else "")
            + (" latch held" if getattr(t, "latch", None) is not None else ""))


def write_state(state: Callable[[], list[str]]) -> None:
    """A SIGUSR2 handler's body: ``state()``'s lines on stderr as ``ros state: ...``, then ``ros state end``.

    A signal handler runs in the main thread wherever the signal found it, so this never raises (a failing
    ``state()`` is reported) and writes with os.write: a print could re-enter a stderr write that the signal
    interrupted (RuntimeError: reentrant call).
    """
    try:
        lines = state()
    except Exception as e:  # a client torn down meanwhile: say so, and let the process go on
        lines = [f"failed ({type(e).__name__}: {e})"]
    # a newline first: the block starts on a line of its own, whatever another thread had half-written
    data = ("\n" + "".join(f"ros state: {ln}\n" for ln in lines) + "ros state end\n").encode(errors="replace")
    try:
        while data:
            data = data[os.write(2, data):]
    except OSError:
        pass


def _master_online(uri: str, timeout: float = 1.0) -> bool:
    """Whether a ROS 1 master answers at ``uri`` (an XML-RPC getPid, bounded by ``timeout``)."""
    import xmlrpc.client
    from urllib.parse import urlparse

    u = urlparse(uri)
    try:  # a cheap TCP check first: a refused port answers at once, an unreachable host within timeout
        with socket.create_connection((u.hostname or "localhost", u.port or 11311), timeout=timeout):
            pass
        code, _msg, _pid = xmlrpc.client.ServerProxy(uri).getPid("/towel_corners_probe")
        return code == 1
    except (OSError, xmlrpc.client.Error, ValueError):
        return False


class Ros2Client(RosClient):
    """rclpy: a node spun by a single-threaded executor in a daemon thread.

    Not exercised against a real ROS 2 in this project's CI (rclpy is not installable there);
    it follows the rclpy API of Humble and later.
    """

    flavour = "rclpy"

    def __init__(self, name: str, argv: Sequence[str], **_kw: Any) -> None:
        import rclpy  # type: ignore[import-not-found]
        from rclpy.executors import SingleThreadedExecutor  # type: ignore[import-not-found]

        super().__init__()
        self.rclpy = rclpy
        try:  # Humble+: keep SIGINT/SIGTERM with the program, as with rospy
            from rclpy.signals import SignalHandlerOptions  # type: ignore[import-not-found]

            rclpy.init(args=list(argv), signal_handler_options=SignalHandlerOptions.NO)
        except (ImportError, TypeError):
            rclpy.init(args=list(argv))
        self.node = rclpy.create_node(name)
        self.node_name = self.node.get_fully_qualified_name()
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, name="rclpy-spin", daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # the context is shut down under it at exit
            pass

    def _qos(self, depth: int, sensor: bool, latch: bool = False) -> Any:
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(int(depth), 1),
                          # best effort receives from reliable and best-effort camera drivers alike
                          reliability=ReliabilityPolicy.BEST_EFFORT if sensor else ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL if latch else DurabilityPolicy.VOLATILE)

    def subscribe(self, topic, msg_class, callback, queue=1):
        sub = self.node.create_subscription(msg_class, topic, callback, self._qos(queue, sensor=True))
        self.subscriptions.append((topic, sub))
        return sub

    def publisher(self, topic, msg_class, queue=1, latch=False):
        pub = self.node.create_publisher(msg_class, topic, self._qos(queue, sensor=False, latch=latch))
        self.publishers.append((topic, pub))
        return pub

    def _topic_state(self, kind, topic, handle):
        if kind == "sub":
            return f"{self.node.count_publishers(topic)} publishers"
        return f"{handle.get_subscription_count()} subscriptions"

    def has_subscribers(self, pub):
        return pub.get_subscription_count() > 0

    def now(self):
        return self.node.get_clock().now().nanoseconds * 1e-9

    def stamp(self, seconds):
        from builtin_interfaces.msg import Time  # type: ignore[import-not-found]

        ns = int(round(seconds * 1e9))
        return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    def duration(self, seconds):
        from builtin_interfaces.msg import Duration  # type: ignore[import-not-found]

        ns = int(round(seconds * 1e9))
        return Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    def set_bytes(self, msg, data):
        import array

        msg.data = array.array("B", data)  # rclpy checks every element of other sequence types

    def shutdown(self):
        def stop() -> None:
            self.executor.shutdown(timeout_sec=SHUTDOWN_WAIT_S)
            self.node.destroy_node()
            self.rclpy.try_shutdown()

        t = threading.Thread(target=stop, daemon=True)
        t.start()
        t.join(SHUTDOWN_WAIT_S + 0.2)


def connect(flavour: str, name: str, argv: Sequence[str] | None = None, **kw: Any) -> RosClient:
    """Start a node named ``name`` with rospy or rclpy; ``argv`` carries the ROS remapping arguments."""
    argv = list(sys.argv if argv is None else argv)
    if flavour == "rospy":
        return Ros1Client(name, argv, **kw)
    if flavour == "rclpy":
        return Ros2Client(name, argv, **kw)
    raise ValueError(f"unknown ROS client library {flavour!r}")
