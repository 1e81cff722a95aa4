"""jawOpen of ``perfcap face rig`` against MediaPipe's reading of the same frames, for the other people's
clips (evaluation only): one panel per clip, our mouthClose beside, r in the legend.

    python scripts/face_jaw_plot.py --model models/face/rig.pt -o reports/face/rig_jaw.png [--clips ...]
"""

from __future__ import annotations

import argparse

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from perfcap.config import shared_path
from perfcap.face.evaluate_rig import pearson, reference_on
from perfcap.face.rig import rig_video


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="models/face/rig.pt")
    ap.add_argument("-o", "--output", required=True, help="the plot (.png)")
    ap.add_argument("--clips", nargs="+", default=["liveportrait_d9", "liveportrait_d13"])
    a = ap.parse_args()
    fig, axes = plt.subplots(len(a.clips), 1, figsize=(14, 3.5 * len(a.clips)), squeeze=False)
    for ax, clip in zip(axes[:, 0], a.clips):
        res = rig_video(shared_path("data", "face", "more", "videos", clip + ".mp4"), a.model)
        names, scores, ref_found = reference_on(f"more_{clip}_mediapipe", res.frames)
        theirs = np.where(ref_found, scores[:, names.index("jawOpen")], np.nan)
        ours = np.where(res.found, res.weights[:, res.names.index("jawOpen")], np.nan)
        # r over the frames both found, as perfcap face evaluate-rig reports it
        ax.plot(ours, label=f"perfcap jawOpen (r {pearson(ours, theirs):.3f})")
        ax.plot(theirs, label="MediaPipe jawOpen")
        ax.plot(res.weights[:, res.names.index("mouthClose")], label="perfcap mouthClose", alpha=0.5)
        ax.set_title(f"{clip} ({a.model})")
        ax.set_xlabel("frame")
        ax.legend()
    fig.tight_layout()
    fig.savefig(a.output, dpi=80)
    print(f"wrote {a.output}")


if __name__ == "__main__":
    main()
