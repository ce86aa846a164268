"""The core's preprocessing steps written the authors' way, with NumPy and OpenCV.

Same parameters as core/examples/preprocess_raw.rs: window 250-2000 mm, a removed rectangle,
a half-plane, the hands line, crop 448x448 at (32, 32), masked area averaging to 224x224
(cv2.resize INTER_AREA of depth*valid and of valid, divided; missing below half coverage),
output in metres. Usage: preprocess_numpy.py IN.u16 W H RUST_OUT.f32 [REPEATS]
"""
import sys
import time

import cv2
import numpy as np


def preprocess(img):
    d = img.astype(np.float32)
    h, w = img.shape
    d[(img < 250) | (img > 2000)] = 0
    d[460:512, 200:312] = 0  # remove rect
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
    d[0.1 * uu + 1.0 * vv - 20.0 < 0] = 0  # half-plane keeps >= 0
    # hands line through (100, 90) and (420, 70), robot at (256, 500)
    ax, ay, bx, by = 100.0, 90.0, 420.0, 70.0
    na, nb = -(by - ay), bx - ax
    nc = -(na * ax + nb * ay)
    s = 1.0 if na * 256 + nb * 500 + nc >= 0 else -1.0
    d[s * (na * uu + nb * vv + nc) < 0] = 0
    c = d[32:480, 32:480]
    valid = (c > 0).astype(np.float32)
    num = cv2.resize(c, (224, 224), interpolation=cv2.INTER_AREA)
    den = cv2.resize(valid, (224, 224), interpolation=cv2.INTER_AREA)
    out = np.where(den >= 0.5, num / np.maximum(den, 1e-12), 0.0).astype(np.float32)
    return out * 1e-3


def main():
    path, w, h, rust_out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    repeats = int(sys.argv[5]) if len(sys.argv) > 5 else 200
    img = np.fromfile(path, dtype="<u2").reshape(h, w)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = preprocess(img)
        times.append(time.perf_counter() - t)
    times.sort()
    print(f"python numpy {np.__version__} + opencv {cv2.__version__}: median {times[len(times) // 2] * 1e3:.3f} ms over {repeats} runs")
    ours = np.fromfile(rust_out, dtype="<f4").reshape(224, 224)
    both = (ours > 0) & (out > 0)
    print(f"agreement: {np.mean((ours > 0) == (out > 0)) * 100:.3f} % of pixels agree on valid/missing; "
          f"max |difference| where both valid {np.max(np.abs(ours[both] - out[both])) * 1e3:.4f} mm")


if __name__ == "__main__":
    main()
