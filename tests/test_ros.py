"""The ROS node against a live ROS 1 master: realtime.py --source ros --publish, data.capture, the launch file.

A module fixture starts ``roscore`` on a free port (ROS_MASTER_URI and ROS_HOME are set for the processes
of these tests only). ``tests/ros_peer.py`` plays the camera (frames of a tiny generated dataset, with
camera_info) and records what the node publishes; the node runs as a subprocess. Everything waits for
conditions (a line, a connection, a message count) with timeouts. Without ROS 1 (rospy, the message
packages and roscore) the live tests are skipped with the reason; the pure helpers are tested anyway.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import types
import warnings
import xmlrpc.client
from pathlib import Path

import numpy as np
import pytest

from data.capture.ros_client import strip_ros_args
from data.files.crop import CROP_SHAPE, FRAME_SHAPE
from data.files.images import read_raw_array, read_rgb
from data.synthetic.tiny import write_dataset
from tests.helpers.checkpoints import tiny_checkpoint
from utils.live.grasp import grasp_orientation
from utils.live.ros_node import FrameSlot, info_topic_for

ROOT = Path(__file__).resolve().parents[1]
INTR = (525.0, 523.0, 318.0, 242.0)  # not the Xtion defaults: the node must take them from camera_info
INTR_S = ",".join(str(v) for v in INTR)
TIMEOUT = 90.0  # generous: a node's start imports torch, slow on a busy CI machine
NUM = r"(?:[\d.]+|nan)"  # a summary of 0 frames has nan percentiles
SUMMARY = re.compile(rf"^(\d+) frames; .*; total p50 {NUM} ms p95 {NUM} ms; [\d.]+ fps; dropped (\d+) of (\d+) "
                     rf"received(?:; stamp to PoseArray p50 ({NUM}) ms p95 ({NUM}) ms)?$")


def _ros1_missing() -> str | None:
    """Why the live tests cannot run here, or None. Checked in a subprocess: this process's sys.path stays as is."""
    if shutil.which("roscore") is None:
        return ("ROS 1 not installed: no roscore on PATH (as root: apt-get install ros-core python3-rospy "
                "python3-sensor-msgs python3-geometry-msgs python3-visualization-msgs)")
    code = ("from data.capture.ros_client import ros_flavour; f = ros_flavour(); assert f == 'rospy', f; "
            "import rospy, sensor_msgs.msg, geometry_msgs.msg, std_msgs.msg, visualization_msgs.msg")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    if r.returncode:
        why = r.stderr.strip().splitlines()[-1] if r.stderr.strip() else f"exit {r.returncode}"
        return f"ROS 1 Python packages not importable: {why}"
    return None


_MISSING = _ros1_missing()
needs_ros = pytest.mark.skipif(_MISSING is not None, reason=str(_MISSING))


# --- pure helpers (no ROS needed) ----------------------------------------------------------
def test_strip_ros_args():
    argv = ["--ckpt", "m.pth", "/camera/x:=/y", "__name:=node", "__log:=/tmp/l.log", "--source", "ros",
            "--ros-args", "-r", "a:=b", "-p", "x:=1", "--", "--publish"]
    assert strip_ros_args(argv) == ["--ckpt", "m.pth", "--source", "ros", "--publish"]
    assert strip_ros_args(["--ros-args", "-r", "a:=b"]) == []


def test_info_topic_is_the_image_topics_sibling():
    assert info_topic_for("/camera/depth_registered/image_raw") == "/camera/depth_registered/camera_info"
    assert info_topic_for("/camera/depth/image_raw") == "/camera/depth/camera_info"


def test_frame_slot_latest_wins_and_counts_drops():
    slot = FrameSlot()
    assert slot.take(0.0) is None
    for i in range(5):
        slot.put(i)
    assert slot.take(0.0) == 4 and (slot.received, slot.dropped) == (5, 4)
    got = []
    t = threading.Thread(target=lambda: got.append(slot.take(30.0)))
    t.start()
    slot.put("late")  # a waiting take wakes on put, without polling
    t.join(30.0)
    assert got == ["late"] and slot.dropped == 4


def test_the_first_frame_after_a_wait_is_called_the_first():
    """A node that warned 'no depth image yet' says 'first depth image' when one comes; a stalled camera, 'again'."""
    from rosbags.typesys import Stores, get_typestore

    from tests.helpers.bags import make_msg
    from utils.live.ros_node import RosSource

    ts = get_typestore(Stores.ROS2_HUMBLE)
    log: list[str] = []
    src = RosSource("rospy", camera_timeout=1e-6, rgb_topic="none", log=log.append)
    src.client = object()  # started: no ROS needed for what follows
    msg = make_msg(ts, 2, 1.5, np.full((4, 4), 800, np.uint16), "16UC1")
    script = iter([None, msg, None, msg])

    def take(_timeout):
        item = next(script)
        if item is not None:
            src.slot.received += 1
            src.slot.last_put = 0.0  # long ago: the next empty take warns at once
        return item

    src.slot.take = take
    frames = src.__iter__()
    next(frames)
    next(frames)
    said = [ln for ln in log if not ln.startswith("warning: no camera_info")]
    assert [ln.split(" on ")[0] for ln in said] == ["warning: no depth image yet", "first depth image",
                                                   "warning: no new depth image", "depth images"], said
    assert said[1] == "first depth image on /camera/depth_registered/image_raw"
    assert said[3] == "depth images on /camera/depth_registered/image_raw again"


# --- processes ------------------------------------------------------------------------------
def _proc_net_addr(a: str) -> str:
    """``0100007F:1F90`` (an IPv4 address of /proc/net/tcp, little-endian hex) -> ``127.0.0.1:8080``; IPv6 as is."""
    host, port = a.rsplit(":", 1)
    ip = ".".join(str(int(host[i:i + 2], 16)) for i in (6, 4, 2, 0)) if len(host) == 8 else host
    return f"{ip}:{int(port, 16)}"


def socket_queues(pid: int) -> list[str]:
    """The TCP sockets of process ``pid`` with their kernel queues, from /proc: ``local -> remote state tx N rx N``.

    For a silent link: bytes waiting in a receiver's rx queue were sent but never read (the reader is stuck);
    bytes in a sender's tx queue were never taken by the other end; both empty: nothing was sent.
    """
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue  # closed meanwhile
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    states = {"01": "ESTABLISHED", "02": "SYN_SENT", "06": "TIME_WAIT", "08": "CLOSE_WAIT", "0A": "LISTEN"}
    out = []
    for table in ("tcp", "tcp6"):
        try:
            rows = Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            f = row.split()
            if f[9] not in inodes:
                continue
            tx, rx = (int(v, 16) for v in f[4].split(":"))
            out.append(f"{_proc_net_addr(f[1])} -> {_proc_net_addr(f[2])} {states.get(f[3], f[3])} tx {tx} rx {rx}")
    return sorted(out)


