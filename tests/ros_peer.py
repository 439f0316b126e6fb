"""The other end of the live-ROS tests: a camera that publishes frames on command, and a recorder of the node's outputs.

Runs as its own process (``python -m tests.ros_peer ...``; rospy allows one node per process and reconfigures
logging) and speaks one JSON object per line: commands on stdin, answers on stdout. Waiting is for conditions
(connections, message counts) with timeouts.
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import os
import signal
import sys
import threading
import time

from data.capture.ros_client import connect, ros_flavour, stamp_seconds, write_state
from utils.live.ros_replay import CameraPublisher, load_folder


class Recorder:
    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.got: dict[str, list] = {"poses": [], "json": [], "markers": [], "image": []}

    def add(self, kind: str, item: dict) -> None:
        with self.cond:
            self.got[kind].append(item)
            self.cond.notify_all()

    def wait(self, kind: str, n: int, timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: len(self.got[kind]) >= n, timeout)


def wait_until(cond, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            return False
        time.sleep(0.02)  # rospy has no connection event to wait on: poll the condition
    return True


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dir", required=True)
    ap.add_argument("--depth_topic", required=True)
    ap.add_argument("--rgb_topic", required=True)
    ap.add_argument("--info_topic", required=True)
    ap.add_argument("--intrinsics", required=True)
    ap.add_argument("--out_ns", default="", help="the node's output topics' prefix; empty: record nothing")
    args = ap.parse_args()
    # a failed wait in the tests dumps this process's threads too (the publishing side of a silent link)
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    # and its client library's state per topic on SIGUSR2, as realtime.py prints it (registered before connecting:
    # the default action of SIGUSR2 would end the process)
    held: list = []
    signal.signal(signal.SIGUSR2, lambda *_: write_state(lambda: held[0].state() if held else ["no ROS client yet"]))
    # a name of its own: a second node registering the same name makes the master shut the first one down
    client = connect(ros_flavour() or "rospy", f"ros_test_peer_{os.getpid()}", ["ros_peer"])
    held.append(client)
    frames = load_folder(args.dir)
    intrinsics = [float(v) for v in args.intrinsics.split(",")]
    cam = CameraPublisher(client, args.depth_topic, args.rgb_topic, args.info_topic, intrinsics)
    cam.pub_info.publish(cam.camera_info(frames[0][1].shape[:2], client.now()))  # latched: each new subscriber gets it
    rec = Recorder()
    subs = []
    if args.out_ns:
        g, v, s, m = client.geometry_msgs, client.visualization_msgs, client.sensor_msgs, client.std_msgs
        ns = args.out_ns.rstrip("/")

        def on_poses(msg):
            rec.add("poses", {"stamp": stamp_seconds(msg.header.stamp), "frame_id": msg.header.frame_id,
                              "xyz": [[p.position.x, p.position.y, p.position.z] for p in msg.poses],
                              "quat": [[p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
                                       for p in msg.poses]})

        def on_markers(msg):
            rec.add("markers", {"stamp": stamp_seconds(msg.markers[0].header.stamp) if msg.markers else None,
                                "types": [mk.type for mk in msg.markers], "actions": [mk.action for mk in msg.markers],
                                "xyz": [[mk.pose.position.x, mk.pose.position.y, mk.pose.position.z]
                                        for mk in msg.markers if mk.type == mk.SPHERE]})

        def on_image(msg):
            rec.add("image", {"stamp": stamp_seconds(msg.header.stamp), "encoding": msg.encoding,
                              "shape": [msg.height, msg.width], "bytes": len(msg.data)})

        subs = [client.subscribe(f"{ns}/poses", g.PoseArray, on_poses, queue=100),
                client.subscribe(f"{ns}/json", m.String, lambda msg: rec.add("json", json.loads(msg.data)), queue=100),
                client.subscribe(f"{ns}/markers", v.MarkerArray, on_markers, queue=100),
                client.subscribe(f"{ns}/image", s.Image, on_image, queue=100)]
    pubs = [cam.pub_depth, cam.pub_info] + ([cam.pub_rgb] if cam.pub_rgb is not None else [])

    print(json.dumps({"ready": True, "frames": len(frames)}), flush=True)
    for line in sys.stdin:
        cmd = json.loads(line)
        c, out = cmd["cmd"], {}
        if c == "wait_links":  # the node subscribes to our camera (without camera_info: "no_info"), we to its outputs
            need = pubs[:] if not cmd.get("no_info") else [p for p in pubs if p is not cam.pub_info]
            out["ok"] = wait_until(lambda: all(client.has_subscribers(p) for p in need)  # noqa: B023
                                   and all(sb.get_num_connections() > 0 for sb in subs), cmd.get("timeout", 30))
            if out["ok"] and not cmd.get("no_info"):
                # once more now that the node is connected, as a camera driver sends camera_info with every frame:
                # under load the latched copy was seen never to arrive (2 of 5 full-suite runs) although both ends
                # counted the link, and a node must not depend on the latch anyway
                cam.pub_info.publish(cam.camera_info(frames[0][1].shape[:2], client.now()))
        elif c == "publish":
            _name, raw, rgb = frames[cmd["i"]]
            out["stamp"] = cam.publish(raw, rgb if cmd.get("rgb", True) else None)
        elif c == "burst":  # back to back, as fast as we can publish
            out["stamps"] = [cam.publish(*frames[k % len(frames)][1:]) for k in range(cmd["n"])]
            out["frames"] = [k % len(frames) for k in range(cmd["n"])]
        elif c == "wait":
            out["ok"] = rec.wait(cmd["kind"], cmd["n"], cmd.get("timeout", 30))
        elif c == "dump":
            with rec.cond:
                out = {k: list(v) for k, v in rec.got.items()}
        elif c == "quit":
            break
        print(json.dumps(out), flush=True)
    client.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
