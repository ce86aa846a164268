"""A ROS 2 depth camera driver as it appears on Zenoh, written with libraries plyfollow does not
use: rosbags' typestore serialises sensor_msgs/msg/Image and CameraInfo to CDR, eclipse-zenoh
publishes them in the key form of zenoh-bridge-ros2dds (the topic name) or of rmw_zenoh
(domain/topic/type/hash, with its attachment).

    python ros_camera.py ENDPOINT --form bridge|rmw_zenoh --good N [--bad] [--encoding 16UC1|32FC1]

Publishes a camera_info, N good frames at 30 Hz, then (with --bad) one frame of each bad kind
(another encoding, big-endian data, a short step, truncated CDR, a size the model was not
trained for, a stamp 5 s in the future), then N more good frames. Prints one JSON line per good
frame it sent: {"index", "stamp_ns", "sum", "first", "last"} (the pixels' sum and the first and
last pixel, as the receiver must see them), and finally {"sent_bad": [...]}.
"""
import argparse
import json
import struct
import sys
import time

import numpy as np
import zenoh
from rosbags.typesys import Stores, get_typestore

TOPIC = "camera/depth/image_raw"
INFO_TOPIC = "camera/depth/camera_info"
# rmw_zenoh's type hashes (Jazzy) of sensor_msgs/msg/Image and CameraInfo (RIHS01: sha256 of the
# type description); the receiver subscribes with * in their place.
IMAGE_HASH = "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47"
INFO_HASH = "RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275"
W = H = 512

ts = get_typestore(Stores.ROS2_JAZZY)
Image = ts.types["sensor_msgs/msg/Image"]
CameraInfo = ts.types["sensor_msgs/msg/CameraInfo"]
Header = ts.types["std_msgs/msg/Header"]
Time = ts.types["builtin_interfaces/msg/Time"]
Roi = ts.types["sensor_msgs/msg/RegionOfInterest"]


def key(form, topic, ros_type, type_hash):
    if form == "bridge":
        return topic
    return f"0/{topic}/{ros_type}/{type_hash}"


def header(stamp_ns):
    return Header(stamp=Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id="depth_camera_link")


def pixels(index, encoding, w=W, h=H):
    base = (np.arange(w * h, dtype=np.int64) * 7 + index * 13) % 1500 + 400  # mm
    if encoding == "16UC1":
        return base.astype("<u2")
    return (base / 1000.0).astype("<f4")


def image(stamp_ns, index, encoding="16UC1", w=W, h=H, step=None, bigendian=0, data=None):
    px = pixels(index, encoding, w, h) if data is None else data
    raw = px.tobytes()
    bpp = 2 if encoding in ("16UC1", "mono16") else 4
    return Image(
        header=header(stamp_ns), height=h, width=w, encoding=encoding, is_bigendian=bigendian,
        step=step if step is not None else w * bpp, data=np.frombuffer(raw, dtype=np.uint8),
    ), px


def camera_info(stamp_ns):
    k = np.array([252.0, 0, 255.5, 0, 252.0, 255.5, 0, 0, 1.0])
    return CameraInfo(
        header=header(stamp_ns), height=H, width=W, distortion_model="plumb_bob", d=np.zeros(5),
        k=k, r=np.eye(3).reshape(9), p=np.array([252.0, 0, 255.5, 0, 0, 252.0, 255.5, 0, 0, 0, 1.0, 0]),
        binning_x=0, binning_y=0, roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )


class Publisher:
    def __init__(self, session, form, topic, ros_type, type_hash):
        self.session, self.form = session, form
        self.key = key(form, topic, ros_type, type_hash)
        self.seq = 0
        self.gid = bytes(range(16))

    def put(self, payload):
        self.seq += 1
        if self.form == "rmw_zenoh":
            # rmw_zenoh's attachment: sequence number, source timestamp (ns), GID length and GID.
            att = struct.pack("<qqB", self.seq, time.time_ns(), 16) + self.gid
            self.session.put(self.key, bytes(payload), attachment=att)
        else:
            self.session.put(self.key, bytes(payload))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("endpoint")
    ap.add_argument("--form", choices=["bridge", "rmw_zenoh"], required=True)
    ap.add_argument("--good", type=int, default=10)
    ap.add_argument("--bad", action="store_true")
    ap.add_argument("--encoding", default="16UC1", choices=["16UC1", "32FC1"])
    a = ap.parse_args()
    conf = zenoh.Config.from_json5(json.dumps({
        "mode": "peer", "connect": {"endpoints": [a.endpoint]}, "scouting": {"multicast": {"enabled": False}},
    }))
    session = zenoh.open(conf)
    img_pub = Publisher(session, a.form, TOPIC, "sensor_msgs::msg::dds_::Image_", IMAGE_HASH)
    info_pub = Publisher(session, a.form, INFO_TOPIC, "sensor_msgs::msg::dds_::CameraInfo_", INFO_HASH)
    time.sleep(1.0)  # let the subscriber's declaration reach us
    sent = 0

    def good(index):
        nonlocal sent
        stamp = time.time_ns() - 20_000_000  # exposure 20 ms ago
        info_pub.put(ts.serialize_cdr(camera_info(stamp), CameraInfo.__msgtype__))
        msg, px = image(stamp, index, a.encoding)
        img_pub.put(ts.serialize_cdr(msg, Image.__msgtype__))
        v = px.astype(np.float64)
        print(json.dumps({"index": index, "stamp_ns": stamp, "sum": float(v.sum()),
                          "first": float(v[0]), "last": float(v[-1])}), flush=True)
        sent += 1
        time.sleep(1 / 30)

    for i in range(a.good):
        good(i)
    bad = []
    if a.bad:
        now = time.time_ns()
        cases = [
            ("encoding", image(now, 0, "16UC1")[0]),
            ("big_endian", image(now, 0, bigendian=1)[0]),
            ("step", image(now, 0, step=W * 2 - 2)[0]),
            ("size", image(now, 0, w=320, h=288)[0]),
            ("future", image(now + 5 * 10**9, 0)[0]),
        ]
        # "encoding": the same pixels declared mono16, which plyfollow does not take as depth.
        cases[0] = ("encoding", Image(header=cases[0][1].header, height=H, width=W, encoding="mono16",
                                      is_bigendian=0, step=W * 2, data=cases[0][1].data))
        for kind, msg in cases:
            img_pub.put(ts.serialize_cdr(msg, Image.__msgtype__))
            bad.append(kind)
            time.sleep(1 / 30)
        truncated = ts.serialize_cdr(image(now, 0)[0], Image.__msgtype__)[:-100]
        img_pub.put(truncated)
        bad.append("malformed")
        time.sleep(1 / 30)
        for i in range(a.good, 2 * a.good):
            good(i)
    print(json.dumps({"sent_good": sent, "sent_bad": bad}), flush=True)
    time.sleep(0.5)
    session.close()


if __name__ == "__main__":
    sys.exit(main())