class Proc:
    """A subprocess whose stdout and stderr lines are collected by threads, to wait on."""

    live: list[Proc] = []  # started and not yet reaped: a failed wait shows the state of all of them

    def __init__(self, cmd: list[str], env: dict, stdin: bool = False, cwd: Path = ROOT):
        self.env = env
        self.p = subprocess.Popen(cmd, cwd=cwd, env=env, stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1,
                                  start_new_session=True)
        self.lines: dict[str, list[str]] = {"out": [], "err": []}
        self.cond = threading.Condition()
        self.threads = [threading.Thread(target=self._read, args=(k, s), daemon=True)
                        for k, s in (("out", self.p.stdout), ("err", self.p.stderr))]
        for t in self.threads:
            t.start()
        Proc.live.append(self)

    @property
    def name(self) -> str:
        return "node" if "realtime.py" in self.p.args else "peer" if "tests.ros_peer" in self.p.args else "process"

    def _read(self, key: str, stream) -> None:
        for line in stream:
            with self.cond:
                self.lines[key].append(line.rstrip("\n"))
                self.cond.notify_all()
        with self.cond:
            self.cond.notify_all()

    def wait_line(self, pattern: str, key: str = "err", count: int = 1, timeout: float = TIMEOUT) -> str:
        rx = re.compile(pattern)

        def found():
            hits = [ln for ln in self.lines[key] if rx.search(ln)]
            return hits[count - 1] if len(hits) >= count else None

        with self.cond:
            ok = self.cond.wait_for(lambda: found() is not None or self.p.poll() is not None, timeout)
            hit = found()
        if hit is None:
            err = self.lines["err"]
            head = "\n".join(err[:10]) + ("\n..." if len(err) > 40 else "")
            tail = "\n".join(err[max(10, len(err) - 30):])
            # raised, not asserted: pytest shortens an assert statement's message, and these lines are the point
            raise AssertionError(f"no line {pattern!r} (x{count}) on std{key} within {timeout} s (ok {ok}); "
                                 f"exit {self.p.poll()}; stderr:\n{head}\n{tail}" + self.diagnostics()
                                 + ros_log_tail(self.env))
        return hit

    def diagnostics(self) -> str:
        """Of every live node and peer (this one first): its threads' stacks, its ROS client's state per topic
        and its TCP sockets' queues."""
        procs = [self] + [p for p in Proc.live if p is not self and p.p.poll() is None]
        return "".join(p.stacks() + p.ros_state_text() + p.sockets() for p in procs)

    def ros_state_text(self) -> str:
        lines = self.ros_state()
        return f"\n--- {self.name} ros state:\n" + "\n".join(lines) if lines else ""

    def ros_state(self, timeout: float = 10.0) -> list[str]:
        """The ``ros state:`` lines realtime.py and the peer print on SIGUSR2 (callback counts, and per topic
        rospy's connections with the messages and bytes each moved); [] for other processes."""
        if self.p.poll() is not None or self.name == "process":
            return []
        n = len(self.lines["err"])
        self.p.send_signal(signal.SIGUSR2)
        with self.cond:
            self.cond.wait_for(lambda: "ros state end" in self.lines["err"][n:], timeout)
            got = [ln for ln in self.lines["err"][n:] if ln.startswith("ros state")]
        return got if "ros state end" in got else [*got, f"(no 'ros state end' within {timeout} s)"]

    def sockets(self) -> str:
        if self.p.poll() is not None:
            return ""
        try:
            rows = socket_queues(self.p.pid)
        except OSError as e:
            rows = [f"(unreadable: {e})"]
        return f"\n--- {self.name} sockets (pid {self.p.pid}):\n" + "\n".join(rows)

    def stacks(self) -> str:
        """The thread stacks of realtime.py or the peer (both dump them on SIGUSR1), for a failure's message."""
        if self.p.poll() is not None or self.name == "process":
            return ""
        n = len(self.lines["err"])
        self.p.send_signal(signal.SIGUSR1)
        with self.cond:  # the dump ends with the main thread's stack, after a "Current thread" header
            self.cond.wait_for(lambda: any("Current thread" in ln for ln in self.lines["err"][n:]), 10.0)
            for _ in range(40):  # then its frames, as fast as the reader threads take them
                if not self.cond.wait(0.5):
                    break
            return f"\n--- {self.name} threads:\n" + "\n".join(self.lines["err"][n:])

    def cpu_s(self) -> float:
        f = Path(f"/proc/{self.p.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")

    def finish(self, timeout: float = 30.0) -> int:
        rc = self.p.wait(timeout)
        for t in self.threads:
            t.join(timeout)
        self._forget()
        return rc

    def kill(self) -> None:
        if self.p.poll() is None:
            os.killpg(self.p.pid, signal.SIGKILL)  # our own session: the process and nothing else
            self.p.wait(30)
        self._forget()

    def _forget(self) -> None:
        if self in Proc.live:
            Proc.live.remove(self)


class Peer(Proc):
    """tests/ros_peer.py: the camera and the recorder, one JSON command per line."""

    def __init__(self, env: dict, data: Path, topics: dict[str, str], out_ns: str = ""):
        cmd = [sys.executable, "-m", "tests.ros_peer", "--dir", str(data), "--depth_topic", topics["depth"],
               "--rgb_topic", topics["rgb"], "--info_topic", topics["info"], "--intrinsics", INTR_S,
               "--out_ns", out_ns]
        super().__init__(cmd, env, stdin=True)
        self.answered = 0
        assert json.loads(self.wait_line(r"^\{", key="out"))["ready"]

    def ask(self, timeout: float = TIMEOUT, **cmd) -> dict:
        self.p.stdin.write(json.dumps(cmd) + "\n")
        self.p.stdin.flush()
        self.answered += 1
        return json.loads(self.wait_line(r"^\{", key="out", count=self.answered + 1, timeout=timeout))

    def close(self) -> None:
        if self.p.poll() is None:
            self.p.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
            self.p.stdin.flush()
            try:
                self.finish(30)
            except subprocess.TimeoutExpired:
                self.kill()


