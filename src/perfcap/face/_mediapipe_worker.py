"""Labeller worker: runs *inside the labeller environment* (``.venv-labeller``, mediapipe 0.10.21, numpy<2).

It imports nothing from perfcap (perfcap's own environment has numpy 2, mediapipe pins numpy<2), so
``perfcap.face.labeller`` runs it as a subprocess with that environment's Python::

    .venv-labeller/bin/python _mediapipe_worker.py VIDEO OUT.npz [--every N] [--static] [--refine]

Writes ``OUT.npz`` with ``frames`` [N] int64 (0-based frame index), ``mesh`` [N, 468, 2] float32 pixel
coordinates (x right, y down, pixel centres at integers; NaN where no face was found), ``found`` [N] bool,
``width``, ``height``, ``settings`` (a string). Frame indices count decoded frames from the start of the
file, as perfcap's own reader does.
"""

from __future__ import annotations

import argparse
import sys
import time

import cv2
import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("video")
    ap.add_argument("out")
    ap.add_argument("--every", type=int, default=1)
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--stop", type=int, default=-1)
    ap.add_argument("--static", action="store_true", help="detect in every frame (no tracking)")
    ap.add_argument("--refine", action="store_true", help="refine_landmarks (attention mesh)")
    a = ap.parse_args(argv)
    import mediapipe as mp

    cap = cv2.VideoCapture(a.video)
    if not cap.isOpened():
        print(f"cannot open video {a.video}", file=sys.stderr)
        return 3
    w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
    h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    fm = mp.solutions.face_mesh.FaceMesh(
        static_image_mode=a.static, max_num_faces=1, refine_landmarks=a.refine,
        min_detection_confidence=0.5, min_tracking_confidence=0.5,
    )
    frames, meshes, found = [], [], []
    i = -1
    t0 = time.time()
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        i += 1
        if i < a.start or (a.stop >= 0 and i >= a.stop):
            continue
        # tracking mode needs consecutive frames; static mode can skip straight to the chosen ones
        if (i - a.start) % a.every != 0:
            continue
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        res = fm.process(rgb)
        pts = np.full((468, 2), np.nan, np.float32)
        if res.multi_face_landmarks:
            lm = res.multi_face_landmarks[0].landmark
            xy = np.array([(p.x, p.y) for p in lm[:468]], np.float32)
            # mediapipe normalised coords: 0..1 over the image edges -> pixel centres
            pts[:, 0] = xy[:, 0] * w - 0.5
            pts[:, 1] = xy[:, 1] * h - 0.5
        frames.append(i)
        meshes.append(pts)
        found.append(bool(res.multi_face_landmarks))
    dt = time.time() - t0
    settings = f"mediapipe {mp.__version__} face_mesh static={a.static} refine={a.refine} every={a.every}"
    np.savez_compressed(
        a.out, frames=np.array(frames, np.int64), mesh=np.array(meshes, np.float32).reshape(-1, 468, 2),
        found=np.array(found, bool), width=w, height=h, settings=settings,
    )
    print(f"labelled {len(frames)} frames ({sum(found)} with a face) in {dt:.1f}s: {settings}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
