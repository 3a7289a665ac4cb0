"""The two dataset layouts `thermalloc eval` reads: a folder with poses.csv, and STheReO."""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass

import numpy as np
from PIL import Image

STEREO_FRAMES = os.path.join("image", "stereo_thermal_14_left")
STEREO_POSES = os.path.join("pose", "global_pose.csv")


@dataclass
class Sample:
    frame: str
    position: np.ndarray  # [3]
    quaternion: np.ndarray  # [4] (w, x, y, z), unit, w >= 0


def _unit(q: np.ndarray) -> np.ndarray:
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def read_frame(path: str) -> np.ndarray:
    img = Image.open(path)
    arr = np.array(img)
    if img.mode.startswith("I"):
        arr = arr.astype(np.uint16)
    if arr.ndim != 2:
        raise ValueError(f"{path}: expected a single-channel 8- or 16-bit PNG, found mode {img.mode}")
    return arr


def rotation_from_rpy_deg(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw)·Ry(pitch)·Rx(roll) as a quaternion (w, x, y, z)."""
    def axis(angle, i):
        q = np.zeros(4)
        q[0] = math.cos(math.radians(angle) / 2)
        q[1 + i] = math.sin(math.radians(angle) / 2)
        return q

    def mul(a, b):
        w1, x1, y1, z1 = a
        w2, x2, y2, z2 = b
        return np.array([
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ])

    return _unit(mul(mul(axis(yaw, 2), axis(pitch, 1)), axis(roll, 0)))


def read_poses_csv(folder: str) -> list[Sample]:
    path = os.path.join(folder, "poses.csv")
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or [c.strip() for c in rows[0]] != ["frame", "x", "y", "z", "qw", "qx", "qy", "qz"]:
        raise ValueError(f"{path} line 1: expected the header frame,x,y,z,qw,qx,qy,qz")
    samples = []
    for n, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) != 8:
            raise ValueError(f"{path} line {n}: expected 8 fields, found {len(row)}")
        v = np.array([float(c) for c in row[1:]])
        samples.append(Sample(os.path.join(folder, row[0].strip()), v[:3], _unit(v[3:])))
    return samples


def read_stereo(folder: str, tolerance: float = 0.25) -> list[Sample]:
    poses = []
    with open(os.path.join(folder, STEREO_POSES)) as f:
        for row in csv.reader(f):
            if row:
                t, e, n, alt, roll, pitch, yaw = map(float, row)
                poses.append((t, np.array([e, n, alt]), rotation_from_rpy_deg(roll, pitch, yaw)))
    poses.sort(key=lambda p: p[0])
    times = np.array([p[0] for p in poses])
    samples = []
    frames_dir = os.path.join(folder, STEREO_FRAMES)
    for name in sorted(os.listdir(frames_dir), key=lambda s: int(os.path.splitext(s)[0]) if s[:-4].isdigit() else 0):
        if not name.lower().endswith(".png"):
            continue
        t = int(os.path.splitext(name)[0]) * 1e-9
        i = int(np.argmin(np.abs(times - t)))
        if abs(times[i] - t) <= tolerance:
            samples.append(Sample(os.path.join(frames_dir, name), poses[i][1], poses[i][2]))
    return samples


def read_sequence(folder: str, tolerance: float = 0.25) -> list[Sample]:
    if os.path.isfile(os.path.join(folder, "poses.csv")):
        return read_poses_csv(folder)
    if os.path.isfile(os.path.join(folder, STEREO_POSES)):
        return read_stereo(folder, tolerance)
    raise ValueError(f"{folder}: neither poses.csv nor {STEREO_POSES} is there")