def ros_log_tail(env: dict, files: int = 4, lines: int = 25) -> str:
    """The ends of the newest rospy log files (connections, callbacks' errors), for a failure's message."""
    logs = sorted(Path(env.get("ROS_LOG_DIR", "/nonexistent")).rglob("*.log"), key=lambda f: f.stat().st_mtime)
    return "".join(f"\n--- {f.name}:\n" + "\n".join(f.read_text(errors="replace").splitlines()[-lines:])
                   for f in logs[-files:])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _master_pid(uri: str) -> int | None:
    try:
        code, _msg, pid = xmlrpc.client.ServerProxy(uri).getPid("/test")
        return int(pid) if code == 1 else None
    except OSError:
        return None


def _rosout_up(uri: str) -> bool:
    """Whether roscore's rosout node has subscribed to /rosout: roscore is fully up only then (the master
    answers first; every node that starts before rosout gets a connection from it later)."""
    try:
        code, _msg, (_pubs, subs, _srvs) = xmlrpc.client.ServerProxy(uri).getSystemState("/test")
    except (OSError, xmlrpc.client.Error):
        return False
    return code == 1 and any(topic == "/rosout" and "/rosout" in nodes for topic, nodes in subs)


def _parent_pid(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


def _start_roscore(home: Path) -> tuple[subprocess.Popen, dict]:
    """roscore on a free port, and the environment that points at it; retried on another port when another
    run's master takes ours between our choosing it and roscore binding it (ours then exits)."""
    for _attempt in range(5):
        port = _free_port()
        env = {**os.environ, "ROS_MASTER_URI": f"http://localhost:{port}", "ROS_HOME": str(home),
               "ROS_LOG_DIR": str(home / "log"), "ROS_HOSTNAME": "localhost", "PYTHONUNBUFFERED": "1"}
        env.pop("ROS_IP", None)
        with open(home / "roscore.log", "w") as log:
            core = subprocess.Popen(["roscore", "-p", str(port)], env=env, stdout=log, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, start_new_session=True)
        end = time.monotonic() + 60
        while core.poll() is None and time.monotonic() < end:
            pid = _master_pid(env["ROS_MASTER_URI"])
            # ours, not another run's master on the port (its nodes and ours would share names and kick each other)
            if pid is not None and _parent_pid(pid) == core.pid and _rosout_up(env["ROS_MASTER_URI"]):
                return core, env
            time.sleep(0.1)  # polls a condition: our master answers and its rosout node has subscribed
        _stop(core)
    raise AssertionError("roscore did not start on a port of its own:\n" + (home / "roscore.log").read_text())


def _stop(core: subprocess.Popen) -> None:
    if core.poll() is None:
        os.killpg(core.pid, signal.SIGINT)  # roscore stops rosmaster and rosout, its children
    try:
        core.wait(20)
    except subprocess.TimeoutExpired:
        os.killpg(core.pid, signal.SIGKILL)
        core.wait(20)


@pytest.fixture(scope="module")
def ros_env(tmp_path_factory):
    """A running roscore of our own; the environment for processes that use it (ours is left alone)."""
    core, env = _start_roscore(tmp_path_factory.mktemp("ros_home"))
    try:
        yield env
    finally:
        _stop(core)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    # the height above the table as input: corners get approach directions, poses their orientations
    return tiny_checkpoint(tmp_path_factory.mktemp("ros_ckpt") / "tiny.pth", depth_norm="plane")


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory) -> Path:
    """Six full 480x640 frames (uint16 mm depth + RGB), as an Xtion gives them."""
    return write_dataset(tmp_path_factory.mktemp("ros_data"), n_train=0, n_val=6, shape=FRAME_SHAPE) / "val_dataset"


@pytest.fixture(scope="module")
def reference(ckpt, frames_dir, ros_env) -> list[dict]:
    """What ``--source DIR`` gives for the same frames (with the camera_info's intrinsics)."""
    r = subprocess.run([sys.executable, "realtime.py", "--ckpt", str(ckpt), "--source", str(frames_dir),
                        "--threshold", "0.01", "--intrinsics", INTR_S, "--display", "off", *GRASP],
                       cwd=ROOT, env=ros_env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in r.stdout.splitlines()]
    assert len(lines) == 6 and any(x["corners"] for x in lines)
    return lines


def topics(ns: str) -> dict[str, str]:
    return {"depth": f"/{ns}/depth_registered/image_raw", "rgb": f"/{ns}/rgb/image_raw",
            "info": f"/{ns}/depth_registered/camera_info"}


# the grasp points 5 mm inside the tips: 17.7 - 5 mm outward of the peaks of a model of 25 mm tapes' centroids
GRASP = ("--grasp_inset", "5")
GRASP_MOVE_M = (25.0 / math.sqrt(2) - 5.0) / 1000.0


def node_cmd(ckpt: Path, ns: str, *extra: str) -> list[str]:
    t = topics(ns)
    return [sys.executable, "realtime.py", "--ckpt", str(ckpt), "--source", "ros", "--display", "off",
            "--threshold", "0.01", "--depth_topic", t["depth"], "--rgb_topic", t["rgb"],
            "--node_name", f"corners_{ns}", *extra]


def reprojected(xyz: list[float]) -> tuple[float, float]:
    fx, fy, cx, cy = INTR
    x, y, z = xyz
    return (y * fy / z + cy, x * fx / z + cx)  # (row, col) in the full frame


def assert_matches(poses: dict, ref: dict) -> None:
    want = [c for c in ref["corners"] if c["xyz_m"] is not None]
    assert len(poses["xyz"]) == len(want), (poses, ref)
    for xyz, c in zip(poses["xyz"], want):  # ranked by score, as the JSON line
        # each pose at the folder run's grasp point: GRASP's inset inside the tip along the approach direction,
        # so away from the detected point wherever a direction was read; at the detected point elsewhere
        assert np.allclose(xyz, c["grasp_xyz"], atol=1e-4), (xyz, c)
        if c["approach_xyz"] is None:
            assert np.allclose(reprojected(xyz), c["frame_rc"], atol=1.0), (xyz, c)
            assert xyz[2] == pytest.approx(c["depth_m"], abs=1e-4)
        else:
            moved = np.subtract(c["grasp_xyz"], c["xyz_m"])
            assert np.allclose(moved, GRASP_MOVE_M * np.asarray(c["approach_xyz"]), atol=2e-4), (moved, c)


@needs_ros
def test_roscore_fixture_never_takes_another_runs_master(tmp_path, monkeypatch):
    """A port taken by another master between choosing and binding it: the fixture moves on, never using it."""
    taken = _free_port()
    other = subprocess.Popen(["roscore", "-p", str(taken)], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, start_new_session=True,
                             env={**os.environ, "ROS_HOME": str(tmp_path / "other"), "ROS_HOSTNAME": "localhost"})
    try:
        end = time.monotonic() + 60
        while _master_pid(f"http://localhost:{taken}") is None:
            assert other.poll() is None and time.monotonic() < end
            time.sleep(0.1)  # polls a condition: the other master answers
        ports = iter([taken])
        real = _free_port
        monkeypatch.setattr(sys.modules[__name__], "_free_port", lambda: next(ports, None) or real())
        core, env = _start_roscore(tmp_path)
        try:
            uri = env["ROS_MASTER_URI"]
            assert uri != f"http://localhost:{taken}" and _parent_pid(_master_pid(uri)) == core.pid
        finally:
            _stop(core)
    finally:
        _stop(other)
        # roslaunch gives rosmaster and rosout sessions of their own, and this roscore, started without a
        # ROS_MASTER_URI for its port, was seen to leave them running: end whatever still logs under tmp_path
        _kill_processes_mentioning(str(tmp_path))
    assert not _processes_mentioning(str(tmp_path))


def _processes_mentioning(text: str) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        try:
            if d.name.isdigit() and text in (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                out.append(int(d.name))
        except OSError:
            continue  # gone meanwhile
    return out


def _kill_processes_mentioning(text: str) -> None:
    for pid in _processes_mentioning(text):
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            continue
    end = time.monotonic() + 10
    while _processes_mentioning(text) and time.monotonic() < end:
        time.sleep(0.05)  # polls a condition: the killed processes are gone


# --- the node -----------------------------------------------------------------------------------
class SilentLink(AssertionError):
    """The end-to-end test's known intermittent failure: the node alive, its camera links up, and not one
    message (not even the latched camera_info) reached its callbacks."""


SILENT_S = 45.0  # after the links are up, camera_info arrives in well under a second; 45 s means it never will
ATTEMPTS = 3
BURST = 12  # frames published back to back, faster than the node


def retry_silent_links(attempt, names: list[str]):
    """``attempt(name)`` for each name in turn until one returns; a :class:`SilentLink` is reported as a warning
    (the diagnostics in full) and the next name tried with new processes; any other failure fails at once."""
    for k, name in enumerate(names):
        try:
            return attempt(name)
        except SilentLink as e:
            if k == len(names) - 1:
                raise AssertionError(f"silent links in all {len(names)} attempts; the last:\n{e}") from None
            warnings.warn(f"attempt {k + 1} of {len(names)} ({name}): silent links, retrying with new processes:\n{e}",
                          stacklevel=2)
    raise AssertionError("no attempt")


def wait_camera_info(node: Proc, timeout: float = SILENT_S) -> None:
    """The node's first camera_info line; :class:`SilentLink` when it is alive and no callback ever ran."""
    try:
        node.wait_line(r"^camera_info from .*fx 525 fy 523 cx 318 cy 242 \(640x480\)", timeout=timeout)
    except AssertionError as e:
        if node.p.poll() is None and re.search(r"^ros state: callbacks camera_info 0, rgb 0, depth 0$", str(e), re.M):
            raise SilentLink(str(e)) from None
        raise


def test_retry_silent_links_retries_that_failure_only():
    calls = []

    def flaky(name):
        calls.append(name)
        if len(calls) < 3:
            raise SilentLink(f"nothing on {name}")
        return name

    with pytest.warns(UserWarning) as warned:
        assert retry_silent_links(flaky, ["a", "b", "c"]) == "c"
    assert calls == ["a", "b", "c"]
    assert [str(w.message) for w in warned] == [
        f"attempt {k} of 3 ({n}): silent links, retrying with new processes:\nnothing on {n}"
        for k, n in ((1, "a"), (2, "b"))]
    calls.clear()
    with pytest.raises(AssertionError, match=r"silent links in all 2 attempts; the last:\nnothing on b"):
        with pytest.warns(UserWarning):
            retry_silent_links(flaky, ["a", "b"])

    def wrong(name):
        calls.append(name)
        raise AssertionError("wrong corners")

    calls.clear()
    with pytest.raises(AssertionError, match="^wrong corners$"):
        retry_silent_links(wrong, ["a", "b", "c"])
    assert calls == ["a"]  # any other failure is never retried


class _FakeNode:
    """A Proc stand-in for wait_camera_info: alive or not, and what its failed wait says."""

    def __init__(self, alive: bool, text: str):
        self.p = types.SimpleNamespace(poll=lambda: None if alive else 1)
        self.text = text

    def wait_line(self, *_a, **_k):
        raise AssertionError(self.text)


def test_only_a_live_node_with_no_callbacks_is_a_silent_link():
    silent = "stderr:\n...\n--- node ros state:\nros state: callbacks camera_info 0, rgb 0, depth 0\nros state end"
    with pytest.raises(SilentLink):
        wait_camera_info(_FakeNode(True, silent))
    for node in (_FakeNode(False, silent),  # it died: a crash, not the silent links
                 _FakeNode(True, silent.replace("camera_info 0", "camera_info 1")),  # a callback ran
                 _FakeNode(True, "stderr:\nTraceback ...")):  # no state at all
        with pytest.raises(AssertionError) as e:
            wait_camera_info(node)
        assert type(e.value) is AssertionError


@needs_ros
def test_a_live_node_that_received_nothing_is_a_silent_link(ros_env, ckpt):
    """The signature read off a real node's diagnostics: subscribed, alive, and no camera ever published."""
    node = Proc(node_cmd(ckpt, "cam_h"), ros_env)
    try:
        node.wait_line(r"^node /corners_cam_h: waiting for ")
        with pytest.raises(SilentLink):
            wait_camera_info(node, timeout=1.0)
    finally:
        node.kill()


@needs_ros
# Known intermittent failure, not yet understood: on a loaded Intel Xeon (3 of about 12 full-suite runs) the
# node's subscriptions connect (both ends' rospy logs show each link added once) yet no message reaches its
# callbacks, not even camera_info sent again after the links are up, for 90 s; a node started afterwards in the
# same run (the stopped-camera test's) received everything. Not a port clash (the fixture refuses another run's
# master), not the latch, and since roscore counts as up only once rosout has subscribed, not a node started
# before rosout. On exactly that failure (alive, links up, no callback ever ran) the test reports the node's and
# the camera's stacks, ROS states and TCP queues as a warning and starts both again, up to ATTEMPTS times; any
# other failure fails at once. (On an AVX2 EPYC it passed in all 18 runs tried, 12 of them beside CPU load.)
def test_node_publishes_the_corners_of_the_folder_run(ros_env, ckpt, frames_dir, reference):
    got, stamps, summary = retry_silent_links(lambda ns: _publish_and_record(ros_env, ckpt, frames_dir, ns),
                                              ["cam_a", "cam_a2", "cam_a3"][:ATTEMPTS])
    poses = got["poses"]
    assert [stamps[p["stamp"]] for p in poses[:6]] == list(range(6))
    for p in poses:  # every published frame, burst included
        assert p["frame_id"] == "camera_rgb_optical_frame"
        ref = reference[stamps[p["stamp"]]]
        assert_matches(p, ref)
        # each orientation is the folder run's: x along its approach_xyz, z along its table normal
        want = [grasp_orientation(c["approach_xyz"], ref["table_normal"]) for c in ref["corners"]
                if c["xyz_m"] is not None]
        assert np.allclose(p["quat"], want, atol=2e-3), (p["quat"], want)
    assert any(q != [0.0, 0.0, 0.0, 1.0] for p in poses for q in p["quat"])  # some corner has an approach
    # the JSON String is the JSON line of realtime.py: same schema, same corners, the stamp as t
    by_t = {round(j["t"], 6): j for j in got["json"]}
    for p in poses:
        j = by_t[round(p["stamp"], 6)]
        assert set(j) == {"frame", "t", "frames_averaged", "table_normal", "corners"} and j["frames_averaged"] == 1
        assert j["corners"] == reference[stamps[p["stamp"]]]["corners"]
    for m in got["markers"]:  # clear the last frame's markers, then a sphere and a label per grasp point, and
        assert m["actions"][0] == 3 and all(t in (0, 2, 9) for t in m["types"][1:])  # an arrow per approach
        ref = by_t[round(m["stamp"], 6)]
        assert m["types"][1:].count(0) == sum(c["approach_xyz"] is not None and c["xyz_m"] is not None
                                          for c in ref["corners"])
    assert [m["xyz"] for m in got["markers"]] == [p["xyz"] for p in poses]
    assert got["image"] and all(im["encoding"] == "rgb8" and im["shape"] == [CROP_SHAPE[0], 2 * 495 + 4]
                                and im["bytes"] == im["shape"][0] * im["shape"][1] * 3 for im in got["image"])
    # the final line: frames processed, dropped of received, stamp-to-PoseArray latency
    m = SUMMARY.match(summary)
    assert m, summary
    processed, dropped, received = int(m.group(1)), int(m.group(2)), int(m.group(3))
    assert processed == len(poses) and received == 6 + BURST and processed + dropped == received
    assert dropped > 0 and m.group(4) not in (None, "nan")


def _publish_and_record(ros_env, ckpt, frames_dir, ns: str) -> tuple[dict, dict[float, int], str]:
    """One run of the end-to-end scenario under node name ``corners_<ns>``: what the camera's peer recorded,
    the stamp -> frame map, and the node's final line."""
    out_ns = f"/corners_{ns}"
    node = Proc(node_cmd(ckpt, ns, "--publish", "--poses_topic", f"{out_ns}/poses", "--json_topic", f"{out_ns}/json",
                         "--markers_topic", f"{out_ns}/markers", "--image_topic", f"{out_ns}/image", *GRASP), ros_env)
    peer = None
    try:
        peer = Peer(ros_env, frames_dir, topics(ns), out_ns=out_ns)
        assert peer.ask(cmd="wait_links", timeout=TIMEOUT)["ok"]
        wait_camera_info(node)  # latched, before any frame
        stamps: dict[float, int] = {}
        # one frame at a time, each awaited: none is dropped; frames 1, 3, 5 come without RGB
        for i in range(6):
            stamps[peer.ask(cmd="publish", i=i, rgb=i % 2 == 0)["stamp"]] = i
            assert peer.ask(cmd="wait", kind="poses", n=i + 1)["ok"]
        # a burst, faster than the node: the latest frame wins, the others are dropped (and counted)
        b = peer.ask(cmd="burst", n=BURST)
        stamps.update(zip(b["stamps"], b["frames"]))
        last = b["stamps"][-1]
        got = peer.ask(cmd="dump")
        end = time.monotonic() + TIMEOUT
        while last not in [p["stamp"] for p in got["poses"]]:  # the burst's last frame is always processed
            assert time.monotonic() < end, "the burst's last frame was never published"
            assert peer.ask(cmd="wait", kind="poses", n=len(got["poses"]) + 1)["ok"]
            got = peer.ask(cmd="dump")
        assert peer.ask(cmd="wait", kind="json", n=len(got["poses"]))["ok"]
        assert peer.ask(cmd="wait", kind="markers", n=len(got["poses"]))["ok"]
        got = peer.ask(cmd="dump")
        node.p.send_signal(signal.SIGINT)
        assert node.finish() == 130
    finally:
        if peer is not None:
            peer.close()
        node.kill()
    return got, stamps, node.lines["err"][-1]


@needs_ros
def test_stopped_camera_warns_waits_idle_and_sigterm_exits_within_a_second(ros_env, ckpt, frames_dir):
    ns = "cam_b"
    node = Proc(node_cmd(ckpt, ns, "--publish", "--camera_timeout", "1.0"), ros_env)
    peer = None
    try:
        peer = Peer(ros_env, frames_dir, topics(ns))
        assert peer.ask(cmd="wait_links", timeout=TIMEOUT)["ok"]
        node.wait_line(r"^camera_info from")
        for i in range(2):  # each frame processed before the next, and both before the camera stops
            peer.ask(cmd="publish", i=i)
            node.wait_line(r"^\{", key="out", count=i + 1)
        # the state dumps of a silent link's diagnosis (SIGUSR2), on a link that works: both ends count the frames
        depth = topics(ns)["depth"]
        got, sent = "\n".join(node.ros_state()), "\n".join(peer.ros_state())
        assert re.search(r"^ros state: callbacks camera_info [1-9]\d*, rgb 2, depth 2$", got, re.M), got
        m = re.search(rf"^ros state: sub {depth}: closed False, 1 callbacks, 1 connections; http://\S+ socket open "
                      r"done False msgs 2 bytes (\d+)$", got, re.M)
        assert m and int(m.group(1)) > 2 * 480 * 640 * 2, got  # two uint16 frames and their headers
        assert re.search(r"^ros state: rospy is_shutdown False$", got, re.M) and got.endswith("ros state end"), got
        m = re.search(rf"^ros state: pub {depth}: closed False, 1 connections; \S+ socket open done False "
                      r"msgs (\d+) bytes (\d+)(?: queued 0)?$", sent, re.M)
        assert m and int(m.group(2)) > 2 * 480 * 640 * 2, sent
        peer.close()  # the camera stops
        first = node.wait_line(r"^warning: no new depth image on /cam_b/depth_registered/image_raw for \d+\.\d s")
        # after the timeout, not before (a loaded machine may wake the node late, so no upper bound)
        assert float(re.search(r"for (\d+\.\d) s", first).group(1)) >= 1.0, first
        c0, t0 = node.cpu_s(), time.monotonic()
        node.wait_line(r"^warning: no new depth image on /cam_b/depth_registered/image_raw", count=3)
        c1, t1 = node.cpu_s(), time.monotonic()
        assert t1 - t0 >= 1.5 and (c1 - c0) / (t1 - t0) < 0.05, f"{c1 - c0:.3f} s CPU in {t1 - t0:.2f} s of waiting"
        t_sig = time.monotonic()
        node.p.send_signal(signal.SIGTERM)
        rc = node.p.wait(10)
        took = time.monotonic() - t_sig
    finally:
        if peer is not None:
            peer.close()
        node.kill()
    node.finish()
    assert rc == 128 + signal.SIGTERM and took < 1.0, f"exit {rc} after {took:.2f} s"
    m = SUMMARY.match(node.lines["err"][-1])
    assert m and (m.group(1), m.group(2), m.group(3)) == ("2", "0", "2"), node.lines["err"][-1]


@needs_ros
def test_without_a_master_the_node_warns_and_sigint_exits(ros_env, ckpt):
    env = {**ros_env, "ROS_MASTER_URI": f"http://localhost:{_free_port()}"}  # nothing listens there
    node = Proc(node_cmd(ckpt, "cam_c", "--camera_timeout", "0.5"), env)
    try:
        node.wait_line(r"^warning: no ROS master at http://localhost:\d+ .*waiting for it")
        t_sig = time.monotonic()
        node.p.send_signal(signal.SIGINT)
        rc = node.p.wait(10)
        took = time.monotonic() - t_sig
    finally:
        node.kill()
    node.finish()
    assert rc == 130 and took < 1.0, f"exit {rc} after {took:.2f} s"
    assert SUMMARY.match(node.lines["err"][-1]), node.lines["err"][-1]


@needs_ros
def test_a_failed_wait_on_the_node_shows_its_threads(ros_env, ckpt):
    """The diagnostics of a failed wait: realtime.py dumps its threads' stacks on SIGUSR1, and keeps running."""
    env = {**ros_env, "ROS_MASTER_URI": f"http://localhost:{_free_port()}"}  # nothing listens: the node waits
    node = Proc(node_cmd(ckpt, "cam_f", "--camera_timeout", "0.5"), env)
    try:
        node.wait_line(r"^warning: no ROS master")
        with pytest.raises(AssertionError) as e:
            node.wait_line(r"^a line the node never prints", timeout=1.0)
        assert node.p.poll() is None  # the dump did not stop it
    finally:
        node.kill()
    msg = str(e.value)
    assert "--- node threads:" in msg and "Current thread" in msg and "realtime.py" in msg.split("--- node threads:")[1]


def test_the_state_dump_never_raises_into_the_node(capfd, monkeypatch):
    """SIGUSR2's handler runs in the main thread wherever it is: a failing state() is reported, not raised."""
    import realtime

    class Broken:
        def state(self):
            raise RuntimeError("node destroyed")

    monkeypatch.setattr(realtime, "ROS_STATE", [Broken()])
    realtime.print_ros_state()
    monkeypatch.setattr(realtime, "ROS_STATE", [])
    realtime.print_ros_state()
    err = capfd.readouterr().err
    assert err == ("\nros state: failed (RuntimeError: node destroyed)\nros state end\n"
                   "\nros state: no ROS source\nros state end\n")


def test_socket_queues_show_bytes_sent_but_never_read():
    """The silent-link diagnostic: unread bytes sit in the receiver's rx queue, seen from /proc."""
    with socket.create_server(("127.0.0.1", 0)) as server:
        client = socket.create_connection(server.getsockname())
        conn, _ = server.accept()
        try:
            client.sendall(b"x" * 1000)
            end = time.monotonic() + 10
            port = client.getsockname()[1]
            rx = None
            while rx != 1000 and time.monotonic() < end:  # polls a condition: the bytes reach conn's queue
                rows = [r for r in socket_queues(os.getpid()) if r.startswith(f"127.0.0.1:{server.getsockname()[1]} "
                                                                             f"-> 127.0.0.1:{port} ")]
                rx = int(rows[0].rsplit(" rx ", 1)[1]) if rows else None
            assert rx == 1000, socket_queues(os.getpid())
            assert rows[0].split()[3] == "ESTABLISHED"
            assert any(r.endswith(" LISTEN tx 0 rx 0") for r in socket_queues(os.getpid()))
            conn.recv(1000)
            assert not any(r.endswith(" rx 1000") for r in socket_queues(os.getpid()))
        finally:
            conn.close()
            client.close()


@needs_ros
def test_a_failed_wait_shows_every_live_process_threads_and_sockets(ros_env, ckpt, frames_dir):
    """A failed wait on the peer shows the node's and the peer's stacks, ROS client states and TCP queues."""
    ns = "cam_g"
    node = Proc(node_cmd(ckpt, ns), ros_env)
    peer = None
    try:
        peer = Peer(ros_env, frames_dir, topics(ns))
        assert peer.ask(cmd="wait_links", timeout=TIMEOUT)["ok"]
        with pytest.raises(AssertionError) as e:
            peer.wait_line(r"^a line the peer never prints", timeout=1.0)
        assert peer.p.poll() is None and node.p.poll() is None  # the dumps stopped neither
    finally:
        if peer is not None:
            peer.close()
        node.kill()
    msg = str(e.value)
    parts = re.split(r"\n--- (node|peer) (threads|ros state|sockets)[^\n]*:\n", msg)
    got = {(parts[i], parts[i + 1]): parts[i + 2] for i in range(1, len(parts) - 2, 3)}
    assert set(got) == {(who, what) for who in ("node", "peer") for what in ("threads", "ros state", "sockets")}, parts
    assert "ros_peer.py" in got["peer", "threads"] and "realtime.py" in got["node", "threads"]
    depth = topics(ns)["depth"]  # the camera link in each end's client library
    assert f"ros state: sub {depth}: closed False, 1 callbacks, 1 connections; " in got["node", "ros state"], got
    assert f"ros state: pub {depth}: closed False, 1 connections; " in got["peer", "ros state"], got
    # the camera links, seen from both ends: established TCP sockets
    for who in ("node", "peer"):
        assert re.search(r"ESTABLISHED tx \d+ rx \d+", got[who, "sockets"]), got[who, "sockets"]


@needs_ros
def test_launch_file_starts_the_node(ros_env, ckpt, frames_dir):
    ns = "cam_d"
    env = {**ros_env, "ROS_PACKAGE_PATH": str(ROOT / "utils" / "ros_launch")}
    launch = Proc(["roslaunch", "towel_corners", "towel_corners.launch", f"ckpt:={ckpt}", f"python:={sys.executable}",
                   f"camera:={ns}", "threshold:=0.01"], env)
    peer = None
    try:
        peer = Peer(ros_env, frames_dir, topics(ns), out_ns="/towel_corners")
        assert peer.ask(cmd="wait_links", timeout=TIMEOUT)["ok"]
        launch.wait_line(r"camera_info from", key="err")
        peer.ask(cmd="publish", i=2)
        assert peer.ask(cmd="wait", kind="poses", n=1)["ok"]
        # the diagnostic signals reach the node through roslaunch's entry too, and leave it running
        pids = [p for p in _processes_mentioning("towel_corners_node") if p != launch.p.pid]
        assert len(pids) == 1, pids
        for sig, line in ((signal.SIGUSR1, r"Current thread"), (signal.SIGUSR2, r"^ros state end$")):
            os.kill(pids[0], sig)
            launch.wait_line(line, key="err")
        peer.ask(cmd="publish", i=3)
        assert peer.ask(cmd="wait", kind="poses", n=2)["ok"]
        launch.p.send_signal(signal.SIGINT)  # roslaunch passes it on to the node
        assert launch.finish(60) == 0
    finally:
        if peer is not None:
            peer.close()
        launch.kill()
    out = launch.lines["out"] + launch.lines["err"]
    assert any(SUMMARY.match(ln) for ln in out), "\n".join(out[-20:])


# --- data.capture ----------------------------------------------------------------------------------
@needs_ros
def test_capture_saves_pairs_on_request_without_overwriting(ros_env, frames_dir, tmp_path):
    ns = "cam_e"
    t = topics(ns)
    out = tmp_path / "captures"
    out.mkdir()
    (out / "image0_rgb.png").write_bytes(b"existing")
    cap = Proc([sys.executable, "-m", "data.capture", "--out", str(out), "--depth_topic", t["depth"],
                "--rgb_topic", t["rgb"]], ros_env, stdin=True)
    peer = None
    try:
        peer = Peer(ros_env, frames_dir, t)
        assert peer.ask(cmd="wait_links", no_info=True, timeout=TIMEOUT)["ok"]
        peer.ask(cmd="publish", i=3)
        cap.wait_line(r"^receiving depth and RGB", key="out")
        for n in (1, 2):
            cap.p.stdin.write("\n")
            cap.p.stdin.flush()
            cap.wait_line(rf"^saved image{n} \(", key="out")
        cap.p.stdin.write("q\n")
        cap.p.stdin.flush()
        assert cap.finish(60) == 0
    finally:
        if peer is not None:
            peer.close()
        cap.kill()
    assert (out / "image0_rgb.png").read_bytes() == b"existing"
    want_depth = read_raw_array(frames_dir / "image3.tif")
    want_rgb = read_rgb(frames_dir / "image3.png", crop=None)
    for n in (1, 2):
        np.testing.assert_array_equal(read_raw_array(out / f"image{n}_depth.tif"), want_depth)
        np.testing.assert_array_equal(read_rgb(out / f"image{n}_rgb.png", crop=None), want_rgb)
        assert (out / f"image{n}_annotated.png").is_file()


# --- the rclpy path, against a stand-in (ROS 2 is not installable here) ---------------------------------
def _fake_ros2(monkeypatch) -> dict:
    """Just enough of rclpy, builtin_interfaces and the message packages (ROS 2 field names) to drive the
    rclpy code path of utils/ros_client.py; records what the node subscribes and publishes."""
    rec: dict = {"subs": {}, "pubs": {}, "init": None, "shutdown": False}

    def mod(name: str, **attrs):
        m = types.ModuleType(name)
        m.__dict__.update(attrs)
        monkeypatch.setitem(sys.modules, name, m)
        return m

    class Msg:
        fields: dict = {}

        def __init__(self, **kw):
            for k, v in {**self.fields, **kw}.items():
                setattr(self, k, v() if callable(v) else v)

    def msg_class(name: str, **fields):
        return type(name, (Msg,), {"fields": fields})

    Time = msg_class("Time", sec=0, nanosec=0)
    Duration = msg_class("Duration", sec=0, nanosec=0)
    Header = msg_class("Header", stamp=Time, frame_id="")
    Point = msg_class("Point", x=0.0, y=0.0, z=0.0)
    Quat = msg_class("Quaternion", x=0.0, y=0.0, z=0.0, w=0.0)
    Pose = msg_class("Pose", position=Point, orientation=Quat)
    Vec = msg_class("Vector3", x=0.0, y=0.0, z=0.0)
    Color = msg_class("ColorRGBA", r=0.0, g=0.0, b=0.0, a=0.0)
    Marker = msg_class("Marker", header=Header, ns="", id=0, type=0, action=0, pose=Pose, scale=Vec, color=Color,
                       lifetime=Duration, text="")
    Marker.ADD, Marker.DELETEALL, Marker.SPHERE, Marker.TEXT_VIEW_FACING = 0, 3, 2, 9
    for name, attrs in {
        "builtin_interfaces": {}, "builtin_interfaces.msg": {"Time": Time, "Duration": Duration},
        "std_msgs": {}, "std_msgs.msg": {"Header": Header, "String": msg_class("String", data="")},
        "geometry_msgs": {}, "geometry_msgs.msg": {"Pose": Pose, "PoseArray": msg_class("PoseArray", header=Header,
                                                                                        poses=list)},
        "visualization_msgs": {}, "visualization_msgs.msg": {"Marker": Marker,
                                                             "MarkerArray": msg_class("MarkerArray", markers=list)},
        "sensor_msgs": {}, "sensor_msgs.msg": {
            "Image": msg_class("Image", header=Header, height=0, width=0, encoding="", is_bigendian=0, step=0,
                               data=list),
            "CameraInfo": msg_class("CameraInfo", header=Header, height=0, width=0, k=lambda: [0.0] * 9)},
    }.items():
        m = mod(name, **attrs)
        if "." in name:
            sys.modules[name.split(".")[0]].msg = m

    class Pub:
        def __init__(self, topic, qos):
            self.topic, self.qos, self.sent = topic, qos, []

        def publish(self, msg):
            self.sent.append(msg)

        def get_subscription_count(self):
            return 1

    class Node:
        def __init__(self, name):
            self.name = name

        def create_subscription(self, cls, topic, cb, qos):
            rec["subs"][topic] = (cls, cb, qos)

        def create_publisher(self, cls, topic, qos):
            rec["pubs"][topic] = Pub(topic, qos)
            return rec["pubs"][topic]

        def get_fully_qualified_name(self):
            return "/" + self.name

        def count_publishers(self, topic):
            return 2 if topic.endswith("image_raw") else 1

        def get_clock(self):
            return types.SimpleNamespace(now=lambda: types.SimpleNamespace(nanoseconds=int(101.25e9)))

        def destroy_node(self):
            rec["destroyed"] = True

    class Executor:
        def __init__(self):
            self.stop = threading.Event()

        def add_node(self, node):
            self.node = node

        def spin(self):
            self.stop.wait()

        def shutdown(self, timeout_sec=None):
            self.stop.set()

    enum = types.SimpleNamespace
    qos = mod("rclpy.qos", QoSProfile=lambda **kw: kw, HistoryPolicy=enum(KEEP_LAST="keep_last"),
              ReliabilityPolicy=enum(BEST_EFFORT="best_effort", RELIABLE="reliable"),
              DurabilityPolicy=enum(TRANSIENT_LOCAL="transient_local", VOLATILE="volatile"))
    executors = mod("rclpy.executors", SingleThreadedExecutor=Executor)
    signals = mod("rclpy.signals", SignalHandlerOptions=enum(NO="no"))
    mod("rclpy", init=lambda args, signal_handler_options=None: rec.update(init=(args, signal_handler_options)),
        create_node=Node, try_shutdown=lambda: rec.update(shutdown=True), qos=qos, executors=executors,
        signals=signals)
    return rec


def test_rclpy_path_subscribes_decodes_and_publishes(monkeypatch):
    import array

    from utils.live.inference import Corner
    from utils.live.ros_node import DetectionPublisher, RosSource

    rec = _fake_ros2(monkeypatch)
    logs: list[str] = []
    src = RosSource("rclpy", "/cam/depth_registered/image_raw", "/cam/rgb/image_raw", argv=["x", "--ros-args"],
                    log=logs.append, camera_timeout=0)
    client = src.start()
    assert rec["init"] == (["x", "--ros-args"], "no")  # our signal handling, not rclpy's
    assert set(rec["subs"]) == {"/cam/depth_registered/image_raw", "/cam/rgb/image_raw",
                                "/cam/depth_registered/camera_info"}
    assert rec["subs"]["/cam/depth_registered/image_raw"][2]["reliability"] == "best_effort"
    S = sys.modules["sensor_msgs.msg"]
    B = sys.modules["builtin_interfaces.msg"]
    info = S.CameraInfo(height=480, width=640, k=[525.0, 0, 318.0, 0, 523.0, 242.0, 0, 0, 1])
    rec["subs"]["/cam/depth_registered/camera_info"][1](info)
    depth = np.full((480, 640), 1000, np.uint16)
    dmsg = S.Image(height=480, width=640, encoding="16UC1", step=1280, data=array.array("B", depth.tobytes()))
    dmsg.header.stamp, dmsg.header.frame_id = B.Time(sec=101, nanosec=200_000_000), "cam_rgb_optical_frame"
    rec["subs"]["/cam/depth_registered/image_raw"][1](dmsg)  # no RGB: processed all the same
    src.should_stop = lambda: src.slot.received > 0 and src.slot.item is None
    frames = list(src)
    assert len(frames) == 1 and frames[0].t == pytest.approx(101.2) and frames[0].rgb is None
    assert float(frames[0].depth_m[0, 0]) == pytest.approx(1.0) and src.intrinsics == (525.0, 523.0, 318.0, 242.0)
    pub = DetectionPublisher(client, render=lambda det, caption: np.zeros((4, 6, 3), np.uint8))
    det = types.SimpleNamespace(table_normal=None,
                                corners=[Corner(0.9, (10.0, 20.0), (98.0, 92.0), 1.0, (0.1, -0.2, 1.0)),
                                         Corner(0.5, (30.0, 40.0), (118.0, 112.0), None, None)])
    lat = pub.publish(frames[0], det, {"frame": 0, "t": 101.2, "corners": []}, "caption")
    assert lat == pytest.approx(0.05)  # the node's clock (101.25 s) minus the stamp
    poses = rec["pubs"]["towel_corners/poses"].sent[0]
    assert poses.header is dmsg.header and len(poses.poses) == 1  # the corner without depth has no pose
    assert (poses.poses[0].position.x, poses.poses[0].position.z, poses.poses[0].orientation.w) == (0.1, 1.0, 1.0)
    markers = rec["pubs"]["towel_corners/markers"].sent[0].markers
    assert [m.action for m in markers] == [3, 0, 0] and markers[1].lifetime.sec == 1
    img = rec["pubs"]["towel_corners/image"].sent[0]
    assert isinstance(img.data, array.array) and len(img.data) == 4 * 6 * 3 and img.step == 18
    assert rec["pubs"]["towel_corners/json"].sent[0].data.startswith('{"frame": 0')
    assert src.state() == ["callbacks camera_info 1, rgb 0, depth 1",
                           "sub /cam/depth_registered/camera_info: 1 publishers",
                           "sub /cam/rgb/image_raw: 2 publishers", "sub /cam/depth_registered/image_raw: 2 publishers",
                           *[f"pub towel_corners/{k}: 1 subscriptions" for k in ("poses", "json", "markers", "image")]]
    src.close()
    assert rec["shutdown"] and rec.get("destroyed")
